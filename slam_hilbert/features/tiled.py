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

Gaussian inputs keep the closed form of the RBF mean map, with the reach widened by the
input's spread.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

from ..errors import InputError
from ..lattice import LatticeIndex
from ..validation import as_points
from .base import FeatureRows, Features, stack_rows
from .dense import rbf

_CHUNK = 8192  # points per vectorised batch (bounds the (pairs, centres, D) temporaries)


class TiledNystroemFeatures(Features):
    """Nyström features of an RBF kernel on tiles of lattice centres (sparse output).

    ``gamma`` (m⁻²) sets the length scale ℓ = 1/√(2γ); centres are ``spacing`` metres
    apart (default ℓ), ``tile`` per axis; tiles whose box lies within ``reach`` × ℓ of a
    point contribute its features (beyond, every kernel value is below exp(−reach²/2)).
    """

    kind = "nystroem_tiled"
    sparse_output = True

    def __init__(self, gamma: float = 25.0, spacing: float | None = None, tile: int = 4,
                 reach: float = 3.0, rank_tol: float = 1e-8, block: int = 8) -> None:
        if gamma <= 0 or tile < 1 or reach <= 0 or (spacing is not None and spacing <= 0):
            raise InputError("TiledNystroemFeatures needs gamma, spacing, reach > 0 and tile >= 1")
        if block < 1 or block & (block - 1):
            raise InputError("block must be a power of two")
        self.gamma = float(gamma)
        self.spacing = float(spacing) if spacing is not None else self.length_scale
        self.tile = int(tile)
        self.reach = float(reach)
        self.rank_tol = float(rank_tol)
        self.block = int(block)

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
        self.projection_ = (evecs[:, keep] / np.sqrt(evals[keep])).T  # (r, m)
        self.side_ = self.tile * self.spacing
        reach_m = self.reach * self.length_scale
        k = int(np.ceil(reach_m / self.side_))
        axes = [np.arange(-k, k + 1)] * dim
        self.stencil_ = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], 1)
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
        indptr, cols, vals = self._csr_parts(*self._point_kernels(X, allocate=True), len(X))
        return FeatureRows(indptr, cols, vals, self.n_features_)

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
        indptr, cols, vals = self._csr_parts(rows, idx, kvec, n)
        return sp.csr_matrix((vals, cols, indptr), shape=(n, self.n_features_))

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
        return self._rows(*self._point_kernels(X, allocate), len(X))

    def _transform_gaussian_exact(self, means: np.ndarray, covs: np.ndarray,
                                  allocate: bool = False) -> sp.csr_matrix:
        self._setup(means.shape[1])
        return self._chunked(lambda m, c: self._gaussian_chunk(m, c, allocate), len(means),
                             means, covs)

    def _gaussian_chunk(self, means: np.ndarray, covs: np.ndarray, allocate: bool
                        ) -> sp.csr_matrix:
        # E[k(x, c)] for x ~ N(μ, Σ): |I + 2γΣ|^{-1/2} exp(−γ (μ − c)ᵀ (I + 2γΣ)⁻¹ (μ − c))
        a = np.eye(self.dim_) + 2.0 * self.gamma * covs
        ainv = np.linalg.inv(a)
        norm = 1.0 / np.sqrt(np.linalg.det(a))
        spread = 3.0 * np.sqrt(np.clip(np.linalg.eigvalsh(covs).max(axis=1), 0.0, None))
        rows, idx, corner = self._pairs(means, allocate, widen=spread)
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
        u = self._centre_weights(w)
        out = np.empty(len(X))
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
        return (self.tiles_.cell_coords(tiles) + 0.5) * self.side_

    # ---- persistence -----------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        st: dict[str, Any] = {"gamma": self.gamma, "spacing": self.spacing, "tile": self.tile,
                              "reach": self.reach, "rank_tol": self.rank_tol,
                              "block": self.block, "dim": getattr(self, "dim_", 0)}
        if hasattr(self, "tiles_"):
            st["tile_block_coords"] = self.tiles_.block_coords
        return st

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> TiledNystroemFeatures:
        obj = cls(gamma=float(state["gamma"]), spacing=float(state["spacing"]),
                  tile=int(state["tile"]), reach=float(state["reach"]),
                  rank_tol=float(state["rank_tol"]), block=int(state["block"]))
        dim = int(state["dim"])
        if dim:
            if "tile_block_coords" in state:
                obj.tiles_ = LatticeIndex.from_state(
                    dim, {"block": obj.block, "block_coords": state["tile_block_coords"]})
            obj._setup(dim)
        return obj
