"""Compiled loops of the 2D scan matcher, part two: the whole point-to-line ICP iteration,
the match covariance from its Hessian, and the smoothed likelihood grid and window scores
of the correlative search (same rules and results as ``scan_matching``'s NumPy path, up
to rounding; cell indices as in ``matching_kernels``)."""

from __future__ import annotations

import numpy as np

from .._jit import jit
from .matching_kernels import _fill_matched_normals, _nearest

# an ICP information direction is unconstrained below this share of the largest
# eigenvalue or below this absolute value (m⁻², about 5 points' worth)
DEGENERATE_RATIO = 1e-3
DEGENERATE_MIN = 5.0


@jit
def _solve3(A, b):  # pragma: no cover - compiled
    """x with A x = b for a 3×3 system (Gaussian elimination, partial pivoting, as LAPACK's
    gesv); ok is False for a singular matrix."""
    M = A.copy()
    x = b.copy()
    for col in range(3):
        piv = col
        for r in range(col + 1, 3):
            if abs(M[r, col]) > abs(M[piv, col]):
                piv = r
        if M[piv, col] == 0.0:
            return x, False
        if piv != col:
            for cc in range(3):
                M[col, cc], M[piv, cc] = M[piv, cc], M[col, cc]
            x[col], x[piv] = x[piv], x[col]
        for r in range(col + 1, 3):
            f = M[r, col] / M[col, col]
            for cc in range(col, 3):
                M[r, cc] -= f * M[col, cc]
            x[r] -= f * x[col]
    for r in range(2, -1, -1):
        acc = x[r]
        for cc in range(r + 1, 3):
            acc -= M[r, cc] * x[cc]
        x[r] = acc / M[r, r]
    return x, True


@jit
def icp_loop(source, pts, normals, ready, start, origin, cell, nx, ny, normals_search,
             init, max_iterations, max_distance, min_distance, tol, min_points,
             ):  # pragma: no cover - compiled
    """The ICP iterations of ``scan_matching.icp`` on sorted target points: returns
    (pose, H, rms, inlier fraction, iterations, converged). The normals of matched
    points are computed on first use (``fill_normals`` with ``normals_search`` from
    ``normals_buffers``): a local map's scans meet only part of it."""
    n = source.shape[0]
    pose = init.copy()
    gate = max_distance
    H = np.eye(3)
    rms, frac, it, converged = np.inf, 0.0, 0, False
    step = np.inf
    px = np.empty(n)
    py = np.empty(n)
    r = np.empty(n)
    match = np.empty(n, dtype=np.int64)
    ran_out = True
    for it in range(1, max_iterations + 1):  # noqa: B007 - reported below
        c, s = np.cos(pose[2]), np.sin(pose[2])
        m = 0
        gate2 = gate * gate
        for i in range(n):
            x = pose[0] + c * source[i, 0] - s * source[i, 1]
            y = pose[1] + s * source[i, 0] + c * source[i, 1]
            row = _nearest(x, y, pts, start, origin, cell, nx, ny, gate2)
            if row >= 0:
                px[m], py[m], match[m] = x, y, row
                m += 1
        _fill_matched_normals(match[:m], normals, ready, pts, origin, cell, normals_search)
        for i in range(m):
            row = match[i]
            r[i] = (px[i] - pts[row, 0]) * normals[row, 0] + (py[i] - pts[row, 1]) * normals[row, 1]
        if m < min_points:
            ran_out = False
            break
        med = np.median(np.abs(r[:m]))
        limit = max(3.0 * 1.4826 * med, 0.02)
        Hn = np.zeros((3, 3))
        g = np.zeros(3)
        kept, sq = 0, 0.0
        for i in range(m):
            if abs(r[i]) > limit:
                continue
            nxr, nyr = normals[match[i], 0], normals[match[i], 1]
            j2 = nyr * (px[i] - pose[0]) - nxr * (py[i] - pose[1])
            J0, J1 = nxr, nyr
            Hn[0, 0] += J0 * J0
            Hn[0, 1] += J0 * J1
            Hn[0, 2] += J0 * j2
            Hn[1, 1] += J1 * J1
            Hn[1, 2] += J1 * j2
            Hn[2, 2] += j2 * j2
            g[0] += J0 * r[i]
            g[1] += J1 * r[i]
            g[2] += j2 * r[i]
            sq += r[i] * r[i]
            kept += 1
        if kept < min_points:
            ran_out = False
            break
        Hn[1, 0], Hn[2, 0], Hn[2, 1] = Hn[0, 1], Hn[0, 2], Hn[1, 2]
        H = Hn
        A = Hn.copy()
        for d in range(3):
            A[d, d] += 1e-9
        delta, ok = _solve3(A, -g)
        if not ok:
            ran_out = False
            break
        pose = pose + delta
        rms = np.sqrt(sq / kept)
        frac = kept / n
        gate = max(min_distance, 0.7 * gate)
        step = max(abs(delta[0]), abs(delta[1]), abs(delta[2]))
        if step < tol and gate <= min_distance:
            converged = True
            ran_out = False
            break
    if ran_out:
        converged = step < 10 * tol
    return pose, H, rms, frac, it, converged


