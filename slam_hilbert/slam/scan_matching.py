"""2D scan matching: point-to-line ICP with a covariance, and a correlative search.

Poses are ``(x, y, θ)`` of the source (scan) frame in the target (map) frame. Covariances
are returned in the body frame of the estimated pose, GTSAM's Pose2 tangent convention
(x, y, θ), so they can feed a ``BetweenFactorPose2`` directly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import distance_transform_edt
from scipy.spatial import cKDTree

from .._jit import HAVE_NUMBA, jit
from ..geometry import transform_points


@dataclass
class MatchResult:
    pose: np.ndarray
    covariance: np.ndarray
    rms: float
    inlier_fraction: float
    degenerate: bool
    converged: bool
    iterations: int


class PointMap:
    """Target points with unit normals (PCA of ``k`` neighbours) and a KD-tree."""

    def __init__(self, points: np.ndarray, k: int = 6) -> None:
        self.points = np.asarray(points, dtype=np.float64)
        self.tree = cKDTree(self.points)
        k = min(k, len(self.points))
        _, nb = self.tree.query(self.points, k=k)
        nbp = self.points[np.atleast_2d(nb.T).T] if k > 1 else self.points[:, None, :]
        c = nbp - nbp.mean(axis=1, keepdims=True)
        cov = np.einsum("nki,nkj->nij", c, c)
        evals, evecs = np.linalg.eigh(cov)
        self.normals = evecs[:, :, 0]  # smallest eigenvalue: across the local line
        self.planarity = evals[:, 0] / np.maximum(evals[:, 1], 1e-12)


def icp(source: np.ndarray, target: PointMap, init: np.ndarray, max_iterations: int = 40,
        max_distance: float = 0.5, min_distance: float = 0.1, tol: float = 1e-4,
        min_points: int = 20, sigma_floor: float = 0.01, weak_sigma: float = 0.5,
        ) -> MatchResult:
    """Point-to-line ICP of ``source`` points (source frame) against ``target``.

    Correspondences farther than the gate (shrinking from ``max_distance`` to
    ``min_distance``) are rejected. The covariance is σ²(JᵀJ)⁻¹ with σ² the residual
    variance (at least ``sigma_floor``²), regularised so that unconstrained directions
    get a standard deviation of about ``weak_sigma``, rotated into the body frame; a
    match whose information matrix is ill-conditioned (corridors) is flagged
    ``degenerate``.
    """
    pose = np.array(init, dtype=np.float64)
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
    if not np.isfinite(rms):
        return MatchResult(pose, np.diag([1.0, 1.0, 0.1]), np.inf, 0.0, True, False, it)
    sigma2 = max(rms**2, sigma_floor**2)
    evals = np.linalg.eigvalsh(H)
    degenerate = bool(evals[0] < 1e-3 * evals[-1] or evals[0] < 5.0)
    # σ²(H + σ²/s²·I)⁻¹: directions the scene does not constrain (along a corridor) get a
    # variance of about s² = (weak_sigma)², so odometry decides them in the graph
    cov_world = sigma2 * np.linalg.inv(H + (sigma2 / weak_sigma**2) * np.eye(3))
    c, s = np.cos(pose[2]), np.sin(pose[2])
    A = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # world increment -> body
    cov = A @ cov_world @ A.T
    pose[2] = (pose[2] + np.pi) % (2 * np.pi) - np.pi
    return MatchResult(pose, 0.5 * (cov + cov.T), rms, frac, degenerate, converged, it)


class LikelihoodGrid:
    """A smoothed occupancy likelihood of target points for correlative matching."""

    def __init__(self, points: np.ndarray, resolution: float, sigma: float,
                 margin: float) -> None:
        self.res = resolution
        self.origin = points.min(0) - margin
        size = np.ceil((points.max(0) + margin - self.origin) / resolution).astype(int) + 1
        occ = np.ones(tuple(size), bool)
        cells = np.floor((points - self.origin) / resolution).astype(int)
        occ[cells[:, 0], cells[:, 1]] = False
        dist = distance_transform_edt(occ) * resolution
        self.grid = np.exp(-0.5 * (dist / sigma) ** 2)

    def score(self, pts: np.ndarray) -> np.ndarray:
        """Mean likelihood of point sets ``(..., N, 2)``; zero outside the grid."""
        c = np.floor((pts - self.origin) / self.res).astype(np.int64)
        inside = ((c >= 0) & (c < np.array(self.grid.shape))).all(-1)
        c = np.where(inside[..., None], c, 0)
        return np.where(inside, self.grid[c[..., 0], c[..., 1]], 0.0).mean(-1)

    def score_offsets(self, pts: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Scores of the point set ``pts`` (N, 2) shifted by each of ``offsets`` (T, 2)."""
        if HAVE_NUMBA:
            return _offset_scores(self.grid, self.origin, self.res, pts, offsets)
        return self.score(pts[None, :, :] + offsets[:, None, :])


