"""The loop closer: candidates gated by the marginal covariance, verification by
correlative search + ICP, a consistency test against the graph, robust loop factors."""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass

import numpy as np

from ..config import LoopClosureConfig
from ..errors import SlamHilbertError
from ..geometry import between
from ..telemetry import Count, Stage, StageTimer
from .keyframes import Keyframe, points_in_map
from .pose_graph import PoseGraph
from .scan_matching import MatchResult, PointMap, correlative_match, icp

log = logging.getLogger(__name__)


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


def candidates(k: int, poses: np.ndarray, cov_k: np.ndarray, cfg: LoopClosureConfig) -> np.ndarray:
    """Earlier keyframes (outside the recent window) whose position is plausible: within
    the overlap radius plus ``gate_sigmas`` standard deviations of k's position."""
    last = k - cfg.min_separation
    if last < 0:
        return np.empty(0, dtype=np.int64)
    d = np.hypot(*(poses[: last + 1, :2] - poses[k, :2]).T)
    sigma = float(np.sqrt(max(np.linalg.eigvalsh(cov_k[:2, :2]).max(), 0.0)))
    ok = np.flatnonzero(d <= cfg.radius + cfg.gate_sigmas * sigma)
    return ok[np.argsort(d[ok])][: cfg.max_candidates]


def relative_covariance(cov_k: np.ndarray, cov_j: np.ndarray, floor: float = 1e-4):
    """Uncertainty of k relative to j along a chain, Σ_k − Σ_j made positive definite
    (variances at least ``floor``); cheaper than a joint marginal and close to it while
    the graph is mostly a chain."""
    evals, evecs = np.linalg.eigh(cov_k - cov_j)
    return (evecs * np.maximum(evals, floor)) @ evecs.T


def consistent_with_prior(estimate: np.ndarray, verified: np.ndarray, cov_rel: np.ndarray,
                          cfg: LoopClosureConfig) -> bool:
    """Mahalanobis test of the verified pose against the graph's estimate: a match found
    far outside the uncertainty (a look-alike room) is refused before it reaches the graph.
    The covariance is floored at ``prior_floor`` (x, y m; θ rad) standard deviations."""
    d = between(estimate, verified)
    floor = np.diag(np.square(cfg.prior_floor))
    m2 = float(d @ np.linalg.solve(cov_rel + floor, d))
    return m2 <= cfg.consistency_chi2


def verify(source: np.ndarray, submap: np.ndarray, guess: np.ndarray, cov_k: np.ndarray,
           cfg: LoopClosureConfig) -> tuple[MatchResult | None, float]:
    """Match the keyframe's points against a submap: correlative search over the window the
    uncertainty allows (skipped when it is small), ICP refinement, thresholds."""
    if len(submap) < 30 or len(source) < 30:
        return None, 0.0
    sig_xy = float(np.sqrt(max(np.linalg.eigvalsh(cov_k[:2, :2]).max(), 0.0)))
    sig_th = float(np.sqrt(max(cov_k[2, 2], 0.0)))
    win_xy = float(np.clip(cfg.gate_sigmas * sig_xy, 0.3, cfg.search_max_xy))
    win_th = float(np.clip(cfg.gate_sigmas * sig_th, 0.1, cfg.search_max_theta))

    def good(r: MatchResult) -> bool:
        return (r.converged and not r.degenerate and r.rms <= cfg.max_rms
                and r.inlier_fraction >= cfg.min_inliers)

    if win_xy <= 0.3 and win_th <= 0.1:  # the guess is inside ICP's basin: refine directly
        res = icp(source, PointMap(submap), guess, max_distance=0.3)
        return (res if good(res) else None), res.inlier_fraction
    start, score = correlative_match(source, submap, guess, win_xy, win_th)
    if score < cfg.min_score:  # most candidates end here: no normals needed
        return None, score
    res = icp(source, PointMap(submap), start, max_distance=0.3)
    return (res if good(res) else None), score


class LoopCloser:
    """Searches each new keyframe for a closure with an earlier one and adds the first
    verified, consistent one as a robust factor (then waits ``cooldown`` keyframes)."""

    def __init__(self, cfg: LoopClosureConfig, graph: PoseGraph, keyframes: list[Keyframe],
                 counts: Counter, timer: StageTimer) -> None:
        self.cfg = cfg
        self.graph = graph
        self.keyframes = keyframes
        self.counts = counts
        self.timer = timer
        self.closures: list[LoopClosure] = []
        self._cooldown = 0

    def search(self, k: int) -> list[LoopClosure]:
        """Closures found for keyframe ``k`` (at most one), already optimised."""
        s = self.cfg
        if not s.enabled or not len(self.keyframes[k].points):
            return []
        if self._cooldown > 0:
            self._cooldown -= 1
            return []
        g = self.graph
        poses = g.poses()
        cov_k = g.marginal(k)
        for j in candidates(k, poses, cov_k, s):
            with self.timer.stage(Stage.LOOP_VERIFICATION):
                ids = range(max(0, j - s.submap_half),
                            min(k - s.min_separation + 1, j + s.submap_half + 1))
                sub = points_in_map(self.keyframes, ids, poses)
                cov_rel = relative_covariance(cov_k, g.marginal(int(j)))
                res, score = verify(self.keyframes[k].points, sub, poses[k], cov_rel, s)
            self.counts[Count.LOOP_CANDIDATES] += 1
            if res is None:
                continue
            if not consistent_with_prior(poses[k], res.pose, cov_rel, s):
                self.counts[Count.CLOSURES_INCONSISTENT] += 1
                continue
            before = poses[k].copy()
            rel = between(poses[j], res.pose)
            g.add_match(int(j), k, rel, res.covariance, robust=True)
            try:
                g.update(extra_iterations=g.closure_iterations)
            except SlamHilbertError as exc:
                log.warning("keyframe %d: %s", k, exc)
                self.counts[Count.FAILED_OPTIMISATIONS] += 1
                continue
            lc = LoopClosure(int(j), k, res.pose, rel, res, score,
                             float(np.hypot(*(g.pose(k)[:2] - before[:2]))))
            self.closures.append(lc)
            self._cooldown = s.cooldown
            log.info("loop closure %d -> %d, correction %.3f m", j, k, lc.correction)
            return [lc]
        return []