@jit
def match_covariance(H, theta, rms, sigma_floor, weak_sigma):  # pragma: no cover - compiled
    """Body-frame covariance of an ICP pose at heading ``theta`` from its information
    ``H`` = JᵀJ and residual ``rms``, and whether the match is degenerate (see ``icp``)."""
    sigma2 = max(rms * rms, sigma_floor * sigma_floor)
    evals = np.linalg.eigvalsh(H)
    degenerate = evals[0] < DEGENERATE_RATIO * evals[-1] or evals[0] < DEGENERATE_MIN
    # σ²(H + σ²/s²·I)⁻¹: directions the scene does not constrain (along a corridor) get a
    # variance of about s² = (weak_sigma)², so odometry decides them in the graph
    cov_world = sigma2 * np.linalg.inv(H + (sigma2 / (weak_sigma * weak_sigma)) * np.eye(3))
    c, s = np.cos(theta), np.sin(theta)
    A = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # world increment -> body
    cov = A @ cov_world @ A.T
    return 0.5 * (cov + cov.T), degenerate


@jit
def likelihood_grid(cells, nx, ny, radius, weights):  # pragma: no cover - compiled
    """Grid (nx, ny) holding at each cell the largest of ``weights[|di|, |dj|]`` over the
    occupied ``cells`` (M, 2; repeats allowed) within ``radius`` cells: a Gaussian of the
    distance to the nearest occupied cell, truncated where it is negligible."""
    grid = np.zeros((nx, ny))
    for m in range(cells.shape[0]):
        ci, cj = cells[m, 0], cells[m, 1]
        if grid[ci, cj] == weights[0, 0]:
            continue  # stamped already (only an occupied cell holds the peak weight)
        for i in range(max(ci - radius, 0), min(ci + radius, nx - 1) + 1):
            wi = abs(i - ci)
            for j in range(max(cj - radius, 0), min(cj + radius, ny - 1) + 1):
                w = weights[wi, abs(j - cj)]
                if w > grid[i, j]:
                    grid[i, j] = w
    return grid


@jit
def window_scores(grid, origin, res, pts, base, n):  # pragma: no cover - compiled
    """Mean grid value of each point set ``pts[r]`` (R, N, 2) shifted by ``base`` + (a, b)
    cells for a, b in 0 … n−1: (R, n·n), row a·n + b; cells outside the grid count 0."""
    nx, ny = grid.shape
    rsets, npts = pts.shape[0], pts.shape[1]
    out = np.zeros((rsets, n * n))
    for r in range(rsets):
        acc = out[r]
        for i in range(npts):
            cx = int(np.floor((pts[r, i, 0] + base[0] - origin[0]) / res))
            cy = int(np.floor((pts[r, i, 1] + base[1] - origin[1]) / res))
            for a in range(max(0, -cx), min(n, nx - cx)):
                row = grid[cx + a]
                for b in range(max(0, -cy), min(n, ny - cy)):
                    acc[a * n + b] += row[cy + b]
        for t in range(n * n):
            acc[t] /= npts
    return out
