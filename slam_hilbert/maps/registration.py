"""Scan-to-map registration on a Hilbert map: the pose that makes a scan most likely under
the map, maximising Σ log p(occupied) at the returns (+ Σ log p(free) just before them,
optionally), by Gauss–Newton on the map's analytic gradient — no grid, no interpolation,
where Hector SLAM and Cartographer's Ceres matcher interpolate an occupancy grid.

With f the map's log-odds and s = ±1 the label, a point's term is log σ(s f(x)); its
gradient in f is s (1 − σ(s f)) and its Fisher weight σ(1 − σ), so each step solves
(Σ w JᵀJ + λI) δ = Σ g J with J = ∇f(x)ᵀ ∂x/∂(x, y, θ), and is halved until the
likelihood rises.

Free points are off by default: on a simulated office (50 scans, 6 cm / 1° from the
truth) the returns alone land 1.7 cm RMS from the true pose, and free points 0.15 m /
0.3 m before them 3.6 / 3.8 cm — the map's free side is smoother than its walls, so
they pull the scan forward.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.se2 import transform_points, wrap_angle
from .hilbert_map import HilbertMap

P_FLOOR = 1e-6  # probabilities are clipped here: a point in a wall's shadow stays finite
# a step's largest move: along a corridor the likelihood is flat and Gauss-Newton's step
# unbounded (one office scan of 120 ran 0.58 m off without it); the basin is a kernel wide
MAX_STEP_M, MAX_STEP_RAD = 0.1, 0.05


@dataclass
class MapFit:
    """A registration: the base pose, the likelihood's information (3×3, for a
    covariance), the mean log-likelihood per point and how many iterations it took."""

    pose: np.ndarray
    information: np.ndarray
    mean_log_likelihood: float
    iterations: int


def scan_points(returns: np.ndarray, mount: np.ndarray, free_offset: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """The points a scan is registered with, base frame: the returns ``(N, 2)``, laser
    frame (label 1) and, with ``free_offset`` > 0, for each return farther than twice it,
    the point ``free_offset`` m before it along its beam (label 0); points and labels."""
    r = np.linalg.norm(returns, axis=1)
    keep = (r > 2 * free_offset) & (free_offset > 0)
    free = returns[keep] * (1.0 - free_offset / r[keep])[:, None]
    pts = transform_points(mount, np.vstack([returns, free]))
    return pts, np.r_[np.ones(len(returns)), np.zeros(int(keep.sum()))]


def _terms(hmap: HilbertMap, pose: np.ndarray, pts: np.ndarray, labels: np.ndarray):
    X = transform_points(pose, pts)
    p = np.clip(hmap.occupancy(X), P_FLOOR, 1 - P_FLOOR)
    ll = np.where(labels > 0, np.log(p), np.log1p(-p))
    return X, p, float(ll.mean())


def register_to_map(hmap: HilbertMap, pts: np.ndarray, labels: np.ndarray,
                    guess: np.ndarray, iterations: int = 12, damping: float = 1e-3,
                    tol: float = 1e-4) -> MapFit:
    """Register ``pts`` (base frame, labels 1 occupied / 0 free; see ``scan_points``) to
    ``hmap`` from the base pose ``guess`` (map frame)."""
    pose = np.asarray(guess, float).copy()
    X, p, ll = _terms(hmap, pose, pts, labels)
    s = np.where(labels > 0, 1.0, -1.0)
    H = np.eye(3) * damping
    it = 0
    for it in range(1, iterations + 1):  # noqa: B007 - the count is reported
        gf = hmap.log_odds_gradient(X)
        d = X - pose[:2]  # lever arms in the map frame
        J = np.column_stack([gf[:, 0], gf[:, 1], gf[:, 1] * d[:, 0] - gf[:, 0] * d[:, 1]])
        w = p * (1 - p)
        g = (s * np.where(s > 0, 1 - p, p)) @ J
        H = (J * w[:, None]).T @ J
        step = np.linalg.solve(H + damping * np.eye(3) * max(np.trace(H) / 3, 1e-9), g)
        step *= min(1.0, MAX_STEP_M / max(float(np.hypot(step[0], step[1])), 1e-12),
                    MAX_STEP_RAD / max(abs(float(step[2])), 1e-12))  # a trust region
        for _ in range(6):  # halve until the likelihood rises
            cand = pose + step
            Xc, pc, llc = _terms(hmap, cand, pts, labels)
            if llc >= ll:
                break
            step = step / 2
        else:
            break
        moved = float(np.abs(cand - pose).max())
        pose, X, p, ll = cand, Xc, pc, llc
        if moved < tol:
            break
    pose[2] = wrap_angle(pose[2])
    return MapFit(pose, H, ll, it)


def register_scan(hmap: HilbertMap, returns: np.ndarray, mount: np.ndarray,
                  guess: np.ndarray, free_offset: float = 0.0) -> MapFit:
    """``register_to_map`` of a scan's returns (laser frame, mounted at ``mount`` on the
    base) with their free points."""
    pts, labels = scan_points(returns, mount, free_offset)
    return register_to_map(hmap, pts, labels, guess)
