"""Tiled Nyström features: the RBF kernel k(x, c) = exp(−γ‖x − c‖²) whitened tile by tile.

Global Nyström (eq. 8) needs every centre in every feature row, so it cannot use enough
centres to draw walls: 1,000 centres over the Intel lab are 0.6 m apart. Here the plane
(or space) is cut into square tiles of ``tile``**D centres ``spacing`` metres apart, and a
point's features are the Nyström features of the tiles within ``reach`` length scales of
it, each tile's kernel vector k(x, C_t) whitened by the same D^{-1/2} Vᵀ. Every tile has
the same centre layout, so one eigendecomposition serves them all; tiles are allocated
lazily where training data lands (as the sparse lattice is), so no extent is needed and
the number of centres grows with the mapped area. The kernel this induces is the sum of
the tiles' Nyström kernels (block-diagonal Nyström): positive definite, exact for points
deep inside one tile, and local, so feature rows are short and SGD runs on CSR rows.

Gaussian inputs keep the closed form of the RBF mean map, an RBF of variance ℓ² + σ²
along each principal axis, with the reach widened to match. Rows, queries and Gaussian
inputs run in compiled loops (``tiled_kernels``) when numba is there, in vectorised
NumPy otherwise (the same values to rounding).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

from .._jit import HAVE_NUMBA
from ..errors import InputError
from ..validation import as_points
from .base import FeatureRows, Features, stack_rows
from .dense import rbf
from .lattice import KEY_OFFSET, LatticeIndex
from .parallel import map_chunks, rows_on_cores
from .tiled_kernels import tiled_log_odds, tiled_rows

_CHUNK = 8192  # points per vectorised batch (bounds the (pairs, centres, D) temporaries)
_ROWS_PER_THREAD = 512  # compiled rows run on several cores from 2 x this many points
_QUERY_CHUNK = 8192  # query points per compiled call (calls share the cores)
_NO_GAUSSIAN = np.empty((0, 1, 1))
WHITENINGS = ("symmetric", "eigen")


class TiledNystroemFeatures(Features):
    """Nyström features of an RBF kernel on tiles of lattice centres (sparse output).

    ``gamma`` (m⁻²) sets the length scale ℓ = 1/√(2γ); centres are ``spacing`` metres
    apart (default ℓ), ``tile`` per axis; tiles whose box lies within ``reach`` × ℓ of a
    point contribute its features (beyond, every kernel value is below exp(−reach²/2)).

    ``whitening`` picks the square root of a tile's inverse kernel matrix K⁻¹ = PᵀP (the
    induced kernel k(x)ᵀK⁻¹k(x′) is the same for both): ``"symmetric"`` P = K^{-1/2}, one
    feature per centre, which factorises over the axes of the tile (K = K₁ ⊗ K₁ …) so
    rows cost a few products per centre; ``"eigen"`` P = D^{-1/2}Vᵀ, truncated to the
    eigenvalues above ``rank_tol`` × the largest (maps saved before the option read back
    with it). A symmetric tile whose K is that close to singular falls back to eigen.
    """

    kind = "nystroem_tiled"
    sparse_output = True

    def __init__(self, gamma: float = 25.0, spacing: float | None = None, tile: int = 4,
                 reach: float = 3.0, rank_tol: float = 1e-8, block: int = 8,
                 whitening: str = "symmetric") -> None:
        if gamma <= 0 or tile < 1 or reach <= 0 or (spacing is not None and spacing <= 0):
            raise InputError("TiledNystroemFeatures needs gamma, spacing, reach > 0 and tile >= 1")
        if whitening not in WHITENINGS:
            raise InputError(f"whitening must be one of {', '.join(WHITENINGS)}, "
                             f"not {whitening!r}")
        if block < 1 or block & (block - 1):
            raise InputError("block must be a power of two")
        self.gamma = float(gamma)
        self.spacing = float(spacing) if spacing is not None else self.length_scale
        self.tile = int(tile)
        self.reach = float(reach)
        self.rank_tol = float(rank_tol)
        self.block = int(block)
        self.whitening = whitening

    @property
    def length_scale(self) -> float:
        """ℓ = 1/√(2γ) in metres."""
        return float(1.0 / np.sqrt(2.0 * self.gamma))

    # ---- set-up ----------------------------------------------------------------------------
    def _fit(self, X: np.ndarray) -> None:
        self._setup(X.shape[1])
        self._transform(X, allocate=True)

    def _setup(self, dim: int) -> None:
        if hasattr(self, "projection_"):
            return
        self.dim_ = dim
        grid = np.indices((self.tile,) * dim).reshape(dim, -1).T
        self.offsets_ = (grid + 0.5) * self.spacing  # centres relative to the tile corner
        evals, evecs = np.linalg.eigh(rbf(self.offsets_, self.offsets_, self.gamma))
        keep = evals > self.rank_tol * evals.max()
        # the factor of one axis when the whitening factorises over the axes (K = K₁ ⊗ K₁ …)
        self.axis_factor_ = np.empty((0, 0))
        if self.whitening == "symmetric" and keep.all():
            c1 = ((np.arange(self.tile) + 0.5) * self.spacing)[:, None]
            e1, v1 = np.linalg.eigh(rbf(c1, c1, self.gamma))
            self.axis_factor_ = (v1 / np.sqrt(e1)) @ v1.T  # K₁^{-1/2}
            self.projection_ = self.axis_factor_
            for _ in range(dim - 1):  # row-major centre order: first axis slowest
                self.projection_ = np.kron(self.projection_, self.axis_factor_)
        else:
            self.projection_ = np.ascontiguousarray((evecs[:, keep] / np.sqrt(evals[keep])).T)
        self.side_ = self.tile * self.spacing
        reach_m = self.reach * self.length_scale
        k = int(np.ceil(reach_m / self.side_))
        axes = [np.arange(-k, k + 1)] * dim
        self.stencil_ = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], 1)
        self._stencil3 = np.zeros((len(self.stencil_), 3), np.int64)
        self._stencil3[:, :dim] = self.stencil_
        self._shift = int(np.log2(self.block))
        if not hasattr(self, "tiles_"):
            self.tiles_ = LatticeIndex(dim, self.block)

    def transform_fit(self, X: np.ndarray) -> sp.csr_matrix:
        X = as_points(X)
        self._setup(X.shape[1])
        return self._transform(as_points(X, self.dim_), allocate=True)

    def training_rows(self, X: np.ndarray):
        """Rows of one scan as SGD reads them, without a SciPy matrix per call."""
        self._setup(X.shape[1])
        if len(X) > _CHUNK:
            return super().training_rows(X)
        if HAVE_NUMBA:
            indptr, cols, vals = self._compiled_rows(X, _NO_GAUSSIAN, allocate=True)
        else:
            indptr, cols, vals = self._csr_parts(*self._point_kernels(X, allocate=True),
                                                 len(X))
        return FeatureRows(indptr, cols, vals, self.n_features_)

    def _compiled_rows(self, X: np.ndarray, covs: np.ndarray, allocate: bool
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(indptr, columns, values) of the rows of ``X`` by the compiled kernel, on every
        core; ``covs`` (N, D, D) makes them Gaussian inputs (``_NO_GAUSSIAN`` for points).
        Tiles reached for the first time are allocated afterwards in sorted key order, as
        ``LatticeIndex.lookup`` does."""
        keys, ids = self.tiles_.search_arrays()
        args = (self.side_, self.spacing, self.tile, self.gamma,
                self.reach * self.length_scale, self._stencil3,
                self.projection_, self.axis_factor_, self._shift, keys, ids, not allocate)

        def kernel(a: int, b: int) -> tuple[np.ndarray, ...]:
            return tiled_rows(X[a:b], covs[a:b] if len(covs) else covs, *args)

        indptr, pair_keys, tiles, cols, vals = rows_on_cores(kernel, len(X),
                                                             _ROWS_PER_THREAD)
        missing = tiles < 0
        if allocate and missing.any():
            tiles = self.tiles_.lookup_keys(pair_keys[missing], -1 - tiles[missing], True)
            r = self.rank_
            cols.reshape(-1, r)[missing] = tiles[:, None] * r + np.arange(r)
        return indptr, cols, vals

    @property
    def n_features_(self) -> int:
        if not hasattr(self, "tiles_"):
            return 0
        return self.tiles_.n_cells * self.projection_.shape[0]

    @property
    def rank_(self) -> int:
        """Features per tile (centres per tile after rank truncation)."""
        return int(self.projection_.shape[0])

    def _kernel_scale(self) -> float:
        return float(np.sqrt(2.0 * self.gamma))

    def has_exact_gaussian(self) -> bool:
        return True

    # ---- neighbour tiles -------------------------------------------------------------------
    def _pairs(self, X: np.ndarray, allocate: bool, widen: np.ndarray | None = None):
        """(row, tile index, tile corner ``(Q, D)``) for every tile within reach of each row
        of ``X``, rows ascending; ``widen`` (N,) adds metres to a row's reach."""
        own = np.floor(X / self.side_).astype(np.int64)
        cand = own[:, None, :] + self.stencil_[None, :, :]  # (N, S, D)
        lo = cand * self.side_
        gap = np.maximum(np.maximum(lo - X[:, None, :], X[:, None, :] - lo - self.side_), 0.0)
        reach = self.reach * self.length_scale + (0.0 if widen is None else widen[:, None])
        inside = (gap**2).sum(axis=2) < np.square(reach)
        rows = np.nonzero(inside)[0]
        tiles = cand[inside]
        idx = self.tiles_.lookup(tiles, allocate=allocate)
        keep = idx >= 0
        return rows[keep], idx[keep], (tiles[keep] * self.side_).astype(np.float64)

    def _csr_parts(self, rows: np.ndarray, idx: np.ndarray, kvec: np.ndarray, n: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(indptr, columns, values) from per-pair kernel vectors ``kvec`` ``(Q, m)``: each
        tile's block is its whitened vector, at columns tile × r … tile × r + r − 1."""
        r = self.rank_
        vals = kvec @ self.projection_.T  # (Q, r)
        cols = (idx[:, None] * r + np.arange(r)).ravel()
        indptr = np.zeros(n + 1, np.int64)
        np.cumsum(np.bincount(rows, minlength=n) * r, out=indptr[1:])
        return indptr, cols, vals.ravel()

    def _rows(self, rows: np.ndarray, idx: np.ndarray, kvec: np.ndarray, n: int
              ) -> sp.csr_matrix:
        return self._csr(*self._csr_parts(rows, idx, kvec, n), n)

    def _chunked(self, fn, n: int, *arrays) -> sp.csr_matrix:
        parts = [fn(*(a[s : s + _CHUNK] for a in arrays)) for s in range(0, max(n, 1), _CHUNK)]
        # later chunks may have allocated tiles: stack at the final width
        return parts[0] if len(parts) == 1 else stack_rows(parts, self.n_features_)

    # ---- features --------------------------------------------------------------------------
    def _transform(self, X: np.ndarray, allocate: bool) -> sp.csr_matrix:
        self._setup(X.shape[1])
        return self._chunked(lambda x: self._transform_chunk(x, allocate), len(X), X)

    def _point_kernels(self, X: np.ndarray, allocate: bool):
        """(row, tile index, kernel vector ``(Q, m)``) of every point–tile pair in reach."""
        rows, idx, corner = self._pairs(X, allocate)
        diff = X[rows][:, None, :] - corner[:, None, :] - self.offsets_[None]  # (Q, m, D)
        return rows, idx, np.exp(-self.gamma * np.einsum("qmd,qmd->qm", diff, diff))

    def _transform_chunk(self, X: np.ndarray, allocate: bool) -> sp.csr_matrix:
        if HAVE_NUMBA:
            return self._csr(*self._compiled_rows(X, _NO_GAUSSIAN, allocate), len(X))
        return self._rows(*self._point_kernels(X, allocate), len(X))

    def _csr(self, indptr: np.ndarray, cols: np.ndarray, vals: np.ndarray, n: int
             ) -> sp.csr_matrix:
        return sp.csr_matrix((vals, cols, indptr), shape=(n, self.n_features_))

    def _transform_gaussian_exact(self, means: np.ndarray, covs: np.ndarray,
                                  allocate: bool = False) -> sp.csr_matrix:
        self._setup(means.shape[1])
        return self._chunked(lambda m, c: self._gaussian_chunk(m, c, allocate), len(means),
                             means, covs)

    def _gaussian_chunk(self, means: np.ndarray, covs: np.ndarray, allocate: bool
                        ) -> sp.csr_matrix:
        # E[k(x, c)] for x ~ N(μ, Σ): |I + 2γΣ|^{-1/2} exp(−γ (μ − c)ᵀ (I + 2γΣ)⁻¹ (μ − c))
        if HAVE_NUMBA:
            return self._csr(*self._compiled_rows(means, np.ascontiguousarray(covs),
                                                  allocate), len(means))
        a = np.eye(self.dim_) + 2.0 * self.gamma * covs
        ainv = np.linalg.inv(a)
        norm = 1.0 / np.sqrt(np.linalg.det(a))
        # the mean map is an RBF of variance ℓ² + σ² along each principal axis: the reach
        # grows from reach × ℓ to reach × √(ℓ² + λ_max(Σ))
        lam = np.clip(np.linalg.eigvalsh(covs).max(axis=1), 0.0, None)
        reach_m = self.reach * self.length_scale
        widen = reach_m * np.sqrt(1.0 + 2.0 * self.gamma * lam) - reach_m
        rows, idx, corner = self._pairs(means, allocate, widen=widen)
        diff = means[rows][:, None, :] - corner[:, None, :] - self.offsets_[None]
        quad = np.einsum("qmi,qij,qmj->qm", diff, ainv[rows], diff)
        kvec = norm[rows][:, None] * np.exp(-self.gamma * quad)
        return self._rows(rows, idx, kvec, len(means))

    def _centre_weights(self, w: np.ndarray) -> np.ndarray:
        """Weights on each tile's kernel functions ``(tiles, m)``: Φ(x)ᵀw = Σ_t k_t(x)ᵀu_t
        with u_t = Pᵀ w_t, so queries skip the per-point projection."""
        r = self.rank_
        wt = np.zeros(self.tiles_.n_cells * r)
        wt[: min(len(w), len(wt))] = w[: len(wt)]
        return wt.reshape(-1, r) @ self.projection_

    def dot(self, X: np.ndarray, w: np.ndarray) -> np.ndarray:
        self._setup(X.shape[1])
        return self._centre_dot(X, self._centre_weights(w))

    def known(self, X: np.ndarray, touched: np.ndarray) -> np.ndarray:
        # a tile is touched when any of its features is; raw kernel values are positive,
        # so a point reaches a touched tile exactly when its sum over their centres is
        r = self.rank_
        flags = np.zeros(self.tiles_.n_cells * r, dtype=bool)
        flags[: min(len(touched), len(flags))] = touched[: len(flags)]
        tiles = flags.reshape(-1, r).any(axis=1).astype(np.float64)
        return self._centre_dot(X, np.repeat(tiles[:, None], len(self.offsets_), 1)) > 0.0

    def _centre_dot(self, X: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Σ_t k_t(x)ᵀ u_t for each point, ``u`` (tiles, m) weights on the centres."""
        out = np.empty(len(X))
        if HAVE_NUMBA:
            keys, ids = self.tiles_.search_arrays()
            args = (u, self.side_, self.spacing, self.tile, self.gamma,
                    self.reach * self.length_scale, self._stencil3, self._shift, keys, ids)

            def run(s: int) -> None:
                sl = slice(s, s + _QUERY_CHUNK)
                tiled_log_odds(X[sl], *args, out[sl])

            map_chunks(run, len(X), _QUERY_CHUNK)
            return out
        for s in range(0, len(X), _CHUNK):
            rows, idx, kvec = self._point_kernels(X[s : s + _CHUNK], allocate=False)
            out[s : s + _CHUNK] = np.bincount(rows, np.einsum("qm,qm->q", kvec, u[idx]),
                                              minlength=len(X[s : s + _CHUNK]))
        return out

    def gradient_dot(self, X: np.ndarray, w: np.ndarray) -> np.ndarray:
        X = self._check(X)
        rows, idx, corner = self._pairs(X, allocate=False)
        u = self._centre_weights(w)[idx]  # weights on each pair's centres (Q, m)
        diff = X[rows][:, None, :] - corner[:, None, :] - self.offsets_[None]
        ku = np.exp(-self.gamma * np.einsum("qmd,qmd->qm", diff, diff)) * u
        terms = -2.0 * self.gamma * np.einsum("qm,qmd->qd", ku, diff)
        out = np.zeros_like(X)
        for d in range(self.dim_):
            out[:, d] = np.bincount(rows, weights=terms[:, d], minlength=len(X))
        return out

    def tile_centres(self, tiles: np.ndarray) -> np.ndarray:
        """Positions (metres) of the kernel centres of tiles ``tiles``: ``(K, m, D)``."""
        return self.tiles_.cell_coords(tiles)[:, None, :] * self.side_ + self.offsets_[None]

    def center_positions(self, indices: np.ndarray) -> np.ndarray:
        """Positions (metres) of features ``indices`` ``(K, D)``: the middle of each one's
        tile (a whitened feature mixes all of its tile's centres)."""
        tiles = np.asarray(indices, dtype=np.int64) // self.rank_
        return self.world((self.tiles_.cell_coords(tiles) + 0.5) * self.side_)

    def coordinate_limit(self) -> float:
        return float(KEY_OFFSET * self.block * self.tile * self.spacing * 0.999)

    # ---- persistence -----------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        st: dict[str, Any] = {"gamma": self.gamma, "spacing": self.spacing, "tile": self.tile,
                              "reach": self.reach, "rank_tol": self.rank_tol,
                              "block": self.block, "dim": getattr(self, "dim_", 0),
                              "whitening": self.whitening}
        if hasattr(self, "tiles_"):
            st["tile_block_coords"] = self.tiles_.block_coords
        return st

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> TiledNystroemFeatures:
        obj = cls(gamma=float(state["gamma"]), spacing=float(state["spacing"]),
                  tile=int(state["tile"]), reach=float(state["reach"]),
                  rank_tol=float(state["rank_tol"]), block=int(state["block"]),
                  whitening=str(state.get("whitening", "eigen")))
        dim = int(state["dim"])
        if dim:
            if "tile_block_coords" in state:
                obj.tiles_ = LatticeIndex.from_state(
                    dim, {"block": obj.block, "block_coords": state["tile_block_coords"]})
            obj._setup(dim)
        return obj
