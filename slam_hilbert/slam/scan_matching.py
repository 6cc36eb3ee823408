"""2D scan matching: point-to-line ICP with a covariance, and a correlative search.

Poses are ``(x, y, θ)`` of the source (scan) frame in the target (map) frame. Covariances
are returned in the body frame of the estimated pose, GTSAM's Pose2 tangent convention
(x, y, θ), so they can feed a ``BetweenFactorPose2`` directly.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.ndimage import distance_transform_edt
from scipy.spatial import cKDTree

from .._jit import HAVE_NUMBA
from ..geometry.se2 import transform_points
from .icp_kernels import (
    DEGENERATE_MIN,
    DEGENERATE_RATIO,
    icp_loop,
    likelihood_grid,
    match_covariance,
    window_scores,
)
from .matching_kernels import (
    TIE_TOLERANCE,
    cell_index,
    fill_normals,
    normals_buffers,
    sorted_cells,
    span_rows,
)


@dataclass
class MatchResult:
    pose: np.ndarray
    covariance: np.ndarray
    rms: float
    inlier_fraction: float
    degenerate: bool
    converged: bool
    iterations: int


MIN_MATCH_POINTS = 30  # fewer returns (scan, local map or submap) are not matched
INDEX_CELL = 0.1  # m: cell of the compiled matcher's neighbour index
NORMALS_CELL = 0.05  # m: cell of the index the normals' neighbours are found through


class PointMap:
    """Target points with unit normals (PCA of ``k`` neighbours) and a neighbour index.

    ``compiled`` (default: numba is installed) builds a cell index and runs the compiled
    ICP; otherwise a KD-tree and the NumPy iteration (the reference path) are used. Both
    give the same normals (up to sign, which ICP does not see) and the same matches.
    """

    def __init__(self, points: np.ndarray, k: int = 6, compiled: bool | None = None) -> None:
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        if not len(self.points):
            raise ValueError("a point map needs at least one point")
        self.compiled = HAVE_NUMBA if compiled is None else compiled
        self.grids: dict = {}  # likelihood grids of searches against this map
        k = min(k, len(self.points))
        if self.compiled:
            order, start, origin, cell, nx, ny = cell_index(self.points, INDEX_CELL)
            self._order = order
            self.sorted_points = self.points[order]
            self.index = (start, origin, cell, nx, ny)
            # normals are computed when ICP first matches a point (``icp_loop``): the
            # scans tracked against a local map meet only part of it
            fine = cell_index(self.sorted_points, NORMALS_CELL)
            self.normals_search = normals_buffers(sorted_cells(start, ny), *fine, k)
            self.sorted_normals = np.zeros_like(self.sorted_points)
            self.normals_ready = np.zeros(len(self.points), dtype=bool)
            self.lock = threading.Lock()  # matches on two threads fill the same normals
        else:
            self.normals = _reference_normals(self.points, self.tree, k)

    @cached_property
    def normals(self) -> np.ndarray:
        """Unit normal of every point, (N, 2), in the order of ``points``."""
        _, origin, cell, _, _ = self.index
        with self.lock:
            fill_normals(np.arange(len(self.points)), self.sorted_normals, self.normals_ready,
                         self.sorted_points, origin, cell, self.normals_search)
        out = np.empty_like(self.sorted_normals)
        out[self._order] = self.sorted_normals
        return out

    @cached_property
    def tree(self) -> cKDTree:
        return cKDTree(self.points)


def span_information(source: np.ndarray, target: PointMap, pose: np.ndarray,
                     radius: float, gate: float) -> np.ndarray:
    """Information JᵀJ (3×3, world increment x, y, θ) of ``source`` at ``pose`` against
    ``target``, with each point's normal fitted to the target points within ``radius`` m
    of its match instead of to its ``k`` nearest.

    Normals of a few neighbours in a stacked local map tilt by several degrees with 1 cm
    range noise; summed over a scan, the tilts give a bare corridor a few mm of apparent
    precision along it, which no wall provides. Fitted over a fixed span the tilt is about
    σ / (span √n): along a corridor the information vanishes and the match is
    degenerate, as it should be. Points without a target point within ``gate`` m,
    residuals (to the fitted line) beyond three robust deviations and neighbourhoods of
    fewer than 3 points are left out. Directions below the degeneracy limits keep no
    information at all, so the covariance gives them the weak prior (``icp``'s
    ``weak_sigma``) and nothing else."""
    if target.compiled:
        start, origin, cell, nx, ny = target.index
        n, r, lever, count = span_rows(
            np.ascontiguousarray(source, dtype=np.float64), np.asarray(pose, np.float64),
            target.sorted_points, start, origin, cell, nx, ny, target.normals_search,
            float(radius), float(gate))
    else:
        n, r, lever, count = _span_rows(source, target, pose, radius, gate)
    if len(r) < 3:
        return np.zeros((3, 3))
    keep = (count >= 3) & (np.abs(r) <= max(3.0 * 1.4826 * float(np.median(np.abs(r))), 0.02))
    n, lever = n[keep], lever[keep]
    J = np.column_stack([n[:, 0], n[:, 1], n[:, 1] * lever[:, 0] - n[:, 0] * lever[:, 1]])
    evals, evecs = np.linalg.eigh(J.T @ J)
    evals[(evals < DEGENERATE_RATIO * evals[-1]) | (evals < DEGENERATE_MIN)] = 0.0
    return (evecs * evals) @ evecs.T


def _span_rows(source: np.ndarray, target: PointMap, pose: np.ndarray, radius: float,
               gate: float) -> tuple:
    """``span_rows`` with a KD-tree (the reference path)."""
    P = transform_points(pose, source)
    d, idx = target.tree.query(P, distance_upper_bound=gate)
    ok = np.isfinite(d)
    P, q = P[ok], target.points[idx[ok]]
    hoods = target.tree.query_ball_point(q, radius * (1 + 1e-12))
    count = np.fromiter((len(h) for h in hoods), np.int64, len(hoods))
    n = np.empty((len(q), 2))
    r = np.empty(len(q))
    for i, h in enumerate(hoods):
        d = target.points[h] - q[i]
        d = d[(d**2).sum(1) <= radius * radius]
        count[i] = len(d)
        mean = d.mean(0)
        c = d - mean
        n[i] = np.linalg.eigh(c.T @ c / len(d))[1][:, 0]
        r[i] = (P[i] - q[i] - mean) @ n[i]
    return n, r, P - pose[:2], count


def _reference_normals(points: np.ndarray, tree: cKDTree, k: int) -> np.ndarray:
    """Normals as ``knn_normals`` computes them (the ``k`` nearest and every point tied
    with the k-th), with a KD-tree and a batched eigen-decomposition."""
    dk2 = tree.query(points, k=[k])[0][:, 0] ** 2 * (1 + TIE_TOLERANCE)
    normals = np.empty_like(points)
    for i, nb in enumerate(tree.query_ball_point(points, np.sqrt(dk2) * (1 + 1e-12) + 1e-15)):
        d = points[nb] - points[i]
        keep = (d**2).sum(1) <= dk2[i]
        c = d[keep] - d[keep].mean(0)
        normals[i] = np.linalg.eigh(c.T @ c)[1][:, 0]  # smallest eigenvalue: across the line
    return normals


def icp(source: np.ndarray, target: PointMap, init: np.ndarray, max_iterations: int = 40,
        max_distance: float = 0.5, min_distance: float = 0.1, tol: float = 1e-4,
        min_points: int = 20, sigma_floor: float = 0.01, weak_sigma: float = 0.5,
        information_radius: float = 0.0, compiled: bool | None = None) -> MatchResult:
    """Point-to-line ICP of ``source`` points (source frame) against ``target``.

    Correspondences farther than the gate (shrinking from ``max_distance`` to
    ``min_distance``) are rejected, then residuals beyond three robust standard
    deviations. The covariance is σ²(JᵀJ)⁻¹ with σ² the residual variance (at least
    ``sigma_floor``²), regularised so that unconstrained directions get a standard
    deviation of about ``weak_sigma``, rotated into the body frame; a match whose
    information matrix is ill-conditioned (corridors) is flagged ``degenerate``. With
    ``information_radius`` > 0 that information is ``span_information`` over this radius
    at the final pose (the iterations are unchanged). ``compiled`` defaults to the
    target's path.
    """
    compiled = target.compiled if compiled is None else compiled
    init = np.array(init, dtype=np.float64)
    if compiled:
        start, origin, cell, nx, ny = target.index
        with target.lock:
            pose, H, rms, frac, it, converged = icp_loop(
                np.ascontiguousarray(source, dtype=np.float64), target.sorted_points,
                target.sorted_normals, target.normals_ready, start, origin, cell, nx, ny,
                target.normals_search, init, max_iterations, max_distance, min_distance,
                tol, min_points)
    else:
        pose, H, rms, frac, it, converged = _icp_iterations(
            source, target, init, max_iterations, max_distance, min_distance, tol,
            min_points)
    if information_radius > 0.0 and np.isfinite(rms):
        H = span_information(source, target, pose, information_radius, min_distance)
    return _match_result(pose, H, float(rms), float(frac), int(it), bool(converged),
                         sigma_floor, weak_sigma)


def _icp_iterations(source: np.ndarray, target: PointMap, pose: np.ndarray,
                    max_iterations: int, max_distance: float, min_distance: float,
                    tol: float, min_points: int) -> tuple:
    """The ICP iterations in NumPy with a KD-tree (the reference for ``icp_loop``)."""
    gate = max_distance
    H = np.eye(3)
    rms, frac, it, converged = np.inf, 0.0, 0, False
    for it in range(1, max_iterations + 1):  # noqa: B007 - reported below
        P = transform_points(pose, source)
        d, idx = target.tree.query(P, distance_upper_bound=gate)
        ok = np.isfinite(d)
        if ok.sum() < min_points:
            break
        Pi, q, n = P[ok], target.points[idx[ok]], target.normals[idx[ok]]
        r = ((Pi - q) * n).sum(1)
        med = np.median(np.abs(r))
        keep = np.abs(r) <= max(3.0 * 1.4826 * med, 0.02)
        Pi, n, r = Pi[keep], n[keep], r[keep]
        if len(r) < min_points:
            break
        rel = Pi - pose[:2]
        J = np.column_stack([n[:, 0], n[:, 1], n[:, 1] * rel[:, 0] - n[:, 0] * rel[:, 1]])
        H = J.T @ J
        try:
            delta = -np.linalg.solve(H + 1e-9 * np.eye(3), J.T @ r)
        except np.linalg.LinAlgError:
            break
        pose = pose + delta
        rms = float(np.sqrt(np.mean(r**2)))
        frac = len(r) / len(source)
        gate = max(min_distance, 0.7 * gate)
        step = max(np.abs(delta[:2]).max(), abs(delta[2]))
        if step < tol and gate <= min_distance:
            converged = True
            break
    else:
        converged = bool(step < 10 * tol)  # settled to within a tenth of a millimetre
    return pose, H, rms, frac, it, converged


def _match_result(pose: np.ndarray, H: np.ndarray, rms: float, frac: float, it: int,
                  converged: bool, sigma_floor: float, weak_sigma: float) -> MatchResult:
    """The match with its body-frame covariance and degeneracy flag (see ``icp``)."""
    if not np.isfinite(rms):
        return MatchResult(pose, np.diag([1.0, 1.0, 0.1]), np.inf, 0.0, True, False, it)
    cov, degenerate = match_covariance(np.ascontiguousarray(H), pose[2], rms, sigma_floor,
                                       weak_sigma)
    pose = pose.copy()
    pose[2] = (pose[2] + np.pi) % (2 * np.pi) - np.pi
    return MatchResult(pose, cov, rms, frac, bool(degenerate), converged, it)


class LikelihoodGrid:
    """A smoothed occupancy likelihood of target points for correlative matching: at each
    cell exp(−d²/2σ²) with d the distance to the nearest cell holding a target point.

    Compiled, the Gaussian is stamped around the occupied cells out to ``TRUNCATE`` σ
    (below 1e-6 beyond); the reference path takes the exact distance transform.
    """

    TRUNCATE = 5.3

    def __init__(self, points: np.ndarray, resolution: float, sigma: float,
                 margin: float, compiled: bool | None = None) -> None:
        self.res = resolution
        self.origin = points.min(0) - margin
        size = np.ceil((points.max(0) + margin - self.origin) / resolution).astype(int) + 1
        cells = np.floor((points - self.origin) / resolution).astype(np.int64)
        if HAVE_NUMBA if compiled is None else compiled:
            radius = int(np.ceil(self.TRUNCATE * sigma / resolution))
            d = np.hypot(*np.meshgrid(np.arange(radius + 1.0), np.arange(radius + 1.0),
                                      indexing="ij")) * resolution
            self.grid = likelihood_grid(cells, int(size[0]), int(size[1]), radius,
                                        np.exp(-0.5 * (d / sigma) ** 2))
        else:
            occ = np.ones(tuple(size), bool)
            occ[cells[:, 0], cells[:, 1]] = False
            dist = distance_transform_edt(occ) * resolution
            self.grid = np.exp(-0.5 * (dist / sigma) ** 2)

    def score(self, pts: np.ndarray) -> np.ndarray:
        """Mean likelihood of point sets ``(..., N, 2)``; zero outside the grid."""
        c = np.floor((pts - self.origin) / self.res).astype(np.int64)
        inside = ((c >= 0) & (c < np.array(self.grid.shape))).all(-1)
        c = np.where(inside[..., None], c, 0)
        return np.where(inside, self.grid[c[..., 0], c[..., 1]], 0.0).mean(-1)

    def window_scores(self, pts: np.ndarray, base: np.ndarray, n: int) -> np.ndarray:
        """Scores ``(R, n·n)`` of point sets ``pts`` (R, N, 2) shifted by ``base`` plus
        ``(a, b)`` cells, a, b in 0 … n−1 (row a·n + b): one cell steps of the search."""
        if HAVE_NUMBA:
            return window_scores(self.grid, self.origin, self.res, pts, base, n)
        steps = base + self.res * np.stack(np.meshgrid(np.arange(n), np.arange(n),
                                                       indexing="ij"), -1).reshape(-1, 2)
        return self.score(pts[:, None, :, :] + steps[None, :, None, :])


def _likelihood_grid(points: np.ndarray, resolution: float, margin: float,
                     cache: dict | None) -> LikelihoodGrid:
    """The search's grid of ``points`` (σ = 1.5 cells), from ``cache`` when it has it."""
    if cache is None:
        return LikelihoodGrid(points, resolution, 1.5 * resolution, margin)
    key = (resolution, margin)
    if key not in cache:
        cache[key] = LikelihoodGrid(points, resolution, 1.5 * resolution, margin)
    return cache[key]


