"""Placing a scan in a prior map with no guess at all (global relocalisation): branch and
bound over every position of the prior's extent and every heading, on the likelihood
grid of the prior keyframes' returns (Cartographer's global localization does the same
over its submaps), then ICP from the best pose.

The search is exhaustive, so a scan is placed where it fits best, and one scan can fit
a wrong place well: a simulated campus scan fits an office map at 0.84–0.89 (the office's
own scans at 0.96–1.00). So a place is given only once ``AGREEMENT`` placements, of
scans at least ``SPACING`` m (or rad) of odometry apart, agree with the odometry between
them; each must reach ``min_score`` on the grid and converge with ICP on ``min_inliers``
of the returns, not degenerate (a bare corridor).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from ..config import LocalizationConfig
from ..errors import PlacementError
from ..geometry.se2 import between
from ..telemetry import Count, Stage, StageTimer
from .branch_bound import PooledGrids, branch_and_bound
from .scan_matching import MIN_MATCH_POINTS, MatchResult, PointMap, correlative_match, icp

MAX_CELLS_PER_AXIS = 1024  # the grid coarsens on larger priors (memory: levels × cells²)
AGREEMENT = 3  # placements that agree with the odometry between them
SPACING = 0.25  # m (or rad) of odometry between the scans searched
AGREE_XY, AGREE_PER_M, AGREE_THETA = 0.1, 0.05, np.radians(3.0)


class Placement:
    """Global placement against ``points`` ``(M, 2)``, the prior's returns (map frame);
    ``place_next`` tries the log's scans in turn."""

    def __init__(self, points: np.ndarray, cfg: LocalizationConfig, counts: Counter,
                 timer: StageTimer) -> None:
        if len(points) < MIN_MATCH_POINTS:
            raise PlacementError("the prior's keyframes hold too few returns to place a "
                                 "log in")
        self.cfg, self.counts, self.timer = cfg, counts, timer
        self.tried = 0
        self._found: list[tuple[np.ndarray, MatchResult]] = []  # (odometry pose, fit)
        self._last_odom: np.ndarray | None = None
        lo, hi = points.min(0), points.max(0)
        self.center = np.r_[(lo + hi) / 2, 0.0]
        self.half = float((hi - lo).max() / 2 + 1.0)
        self.res = max(cfg.place_resolution, 2 * self.half / MAX_CELLS_PER_AXIS)
        levels = int(np.ceil(np.log2(2 * self.half / self.res + 1)))
        self.grids = PooledGrids(points, self.res, 1.5, levels)
        self.points = points
        self.target = PointMap(points)

    def place_next(self, source: np.ndarray, odom_pose: np.ndarray) -> MatchResult | None:
        """The map-frame fit of this scan (``source``: returns, base frame; at
        ``odom_pose`` in the log's odometry frame) once the log is placed (module
        docstring), else None; a ``PlacementError`` once ``place_scans`` scans have not
        placed it."""
        if self.tried >= self.cfg.place_scans:
            raise self.refusal()
        self.tried += 1
        res = self._search(source, odom_pose)
        if res is None:
            self.counts[Count.NOT_PLACED] += 1
        return res

    def _search(self, source: np.ndarray, odom_pose: np.ndarray) -> MatchResult | None:
        """This scan's fit once it completes an agreeing group, else None (also for a
        scan too close to the last one searched)."""
        if self._last_odom is not None:
            d = between(self._last_odom, odom_pose)
            if max(float(np.hypot(d[0], d[1])), abs(float(d[2]))) < SPACING:
                return None
        self._last_odom = np.array(odom_pose, float)
        with self.timer.stage(Stage.PLACEMENT):
            self.counts[Count.PLACEMENT_SEARCHES] += 1
            res = self.place(source)
        if res is None:
            return None
        self._found = [(o, f) for o, f in self._found if _agree(o, f, odom_pose, res)]
        self._found.append((self._last_odom, res))
        return res if len(self._found) >= AGREEMENT else None

    def refusal(self) -> PlacementError:
        """The error of a log that found no place (after ``tried`` scans)."""
        return PlacementError(
            f"the log's first {self.tried} scans found no place in the prior map (fits of score "
            f"{self.cfg.place_min_score}+ on {self.cfg.place_min_inliers:.0%} of the returns, "
            f"{AGREEMENT} agreeing with the odometry): is it the same place?")

    def place(self, source: np.ndarray) -> MatchResult | None:
        """The map-frame fit of ``source`` (returns, base frame) alone; None when no fit
        passes (module docstring)."""
        if len(source) < MIN_MATCH_POINTS:
            return None
        start, score = branch_and_bound(source, self.grids, self.center, self.half, np.pi,
                                        min_score=self.cfg.place_min_score)
        if score < self.cfg.place_min_score:
            return None
        if self.res > 0.1:  # a coarse grid: close the gap to ICP's basin first
            start, _ = correlative_match(source, self.points, start, 2 * self.res,
                                         np.radians(3.0), coarse=0.05, fine=None)
        res = icp(source, self.target, start, max_distance=0.3)
        ok = (res.converged and not res.degenerate
              and res.inlier_fraction >= self.cfg.place_min_inliers)
        return res if ok else None


def _agree(odom_a: np.ndarray, fit_a: MatchResult, odom_b: np.ndarray,
           fit_b: MatchResult) -> bool:
    """Whether two placements move as the odometry between their scans does."""
    e = between(between(fit_a.pose, fit_b.pose), between(odom_a, odom_b))
    travel = float(np.hypot(*between(odom_a, odom_b)[:2]))
    return (float(np.hypot(e[0], e[1])) <= AGREE_XY + AGREE_PER_M * travel
            and abs(float(e[2])) <= AGREE_THETA)
