"""Base machinery of the kernel feature maps Φ(x) (Ramos & Ott 2016, section 2).

``Features`` is the interface every feature map implements (``fit``, ``transform``,
``gradient_dot``, persistence) and the generic part of mapping a Gaussian input N(μ, Σ)
to its expected feature vector (the mean map of eq. 18): ``transform_gaussian(means,
covariances, method=...)`` with ``"exact"`` (closed form where one exists),
``"quadrature"`` (deterministic Gauss–Hermite product rule, order chosen per input and
principal axis) and ``"monte_carlo"`` (the paper's estimator with ``n_samples`` draws).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from functools import lru_cache
from typing import Any, NamedTuple

import numpy as np
import scipy.sparse as sp
from numpy.polynomial.hermite_e import hermegauss

from ..errors import InputError, NotFittedError
from ..params import ParamsMixin
from ..validation import as_covariances, as_points

GAUSSIAN_METHODS = ("exact", "quadrature", "monte_carlo")


@lru_cache(maxsize=64)
def gauss_hermite_rule(orders: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Tensor-product Gauss–Hermite nodes ``(Q, D)`` and weights ``(Q,)`` for N(0, I), with
    ``orders[d]`` nodes along axis d (Q = Π orders)."""
    rules = [hermegauss(int(o)) for o in orders]
    grids = np.meshgrid(*[x for x, _ in rules], indexing="ij")
    wgrids = np.meshgrid(*[w / w.sum() for _, w in rules], indexing="ij")
    nodes = np.stack([g.ravel() for g in grids], axis=1)
    weights = np.prod(np.stack([g.ravel() for g in wgrids], axis=1), axis=1)
    return nodes, weights


def _hermite_rule_table(orders: np.ndarray) -> tuple[np.ndarray, ...]:
    """Concatenated Gauss–Hermite rules for per-input, per-axis ``orders`` ``(N, D)``:
    (rule of each input, rule start offsets, nodes ``(M, D)``, weights ``(M,)``)."""
    code = np.zeros(len(orders), dtype=np.int64)
    for d in range(orders.shape[1]):  # orders are < 64: one integer per combination, as
        code = code * 64 + orders[:, d]  # np.unique(axis=0) sorts rows far more slowly
    _, first, rule_of = np.unique(code, return_index=True, return_inverse=True)
    rules = [gauss_hermite_rule(tuple(int(o) for o in orders[i])) for i in first]
    start = np.cumsum([0] + [len(w) for _, w in rules])
    return (rule_of.ravel(), start, np.vstack([z for z, _ in rules]),
            np.concatenate([w for _, w in rules]))


class FeatureRows(NamedTuple):
    """Sparse feature rows as CSR arrays: int64 ``indptr`` ``(N + 1,)``, int64 ``indices``
    and ``data`` of the nonzeros, over ``n_features`` columns. What SGD reads; cheaper to
    make per scan than a SciPy matrix (whose constructor checks cost ~0.1 ms a call)."""

    indptr: np.ndarray
    indices: np.ndarray
    data: np.ndarray
    n_features: int

    @property
    def n_rows(self) -> int:
        return len(self.indptr) - 1

    @classmethod
    def of_csr(cls, matrix: sp.spmatrix) -> FeatureRows:
        m = matrix.tocsr()
        return cls(m.indptr.astype(np.int64, copy=False), m.indices.astype(np.int64, copy=False),
                   m.data, m.shape[1])

    def to_csr(self) -> sp.csr_matrix:
        return sp.csr_matrix((self.data, self.indices, self.indptr),
                             shape=(self.n_rows, self.n_features))