def _rotated(source: np.ndarray, thetas: np.ndarray) -> np.ndarray:
    """``source`` (N, 2) rotated by each of ``thetas`` (R,): (R, N, 2)."""
    c, s = np.cos(thetas)[:, None], np.sin(thetas)[:, None]
    x, y = source[:, 0], source[:, 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


SEARCH_MAX_CELLS = 1 << 22  # cells of a search's finest likelihood grid before it is bounded
SEARCH_RANGE = 30.0  # m: returns a bounded search keeps


def _bounded_search(source: np.ndarray, target: np.ndarray, center: np.ndarray,
                    xy_window: float, resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """Source and target points for a search whose grid would exceed
    ``SEARCH_MAX_CELLS`` (long-range lasers: a scan reaching 80 m spans 160 m, 28 M cells
    at 0.03 m): the returns within ``SEARCH_RANGE`` and the target points they can reach.
    Smaller searches are returned unchanged."""
    span = np.ptp(target, axis=0) + 2 * (xy_window + 0.5)
    if np.prod(span / resolution) <= SEARCH_MAX_CELLS:
        return source, target
    near = np.hypot(source[:, 0], source[:, 1]) <= SEARCH_RANGE
    if near.sum() >= 30:
        source = source[near]
    reach = float(np.hypot(source[:, 0], source[:, 1]).max()) + xy_window + 0.5
    keep = np.all(np.abs(target - np.asarray(center)[:2]) <= reach, axis=1)
    return source, (target[keep] if keep.sum() >= 30 else target)


def correlative_match(source: np.ndarray, target_points: np.ndarray, center: np.ndarray,
                      xy_window: float, theta_window: float, coarse: float = 0.1,
                      fine: float | None = 0.03, max_points: int = 120,
                      grids: dict | None = None) -> tuple[np.ndarray, float]:
    """Exhaustive coarse-to-fine search of the source pose around ``center``.

    Returns the best pose and its score: the mean likelihood of the source points on a
    Gaussian-blurred map of the target (1 = every point on a target point). With
    ``fine=None`` only the coarse level runs (a starting point for ICP). ``grids`` keeps
    the target's likelihood grids for the next search on the same target (the scans
    tracked against one local map).
    """
    bounded_source, bounded_target = _bounded_search(source, target_points, center,
                                                     xy_window, fine or coarse)
    if bounded_target is not target_points:
        grids = None  # a grid of part of the target serves this search only
    source, target_points = bounded_source, bounded_target
    if len(source) > max_points:
        source = source[np.linspace(0, len(source) - 1, max_points).astype(int)]
    best = (np.array(center, float), -1.0)
    coarse_grid = _likelihood_grid(target_points, coarse, xy_window + 0.5, grids)
    radius = np.quantile(np.linalg.norm(source, axis=1), 0.9) if len(source) else 1.0
    dth = float(np.clip(coarse / max(radius, 1.0), np.radians(0.5), np.radians(2.0)))
    ths = center[2] + np.arange(-theta_window, theta_window + 1e-12, dth)
    offs = np.arange(-xy_window, xy_window + 1e-12, coarse)
    n = len(offs)
    scores = coarse_grid.window_scores(_rotated(source, ths), center[:2] + offs[0], n)
    if fine is None:  # the best cell: the first maximum in heading-major order, as below
        r, i = np.unravel_index(int(scores.argmax()), scores.shape)
        t = offs[[i // n, i % n]]
        return np.array([center[0] + t[0], center[1] + t[1], ths[r]]), float(scores[r, i])
    top = scores.argmax(1)
    cands = [(scores[r, i], ths[r], offs[[i // n, i % n]]) for r, i in enumerate(top)]
    cands.sort(key=lambda x: -x[0])
    fine_grid = _likelihood_grid(target_points, fine, xy_window + 0.5, grids)
    fo = np.arange(-coarse, coarse + 1e-12, fine)
    nf = len(fo)
    for _, th0, t0 in cands[:5]:
        fths = th0 + np.arange(-dth, dth + 1e-12, dth / 4)
        scores = fine_grid.window_scores(_rotated(source, fths), center[:2] + t0 + fo[0], nf)
        r, i = np.unravel_index(int(scores.argmax()), scores.shape)
        if scores[r, i] > best[1]:
            t = t0 + fo[[i // nf, i % nf]]
            best = (np.array([center[0] + t[0], center[1] + t[1], fths[r]]), float(scores[r, i]))
    return best
