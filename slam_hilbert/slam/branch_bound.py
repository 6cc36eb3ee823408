"""Branch-and-bound correlative scan matching over wide windows (Olson 2009; the fast
correlative matcher of Cartographer, Hess et al. 2016).

The target's likelihood grid (``scan_matching.LikelihoodGrid``) is max-pooled into
levels (``PooledGrids``): level L bounds, at each point's cell, the largest value of the
2^L × 2^L block starting there, so the mean over a scan's points of level L at a
translation offset bounds the score of every offset in the block it starts. A
depth-first search over (rotation, block) nodes, best bound first, prunes every block
whose bound cannot beat the best score found so far; leaves are single cells of the
finest grid, scored exactly. The result is the exhaustive search's optimum over the
same discrete poses (tested), at a cost that grows with the window far more slowly than
the exhaustive search's.
"""

from __future__ import annotations

import numpy as np

from .._jit import jit
from .scan_matching import LikelihoodGrid, _rotated


class PooledGrids:
    """The likelihood grid of ``points`` at ``resolution`` (σ = 1.5 cells) with
    ``levels`` max-pooled levels above it, for searches within ``margin`` m of them.

    Level L is kept at its own resolution, 2^L cells a cell: cell u holds the largest
    value of the fine cells u·2^L … (u + 2)·2^L − 1 (its block and the next, per axis),
    which bounds every block of 2^L fine cells starting inside cell u. All levels
    together take 1.33× the fine grid (a level per fine cell would take one fine grid
    each: 360 MiB for a campus submap's eight); the bounds are looser by at most the
    neighbouring block, and the leaves are the fine grid, scored exactly. The levels
    sit one after the other in ``flat`` (level L at ``offsets[L]``, ``shapes[L]``)."""

    def __init__(self, points: np.ndarray, resolution: float, margin: float,
                 levels: int) -> None:
        base = LikelihoodGrid(points, resolution, 1.5 * resolution, margin)
        self.origin, self.res = base.origin, resolution
        pooled, parts, shapes = base.grid, [base.grid.ravel()], [base.grid.shape]
        for _ in range(levels):
            pooled = _halve(pooled)  # each cell: the largest of its 2^L block of fine cells
            parts.append(_with_next(pooled).ravel())
            shapes.append(pooled.shape)
        self.shapes = np.array(shapes, dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum([len(p) for p in parts])[:-1]])
        self.flat = np.concatenate(parts)

    @property
    def base(self) -> np.ndarray:
        """The fine likelihood grid ``(nx, ny)``."""
        nx, ny = self.shapes[0]
        return self.flat[: nx * ny].reshape(nx, ny)

    @property
    def n_levels(self) -> int:
        return len(self.shapes)


def _halve(grid: np.ndarray) -> np.ndarray:
    """Each cell the largest of a 2x2 block of ``grid`` (odd edges padded with 0, the
    likelihood of open space)."""
    nx, ny = grid.shape
    padded = np.zeros((nx + nx % 2, ny + ny % 2))
    padded[:nx, :ny] = grid
    return np.maximum(np.maximum(padded[0::2, 0::2], padded[1::2, 0::2]),
                      np.maximum(padded[0::2, 1::2], padded[1::2, 1::2]))


def _with_next(grid: np.ndarray) -> np.ndarray:
    """Each cell the largest of itself and its next neighbours along each axis (the 2x2
    block starting there; past the edge 0)."""
    out = grid.copy()
    np.maximum(out[:-1], grid[1:], out=out[:-1])
    np.maximum(out[:, :-1], out[:, 1:].copy(), out=out[:, :-1])
    return out


