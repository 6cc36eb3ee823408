"""Sparse features of the compactly supported Melkumyan–Ramos kernel (eqs. 10–11).

r = √((x − c)ᵀ Ω (x − c)) with Ω = I / radius² unless ``omega`` is given; a point touches
only centres with r < 1, so feature rows are short and the output is CSR.

* ``SparseFeatures``: centres on an unbounded lattice, allocated lazily as training data
  arrives, so a replay needs no map extent (the map's default);
* ``SparseCentresFeatures``: centres given up front (e.g. to compare with a fixed basis).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

from .._jit import HAVE_NUMBA
from ..errors import InputError
from ..validation import as_points
from .base import FeatureRows, Features, stack_rows
from .kernels import (
    KERNEL_TABLE,
    TABLE_SIZE,
    lattice_expected_rows,
    lattice_log_odds,
    lattice_rows,
    padded_to_3d,
    sparse_kernel_dr_over_r,
)
from .lattice import KEY_OFFSET, LatticeIndex
from .parallel import map_chunks, rows_on_cores, thread_pool

_CHUNK = 65536  # rows per neighbour-search batch: bounds temporary memory
_QUERY_CHUNK = 16384  # query rows per compiled call (calls share the cores)
_ROWS_PER_THREAD = 1024  # training rows are searched on several cores from 2 x this many
_GAUSSIAN_CHUNK = 4096  # Gaussian inputs per compiled-kernel call (one thread each) ...
_GAUSSIAN_BUFFER = 1 << 22  # ... fewer when their output buffer would exceed this


def _indptr_of(rows: np.ndarray, n_rows: int) -> np.ndarray:
    """CSR row pointers of nonzeros grouped by ascending row."""
    indptr = np.zeros(n_rows + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=n_rows), out=indptr[1:])
    return indptr


def _csr_from_rows(rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, n_rows: int,
                   n_features: int) -> sp.csr_matrix:
    """CSR matrix from nonzeros already grouped by ascending row."""
    return sp.csr_matrix((vals, cols, _indptr_of(rows, n_rows)), shape=(n_rows, n_features))


class _SparseKernelFeatures(Features):
    """What both centre layouts share: the metric Ω, the kernel's support, batched CSR
    transforms and the analytic gradient. Subclasses provide ``_candidates``."""

    kind = "sparse"
    sparse_output = True

    def __init__(self, radius: float = 0.5, omega: np.ndarray | None = None) -> None:
        if radius <= 0:
            raise InputError("sparse features need radius > 0")
        self.radius = float(radius)
        self.omega = None if omega is None else np.asarray(omega, dtype=np.float64)

    def _fit(self, X: np.ndarray) -> None:
        self._setup(X.shape[1])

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
        self._setup_centres()

    def _setup_centres(self) -> None:
        pass

    def _kernel_scale(self) -> float:
        return float(np.sqrt(np.linalg.eigvalsh(self.omega_).max()))

    def _candidates(self, X: np.ndarray, allocate: bool) -> tuple[np.ndarray, ...]:
        """(row, feature index, x − c, r²) for every centre within the support of each row,
        grouped by ascending row."""
        raise NotImplementedError

    def _csr_part(self, X: np.ndarray, allocate: bool) -> tuple[np.ndarray, ...]:
        """(indptr, column, value) of the feature rows of ``X``."""
        rows, cols, _, r2 = self._candidates(X, allocate)
        vals = np.interp(r2, np.linspace(0.0, 1.0, TABLE_SIZE + 1), KERNEL_TABLE)
        return _indptr_of(rows, len(X)), cols, vals

    def _transform(self, X: np.ndarray, allocate: bool) -> sp.csr_matrix:
        if not hasattr(self, "omega_"):
            self._setup(X.shape[1])
        parts = [(len(X[s : s + _CHUNK]), self._csr_part(X[s : s + _CHUNK], allocate))
                 for s in range(0, max(len(X), 1), _CHUNK)]
        n = self.n_features_
        blocks = [sp.csr_matrix((vals, cols, indptr), shape=(n_rows, n))
                  for n_rows, (indptr, cols, vals) in parts]
        return blocks[0] if len(blocks) == 1 else stack_rows(blocks, n)

    def known(self, X: np.ndarray, touched: np.ndarray) -> np.ndarray:
        # the kernel is positive inside its support: a point reaches a touched centre
        # exactly when the sum of its kernel values over touched centres is
        return self.dot(X, touched.astype(np.float64)) > 0.0

    def gradient_dot(self, X: np.ndarray, w: np.ndarray) -> np.ndarray:
        X = self._check(X)
        rows, cols, diff, r2 = self._candidates(X, allocate=False)
        coef = sparse_kernel_dr_over_r(np.sqrt(r2)) * w[cols]
        grad_terms = coef[:, None] * (diff @ self.omega_)  # Ω symmetric
        out = np.zeros_like(X)
        for d in range(self.dim_):
            out[:, d] = np.bincount(rows, weights=grad_terms[:, d], minlength=len(X))
        return out

    def _base_state(self) -> dict[str, Any]:
        return {"radius": self.radius, "dim": getattr(self, "dim_", 0),
                "omega": self.omega if self.omega is not None else np.zeros((0, 0))}


def _omega_of(state: dict[str, Any]) -> np.ndarray | None:
    omega = np.asarray(state["omega"])
    return omega if omega.size else None


class SparseFeatures(_SparseKernelFeatures):
    """Sparse kernel features on an unbounded lattice.

    Lattice centres sit at integer multiples of ``spacing`` metres (default
    ``spacing_ratio`` × radius) and are allocated lazily, in blocks of ``block``**D cells,
    the first time a training point reaches them.
    """

    def __init__(
        self,
        radius: float = 0.5,
        spacing: float | None = None,
        spacing_ratio: float = 0.5,
        omega: np.ndarray | None = None,
        block: int = 16,
    ) -> None:
        super().__init__(radius, omega)
        if spacing_ratio <= 0 or (spacing is not None and spacing <= 0):
            raise InputError("SparseFeatures needs spacing > 0")
        if block < 1 or block & (block - 1):
            raise InputError("block must be a power of two")
        self.spacing_ratio = float(spacing_ratio)
        self.spacing = float(spacing) if spacing is not None else self.radius * self.spacing_ratio
        self.block = int(block)

    def _fit(self, X: np.ndarray) -> None:
        self._setup(X.shape[1])
        self._transform(X, allocate=True)

    def _setup_centres(self) -> None:
        self.lattice_ = LatticeIndex(self.dim_, self.block)
        self._shift = int(np.log2(self.block))
        self.stencil_ = self._lattice_stencil()
        self._stencil3, self._omega3 = padded_to_3d(self.stencil_, self.omega_)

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

    @property
    def n_features_(self) -> int:
        return self.lattice_.n_cells if hasattr(self, "lattice_") else 0

    def center_positions(self, indices: np.ndarray) -> np.ndarray:
        """Positions (metres, the world's frame) of feature ``indices``."""
        return self.world(self._local_centres(indices))

    def _local_centres(self, indices: np.ndarray) -> np.ndarray:
        return self.lattice_.cell_coords(indices) * self.spacing

    def coordinate_limit(self) -> float:
        return float(KEY_OFFSET * self.block * self.spacing * 0.999)

    # ---- neighbour search ----------------------------------------------------------------
    def _candidates(self, X: np.ndarray, allocate: bool) -> tuple[np.ndarray, ...]:
        if HAVE_NUMBA:
            indptr, cols, _ = self._compiled_rows(X, allocate)
            rows = np.repeat(np.arange(len(X)), np.diff(indptr))
            diff = X[rows] - self._local_centres(cols)
            return rows, cols, diff, np.einsum("ni,ij,nj->n", diff, self.omega_, diff)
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

    def _search_args(self) -> tuple:
        sorted_keys, sorted_ids = self.lattice_.search_arrays()
        return (self.spacing, self._stencil3, self._omega3, self._shift, sorted_keys,
                sorted_ids, KERNEL_TABLE)

    def _compiled_rows(self, X: np.ndarray, allocate: bool) -> tuple[np.ndarray, ...]:
        """(indptr, column, value) of the feature rows of ``X``; with ``allocate`` the
        blocks they reach are allocated (in sorted key order, as ``LatticeIndex`` does),
        otherwise nodes in unallocated blocks are left out."""
        args = (*self._search_args(), not allocate)
        # the compiled kernel releases the GIL: row ranges on all cores
        indptr, keys, cols, vals = rows_on_cores(lambda a, b: lattice_rows(X[a:b], *args),
                                                 len(X), _ROWS_PER_THREAD)
        missing = cols < 0
        if allocate and missing.any():
            cols[missing] = self.lattice_.lookup_keys(keys[missing], -1 - cols[missing], True)
        return indptr, cols, vals

    def _csr_part(self, X: np.ndarray, allocate: bool) -> tuple[np.ndarray, ...]:
        if not HAVE_NUMBA:
            return super()._csr_part(X, allocate)
        return self._compiled_rows(X, allocate)

    def training_rows(self, X: np.ndarray) -> FeatureRows:
        if not hasattr(self, "omega_"):
            self._setup(X.shape[1])
        if not HAVE_NUMBA or len(X) > _CHUNK:
            return super().training_rows(X)
        indptr, cols, vals = self._compiled_rows(X, allocate=True)
        return FeatureRows(indptr, cols, vals, self.n_features_)

    def dot(self, X: np.ndarray, w: np.ndarray) -> np.ndarray:
        if not HAVE_NUMBA:
            return super().dot(X, w)
        out = np.empty(len(X))
        args = self._search_args()

        def run(s: int) -> None:
            sl = slice(s, s + _QUERY_CHUNK)
            lattice_log_odds(X[sl], w, *args, out[sl])

        # the compiled kernel releases the GIL: chunks of a large query run on all cores
        map_chunks(run, len(X), _QUERY_CHUNK)
        return out

    def _expected_rows(self, means, factors, rule_of, rule_start, nodes, weights, allocate):
        if not HAVE_NUMBA:
            return super()._expected_rows(means, factors, rule_of, rule_start, nodes,
                                          weights, allocate)
        if not hasattr(self, "omega_"):
            self._setup(means.shape[1])
        lat = self.lattice_
        sorted_keys, sorted_ids = lat.search_arrays()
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
            out = lattice_expected_rows(
                means[sl], factors[sl], rule_of[sl], rule_start, nodes, weights, self.spacing,
                self.stencil_, self.omega_, self._shift, sorted_keys, sorted_ids,
                KERNEL_TABLE, reach)
            return (out[0] + s, *out[1:])

        # the compiled kernel releases the GIL: chunks run on all cores; allocation of new
        # lattice blocks happens afterwards, in input order, so results do not depend on it
        chunks = list(thread_pool().map(run, range(0, len(means), chunk)))
        rows, keys, cols, vals = (np.concatenate(a) for a in zip(*chunks, strict=True))
        missing = cols < 0
        if missing.any():
            if allocate:
                cols[missing] = lat.lookup_keys(keys[missing], -1 - cols[missing], True)
            else:
                rows, cols, vals = rows[~missing], cols[~missing], vals[~missing]
        return _csr_from_rows(rows, cols, vals, len(means), self.n_features_)

    # ---- persistence ---------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        st = {**self._base_state(), "spacing": self.spacing,
              "spacing_ratio": self.spacing_ratio, "block": self.block}
        if hasattr(self, "lattice_"):
            st["lattice_block_coords"] = self.lattice_.block_coords
        return st

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> Features:
        if "centers" in state:  # maps written before the two layouts were separate classes
            return SparseCentresFeatures.from_state(state)
        obj = cls(radius=float(state["radius"]), spacing=float(state["spacing"]),
                  spacing_ratio=float(state["spacing_ratio"]), omega=_omega_of(state),
                  block=int(state["block"]))
        dim = int(state["dim"])
        if dim:
            obj._setup(dim)
            if "lattice_block_coords" in state:
                obj.lattice_ = LatticeIndex.from_state(
                    dim, {"block": obj.block, "block_coords": state["lattice_block_coords"]}
                )
        return obj


