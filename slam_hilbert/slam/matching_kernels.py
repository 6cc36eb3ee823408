"""Compiled loops of the 2D scan matcher, part one: a cell index over target points,
nearest and k-nearest neighbours through it, and the surface normals (the ICP iteration,
its covariance and the correlative search's grid are in ``icp_kernels``).

Each kernel does in one call what ``scan_matching`` does with NumPy and a KD-tree per
iteration, with the same rules and the same result up to rounding (tested to 1e-9 against
that reference path, which is also what runs without numba). Cell indices store the
points sorted by cell (``order``) with ``start[c] … start[c + 1]`` the rows of cell c,
cells numbered ``ix * ny + iy`` from ``origin`` at ``cell`` metres.
"""

from __future__ import annotations

import numpy as np

from .._jit import jit

MAX_CELLS = 1 << 18  # cell index size cap: wider extents get coarser cells
TIE_TOLERANCE = 1e-9  # relative, on squared distances: neighbours this close to the k-th tie


def cell_index(points: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                         float, int, int]:
    """Sort ``points`` (N, 2) by cell: returns (order, start, origin, cell, nx, ny).

    The cell grows (never shrinks) until the bounding box needs at most ``MAX_CELLS``
    cells, so a long-range scan's map stays a few megabytes.
    """
    lo = points.min(0)
    extent = points.max(0) - lo
    while np.prod(np.floor(extent / cell) + 1) > MAX_CELLS:
        cell *= 2.0
    nx, ny = (np.floor(extent / cell).astype(np.int64) + 1).tolist()
    lo = lo.astype(np.float64)
    order, start = _counting_sort_by_cell(points, lo, float(cell), int(nx), int(ny))
    return order, start, lo, float(cell), int(nx), int(ny)


