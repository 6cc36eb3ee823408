"""Kernel feature maps Φ(x) for Hilbert maps (Ramos & Ott 2016, section 2).

Three approximations, all taking points ``(N, D)`` in metres (D = 2 or 3):

* ``FourierFeatures``  random Fourier features of the RBF kernel exp(-γ‖x−x'‖²) (eq. 7);
* ``NystroemFeatures`` Nyström features on inducing points from k-means++ (eq. 8);
* ``SparseFeatures``   the compactly supported Melkumyan–Ramos kernel (eqs. 10–11) centred on
  a lazily allocated lattice (an unbounded map), or on given centres; CSR output.

Each also maps a Gaussian input N(μ, Σ) to its expected feature vector (the mean map of
eq. 18): ``transform_gaussian(means, covariances, method=...)`` with ``"exact"`` (closed
form where one exists), ``"quadrature"`` (deterministic Gauss–Hermite product rule) and
``"monte_carlo"`` (the paper's estimator with ``n_samples`` draws).
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.polynomial.hermite_e import hermegauss
from scipy.cluster.vq import kmeans2

from ._jit import HAVE_NUMBA, jit
from .errors import InputError, NotFittedError
from .lattice import LatticeIndex, pack_block_key
from .validation import as_covariances, as_points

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


class Features(ABC):
    """Common interface: ``fit``, ``transform``, ``transform_gaussian``, ``gradient_dot``."""

    kind: str = ""
    sparse_output: bool = False
    dim_: int

    def fit(self, X: np.ndarray) -> Features:
        """Prepare the feature map from sample points ``(N, D)``; returns ``self``."""
        X = as_points(X)
        self.dim_ = X.shape[1]
        self._fit(X)
        return self

    def _fit(self, X: np.ndarray) -> None:  # noqa: B027 - optional hook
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
        if method == "exact" and self._has_exact_gaussian():
            return self._transform_gaussian_exact(means, covs)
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

    def _has_exact_gaussian(self) -> bool:
        return False

    def _transform_gaussian_exact(self, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    # ---- persistence -------------------------------------------------------------------
    @abstractmethod
    def state(self) -> dict[str, Any]:
        """Parameters and learned arrays as a flat dict of NumPy arrays / scalars."""

    @classmethod
    @abstractmethod
    def from_state(cls, state: dict[str, Any]) -> Features: ...


class FourierFeatures(Features):
    """Random Fourier features φ_j(x) = √(2/m) cos(s_jᵀx + b_j), s ~ N(0, 2γI), b ~ U[−π, π].

    Their inner products approximate the RBF kernel k(x, x') = exp(−γ‖x − x'‖²) (eq. 7).
    Default γ = 4 m⁻²: on the Intel protocol the Fourier map gains with γ (0.916 AUC at
    γ = 1, 0.933 at 2, 0.949 at 4 with 10,000 components), as the paper's Fig. 8 notes.
    ``dtype="float32"`` evaluates the cosine in single precision (about 10x faster here,
    |error| < 1e-6, phases still formed in float64); ``"float64"`` is exact to rounding.
    """

    kind = "fourier"

    def __init__(
        self, n_components: int = 10000, gamma: float = 4.0, random_state: int | None = 0,
        dtype: str = "float32",
    ) -> None:
        if n_components < 1 or gamma <= 0:
            raise InputError("FourierFeatures needs n_components >= 1 and gamma > 0")
        if dtype not in ("float32", "float64"):
            raise InputError("dtype must be 'float32' or 'float64'")
        self.n_components = int(n_components)
        self.gamma = float(gamma)
        self.random_state = random_state
        self.dtype = dtype

    def _fit(self, X: np.ndarray) -> None:
        rng = np.random.default_rng(self.random_state)
        self.frequencies_ = rng.normal(
            0.0, np.sqrt(2.0 * self.gamma), (self.dim_, self.n_components)
        )
        self.phases_ = rng.uniform(-np.pi, np.pi, self.n_components)
        self.scale_ = np.sqrt(2.0 / self.n_components)

    @property
    def n_features_(self) -> int:
        return self.n_components

    def _transform(self, X: np.ndarray, allocate: bool) -> np.ndarray:
        phase = self.phases_ + X[:, :1] * self.frequencies_[0]
        for d in range(1, self.dim_):
            phase += X[:, d : d + 1] * self.frequencies_[d]
        if self.dtype == "float64":
            return self.scale_ * np.cos(phase)
        out = np.cos(phase.astype(np.float32))
        out *= np.float32(self.scale_)
        return out.astype(np.float64)

    def _has_exact_gaussian(self) -> bool:
        return True

    def _kernel_scale(self) -> float:
        return float(np.sqrt(2.0 * self.gamma))

    def _transform_gaussian_exact(self, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
        s = self.frequencies_
        damp = np.exp(-0.5 * np.einsum("im,nij,jm->nm", s, covs, s))
        return self.scale_ * damp * np.cos(means @ s + self.phases_)

    def gradient_dot(self, X: np.ndarray, w: np.ndarray) -> np.ndarray:
        X = self._check(X)
        sin = np.sin(X @ self.frequencies_ + self.phases_)
        return -self.scale_ * (sin * w) @ self.frequencies_.T

    def state(self) -> dict[str, Any]:
        return {
            "n_components": self.n_components,
            "gamma": self.gamma,
            "dtype": self.dtype,
            "dim": self.dim_,
            "frequencies": self.frequencies_,
            "phases": self.phases_,
        }

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> FourierFeatures:
        obj = cls(int(state["n_components"]), float(state["gamma"]), None,
                  str(state.get("dtype", "float64")))
        obj.dim_ = int(state["dim"])
        obj.frequencies_ = np.asarray(state["frequencies"], dtype=np.float64)
        obj.phases_ = np.asarray(state["phases"], dtype=np.float64)
        obj.scale_ = np.sqrt(2.0 / obj.n_components)
        return obj


def rbf(X: np.ndarray, C: np.ndarray, gamma: float) -> np.ndarray:
    """RBF kernel matrix exp(−γ‖x − c‖²), ``(N, M)``."""
    d2 = (X**2).sum(1)[:, None] + (C**2).sum(1)[None, :] - 2.0 * X @ C.T
    return np.exp(-gamma * np.clip(d2, 0.0, None))


class NystroemFeatures(Features):
    """Nyström features Φ(x) = D^{-1/2} Vᵀ k(x, C) of the RBF kernel exp(−γ‖x − c‖²) (eq. 8).

    Inducing points ``C`` come from k-means++ on (a subsample of) the fitted data unless
    ``centers`` is given; eigenvalues below ``rank_tol`` × the largest are truncated.
    Default γ = 2 m⁻² (Intel protocol, 1,000 centres: 0.917 AUC at γ = 1, 0.935 at 2,
    0.932 at 4).
    """

    kind = "nystroem"

    def __init__(
        self,
        n_components: int = 1000,
        gamma: float = 2.0,
        random_state: int | None = 0,
        centers: np.ndarray | None = None,
        rank_tol: float = 1e-8,
        max_fit_samples: int = 20000,
    ) -> None:
        if n_components < 1 or gamma <= 0:
            raise InputError("NystroemFeatures needs n_components >= 1 and gamma > 0")
        self.n_components = int(n_components)
        self.gamma = float(gamma)
        self.random_state = random_state
        self.centers = None if centers is None else as_points(centers, name="centers")
        self.rank_tol = float(rank_tol)
        self.max_fit_samples = int(max_fit_samples)

    def _fit(self, X: np.ndarray) -> None:
        rng = np.random.default_rng(self.random_state)
        if self.centers is not None:
            centers = self.centers
        else:
            uniq = np.unique(X, axis=0)
            if len(uniq) > self.max_fit_samples:
                uniq = uniq[rng.choice(len(uniq), self.max_fit_samples, replace=False)]
            k = min(self.n_components, len(uniq))
            centers, _ = kmeans2(uniq, k, iter=10, minit="++", seed=rng)
        self._set_centers(np.asarray(centers, dtype=np.float64))

    def _set_centers(self, centers: np.ndarray) -> None:
        self.centers_ = centers
        evals, evecs = np.linalg.eigh(rbf(centers, centers, self.gamma))
        keep = evals > self.rank_tol * evals.max()
        evals, evecs = evals[keep][::-1], evecs[:, keep][:, ::-1]
        self.projection_ = (evecs / np.sqrt(evals)).T  # (r, m)

    @property
    def n_features_(self) -> int:
        return self.projection_.shape[0]

    def _transform(self, X: np.ndarray, allocate: bool) -> np.ndarray:
        return rbf(X, self.centers_, self.gamma) @ self.projection_.T

    def _has_exact_gaussian(self) -> bool:
        return True

    def _kernel_scale(self) -> float:
        return float(np.sqrt(2.0 * self.gamma))

    # the projection is linear: average the kernel vectors, then project once
    def _linear_basis(self, X: np.ndarray, allocate: bool) -> np.ndarray:
        return rbf(X, self.centers_, self.gamma)

    def _from_linear_basis(self, B: np.ndarray) -> np.ndarray:
        return B @ self.projection_.T

    def _transform_gaussian_exact(self, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
        d = self.dim_
        a = np.eye(d) + 2.0 * self.gamma * covs  # (N, D, D)
        ainv = np.linalg.inv(a)
        norm = 1.0 / np.sqrt(np.linalg.det(a))
        diff = means[:, None, :] - self.centers_[None, :, :]  # (N, M, D)
        quad = np.einsum("nmi,nij,nmj->nm", diff, ainv, diff)
        return (norm[:, None] * np.exp(-self.gamma * quad)) @ self.projection_.T

    def gradient_dot(self, X: np.ndarray, w: np.ndarray) -> np.ndarray:
        X = self._check(X)
        u = self.projection_.T @ w  # weights on the kernel columns
        ku = rbf(X, self.centers_, self.gamma) * u
        return -2.0 * self.gamma * (ku.sum(1)[:, None] * X - ku @ self.centers_)

    def state(self) -> dict[str, Any]:
        return {
            "n_components": self.n_components,
            "gamma": self.gamma,
            "dim": self.dim_,
            "centers": self.centers_,
            "rank_tol": self.rank_tol,
        }

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> NystroemFeatures:
        obj = cls(int(state["n_components"]), float(state["gamma"]), None)
        obj.rank_tol = float(state["rank_tol"])
        obj.dim_ = int(state["dim"])
        obj._set_centers(np.asarray(state["centers"], dtype=np.float64))
        return obj


def sparse_kernel(r: np.ndarray) -> np.ndarray:
    """Melkumyan–Ramos kernel of normalised distance r (eq. 10); zero for r ≥ 1."""
    r = np.minimum(r, 1.0)
    t = 2.0 * np.pi * r
    return (2.0 + np.cos(t)) / 3.0 * (1.0 - r) + np.sin(t) / (2.0 * np.pi)


_TABLE_SIZE = 1 << 16
_KERNEL_TABLE = sparse_kernel(np.sqrt(np.linspace(0.0, 1.0, _TABLE_SIZE + 1)))


@jit
def sparse_kernel_of_r2(r2: float, table: np.ndarray) -> float:
    """The sparse kernel as a function of r², by linear interpolation in a 65,537-entry
    table (max abs error ~1e-9 against ``sparse_kernel``; ~10x cheaper than sin/cos)."""
    if r2 >= 1.0:
        return 0.0
    u = r2 * (table.shape[0] - 1)
    i = int(u)
    f = u - i
    return table[i] + f * (table[i + 1] - table[i])


def sparse_kernel_dr_over_r(r: np.ndarray) -> np.ndarray:
    """(dk/dr) / r of the sparse kernel, finite at r = 0 (limit −4π²/3), zero for r ≥ 1."""
    r = np.minimum(r, 1.0)
    t = 2.0 * np.pi * r
    dk = (2.0 / 3.0) * (np.cos(t) - 1.0) - (2.0 * np.pi / 3.0) * np.sin(t) * (1.0 - r)
    small = r < 1e-6
    out = np.where(small, -4.0 * np.pi**2 / 3.0, dk / np.where(small, 1.0, r))
    return np.where(r >= 1.0, 0.0, out)


class SparseFeatures(Features):
    """Sparse kernel features on an unbounded lattice (default) or on given centres.

    r = √((x − c)ᵀ Ω (x − c)) with Ω = I / radius² unless ``omega`` is given; a point touches
    only centres with r < 1. Lattice centres sit at integer multiples of ``spacing`` metres
    (default ``spacing_ratio`` × radius) and are allocated lazily as training data arrives,
    so a replay needs no map extent. Output is CSR.
    """

    kind = "sparse"
    sparse_output = True

    def __init__(
        self,
        radius: float = 0.5,
        spacing: float | None = None,
        spacing_ratio: float = 0.5,
        omega: np.ndarray | None = None,
        centers: np.ndarray | None = None,
        block: int = 16,
    ) -> None:
        if radius <= 0 or spacing_ratio <= 0 or (spacing is not None and spacing <= 0):
            raise InputError("SparseFeatures needs radius > 0 and spacing > 0")
        if block < 1 or block & (block - 1):
            raise InputError("block must be a power of two")
        self.radius = float(radius)
        self.spacing_ratio = float(spacing_ratio)
        self.spacing = float(spacing) if spacing is not None else self.radius * self.spacing_ratio
        self.omega = None if omega is None else np.asarray(omega, dtype=np.float64)
        self.centers = None if centers is None else as_points(centers, name="centers")
        self.block = int(block)

    # ---- set-up ------------------------------------------------------------------------
    def _fit(self, X: np.ndarray) -> None:
        self._setup(X.shape[1])
        if self.centers is None:
            self._transform(X, allocate=True)

    def _setup(self, dim: int) -> None:
        if hasattr(self, "omega_"):
            if dim != self.dim_:
                raise InputError(f"points have {dim} columns, features were built for {self.dim_}")
            return
        self.dim_ = dim
        omega = self.omega if self.omega is not None else np.eye(dim) / self.radius**2
        if omega.shape != (dim, dim) or np.linalg.eigvalsh(omega).min() <= 0:
            raise InputError(f"omega must be a positive definite {dim}x{dim} matrix")
        self.omega_ = omega
        # half-widths of the support ellipse's bounding box, in metres
        self.half_width_ = np.sqrt(np.diag(np.linalg.inv(omega)))
        if self.centers is not None:
            if self.centers.shape[1] != dim:
                raise InputError("centers and points differ in dimension")
            self._build_center_hash(self.centers)
        else:
            self.lattice_ = LatticeIndex(dim, self.block)
            self._shift = int(np.log2(self.block))
            self.stencil_ = self._lattice_stencil()

    def transform_fit(self, X: np.ndarray) -> sp.csr_matrix:
        X = as_points(X)
        self._setup(X.shape[1])
        return self._transform(as_points(X, self.dim_), allocate=True)

    def _lattice_stencil(self) -> np.ndarray:
        """Integer offsets from the nearest lattice node that can lie inside the support."""
        k = np.ceil(self.half_width_ / self.spacing + 0.5).astype(int)
        axes = [np.arange(-kd, kd + 1) for kd in k]
        offs = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)
        d = offs * self.spacing
        r = np.sqrt(np.einsum("ni,ij,nj->n", d, self.omega_, d))
        # a point lies within half a spacing of its nearest node along each axis, so by the
        # triangle inequality (Ω-norm) only offsets with r < 1 + max r(δ) can be in reach
        slack = np.sqrt(np.linalg.eigvalsh(self.omega_).max() * self.dim_) * 0.5 * self.spacing
        return offs[r < 1.0 + slack]

    def _build_center_hash(self, centers: np.ndarray) -> None:
        self.centers_ = centers
        cell = 2.0 * self.half_width_
        self.hash_cell_ = cell
        keys = np.floor(centers / cell).astype(np.int64)
        self._hash_index = LatticeIndex(self.dim_, 1)
        slots = self._hash_index.lookup(keys, allocate=True)
        order = np.argsort(slots, kind="stable")
        self._hash_sorted_slots = slots[order]
        self._hash_order = order
        axes = [np.arange(-1, 2)] * self.dim_
        self._hash_stencil = np.stack(
            [g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1
        )

    @property
    def n_features_(self) -> int:
        if not hasattr(self, "omega_"):
            return 0
        if self.centers is not None:
            return len(self.centers_)
        return self.lattice_.n_cells

    def center_positions(self, indices: np.ndarray) -> np.ndarray:
        """Positions (metres) of feature ``indices``."""
        if self.centers is not None:
            return self.centers_[indices]
        return self.lattice_.cell_coords(indices) * self.spacing

    def _kernel_scale(self) -> float:
        return float(np.sqrt(np.linalg.eigvalsh(self.omega_).max()))

    # ---- neighbour search ----------------------------------------------------------------
    def _candidates(self, X: np.ndarray, allocate: bool) -> tuple[np.ndarray, ...]:
        """(row, feature index, x − c, r²) for every centre within the support of each row."""
        if self.centers is not None:
            return self._candidates_given(X)
        if HAVE_NUMBA:
            rows, _, cols, diff, r2, _ = self._lattice_kernel(X, allocate)
        else:
            base = np.floor(X / self.spacing + 0.5).astype(np.int64)
            s = len(self.stencil_)
            cells = (base[:, None, :] + self.stencil_[None, :, :]).reshape(-1, self.dim_)
            diff = np.repeat(X, s, axis=0) - cells * self.spacing
            r2 = np.einsum("ni,ij,nj->n", diff, self.omega_, diff)
            inside = r2 < 1.0
            rows, diff, r2 = np.repeat(np.arange(len(X)), s)[inside], diff[inside], r2[inside]
            cols = self.lattice_.lookup(cells[inside], allocate=allocate)
        keep = cols >= 0
        return rows[keep], cols[keep], diff[keep], r2[keep]

    def _lattice_kernel(self, X: np.ndarray, allocate: bool) -> tuple[np.ndarray, ...]:
        lat = self.lattice_
        out = _lattice_candidates(
            X,
            self.spacing,
            self.stencil_,
            self.omega_,
            self._shift,
            lat._sorted_keys,
            lat._sorted_ids,
            _KERNEL_TABLE,
        )
        cols = out[2]
        if allocate:
            missing = cols < 0
            if missing.any():
                cols[missing] = lat.lookup_keys(out[1][missing], -1 - cols[missing], True)
        return out

    def _csr_rows(self, X: np.ndarray, allocate: bool) -> tuple[np.ndarray, ...]:
        """(values, columns, indptr) of the feature rows of ``X`` (one neighbour batch)."""
        if self.centers is None and HAVE_NUMBA:
            rows, _, cols, _, _, vals = self._lattice_kernel(X, allocate)
            if not allocate:
                keep = cols >= 0
                rows, cols, vals = rows[keep], cols[keep], vals[keep]
        else:
            rows, cols, _, r2 = self._candidates(X, allocate)
            vals = np.interp(r2, np.linspace(0.0, 1.0, _TABLE_SIZE + 1), _KERNEL_TABLE)
        indptr = np.zeros(len(X) + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=len(X)), out=indptr[1:])
        return vals, cols, indptr

    def _expected_rows(self, means, factors, rule_of, rule_start, nodes, weights, allocate):
        if self.centers is not None or not HAVE_NUMBA:
            return super()._expected_rows(means, factors, rule_of, rule_start, nodes,
                                          weights, allocate)
        if not hasattr(self, "omega_"):
            self._setup(means.shape[1])
        lat = self.lattice_
        node_reach = np.abs(nodes).max(initial=0.0) * np.abs(factors).sum(axis=(1, 2)).max(
            initial=0.0)
        reach = int(np.abs(self.stencil_).max() + np.ceil(node_reach / self.spacing) + 1)
        # inputs per kernel call: its output buffer holds up to min(window, nodes × stencil)
        # entries per input; keep it near _GAUSSIAN_BUFFER entries whatever the spread
        per_input = min((2 * reach + 1) ** self.dim_,
                        int(np.diff(rule_start).max(initial=1)) * len(self.stencil_))
        chunk = int(np.clip(_GAUSSIAN_BUFFER // max(per_input, 1), 16, _GAUSSIAN_CHUNK))

        def run(s: int) -> tuple[np.ndarray, ...]:
            sl = slice(s, s + chunk)
            out = _lattice_expected_rows(
                means[sl], factors[sl], rule_of[sl], rule_start, nodes, weights, self.spacing,
                self.stencil_, self.omega_, self._shift, lat._sorted_keys, lat._sorted_ids,
                _KERNEL_TABLE, reach)
            return (out[0] + s, *out[1:])

        # the compiled kernel releases the GIL: chunks run on all cores; allocation of new
        # lattice blocks happens afterwards, in input order, so results do not depend on it
        chunks = list(_thread_pool().map(run, range(0, len(means), chunk)))
        rows, keys, cols, vals = (np.concatenate(a) for a in zip(*chunks, strict=True))
        missing = cols < 0
        if missing.any():
            if allocate:
                cols[missing] = lat.lookup_keys(keys[missing], -1 - cols[missing], True)
            else:
                rows, cols, vals = rows[~missing], cols[~missing], vals[~missing]
        indptr = np.zeros(len(means) + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=len(means)), out=indptr[1:])
        return sp.csr_matrix((vals, cols, indptr), shape=(len(means), self.n_features_))

    def _candidates_given(self, X: np.ndarray) -> tuple[np.ndarray, ...]:
        keys = np.floor(X / self.hash_cell_).astype(np.int64)
        ns = len(self._hash_stencil)
        nb = (keys[:, None, :] + self._hash_stencil[None]).reshape(-1, self.dim_)
        slots = self._hash_index.lookup(nb)
        lo = np.searchsorted(self._hash_sorted_slots, slots, side="left")
        hi = np.searchsorted(self._hash_sorted_slots, slots, side="right")
        hi = np.where(slots < 0, lo, hi)
        counts = hi - lo
        pair_rows = np.repeat(np.arange(len(X)), ns)
        rows = np.repeat(pair_rows, counts)
        starts = np.repeat(lo - np.cumsum(counts) + counts, counts)
        pos = np.arange(counts.sum()) + starts
        cols = self._hash_order[pos]
        diff = X[rows] - self.centers_[cols]
        r2 = np.einsum("ni,ij,nj->n", diff, self.omega_, diff)
        inside = r2 < 1.0
        order = np.argsort(rows[inside], kind="stable")
        return rows[inside][order], cols[inside][order], diff[inside][order], r2[inside][order]

    def _transform(self, X: np.ndarray, allocate: bool) -> sp.csr_matrix:
        if not hasattr(self, "omega_"):
            self._setup(X.shape[1])
        parts = [
            self._csr_rows(X[s : s + _CHUNK], allocate) for s in range(0, max(len(X), 1), _CHUNK)
        ]
        n = self.n_features_
        blocks = [sp.csr_matrix(p, shape=(len(p[2]) - 1, n)) for p in parts]
        return blocks[0] if len(blocks) == 1 else stack_rows(blocks, n)

    def gradient_dot(self, X: np.ndarray, w: np.ndarray) -> np.ndarray:
        X = self._check(X)
        rows, cols, diff, r2 = self._candidates(X, allocate=False)
        coef = sparse_kernel_dr_over_r(np.sqrt(r2)) * w[cols]
        grad_terms = coef[:, None] * (diff @ self.omega_)  # Ω symmetric
        out = np.zeros_like(X)
        for d in range(self.dim_):
            out[:, d] = np.bincount(rows, weights=grad_terms[:, d], minlength=len(X))
        return out

    # ---- persistence ---------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        st: dict[str, Any] = {
            "radius": self.radius,
            "spacing": self.spacing,
            "spacing_ratio": self.spacing_ratio,
            "block": self.block,
            "dim": getattr(self, "dim_", 0),
            "omega": self.omega if self.omega is not None else np.zeros((0, 0)),
        }
        if self.centers is not None:
            st["centers"] = self.centers
        elif hasattr(self, "lattice_"):
            st["lattice_block_coords"] = self.lattice_.block_coords
        return st

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> SparseFeatures:
        omega = np.asarray(state["omega"])
        obj = cls(
            radius=float(state["radius"]),
            spacing=float(state["spacing"]),
            spacing_ratio=float(state["spacing_ratio"]),
            omega=omega if omega.size else None,
            centers=state.get("centers"),
            block=int(state["block"]),
        )
        dim = int(state["dim"])
        if dim:
            obj._setup(dim)
            if "lattice_block_coords" in state:
                obj.lattice_ = LatticeIndex.from_state(
                    dim, {"block": obj.block, "block_coords": state["lattice_block_coords"]}
                )
        return obj


_CHUNK = 65536  # rows per neighbour-search batch: bounds temporary memory
_GAUSSIAN_CHUNK = 4096  # Gaussian inputs per compiled-kernel call (one thread each) ...
_GAUSSIAN_BUFFER = 1 << 22  # ... fewer when their output buffer would exceed this


@lru_cache(maxsize=1)
def _thread_pool() -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=os.cpu_count() or 1)


@jit
def _lattice_column(cell, bc, shift, sorted_keys, sorted_ids, cache):
    """(packed block key, feature index) of lattice ``cell``; the index is −1 − offset in
    block while the block is unallocated. ``bc`` is scratch (D,); ``cache`` holds the
    last (key, block id) looked up, since consecutive cells mostly share a block."""
    dim = cell.shape[0]
    mask = (np.int64(1) << shift) - 1
    lin = np.int64(0)
    for a in range(dim):
        bc[a] = cell[a] >> shift
        lin = (lin << shift) | (cell[a] & mask)
    key = pack_block_key(bc)
    if key != cache[0]:
        cache[0] = key
        j = np.searchsorted(sorted_keys, key)
        cache[1] = sorted_ids[j] if j < sorted_keys.shape[0] and sorted_keys[j] == key else -1
    if cache[1] >= 0:
        return key, (cache[1] << (shift * dim)) | lin
    return key, -1 - lin


@jit
def _lattice_candidates(X, spacing, stencil, omega, shift, sorted_keys, sorted_ids, table):
    """Lattice nodes within the support of each point (the nearest node plus a precomputed
    stencil covers them all). Returns per candidate: row, packed block key, feature index
    (−1 − offset-in-block while its block is unallocated), x − c, r², kernel value.
    Blocks are 2**shift cells wide; consecutive candidates mostly share a block, so its id
    is cached."""
    n, dim = X.shape
    ns = stencil.shape[0]
    cap = n * ns
    rows = np.empty(cap, np.int64)
    keys = np.empty(cap, np.int64)
    cols = np.empty(cap, np.int64)
    diffs = np.empty((cap, dim))
    r2s = np.empty(cap)
    vals = np.empty(cap)
    base = np.empty(dim, np.int64)
    cell = np.empty(dim, np.int64)
    bc = np.empty(dim, np.int64)
    d = np.empty(dim)
    mask = (np.int64(1) << shift) - 1
    last_key = np.int64(-1)
    last_id = np.int64(-1)
    nk = sorted_keys.shape[0]
    k = 0
    for i in range(n):
        for a in range(dim):
            base[a] = np.int64(np.floor(X[i, a] / spacing + 0.5))
        for s in range(ns):
            r2 = 0.0
            for a in range(dim):
                cell[a] = base[a] + stencil[s, a]
                d[a] = X[i, a] - cell[a] * spacing
            for a in range(dim):
                for b in range(dim):
                    r2 += d[a] * omega[a, b] * d[b]
            if r2 >= 1.0:
                continue
            # the block lookup of _lattice_column, written out: as a call it made this,
            # the hottest loop of training and queries, 1.7x slower (bench_core)
            lin = np.int64(0)
            for a in range(dim):
                bc[a] = cell[a] >> shift
                lin = (lin << shift) | (cell[a] & mask)
            key = pack_block_key(bc)
            if key != last_key:
                last_key = key
                j = np.searchsorted(sorted_keys, key)
                last_id = sorted_ids[j] if j < nk and sorted_keys[j] == key else -1
            rows[k] = i
            keys[k] = key
            cols[k] = (last_id << (shift * dim)) | lin if last_id >= 0 else -1 - lin
            for a in range(dim):
                diffs[k, a] = d[a]
            r2s[k] = r2
            vals[k] = sparse_kernel_of_r2(r2, table)
            k += 1
    return rows[:k], keys[:k], cols[:k], diffs[:k], r2s[:k], vals[:k]


@jit
def _lattice_expected_rows(means, factors, rule_of, rule_start, nodes, weights, spacing,
                           stencil, omega, shift, sorted_keys, sorted_ids, table, reach):
    """Expected lattice features of Gaussian inputs by quadrature (see
    ``Features._expected_rows``): row i is Σ_q w_q Φ(μ_i + L_i z_q). Contributions are
    accumulated in a dense window of (2 reach + 1)**D cells around the mean's nearest node,
    so each cell is looked up once per input rather than once per node. Returns per
    nonzero: row, packed block key, feature index (−1 − offset-in-block while
    unallocated), value."""
    n, dim = means.shape
    ns = stencil.shape[0]
    side = 2 * reach + 1
    size = side**dim
    acc = np.zeros(size)
    seen = np.zeros(size, np.bool_)  # cells of the window this input has reached
    touched = np.empty(size, np.int64)
    cap = 0
    for i in range(n):
        r = rule_of[i]
        cap += min(size, (rule_start[r + 1] - rule_start[r]) * ns)
    rows = np.empty(cap, np.int64)
    keys = np.empty(cap, np.int64)
    cols = np.empty(cap, np.int64)
    vals = np.empty(cap)
    mean_cell = np.empty(dim, np.int64)
    base = np.empty(dim, np.int64)
    cell = np.empty(dim, np.int64)
    bc = np.empty(dim, np.int64)
    d = np.empty(dim)
    x = np.empty(dim)
    cache = np.full(2, -1, np.int64)  # last block key looked up, its id
    k = 0
    for i in range(n):
        for a in range(dim):
            mean_cell[a] = np.int64(np.floor(means[i, a] / spacing + 0.5))
        nt = 0
        r = rule_of[i]
        for q in range(rule_start[r], rule_start[r + 1]):
            for a in range(dim):
                x[a] = means[i, a]
                for b in range(dim):
                    x[a] += factors[i, a, b] * nodes[q, b]
                base[a] = np.int64(np.floor(x[a] / spacing + 0.5))
            for s in range(ns):
                for a in range(dim):
                    cell[a] = base[a] + stencil[s, a]
                    d[a] = x[a] - cell[a] * spacing
                r2 = 0.0
                for a in range(dim):
                    for b in range(dim):
                        r2 += d[a] * omega[a, b] * d[b]
                if r2 >= 1.0:
                    continue
                w = 0
                for a in range(dim):
                    w = w * side + (cell[a] - mean_cell[a] + reach)
                if not seen[w]:
                    seen[w] = True
                    touched[nt] = w
                    nt += 1
                acc[w] += weights[q] * sparse_kernel_of_r2(r2, table)
        for t in range(nt):
            w = touched[t]
            rest = w
            for a in range(dim - 1, -1, -1):
                cell[a] = mean_cell[a] + rest % side - reach
                rest //= side
            key, col = _lattice_column(cell, bc, shift, sorted_keys, sorted_ids, cache)
            rows[k] = i
            keys[k] = key
            cols[k] = col
            vals[k] = acc[w]
            acc[w] = 0.0
            seen[w] = False
            k += 1
    return rows[:k].copy(), keys[:k].copy(), cols[:k].copy(), vals[:k].copy()


FEATURE_CLASSES: dict[str, type[Features]] = {
    cls.kind: cls for cls in (FourierFeatures, NystroemFeatures, SparseFeatures)
}
