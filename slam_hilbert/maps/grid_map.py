"""Occupancy-grid baseline (Elfes): per-cell evidence from ray casting, unbounded lattice.

``model="log_odds"`` sums an inverse sensor model (``l_occ`` for the cell of a return,
``l_free`` for cells a beam crosses) with clamping; ``model="counts"`` is the plain
frequency estimate hits / (hits + misses). Unobserved cells answer 0.5.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError, NotFittedError
from ..features.lattice import LatticeIndex
from ..validation import as_labels, as_points


class OccupancyGrid:
    """2D occupancy grid with ray casting; ``occupancy(X)`` like ``HilbertMap``."""

    def __init__(
        self,
        resolution: float = 0.1,
        model: str = "counts",
        l_occ: float = 0.85,
        l_free: float = -0.4,
        clamp: float = 6.0,
        block: int = 32,
    ) -> None:
        if resolution <= 0:
            raise InputError("resolution must be > 0")
        if model not in ("counts", "log_odds"):
            raise InputError("model must be 'counts' or 'log_odds'")
        self.resolution = float(resolution)
        self.model = model
        self.l_occ = float(l_occ)
        self.l_free = float(l_free)
        self.clamp = float(clamp)
        self.lattice_ = LatticeIndex(2, block)
        self.hits_ = np.zeros(0)
        self.misses_ = np.zeros(0)

    def _cells(self, pts: np.ndarray) -> np.ndarray:
        return np.floor(pts / self.resolution).astype(np.int64)

    def _grow(self) -> None:
        n = self.lattice_.n_cells
        if n > len(self.hits_):
            extra = n - len(self.hits_)
            self.hits_ = np.concatenate([self.hits_, np.zeros(extra)])
            self.misses_ = np.concatenate([self.misses_, np.zeros(extra)])

    def integrate_scan(
        self, origin: np.ndarray, endpoints: np.ndarray, is_return: np.ndarray | None = None
    ) -> OccupancyGrid:
        """Cast rays from ``origin`` (2,) to ``endpoints`` (N, 2), map frame.

        Cells crossed get a miss; the end cell of a beam with a return (``is_return``,
        default all) gets a hit. Rays are traversed at half-cell steps.
        """
        origin = np.asarray(origin, dtype=np.float64)[:2]
        ends = as_points(endpoints, 2, "endpoints")
        ret = np.ones(len(ends), bool) if is_return is None else np.asarray(is_return, bool)
        if len(ends) == 0:
            return self
        delta = ends - origin
        length = np.hypot(delta[:, 0], delta[:, 1])
        step = 0.5 * self.resolution
        n_steps = np.ceil(length / step).astype(np.int64)
        beam = np.repeat(np.arange(len(ends)), n_steps)
        first = np.cumsum(n_steps) - n_steps
        k = np.arange(len(beam)) - np.repeat(first, n_steps)
        frac = (k + 0.5) / np.maximum(n_steps[beam], 1)
        pts = origin + delta[beam] * frac[:, None]
        cells = self._cells(pts)
        end_cells = self._cells(ends)
        # skip the return's own cell, and consecutive duplicates along each ray
        not_end = ~(ret[beam] & (cells == end_cells[beam]).all(axis=1))
        newcell = np.ones(len(beam), bool)
        newcell[1:] = (cells[1:] != cells[:-1]).any(axis=1) | (beam[1:] != beam[:-1])
        keep = not_end & newcell
        miss_idx = self.lattice_.lookup(cells[keep], allocate=True)
        hit_idx = self.lattice_.lookup(end_cells[ret], allocate=True)
        self._grow()
        np.add.at(self.misses_, miss_idx, 1.0)
        np.add.at(self.hits_, hit_idx, 1.0)
        return self

    def add_points(self, X: np.ndarray, y: np.ndarray) -> OccupancyGrid:
        """Count labelled point samples directly (1 = hit, 0 = miss) without ray casting."""
        X = as_points(X, 2)
        y = as_labels(y, len(X))
        idx = self.lattice_.lookup(self._cells(X), allocate=True)
        self._grow()
        np.add.at(self.hits_, idx, y)
        np.add.at(self.misses_, idx, 1.0 - y)
        return self

    def counts_at(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(hits, misses) of the cell of each query point ``(N,)``; 0 where unobserved."""
        if self.lattice_.n_cells == 0:
            raise NotFittedError("OccupancyGrid has no data; integrate a scan first")
        idx = self.lattice_.lookup(self._cells(as_points(X, 2)))
        seen = idx >= 0
        return (np.where(seen, self.hits_[np.maximum(idx, 0)], 0.0),
                np.where(seen, self.misses_[np.maximum(idx, 0)], 0.0))

    def occupancy(self, X: np.ndarray) -> np.ndarray:
        """Probability of occupied for each query point ``(N,)``; 0.5 where unobserved."""
        h, m = self.counts_at(X)
        if self.model == "counts":
            tot = h + m
            return np.where(tot > 0, h / np.where(tot > 0, tot, 1.0), 0.5)
        lo = np.clip(h * self.l_occ + m * self.l_free, -self.clamp, self.clamp)
        return 1.0 / (1.0 + np.exp(-lo))