class SparseCentresFeatures(_SparseKernelFeatures):
    """Sparse kernel features on given ``centers`` ``(M, D)``; neighbours are found through
    a hash of cells as wide as the support."""

    kind = "sparse_centres"

    def __init__(self, centers: np.ndarray, radius: float = 0.5,
                 omega: np.ndarray | None = None) -> None:
        super().__init__(radius, omega)
        self.centers = as_points(centers, name="centers")

    def _setup_centres(self) -> None:
        if self.centers.shape[1] != self.dim_:
            raise InputError("centers and points differ in dimension")
        self.centers_ = self.centers
        self.hash_cell_ = 2.0 * self.half_width_
        keys = np.floor(self.centers_ / self.hash_cell_).astype(np.int64)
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
        return len(self.centers_) if hasattr(self, "centers_") else 0

    def center_positions(self, indices: np.ndarray) -> np.ndarray:
        """Positions (metres, the world's frame) of feature ``indices``."""
        return self.world(self.centers_[indices])

    def _candidates(self, X: np.ndarray, allocate: bool) -> tuple[np.ndarray, ...]:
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

    def state(self) -> dict[str, Any]:
        return {**self._base_state(), "centers": self.centers}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> SparseCentresFeatures:
        obj = cls(np.asarray(state["centers"]), radius=float(state["radius"]),
                  omega=_omega_of(state))
        dim = int(state["dim"])
        if dim:
            obj._setup(dim)
        return obj