def branch_and_bound(source: np.ndarray, grids: PooledGrids, center: np.ndarray,
                     xy_window: float, theta_window: float, theta_step: float | None = None,
                     min_score: float = 0.0, max_points: int = 200
                     ) -> tuple[np.ndarray, float]:
    """The pose of ``source`` points (N, 2, source frame) within ±``xy_window`` m and
    ±``theta_window`` rad of ``center`` with the best mean likelihood on ``grids``, and
    that score; ``(center, -1)`` when nothing reaches ``min_score``. Translations step one
    cell of the finest grid, rotations ``theta_step`` (default: a cell at the 90 %
    quantile of the points' range)."""
    if len(source) > max_points:
        source = source[np.linspace(0, len(source) - 1, max_points).astype(int)]
    res = grids.res
    reach = float(np.quantile(np.hypot(source[:, 0], source[:, 1]), 0.9)) if len(source) \
        else 1.0
    if theta_step is None:
        theta_step = float(np.clip(res / max(reach, 1.0), np.radians(0.1), np.radians(1.0)))
    thetas = center[2] + np.arange(-theta_window, theta_window + 1e-12, theta_step)
    width = int(np.floor(2 * xy_window / res)) + 1  # translation offsets per axis
    corner = np.asarray(center[:2], float) - xy_window
    pts = _rotated(source, thetas) + corner  # (R, N, 2) at offset (0, 0)
    cells = np.floor((pts - grids.origin) / res).astype(np.int64)
    top = min(grids.n_levels - 1, max(0, int(np.ceil(np.log2(max(width, 1))))))
    r, a, b, score = _search(grids.flat, grids.offsets, grids.shapes, cells, width, top,
                             float(min_score))
    if r < 0:
        return np.asarray(center, float).copy(), -1.0
    return np.array([corner[0] + a * res, corner[1] + b * res, thetas[r]]), float(score)


@jit
def _bound(flat, offsets, shapes, cells, r, level, a, b):  # pragma: no cover - compiled
    """Mean over the points of rotation ``r`` of level ``level`` at offset (a, b): at
    level 0 the fine grid's value of each point's cell, above it the value of the coarse
    cell the point's block of 2^level fine cells starts in (``PooledGrids``). A block
    starting left of (or below) the grid but reaching into it takes the first coarse
    cell, so the bound holds for windows wider than the grid's margin (a global search)."""
    nx, ny = shapes[level, 0], shapes[level, 1]
    base = offsets[level]
    total = 0.0
    for i in range(cells.shape[1]):
        cx, cy = cells[r, i, 0] + a, cells[r, i, 1] + b
        if level > 0:
            cx, cy = cx >> level, cy >> level  # floor division: -1 for a block reaching in
            cx, cy = 0 if cx == -1 else cx, 0 if cy == -1 else cy
        if 0 <= cx < nx and 0 <= cy < ny:
            total += flat[base + cx * ny + cy]
    return total / cells.shape[1]


@jit
def _search(flat, offsets, shapes, cells, width, top, min_score):  # pragma: no cover
    """Depth-first branch and bound; returns (rotation, a, b, score) of the best leaf
    above ``min_score``, rotation -1 when none is."""
    step = 1 << top
    n_rot = cells.shape[0]
    per_axis = (width + step - 1) // step
    n_roots = n_rot * per_axis * per_axis
    roots = np.empty((n_roots, 4), dtype=np.int64)
    bounds = np.empty(n_roots)
    k = 0
    for r in range(n_rot):
        for i in range(per_axis):
            for j in range(per_axis):
                roots[k, 0], roots[k, 1], roots[k, 2], roots[k, 3] = r, i * step, j * step, top
                bounds[k] = _bound(flat, offsets, shapes, cells, r, top, i * step, j * step)
                k += 1
    order = np.argsort(-bounds)
    cap = n_roots + 4 * (top + 1) + 8
    stack = np.empty((cap, 4), dtype=np.int64)
    stack_bound = np.empty(cap)
    best, best_r, best_a, best_b = min_score, -1, 0, 0
    for o in range(n_roots):
        q = order[o]
        if bounds[q] <= best:
            break  # roots are sorted: none after this one can win
        n = 0
        stack[0] = roots[q]
        stack_bound[0] = bounds[q]
        n = 1
        while n > 0:
            n -= 1
            r, a, b, level = stack[n, 0], stack[n, 1], stack[n, 2], stack[n, 3]
            if stack_bound[n] <= best:
                continue
            if level == 0:
                best, best_r, best_a, best_b = stack_bound[n], r, a, b
                continue
            half = 1 << (level - 1)
            child = np.empty((4, 4), dtype=np.int64)
            cb = np.empty(4)
            m = 0
            for da in (0, half):
                for db in (0, half):
                    if a + da < width and b + db < width:
                        child[m, 0], child[m, 1], child[m, 2], child[m, 3] = (
                            r, a + da, b + db, level - 1)
                        cb[m] = _bound(flat, offsets, shapes, cells, r, level - 1, a + da,
                                       b + db)
                        m += 1
            idx = np.argsort(cb[:m])  # ascending: the best child is pushed last, popped first
            for t in range(m):
                c = idx[t]
                if cb[c] > best:
                    stack[n] = child[c]
                    stack_bound[n] = cb[c]
                    n += 1
    return best_r, best_a, best_b, best
