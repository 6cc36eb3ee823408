"""The SLAM front end: keyframe selection, tracking of the scans between keyframes, local
maps and scan matching, turned into odometry / scan-match factors of the pose graph."""

from __future__ import annotations

from collections import Counter
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from ..config import FrontendConfig, KeyframeConfig
from ..geometry.se2 import between, compose, transform_points
from ..sensors.keyframes import Keyframe, points_in_map
from ..sensors.scan import ScanRecord
from ..telemetry import Count, Stage, StageTimer
from .odometry_calibration import OdometryCalibration
from .pose_graph import PoseGraph
from .scan_matching import MIN_MATCH_POINTS, MatchResult, PointMap, correlative_match, icp

TRACKING_MAX_DISTANCE = 0.3  # m: ICP gate for tracked scans (close to their keyframe)
ANCHOR_COVARIANCE = np.diag([1e-6, 1e-6, 1e-8])  # the first keyframe's prior


class FrontEnd:
    """Decides keyframes and adds each one to the graph with its best relative constraint.

    ``keyframes`` is the shared store (appended to by the system); the local map of the
    ``local_window`` latest keyframes is cached until the graph changes, so the scans
    tracked after keyframe k and keyframe k + 1 itself are matched against the same map.
    """

    def __init__(self, cfg: FrontendConfig, keyframing: KeyframeConfig, graph: PoseGraph,
                 keyframes: list[Keyframe], counts: Counter, timer: StageTimer) -> None:
        self.cfg = cfg
        self.keyframing = keyframing
        self.graph = graph
        self.keyframes = keyframes
        self.counts = counts
        self.timer = timer
        self._local: tuple[tuple[int, int], PointMap | None] | None = None
        self.calibration = (OdometryCalibration(cfg.calibration_scale_sigma,
                                                cfg.calibration_heading_sigma,
                                                cfg.calibration_memory_m)
                            if cfg.odometry_calibration else None)
        self._odometry_steps: dict[int, np.ndarray] = {}  # raw increment per odometry factor
        self._issued = (1.0, 0.0)  # calibration the odometry factors were issued with
        self._thread = (ThreadPoolExecutor(max_workers=1, thread_name_prefix="tracking")
                        if cfg.background else None)
        self.session_start = 0  # the first keyframe of this log (after a prior's)

    def is_keyframe(self, rec: ScanRecord) -> bool:
        """Whether ``rec`` moved, turned or waited enough since the last keyframe."""
        if len(self.keyframes) <= self.session_start:
            return True
        last = self.keyframes[-1]
        d = between(last.odom_pose, rec.odom_pose)
        kc = self.keyframing
        return bool(np.hypot(d[0], d[1]) >= kc.distance or abs(d[2]) >= kc.rotation
                    or rec.scan.stamp - last.stamp >= kc.interval)

    def odometry_increment(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """The motion from odometry pose ``a`` to ``b`` in ``a``'s frame, with the
        calibrated wheel-scale and heading bias removed (``odometry_calibration``)."""
        return self._calibrated(between(a, b))

    def _calibrated(self, d: np.ndarray) -> np.ndarray:
        return self.calibration.correct(d) if self.calibration is not None else d

    def calibration_summary(self) -> dict | None:
        """The calibration reached (``metrics.json``), None when it is off."""
        c = self.calibration
        if c is None:
            return None
        return {"wheel_scale": round(c.scale, 5), "heading_rad_per_m": round(c.heading_per_m, 6),
                "matched_steps": c.observations}

    def track(self, rec: ScanRecord, k: int, delta: np.ndarray) -> np.ndarray | Future:
        """Pose of a scan between keyframes relative to keyframe ``k``: matched against the
        local map (the same ICP + search as keyframes) when the match converges on more
        than ``match_min_inliers`` of the scan, else the odometry increment ``delta``.

        With ``background`` the match runs on the tracking thread and a future of the
        pose is returned (nothing later depends on it but the trajectory); inputs are
        fixed here, so the result is the same."""
        with self.timer.stage(Stage.TRACKING):
            target = self.local_map(k)
            pts = transform_points(rec.mount, rec.scan.endpoints())
            if target is None or len(pts) < MIN_MATCH_POINTS:
                return delta
            kp = self.graph.pose(k)
            if self._thread is None:
                return self._track(pts, target, kp, delta, self.counts)
        return self._thread.submit(self.timer.timed, Stage.TRACKING, self._counted_track,
                                   pts, target, kp, delta)

    def _counted_track(self, pts: np.ndarray, target: PointMap, kp: np.ndarray,
                       delta: np.ndarray) -> tuple[np.ndarray, Counter]:
        """``_track`` on the tracking thread: the pose and its own counts (merged by the
        caller in scan order)."""
        counts: Counter = Counter()
        return self._track(pts, target, kp, delta, counts), counts

    def _track(self, pts: np.ndarray, target: PointMap, kp: np.ndarray, delta: np.ndarray,
               counts: Counter) -> np.ndarray:
        res = self._match(pts, target, compose(kp, delta), TRACKING_MAX_DISTANCE,
                          Count.TRACKING_SEARCHES, counts, turn=float(delta[2]))
        if res.converged and res.inlier_fraction > self.cfg.match_min_inliers:
            counts[Count.TRACKED_SCANS] += 1
            return between(kp, res.pose)
        return delta

    def close(self) -> None:
        """Stop the tracking thread (after its queued matches)."""
        if self._thread is not None:
            self._thread.shutdown()
            self._thread = None

    def local_map(self, last: int) -> PointMap | None:
        """The returns of keyframes ``last - local_window + 1 … last`` at their current
        poses (None below ``MIN_MATCH_POINTS``), cached per (last, graph revision)."""
        key = (last, self.graph.revision)
        if self._local is None or self._local[0] != key:
            ids = range(max(self.session_start, last - self.cfg.local_window + 1), last + 1)
            pts = points_in_map(self.keyframes, ids, self.graph.poses())
            self._local = (key, PointMap(pts) if len(pts) >= MIN_MATCH_POINTS else None)
        return self._local[1]

    def _good_fit(self, res: MatchResult) -> bool:
        """An ICP result that needs no second opinion from the correlative search."""
        return bool(res.converged and res.inlier_fraction >= self.cfg.good_fit_inliers
                    and res.rms <= self.cfg.good_fit_rms)

    def _match(self, points: np.ndarray, target: PointMap, guess: np.ndarray,
               max_distance: float, counter: str, counts: Counter,
               information_radius: float = 0.0, turn: float = 0.0) -> MatchResult:
        """ICP from the odometry guess; when the fit is poor (odometry priors can be
        degrees off in fast turns, or slip), a coarse correlative search then ICP again,
        keeping whichever fit explains more of the scan. ``information_radius``: see
        ``icp`` (keyframe matches, whose covariance enters the graph)."""
        s = self.cfg
        res = icp(points, target, guess, max_distance=max_distance,
                  information_radius=information_radius)
        if s.search_xy > 0 and not self._good_fit(res):
            theta = max(s.search_theta, s.search_turn_share * abs(turn))
            start, _ = correlative_match(points, target.points, guess, s.search_xy, theta,
                                         coarse=0.05, fine=None, grids=target.grids)
            alt = icp(points, target, start, max_distance=max_distance,
                      information_radius=information_radius)
            counts[counter] += 1
            if alt.converged and (alt.inlier_fraction, -alt.rms) > (res.inlier_fraction,
                                                                    -res.rms):
                res = alt
        return res

    def odometry_covariance(self, d: np.ndarray) -> np.ndarray:
        """Body-frame covariance of an odometry increment ``d`` (x, y, θ)."""
        s = self.cfg
        sxy = max(s.odom_trans_noise * np.hypot(d[0], d[1]), s.odom_min_sigma_xy)
        sth = max(s.odom_rot_noise * abs(d[2]) + 0.02 * np.hypot(d[0], d[1]),
                  s.odom_min_sigma_theta)
        return np.diag([sxy**2, sxy**2, sth**2])

    def add_keyframe(self, k: int) -> None:
        """Insert keyframe ``k`` (already in the store) into the graph: anchored if first,
        else at the odometry guess with a scan-match factor against the local map (and the
        odometry factor) or the odometry factor alone; then one iSAM2 update."""
        g = self.graph
        kf = self.keyframes[k]
        if k == 0:
            g.add_keyframe(0, kf.odom_pose, ANCHOR_COVARIANCE)
            g.update()
            return
        prev = self.keyframes[k - 1]
        d_raw = between(prev.odom_pose, kf.odom_pose)
        d_odo = self._calibrated(d_raw)
        guess = compose(g.pose(k - 1), d_odo)
        g.add_keyframe(k, guess)
        odo_cov = self.odometry_covariance(d_odo)
        res = self._match_keyframe(k, kf, guess, float(d_odo[2]))
        if res is None:
            self._add_odometry(k, d_raw)
        elif res.converged and res.inlier_fraction > self.cfg.match_min_inliers:
            # a degenerate match still fixes the directions it constrains; its
            # covariance hands the others (along a corridor) to odometry
            d_match = between(g.pose(k - 1), res.pose)
            g.add_match(k - 1, k, d_match, res.covariance)
            if self.calibration is not None and not res.degenerate and self._good_fit(res):
                if self.calibration.observe(d_raw, d_match, odo_cov,
                                            res.covariance * g.match_cov_scale):
                    self._reissue_if_moved()
            self.counts[Count.DEGENERATE_SCAN_MATCHES if res.degenerate
                        else Count.SCAN_MATCHES] += 1
            if self.cfg.odometry_factor_with_match:
                self._add_odometry(k, d_raw)
        else:
            self.counts[Count.FAILED_MATCHES] += 1
            self._add_odometry(k, d_raw)
        g.update()

    def _add_odometry(self, k: int, d_raw: np.ndarray) -> None:
        """The odometry factor of keyframe ``k - 1`` → ``k`` (calibrated), kept by its raw
        increment so that it can be re-issued when the calibration moves."""
        d = self._calibrated(d_raw)
        self.graph.add_between(k - 1, k, d, self.odometry_covariance(d), tag=("odometry", k))
        self._odometry_steps[k] = d_raw

    def loop_closed(self) -> None:
        """A loop closure measured the odometry up to here: its factors are no longer
        re-issued (and re-issuing stays bounded by the path since the last closure)."""
        self._odometry_steps.clear()
        if self.calibration is not None:
            self._issued = (self.calibration.scale, self.calibration.heading_per_m)

    def _reissue_if_moved(self) -> None:
        """Re-issue the odometry factors since the last loop closure with the current
        calibration once it has moved more than ``calibration_reissue`` (wheel scale;
        heading drift in rad per 10 m) since they were issued: the factors added while it
        was converging, along a corridor matching cannot measure, would otherwise keep its
        early error for good."""
        c, step = self.calibration, self.cfg.calibration_reissue
        if step <= 0.0:
            return
        moved = max(abs(c.scale - self._issued[0]), 10.0 * abs(c.heading_per_m - self._issued[1]))
        if moved < step:
            return
        for k, d_raw in self._odometry_steps.items():
            d = c.correct(d_raw)
            self.graph.replace(("odometry", k), k - 1, k, d, self.odometry_covariance(d))
        self._issued = (c.scale, c.heading_per_m)
        self.counts[Count.ODOMETRY_REISSUES] += 1

    def _match_keyframe(self, k: int, kf: Keyframe, guess: np.ndarray, turn: float
                        ) -> MatchResult | None:
        """The keyframe matched against the local map of its predecessors (``turn``: the
        odometry's rotation since the last keyframe, rad); None (counted) when either has
        too few points."""
        with self.timer.stage(Stage.KEYFRAME_MATCHING):
            local = self.local_map(k - 1)
            if local is not None and len(kf.points) >= MIN_MATCH_POINTS:
                return self._match(kf.points, local, guess, self.cfg.icp_max_distance,
                                   Count.KEYFRAME_SEARCHES, self.counts,
                                   self.cfg.information_radius, turn)
        self.counts[Count.TOO_FEW_POINTS] += 1
        return None