def stack_rows(parts: list, n_features: int):
    """Stack feature blocks (dense arrays or CSR matrices) row-wise."""
    if not sp.issparse(parts[0]):
        return np.vstack(parts)
    parts = [p.tocsr() for p in parts]
    offsets = np.cumsum([0] + [p.nnz for p in parts[:-1]])
    indptr = np.concatenate([np.zeros(1, np.int64)] + [p.indptr[1:] + o for p, o in
                                                       zip(parts, offsets, strict=True)])
    return sp.csr_matrix((np.concatenate([p.data for p in parts]),
                          np.concatenate([p.indices for p in parts]), indptr),
                         shape=(sum(p.shape[0] for p in parts), n_features))


def covariance_factors(covs: np.ndarray) -> np.ndarray:
    """Square-root factors L with L Lᵀ = Σ for ``(N, D, D)`` PSD matrices (eigen-based, robust)."""
    sym = 0.5 * (covs + np.swapaxes(covs, 1, 2))
    evals, evecs = np.linalg.eigh(sym)
    return evecs * np.sqrt(np.clip(evals, 0.0, None))[:, None, :]


# m: maps whose first points lie farther from the world's origin get a local one (below
# this, every log the project knows keeps its frame, and its maps their exact bits)
FAR_FROM_ORIGIN = 100_000.0