@jit
def _offset_scores(grid, origin, res, pts, offsets):  # pragma: no cover - compiled
    nx, ny = grid.shape
    out = np.zeros(offsets.shape[0])
    n = pts.shape[0]
    for t in range(offsets.shape[0]):
        acc = 0.0
        for i in range(n):
            cx = int(np.floor((pts[i, 0] + offsets[t, 0] - origin[0]) / res))
            cy = int(np.floor((pts[i, 1] + offsets[t, 1] - origin[1]) / res))
            if 0 <= cx < nx and 0 <= cy < ny:
                acc += grid[cx, cy]
        out[t] = acc / n
    return out


def correlative_match(source: np.ndarray, target_points: np.ndarray, center: np.ndarray,
                      xy_window: float, theta_window: float, coarse: float = 0.1,
                      fine: float | None = 0.03, max_points: int = 120,
                      ) -> tuple[np.ndarray, float]:
    """Exhaustive coarse-to-fine search of the source pose around ``center``.

    Returns the best pose and its score: the mean likelihood of the source points on a
    Gaussian-blurred map of the target (1 = every point on a target point). With
    ``fine=None`` only the coarse level runs (a starting point for ICP).
    """
    if len(source) > max_points:
        source = source[np.linspace(0, len(source) - 1, max_points).astype(int)]
    best = (np.array(center, float), -1.0)
    coarse_grid = LikelihoodGrid(target_points, coarse, 1.5 * coarse, xy_window + 0.5)
    radius = np.quantile(np.linalg.norm(source, axis=1), 0.9) if len(source) else 1.0
    dth = float(np.clip(coarse / max(radius, 1.0), np.radians(0.5), np.radians(2.0)))
    ths = center[2] + np.arange(-theta_window, theta_window + 1e-12, dth)
    offs = np.arange(-xy_window, xy_window + 1e-12, coarse)
    T = np.stack(np.meshgrid(offs, offs, indexing="ij"), -1).reshape(-1, 2)
    cands = []
    for th in ths:
        c, s = np.cos(th), np.sin(th)
        rot = source @ np.array([[c, s], [-s, c]])
        sc = coarse_grid.score_offsets(rot, center[:2] + T)
        i = int(np.argmax(sc))
        cands.append((sc[i], th, T[i]))
    cands.sort(key=lambda x: -x[0])
    if fine is None:
        sc, th, t = cands[0]
        return np.array([center[0] + t[0], center[1] + t[1], th]), float(sc)
    fine_grid = LikelihoodGrid(target_points, fine, 1.5 * fine, xy_window + 0.5)
    for _, th0, t0 in cands[:5]:
        fo = np.arange(-coarse, coarse + 1e-12, fine)
        Tf = np.stack(np.meshgrid(fo, fo, indexing="ij"), -1).reshape(-1, 2) + t0
        for th in th0 + np.arange(-dth, dth + 1e-12, dth / 4):
            c, s = np.cos(th), np.sin(th)
            rot = source @ np.array([[c, s], [-s, c]])
            sc = fine_grid.score_offsets(rot, center[:2] + Tf)
            i = int(np.argmax(sc))
            if sc[i] > best[1]:
                best = (np.array([center[0] + Tf[i, 0], center[1] + Tf[i, 1], th]), float(sc[i]))
    return best