def sorted_cells(start: np.ndarray, ny: int) -> np.ndarray:
    """Cell (ix, iy) of each point sorted by ``cell_index`` (its ``start``, ``ny``),
    (N, 2): the cells the matcher's searches order equally near points by."""
    key = np.repeat(np.arange(len(start) - 1), np.diff(start))
    return np.column_stack([key // ny, key % ny])


@jit
def _counting_sort_by_cell(points, lo, cell, nx, ny):  # pragma: no cover - compiled
    """(order, start) of ``cell_index``: a stable counting sort of the points by cell
    ``ix * ny + iy`` (the same order as a stable argsort of the keys, in O(N + cells))."""
    n = points.shape[0]
    key = np.empty(n, np.int64)
    start = np.zeros(nx * ny + 1, np.int64)
    for p in range(n):
        ix = min(int(np.floor((points[p, 0] - lo[0]) / cell)), nx - 1)
        iy = min(int(np.floor((points[p, 1] - lo[1]) / cell)), ny - 1)
        key[p] = ix * ny + iy
        start[key[p] + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    order = np.empty(n, np.int64)
    for p in range(n):  # start[c] as the fill cursor of cell c: it ends at start[c + 1]
        order[start[key[p]]] = p
        start[key[p]] += 1
    for c in range(nx * ny, 0, -1):  # shift back: the array is as large as the grid,
        start[c] = start[c - 1]  # so it is not copied (its pages cost more than the sort)
    start[0] = 0
    return order, start


@jit
def _ring_size(ring):  # pragma: no cover - compiled
    """Cells at Chebyshev distance ``ring`` from a cell."""
    return 1 if ring == 0 else 8 * ring


@jit
def _ring_cell(cx, cy, ring, t):  # pragma: no cover - compiled
    """The ``t``-th cell (ix, iy) of the ring around (cx, cy), column by column (ix
    ascending, iy ascending within a column): the order both searches visit cells in."""
    if ring == 0:
        return cx, cy
    side = 2 * ring + 1
    if t < side:
        return cx - ring, cy - ring + t
    t -= side
    if t < 2 * (side - 2):  # the columns between: their top and bottom cells
        return cx - ring + 1 + t // 2, (cy - ring if t % 2 == 0 else cy + ring)
    return cx + ring, cy - ring + t - 2 * (side - 2)


@jit
def _border_margin(x, y, origin, cell, cx, cy):  # pragma: no cover - compiled
    """Distance from (x, y) to the nearest border of its cell (cx, cy), less 1e-9 m: any
    point in ring r of the cells around it is at least (r − 1) · cell + this far, so a
    search can stop before a ring whose nearest point cannot beat the best so far."""
    ux = (x - origin[0]) / cell - cx
    uy = (y - origin[1]) / cell - cy
    return max(0.0, cell * min(ux, 1.0 - ux, uy, 1.0 - uy) - 1e-9)


@jit
def _nearest(x, y, pts, start, origin, cell, nx, ny, gate2):  # pragma: no cover - compiled
    """Row of the nearest sorted point to (x, y) closer than sqrt(gate2), or -1.

    Rings of cells around the query's cell are visited outwards and the search stops when
    the next ring cannot hold anything closer than the best so far (or the gate)."""
    cx = int(np.floor((x - origin[0]) / cell))
    cy = int(np.floor((y - origin[1]) / cell))
    margin = _border_margin(x, y, origin, cell, cx, cy)
    best, best_d2 = -1, gate2
    for ring in range(int(np.ceil(np.sqrt(gate2) / cell)) + 2):
        bound = (ring - 1) * cell + margin
        if ring > 0 and bound > 0.0 and bound * bound >= best_d2:
            break
        for t in range(_ring_size(ring)):
            ix, iy = _ring_cell(cx, cy, ring, t)
            if 0 <= ix < nx and 0 <= iy < ny:
                c = ix * ny + iy
                for row in range(start[c], start[c + 1]):
                    dx = pts[row, 0] - x
                    dy = pts[row, 1] - y
                    d2 = dx * dx + dy * dy
                    if d2 < best_d2:
                        best_d2 = d2
                        best = row
    return best


@jit
def _ring_position(dx, dy):  # pragma: no cover - compiled
    """Inverse of ``_ring_cell``: (ring, t) of the cell offset (dx, dy) from the centre."""
    ring = max(abs(dx), abs(dy))
    if ring == 0:
        return 0, 0
    side = 2 * ring + 1
    if dx == -ring:
        return ring, dy + ring
    if dx == ring:
        return ring, side + 2 * (side - 2) + dy + ring
    return ring, side + 2 * (dx + ring - 1) + (0 if dy == -ring else 1)


@jit
def knn_normals(pts, cells, origin, cell, fine_order, fine_start, fine_origin, fine_cell,
                fnx, fny, k):  # pragma: no cover - compiled
    """Unit normals (N, 2) of every point of ``pts`` (N, 2) (see ``fill_normals``)."""
    n = pts.shape[0]
    normals = np.empty((n, 2))
    fill_normals(np.arange(n), normals, np.zeros(n, np.bool_), pts, origin, cell,
                 normals_buffers(cells, fine_order, fine_start, fine_origin, fine_cell, fnx,
                                 fny, k))
    return normals


@jit
def normals_buffers(cells, fine_order, fine_start, fine_origin, fine_cell, fnx, fny, k
                    ):  # pragma: no cover - compiled
    """What ``fill_normals`` needs besides the points: their matcher cells, the finer
    index, k, and its candidate buffers (each point is met at most once per query, so N
    bounds them; buffers that could grow made the search 3.5x slower)."""
    n = cells.shape[0]
    return (cells, fine_order, fine_start, fine_origin, fine_cell, fnx, fny, k,
            np.empty(n, np.int64), np.empty(n), np.empty(n, np.int64))


@jit
def fill_normals(rows, normals, ready, pts, origin, cell, search
                 ):  # pragma: no cover - compiled
    """Unit normal (eigenvector of the smallest eigenvalue of the scatter of the ``k``
    nearest points, the point itself included, and of every point tied with the k-th to
    ``TIE_TOLERANCE``) of the points ``rows`` of ``pts`` (N, 2) not yet ``ready``, into
    ``normals`` (N, 2). ``pts`` are sorted by the matcher's cells (``cell`` metres from
    ``origin``); ``search`` is ``normals_buffers(cells …)``, ``cells`` (N, 2) each
    point's matcher cell.

    Quantised ranges make ties common; taking them all makes the set independent of the
    order the search meets them in. The set is found through a finer index (rows
    ``fine_order`` of ``pts`` by cell, ``fine_start`` …): dense local maps put dozens of
    points in a matcher cell, and the k nearest are a few centimetres away. The scatter is
    summed in the order the matcher's cells would visit the set (ring, position in the
    ring, row), so normals do not depend on the finer index. Candidates are kept as they
    are met (a superset, since the k-th distance only shrinks)."""
    cells, fine_order, fine_start, fine_origin, fine_cell, fnx, fny, k, cand, cand_d2, \
        order_key = search
    n = pts.shape[0]
    bd = np.empty(k)
    scatter = np.empty(6)
    grow = 1.0 + TIE_TOLERANCE
    for p in rows:
        if ready[p]:
            continue
        x, y = pts[p, 0], pts[p, 1]
        bd[:] = np.inf
        nc = 0
        fx = int(np.floor((x - fine_origin[0]) / fine_cell))
        fy = int(np.floor((y - fine_origin[1]) / fine_cell))
        margin = _border_margin(x, y, fine_origin, fine_cell, fx, fy)
        for ring in range(max(fnx, fny) + 1):
            bound = (ring - 1) * fine_cell + margin
            if ring > 0 and bound > 0.0 and bound * bound > bd[k - 1] * grow:
                break
            for t in range(_ring_size(ring)):
                ix, iy = _ring_cell(fx, fy, ring, t)
                if not (0 <= ix < fnx and 0 <= iy < fny):
                    continue
                c = ix * fny + iy
                for slot in range(fine_start[c], fine_start[c + 1]):
                    row = fine_order[slot]
                    dx = pts[row, 0] - x
                    dy = pts[row, 1] - y
                    d2 = dx * dx + dy * dy
                    if d2 <= bd[k - 1] * grow:
                        cand[nc] = row
                        cand_d2[nc] = d2
                        nc += 1
                    if d2 < bd[k - 1]:  # insert, keeping bd sorted
                        j = k - 1
                        while j > 0 and bd[j - 1] > d2:
                            bd[j] = bd[j - 1]
                            j -= 1
                        bd[j] = d2
        dk = bd[k - 1] * grow
        # the set, ordered as the matcher's cells visit it: (ring, t) then row
        cx = int(np.floor((x - origin[0]) / cell))
        cy = int(np.floor((y - origin[1]) / cell))
        m = 0
        for j in range(nc):
            if cand_d2[j] <= dk:
                row = cand[j]
                ring, t = _ring_position(cells[row, 0] - cx, cells[row, 1] - cy)
                key = ((2 * ring + 1) * (2 * ring + 1) + t) * n + row
                i = m
                while i > 0 and order_key[i - 1] > key:
                    order_key[i] = order_key[i - 1]
                    i -= 1
                order_key[i] = key
                m += 1
        scatter[:] = 0.0
        for j in range(m):
            row = order_key[j] % n
            _add_to_scatter(scatter, pts[row, 0] - x, pts[row, 1] - y)
        normals[p, 0], normals[p, 1], _, _ = _scatter_normal(scatter)
        ready[p] = True


@jit
def _fill_matched_normals(rows, normals, ready, pts, origin, cell, search
                          ):  # pragma: no cover - compiled
    """``fill_normals`` of the ``rows`` not ready, if any."""
    for p in rows:
        if not ready[p]:
            fill_normals(rows, normals, ready, pts, origin, cell, search)
            return


@jit
def span_rows(source, pose, pts, start, origin, cell, nx, ny, normals_search, radius, gate
              ):  # pragma: no cover - compiled
    """Rows of ``scan_matching.span_information`` on sorted target points: for each
    ``source`` point at ``pose`` with a target point within ``gate``, the normal fitted to
    every target point within ``radius`` of that one, and the residual to the fitted line.
    Returns (normals (M, 2), residuals (M,), lever arms (M, 2), neighbour counts (M,))."""
    fine_order, fine_start, fine_origin, fine_cell, fnx, fny = normals_search[1:7]
    n = source.shape[0]
    normals = np.empty((n, 2))
    res = np.empty(n)
    lever = np.empty((n, 2))
    count = np.empty(n, np.int64)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    rings = int(np.ceil(radius / fine_cell))
    r2 = radius * radius
    scatter = np.empty(6)
    m = 0
    for i in range(n):
        x = pose[0] + c * source[i, 0] - s * source[i, 1]
        y = pose[1] + s * source[i, 0] + c * source[i, 1]
        row = _nearest(x, y, pts, start, origin, cell, nx, ny, gate * gate)
        if row < 0:
            continue
        qx, qy = pts[row, 0], pts[row, 1]
        fx = int(np.floor((qx - fine_origin[0]) / fine_cell))
        fy = int(np.floor((qy - fine_origin[1]) / fine_cell))
        scatter[:] = 0.0
        for ix in range(max(fx - rings, 0), min(fx + rings, fnx - 1) + 1):
            for iy in range(max(fy - rings, 0), min(fy + rings, fny - 1) + 1):
                cc = ix * fny + iy
                for slot in range(fine_start[cc], fine_start[cc + 1]):
                    p = fine_order[slot]
                    dx = pts[p, 0] - qx
                    dy = pts[p, 1] - qy
                    if dx * dx + dy * dy <= r2:
                        _add_to_scatter(scatter, dx, dy)
        nxr, nyr, mx, my = _scatter_normal(scatter)
        normals[m, 0], normals[m, 1] = nxr, nyr
        res[m] = (x - qx - mx) * nxr + (y - qy - my) * nyr
        lever[m, 0], lever[m, 1] = x - pose[0], y - pose[1]
        count[m] = int(scatter[0])
        m += 1
    return normals[:m], res[:m], lever[:m], count[:m]


@jit
def _add_to_scatter(scatter, dx, dy):  # pragma: no cover - compiled
    """Add the offset (dx, dy) to ``scatter`` = (count, Σx, Σy, Σx², Σxy, Σy²)."""
    scatter[0] += 1.0
    scatter[1] += dx
    scatter[2] += dy
    scatter[3] += dx * dx
    scatter[4] += dx * dy
    scatter[5] += dy * dy


@jit
def _scatter_normal(scatter):  # pragma: no cover - compiled
    """Unit normal (smallest-eigenvalue direction) of the points summed in ``scatter``,
    and their mean offset: (nx, ny, mean x, mean y)."""
    m = scatter[0]
    mx = scatter[1] / m
    my = scatter[2] / m
    nx, ny = _smallest_eigenvector(scatter[3] / m - mx * mx, scatter[4] / m - mx * my,
                                   scatter[5] / m - my * my)
    return nx, ny, mx, my


@jit
def _smallest_eigenvector(a, b, c):  # pragma: no cover - compiled
    """Unit eigenvector of the smaller eigenvalue of [[a, b], [b, c]]."""
    if b == 0.0:
        return (1.0, 0.0) if a <= c else (0.0, 1.0)
    half = 0.5 * (a - c)
    lam = 0.5 * (a + c) - np.sqrt(half * half + b * b)
    ux, uy = b, lam - a  # (H - λI) v = 0 from the first row, or from the second:
    vx, vy = lam - c, b
    if ux * ux + uy * uy >= vx * vx + vy * vy:
        norm = np.sqrt(ux * ux + uy * uy)
        return ux / norm, uy / norm
    norm = np.sqrt(vx * vx + vy * vy)
    return vx / norm, vy / norm
