"""Loop-closure candidates (gated by the marginal covariance) and their verification."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import SlamConfig
from .scan_matching import MatchResult, PointMap, correlative_match, icp


@dataclass
class LoopClosure:
    """An accepted closure: keyframe ``j`` (earlier) seen again from keyframe ``k``."""

    j: int
    k: int
    pose_k: np.ndarray  # verified map-frame pose of k against j's submap
    relative: np.ndarray  # the measured pose of k in j's frame (the factor's value)
    match: MatchResult
    score: float
    correction: float = 0.0  # m moved by k when the closure was optimised


def candidates(k: int, poses: np.ndarray, cov_k: np.ndarray, cfg: SlamConfig) -> np.ndarray:
    """Earlier keyframes (outside the recent window) whose position is plausible: within
    the overlap radius plus ``loop_gate_sigmas`` standard deviations of k's position."""
    last = k - cfg.loop_min_separation
    if last < 0:
        return np.empty(0, dtype=np.int64)
    d = np.hypot(*(poses[: last + 1, :2] - poses[k, :2]).T)
    sigma = float(np.sqrt(max(np.linalg.eigvalsh(cov_k[:2, :2]).max(), 0.0)))
    ok = np.flatnonzero(d <= cfg.loop_radius + cfg.loop_gate_sigmas * sigma)
    return ok[np.argsort(d[ok])][: cfg.loop_max_candidates]


def relative_covariance(cov_k: np.ndarray, cov_j: np.ndarray, floor: float = 1e-4):
    """Uncertainty of k relative to j along a chain, Σ_k − Σ_j made positive definite
    (variances at least ``floor``); cheaper than a joint marginal and close to it while
    the graph is mostly a chain."""
    evals, evecs = np.linalg.eigh(cov_k - cov_j)
    return (evecs * np.maximum(evals, floor)) @ evecs.T


def consistent_with_prior(estimate: np.ndarray, verified: np.ndarray, cov_rel: np.ndarray,
                          cfg: SlamConfig) -> bool:
    """Mahalanobis test of the verified pose against the graph's estimate: a match found
    far outside the uncertainty (a look-alike room) is refused before it reaches the graph.
    The covariance is floored at ``loop_prior_floor`` (x, y m; θ rad) standard deviations."""
    from ..geometry import between

    d = between(estimate, verified)
    floor = np.diag(np.square(cfg.loop_prior_floor))
    m2 = float(d @ np.linalg.solve(cov_rel + floor, d))
    return m2 <= cfg.loop_consistency_chi2


def verify(source: np.ndarray, submap: np.ndarray, guess: np.ndarray, cov_k: np.ndarray,
           cfg: SlamConfig) -> tuple[MatchResult | None, float]:
    """Match the keyframe's points against a submap: correlative search over the window the
    uncertainty allows (skipped when it is small), ICP refinement, thresholds."""
    if len(submap) < 30 or len(source) < 30:
        return None, 0.0
    sig_xy = float(np.sqrt(max(np.linalg.eigvalsh(cov_k[:2, :2]).max(), 0.0)))
    sig_th = float(np.sqrt(max(cov_k[2, 2], 0.0)))
    win_xy = float(np.clip(cfg.loop_gate_sigmas * sig_xy, 0.3, cfg.loop_search_max_xy))
    win_th = float(np.clip(cfg.loop_gate_sigmas * sig_th, 0.1, cfg.loop_search_max_theta))
    target = PointMap(submap)

    def good(r: MatchResult) -> bool:
        return (r.converged and not r.degenerate and r.rms <= cfg.loop_max_rms
                and r.inlier_fraction >= cfg.loop_min_inliers)

    if win_xy <= 0.3 and win_th <= 0.1:  # the guess is inside ICP's basin: refine directly
        res = icp(source, target, guess, max_distance=0.3)
        return (res if good(res) else None), res.inlier_fraction
    start, score = correlative_match(source, submap, guess, win_xy, win_th)
    if score < cfg.loop_min_score:
        return None, score
    res = icp(source, target, start, max_distance=0.3)
    return (res if good(res) else None), score
