"""The loop closer: candidates gated by the marginal covariance, verification by
correlative search + ICP, a consistency test against the graph, robust loop factors.

When the path since the last accepted closure is long enough that unmodelled drift
(biased wheels, ``drift_per_metre`` of the path) could exceed the largest gated window,
the closer searches wide instead: every earlier keyframe within reach, grouped into
distinct submaps, matched by branch and bound over the drift window; such a closure lies
outside the covariance by construction, so instead of the Mahalanobis test it waits until
``agreement_size`` closures (it included) agree pairwise (consistency of the loops, as
in PCM), and is refused when none do within ``agreement_window`` keyframes. Verification
takes the match's information from normals fitted over ``information_radius`` (see
``scan_matching.span_information``): a corridor closure is degenerate and refused.

Closures grow with the area revisited, not with the time spent there: a place that
``settled_closures`` closures have reached before, closed again with a correction below
``settled_correction``, is closed — the graph already agrees with it — so the next search
waits until the robot has travelled ``settled_spacing`` (a robot circling one building
for hours would otherwise close a loop every few keyframes, each one re-eliminating a
growing part of the graph)."""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass

import numpy as np

from ..config import LoopClosureConfig
from ..errors import SlamHilbertError
from ..geometry.se2 import between, compose
from ..sensors.keyframes import Keyframe, points_in_map
from ..telemetry import Count, Stage, StageTimer
from .branch_bound import PooledGrids, branch_and_bound
from .pose_graph import PoseGraph
from .scan_matching import MIN_MATCH_POINTS, MatchResult, PointMap, correlative_match, icp

log = logging.getLogger(__name__)


@dataclass
class Hypothesis:
    """A verified match of keyframe ``k`` against the submap of an earlier keyframe ``j``
    (accepted at once, or waiting for others that agree)."""

    j: int
    k: int
    pose_k: np.ndarray  # verified map-frame pose of k against j's submap
    relative: np.ndarray  # the measured pose of k in j's frame (the factor's value)
    match: MatchResult
    score: float


@dataclass
class LoopClosure(Hypothesis):
    """An accepted closure: keyframe ``j`` (earlier) seen again from keyframe ``k``."""

    correction: float = 0.0  # m moved by k when the closure was optimised