class Features(ParamsMixin, ABC):
    """Common interface: ``fit``, ``transform``, ``transform_gaussian``, ``gradient_dot``."""

    kind: str = ""
    sparse_output: bool = False
    dim_: int
    # the local frame of a map far from the world's origin (UTM, ECEF): points are
    # taken relative to it before any feature sees them (``HilbertMap`` does so), and
    # ``center_positions`` answers in the world's frame; None: the world's own origin
    origin_: np.ndarray | None = None

    def coordinate_limit(self) -> float:
        """How far (m) from the origin a point may lie (integer keys of a lattice)."""
        return float("inf")

    def local(self, X: np.ndarray) -> np.ndarray:
        """Validated points ``(N, D)`` in the local frame. The first points fit the
        features and, far from the world's origin (UTM, ECEF: beyond
        ``FAR_FROM_ORIGIN``), fix a local origin on a 1 km grid, so that integer lattice
        keys and float precision stay those of a map near (0, 0); a point beyond the
        keys' reach from it is an error, never a silently shared weight."""
        if not self.is_fitted:
            self.fit(X)
            if len(X) and np.isfinite(self.coordinate_limit()) and \
                    np.abs(X).max() > FAR_FROM_ORIGIN:
                self.origin_ = np.round(X[0] / 1000.0) * 1000.0
        local = X if self.origin_ is None else X - self.origin_
        limit = self.coordinate_limit()
        if len(local) and np.isfinite(limit) and np.abs(local).max() > limit:
            far = X[int(np.argmax(np.abs(local).max(axis=1)))]
            origin = self.origin_ if self.origin_ is not None else 0.0 * far
            raise InputError(f"a point at {np.array2string(far, precision=1)} m lies over "
                             f"{limit / 1000:,.0f} km from the map's origin "
                             f"({np.array2string(origin, precision=1)} m): one map cannot "
                             "hold it at this kernel size")
        return local

    def world(self, positions: np.ndarray) -> np.ndarray:
        """Local positions ``(N, D)`` in the world's frame."""
        return positions if self.origin_ is None else positions + self.origin_

    def full_state(self) -> dict[str, Any]:
        """``state()`` with the local frame's origin (when there is one)."""
        st = self.state()
        if self.origin_ is not None:
            st["origin"] = np.asarray(self.origin_, dtype=np.float64)
        return st

    @classmethod
    def restored(cls, state: dict[str, Any]) -> Features:
        """The inverse of ``full_state``."""
        state = dict(state)
        origin = state.pop("origin", None)
        obj = cls.from_state(state)
        if origin is not None:
            obj.origin_ = np.asarray(origin, dtype=np.float64).reshape(-1)
        return obj

    def fit(self, X: np.ndarray) -> Features:
        """Prepare the feature map from sample points ``(N, D)``; returns ``self``."""
        X = as_points(X)
        self.dim_ = X.shape[1]
        self._fit(X)
        return self

    def _fit(self, X: np.ndarray) -> None:
        pass

    @property
    def is_fitted(self) -> bool:
        return hasattr(self, "dim_")

    def _check(self, X: np.ndarray, name: str = "X") -> np.ndarray:
        if not self.is_fitted:
            raise NotFittedError(f"{type(self).__name__} is not fitted; call fit(X) first")
        return as_points(X, self.dim_, name)

    @property
    @abstractmethod
    def n_features_(self) -> int:
        """Current length of the feature vector (may grow for lazily allocated lattices)."""

    def transform(self, X: np.ndarray) -> np.ndarray | sp.csr_matrix:
        """Feature matrix ``(N, n_features_)`` of points ``X`` ``(N, D)``."""
        return self._transform(self._check(X), allocate=False)

    def transform_fit(self, X: np.ndarray) -> np.ndarray | sp.csr_matrix:
        """Like ``transform``, but lazily allocated features may grow to cover ``X``."""
        return self._transform(self._check(X), allocate=True)

    def training_rows(self, X: np.ndarray) -> np.ndarray | FeatureRows:
        """``transform_fit`` of points already validated (finite ``(N, dim_)`` float64),
        as SGD reads them: dense rows, or ``FeatureRows`` for sparse features."""
        phi = self._transform(X, allocate=True)
        return FeatureRows.of_csr(phi) if sp.issparse(phi) else phi

    def dot(self, X: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Φ(x)ᵀw for each point of validated ``X``: ``(N,)``; weights past ``len(w)`` count
        as zero (features allocated after the weights were sized)."""
        phi = self._transform(X, allocate=False)
        if phi.shape[1] > len(w):
            phi = phi[:, : len(w)]
        return np.asarray(phi @ w[: phi.shape[1]]).ravel()

    def known(self, X: np.ndarray, touched: np.ndarray) -> np.ndarray:
        """Whether each point of validated ``X`` reaches a feature that training data
        touched (``touched`` (n,) bool per feature; past its end: untouched): ``(N,)``.
        Dense features reach every point, so everything is known to them."""
        return np.ones(len(X), dtype=bool)

    @abstractmethod
    def _transform(self, X: np.ndarray, allocate: bool) -> np.ndarray | sp.csr_matrix: ...

    @abstractmethod
    def gradient_dot(self, X: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Σ_j w_j ∂Φ_j(x)/∂x for each point: ``(N, D)``; ``w`` is ``(n_features_,)``."""

    # ---- features of Gaussian inputs -------------------------------------------------
    def transform_gaussian(
        self,
        means: np.ndarray,
        covariances: np.ndarray,
        method: str = "exact",
        n_samples: int = 50,
        quadrature_order: int | None = None,
        random_state: int | np.random.Generator | None = None,
        allocate: bool = False,
    ) -> np.ndarray | sp.csr_matrix:
        """Expected features E[Φ(x)], x ~ N(mean, cov), per row: ``(N, n_features_)``.

        ``exact`` is the closed form (Fourier, Nyström) and falls back to ``quadrature``
        where none exists (sparse kernel); ``monte_carlo`` averages ``n_samples`` draws.
        """
        means = self._check(means, "means")
        covs = as_covariances(covariances, means.shape[0], self.dim_)
        if method not in GAUSSIAN_METHODS:
            raise InputError(f"method must be one of {GAUSSIAN_METHODS}, got {method!r}")
        if method == "monte_carlo" and n_samples < 1:
            raise InputError("n_samples must be >= 1")
        # bound temporary memory: ~16 M feature values (dense) per batch of inputs
        per_input = (n_samples if method == "monte_carlo" else 225) * (
            1 if self.sparse_output else max(self.n_features_, 1))
        batch = max(1, (1 << 24) // per_input) if not self.sparse_output else 1 << 15
        if len(means) > batch:
            rng = np.random.default_rng(random_state)
            parts = [self.transform_gaussian(means[s : s + batch], covs[s : s + batch],
                                             method, n_samples, quadrature_order, rng,
                                             allocate)
                     for s in range(0, len(means), batch)]
            return stack_rows(parts, self.n_features_)
        if method == "exact" and self.has_exact_gaussian():
            return self._transform_gaussian_exact(means, covs, allocate)
        factors = covariance_factors(covs)  # columns: principal axes scaled by their σ
        if method == "monte_carlo":
            rng = np.random.default_rng(random_state)
            n = len(means)
            rules = (np.arange(n), np.arange(0, n * n_samples + 1, n_samples),
                     rng.standard_normal((n * n_samples, self.dim_)),
                     np.full(n * n_samples, 1.0 / n_samples))
        else:
            orders = (
                np.full((len(means), self.dim_), quadrature_order)
                if quadrature_order
                else self.auto_quadrature_order(factors)
            )
            rules = _hermite_rule_table(orders)
        return self._expected_rows(means, factors, *rules, allocate)

    def auto_quadrature_order(self, factors: np.ndarray) -> np.ndarray:
        """Gauss–Hermite order per input and principal axis ``(N, D)`` from the axis' spread
        in kernel units (σ / width, ``factors`` from ``covariance_factors``): 3 nodes up
        to 0.1, then 2 more per 0.1, at most 15 (error ≲ 0.3% up to 0.4)."""
        sig = np.linalg.norm(factors, axis=1) * self._kernel_scale()
        return np.clip(2 * np.ceil(10.0 * sig) + 1, 3, 15).astype(np.int64)

    def _kernel_scale(self) -> float:
        """Inverse length scale of the kernel (1/m), used to size quadrature rules."""
        return 1.0

    def _expected_rows(self, means, factors, rule_of, rule_start, nodes, weights, allocate):
        """Σ_q w_q Φ(μ_i + L_i z_q) per input i, with input i using the nodes z and weights w
        of rule ``rule_of[i]``: rows ``rule_start[r]:rule_start[r + 1]`` of ``nodes``
        ``(M, D)`` and ``weights`` ``(M,)``; ``factors`` ``(N, D, D)`` are the L_i."""
        n = len(means)
        counts = np.diff(rule_start)[rule_of]
        inp = np.repeat(np.arange(n), counts)
        first = np.repeat(np.cumsum(counts) - counts, counts)
        node = rule_start[rule_of][inp] + np.arange(len(inp)) - first
        pts = means[inp] + np.einsum("pij,pj->pi", factors[inp], nodes[node])
        avg = sp.csr_matrix((weights[node], (inp, np.arange(len(inp)))), shape=(n, len(inp)))
        basis = self._linear_basis(pts, allocate)
        if sp.issparse(basis):
            out = (avg @ basis).tocsr()
            out.sum_duplicates()
            return out
        return self._from_linear_basis(np.asarray(avg @ basis))

    def _linear_basis(self, X: np.ndarray, allocate: bool) -> np.ndarray | sp.csr_matrix:
        """Features of which Φ is a fixed linear map (``_from_linear_basis``), so that
        expectations can be taken before it; Φ itself by default."""
        return self._transform(X, allocate=allocate)

    def _from_linear_basis(self, B: np.ndarray) -> np.ndarray:
        return B

    def has_exact_gaussian(self) -> bool:
        """Whether expected features of Gaussian inputs have a closed form here."""
        return False

    def _transform_gaussian_exact(self, means: np.ndarray, covs: np.ndarray,
                                  allocate: bool = False) -> np.ndarray:
        """Closed-form expected features; ``allocate`` lets lazily allocated ones grow."""
        raise NotImplementedError

    # ---- persistence -------------------------------------------------------------------
    @abstractmethod
    def state(self) -> dict[str, Any]:
        """Parameters and learned arrays as a flat dict of NumPy arrays / scalars."""

    @classmethod
    @abstractmethod
    def from_state(cls, state: dict[str, Any]) -> Features: ...