def within_reach(k: int, poses: np.ndarray, reach: float, min_separation: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Keyframes at least ``min_separation`` before ``k`` whose position is within
    ``reach`` m of k's: their indices and distances, nearest first."""
    last = k - min_separation
    if last < 0:
        return np.empty(0, dtype=np.int64), np.empty(0)
    d = np.hypot(*(poses[: last + 1, :2] - poses[k, :2]).T)
    ok = np.flatnonzero(d <= reach)
    order = np.argsort(d[ok])
    return ok[order], d[ok][order]


def candidates(k: int, poses: np.ndarray, cov_k: np.ndarray, cfg: LoopClosureConfig
               ) -> tuple[np.ndarray, np.ndarray]:
    """Earlier keyframes (outside the recent window) whose position is plausible: within
    the overlap radius plus ``gate_sigmas`` standard deviations of k's position; their
    indices and distances (m) from k, nearest first."""
    sigma = float(np.sqrt(max(np.linalg.eigvalsh(cov_k[:2, :2]).max(), 0.0)))
    return within_reach(k, poses, cfg.radius + cfg.gate_sigmas * sigma, cfg.min_separation)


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


def near_threshold(r: MatchResult, score: float, cfg: LoopClosureConfig) -> bool:
    """A verified match within ``hold_margin`` of the score or inlier limit: one such
    closure may be a look-alike that just passed, so it waits for others that agree
    (``agreement_size``)."""
    m = cfg.hold_margin
    return score < cfg.min_score + m or r.inlier_fraction < cfg.min_inliers + m


def acceptable(r: MatchResult, cfg: LoopClosureConfig) -> bool:
    """A verified match: converged, constrained in every direction, close and broad."""
    return (r.converged and not r.degenerate and r.rms <= cfg.max_rms
            and r.inlier_fraction >= cfg.min_inliers)


def verify(source: np.ndarray, submap: np.ndarray, guess: np.ndarray, cov_k: np.ndarray,
           cfg: LoopClosureConfig) -> tuple[MatchResult | None, float]:
    """Match the keyframe's points against a submap: correlative search over the window the
    uncertainty allows (skipped when it is small), ICP refinement, thresholds."""
    if len(submap) < MIN_MATCH_POINTS or len(source) < MIN_MATCH_POINTS:
        return None, 0.0
    sig_xy = float(np.sqrt(max(np.linalg.eigvalsh(cov_k[:2, :2]).max(), 0.0)))
    sig_th = float(np.sqrt(max(cov_k[2, 2], 0.0)))
    win_xy = float(np.clip(cfg.gate_sigmas * sig_xy, 0.3, cfg.search_max_xy))
    win_th = float(np.clip(cfg.gate_sigmas * sig_th, 0.1, cfg.search_max_theta))
    if win_xy <= 0.3 and win_th <= 0.1:  # the guess is inside ICP's basin: refine directly
        res = icp(source, PointMap(submap), guess, max_distance=0.3,
                  information_radius=cfg.information_radius)
        return (res if acceptable(res, cfg) else None), res.inlier_fraction
    start, score = correlative_match(source, submap, guess, win_xy, win_th)
    if score < cfg.min_score:  # most candidates end here: no normals needed
        return None, score
    res = icp(source, PointMap(submap), start, max_distance=0.3,
              information_radius=cfg.information_radius)
    return (res if acceptable(res, cfg) else None), score


def agree(a: Hypothesis, b: Hypothesis, poses: np.ndarray, tol_xy: float, tol_theta: float,
          min_stretch: float = 0.0, per_metre: float = 0.02) -> bool:
    """Pairwise consistency of two loop hypotheses: the pose of ``b.k`` in ``a.j``'s frame
    through ``a`` and the graph's new stretch (a.k → b.k) equals the one through the old
    stretch (a.j → b.j) and ``b``, within ``tol_xy`` m (+ ``per_metre`` of the stretches)
    and ``tol_theta`` rad. The graph's stretches are locally accurate even when its global
    drift is metres: that is what the test relies on. The two must be taken at least
    ``min_stretch`` m apart: neighbouring keyframes see one view and repeat one mistake."""
    old = between(poses[a.j], poses[b.j])
    new = between(poses[a.k], poses[b.k])
    if float(np.hypot(*new[:2])) < min_stretch:
        return False
    e = between(compose(a.relative, new), compose(old, b.relative))
    slack = tol_xy + per_metre * (float(np.hypot(*old[:2])) + float(np.hypot(*new[:2])))
    return float(np.hypot(*e[:2])) <= slack and abs(float(e[2])) <= tol_theta


def distinct_submaps(ids: np.ndarray, d: np.ndarray, half: int) -> list[int]:
    """One representative keyframe (the nearest) per run of candidate indices, runs split
    where indices are more than a submap apart, nearest run first."""
    if not len(ids):
        return []
    order = np.argsort(ids)
    ids, d = ids[order], d[order]
    cuts = np.flatnonzero(np.diff(ids) > 2 * half + 1) + 1
    reps = [(float(dd.min()), int(ii[dd.argmin()]))
            for ii, dd in zip(np.split(ids, cuts), np.split(d, cuts), strict=True)]
    return [j for _, j in sorted(reps)]


def _clique(candidates: list[Hypothesis], size: int, agrees) -> list[Hypothesis] | None:
    """``size`` of ``candidates`` that pairwise ``agrees`` (the first such set in
    candidate order), or None."""
    if size <= 0:
        return []
    for i, h in enumerate(candidates):
        rest = _clique([c for c in candidates[i + 1:] if agrees(c, h)],
                       size - 1, agrees)
        if rest is not None:
            return [h, *rest]
    return None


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
        self._travelled = 0.0  # m along the keyframes since the last accepted closure
        self._settled_for = 0.0  # m still to travel before searching (a closed stretch)
        self._pending: list[Hypothesis] = []

    def drift_window(self) -> float:
        """Half-width (m) that unmodelled drift could have reached since the last closure."""
        return min(self.cfg.drift_per_metre * self._travelled, self.cfg.wide_max_xy)

    def search(self, k: int) -> list[LoopClosure]:
        """Closures found for keyframe ``k`` (at most one, or two confirming each other),
        already optimised."""
        s = self.cfg
        if not s.enabled:
            return []
        g = self.graph
        step = float(np.hypot(*(g.pose(k)[:2] - g.pose(k - 1)[:2]))) if k > 0 else 0.0
        if s.wide_search:
            self._travelled += step
        self._settled_for -= step
        if not len(self.keyframes[k].points):
            return []
        if self._cooldown > 0:
            self._cooldown -= 1
            return []
        if self._settled_for > 0.0:
            self.counts[Count.SEARCHES_SETTLED] += 1
            return []
        self._expire(k)
        poses = g.poses()
        if s.wide_search and self.drift_window() > s.search_max_xy:
            return self._wide(k, poses)
        cov_k = g.marginal(k)
        for j in self._gated(k, poses, cov_k):
            with self.timer.stage(Stage.LOOP_VERIFICATION):
                sub = self._submap(j, k, poses)
                cov_rel = relative_covariance(cov_k, g.marginal(int(j)))
                res, score = verify(self.keyframes[k].points, sub, poses[k], cov_rel, s)
            self.counts[Count.LOOP_CANDIDATES] += 1
            if res is None:
                continue
            if not consistent_with_prior(poses[k], res.pose, cov_rel, s):
                self.counts[Count.CLOSURES_INCONSISTENT] += 1
                continue
            hyp = Hypothesis(int(j), k, res.pose, between(poses[j], res.pose), res, score)
            if near_threshold(res, score, s):
                return self._confirm(hyp, poses)
            return self._add([hyp], poses[k])
        return []

    def _submap(self, j: int, k: int, poses: np.ndarray) -> np.ndarray:
        """The returns of keyframe ``j`` and its ``submap_half`` neighbours each side (none
        within ``min_separation`` of ``k``) at ``poses``, map frame."""
        s = self.cfg
        ids = range(max(0, j - s.submap_half),
                    min(k - s.min_separation + 1, j + s.submap_half + 1))
        return points_in_map(self.keyframes, ids, poses)

    def _gated(self, k: int, poses: np.ndarray, cov_k: np.ndarray) -> list[int]:
        """The keyframes to verify ``k`` against: the nearest ``max_candidates`` inside
        the gate, or with ``group_candidates`` one per distinct submap, nearest first."""
        s = self.cfg
        ids, d = candidates(k, poses, cov_k, s)
        if s.group_candidates:
            return distinct_submaps(ids, d, s.submap_half)[: s.max_candidates]
        return [int(j) for j in ids[: s.max_candidates]]

    def _add(self, found: list[Hypothesis], before: np.ndarray, robust: bool = True
             ) -> list[LoopClosure]:
        """Add verified closures as factors (robust unless ``robust`` is False: a group
        confirmed by agreement must be able to move the graph by more than its
        covariance, which a robust kernel would refuse), optimise, and record them."""
        g = self.graph
        for h in found:
            g.add_match(h.j, h.k, h.relative, h.match.covariance, robust=robust)
        try:
            g.update(extra_iterations=g.closure_iterations)
        except SlamHilbertError as exc:
            log.warning("keyframe %d: %s", found[-1].k, exc)
            self.counts[Count.FAILED_OPTIMISATIONS] += 1
            return []
        moved = float(np.hypot(*(g.pose(found[-1].k)[:2] - before[:2])))
        closures = [LoopClosure(h.j, h.k, h.pose_k, h.relative, h.match, h.score, moved)
                    for h in found]
        self._accepted(closures)
        for c in closures:
            log.info("loop closure %d -> %d, correction %.3f m", c.j, c.k, c.correction)
        return closures

    def _confirm(self, hyp: Hypothesis, poses: np.ndarray) -> list[LoopClosure]:
        """A hypothesis that may not stand alone: accepted with earlier waiting ones when
        ``agreement_size`` of them, it included, all agree pairwise (all enter), else kept
        to wait ``agreement_window`` keyframes for them."""
        s = self.cfg

        def agrees(a: Hypothesis, b: Hypothesis) -> bool:
            return agree(a, b, poses, s.agreement_xy, s.agreement_theta,
                         s.agreement_min_stretch)

        group = _clique([h for h in reversed(self._pending) if agrees(h, hyp)],
                        s.agreement_size - 1, agrees)
        if group is None:
            self._pending.append(hyp)
            self.counts[Count.CLOSURES_AWAITING_AGREEMENT] += 1
            return []
        found = [*sorted(group, key=lambda h: h.k), hyp]
        self.counts[Count.CLOSURES_BY_AGREEMENT] += len(found)
        return self._add(found, poses[hyp.k], robust=False)

    def _expire(self, k: int) -> None:
        """Refuse (and count) the waiting hypotheses no agreeing group formed with in time."""
        waiting = [h for h in self._pending if k - h.k <= self.cfg.agreement_window]
        self.counts[Count.CLOSURES_WITHOUT_AGREEMENT] += len(self._pending) - len(waiting)
        self._pending = waiting

    def _accepted(self, closures: list[LoopClosure]) -> None:
        self.closures.extend(closures)
        self._cooldown = self.cfg.cooldown
        if self._settled(closures):
            self._settled_for = self.cfg.settled_spacing
        self._travelled = 0.0
        self._pending.clear()

    def _settled(self, closures: list[LoopClosure]) -> bool:
        """Whether the place just closed is closed already: ``settled_closures`` earlier
        closures reached keyframes within ``radius`` of it, and these moved the graph by
        less than ``settled_correction``."""
        s = self.cfg
        if max(c.correction for c in closures) >= s.settled_correction:
            return False
        earlier = np.array([c.j for c in self.closures[: -len(closures)]], dtype=np.int64)
        if len(earlier) < s.settled_closures:
            return False
        poses = self.graph.poses()
        d = np.hypot(*(poses[earlier, :2] - poses[closures[-1].j, :2]).T)
        return int(np.count_nonzero(d <= s.radius)) >= s.settled_closures

    def _wide(self, k: int, poses: np.ndarray) -> list[LoopClosure]:
        """The wide search (module docstring): a hypothesis for ``k``, accepted once it
        completes an agreeing group (``_confirm``), else kept to wait for one."""
        hyp = self._wide_match(k, poses, self.drift_window())
        return [] if hyp is None else self._confirm(hyp, poses)

    def _wide_match(self, k: int, poses: np.ndarray, window: float) -> Hypothesis | None:
        """The best verified match of keyframe ``k`` over ±``window`` m against the distinct
        submaps within reach (branch and bound, then ICP)."""
        s = self.cfg
        near, d = within_reach(k, poses, s.radius + window, s.min_separation)
        theta = float(np.clip(s.drift_theta_per_metre * self._travelled, 0.1,
                              s.search_max_theta))
        source = self.keyframes[k].points
        best: Hypothesis | None = None
        for j in distinct_submaps(near, d, s.submap_half)[: s.max_groups]:
            with self.timer.stage(Stage.LOOP_VERIFICATION):
                sub = self._submap(j, k, poses)
                self.counts[Count.LOOP_CANDIDATES] += 1
                if len(sub) < MIN_MATCH_POINTS or len(source) < MIN_MATCH_POINTS:
                    continue
                pooled = PooledGrids(sub, 0.05, window + 1.0, 7)
                start, score = branch_and_bound(source, pooled, poses[k], window, theta,
                                                min_score=s.min_score)
                del pooled  # up to 360 MB on a campus submap: one alive at a time
                if score < s.min_score or (best is not None and score <= best.score):
                    continue
                res = icp(source, PointMap(sub), start, max_distance=0.3,
                          information_radius=s.information_radius)
            if acceptable(res, s):
                best = Hypothesis(int(j), k, res.pose, between(poses[j], res.pose), res,
                                  score)
        return best
