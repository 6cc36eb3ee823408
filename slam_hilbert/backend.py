"""``MappingBackend``: one call per scan; joins the pose graph, the scan store and the map.

Poses: ``"slam"`` (keyframes optimised in a GTSAM iSAM2 graph of odometry, scan-match and
loop factors) or ``"given"`` (the log's own poses). Scans are stored in the sensor frame
with their keyframe id, so every stored scan can be re-projected at any time with the
current pose and marginal covariance (``keyframe_poses`` / ``keyframe_covariances``).
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from .config import RunConfig
from .errors import ConfigError, SlamHilbertError
from .geometry import between, compose, transform_points
from .hilbert_map import HilbertMap
from .io.mcap_log import ScanRecord
from .scan import BeamSamples, SamplingConfig, sample_beams
from .slam.loop_closure import (
    LoopClosure,
    candidates,
    consistent_with_prior,
    relative_covariance,
    verify,
)
from .slam.pose_graph import PoseGraph
from .slam.scan_matching import MatchResult, PointMap, correlative_match, icp
from .uncertainty import sample_covariances

log = logging.getLogger(__name__)


@dataclass
class Keyframe:
    """A stored scan: sensor-frame data plus the odometry pose it was taken at."""

    stamp: float
    odom_pose: np.ndarray
    mount: np.ndarray
    points: np.ndarray  # returns in the base_link frame (N, 2)
    samples: BeamSamples  # training samples in the laser frame
    record: ScanRecord


@dataclass
class StepResult:
    keyframe: int | None
    closures: list[LoopClosure] = field(default_factory=list)


def _good_fit(res, s) -> bool:
    """An ICP result that needs no second opinion from the correlative search."""
    return bool(res.converged and res.inlier_fraction >= s.front_min_inliers
                and res.rms <= s.front_max_rms)


class MappingBackend:
    """The stepper: ``step(record)`` per scan, in stamp order."""

    def __init__(self, cfg: RunConfig, hmap: HilbertMap) -> None:
        if cfg.poses not in ("slam", "given"):
            raise ConfigError(f"poses must be 'slam' or 'given', not {cfg.poses!r}")
        if cfg.slam.final_map not in ("rebuild", "online"):
            raise ConfigError("slam.final_map must be 'rebuild' or 'online'")
        if cfg.map.adapt not in ("passes", "none"):
            raise ConfigError("map.adapt must be 'passes' or 'none'")
        if not cfg.map.adapt_max_sigma > 0:
            raise ConfigError("map.adapt_max_sigma must be > 0 (metres)")
        self.cfg = cfg
        self.hmap = hmap
        m = cfg.map
        self.sampling = SamplingConfig(m.free_per_metre, m.hit_margin, m.no_return_length)
        self.rng = np.random.default_rng(m.seed)
        self.graph = PoseGraph(robust=cfg.slam.robust) if cfg.poses == "slam" else None
        self.keyframes: list[Keyframe] = []
        self._given: list[np.ndarray] = []
        self.scan_track: list[tuple[float, int, np.ndarray]] = []  # stamp, keyframe, delta
        self.closures: list[LoopClosure] = []
        self.counts: Counter = Counter()
        self.timing: Counter = Counter()
        self._cooldown = 0
        self._local: tuple[tuple[int, int], PointMap | None] | None = None
        self._trained_at: list[np.ndarray] = []  # pose each keyframe last trained the map at

    # ---- poses -----------------------------------------------------------------------
    def keyframe_poses(self) -> np.ndarray:
        """Current map-frame poses of all keyframes ``(K, 3)`` (base_link)."""
        if self.graph is None:
            return np.asarray(self._given).reshape(-1, 3)
        return self.graph.poses()

    def keyframe_covariances(self) -> np.ndarray:
        """Marginal covariances ``(K, 3, 3)``, body frame (zeros with given poses)."""
        if self.graph is None:
            return np.zeros((len(self.keyframes), 3, 3))
        return self.graph.marginals()

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Every scan's pose: its keyframe's current pose ⊕ the odometry since it."""
        if not self.scan_track:
            return np.empty(0), np.empty((0, 3))
        kp = self.keyframe_poses()
        t = np.array([s[0] for s in self.scan_track])
        k = np.array([s[1] for s in self.scan_track])
        d = np.array([s[2] for s in self.scan_track])
        return t, compose(kp[k], d)

    # ---- stepping ----------------------------------------------------------------------
    def _is_keyframe(self, rec: ScanRecord) -> bool:
        if not self.keyframes:
            return True
        last = self.keyframes[-1]
        d = between(last.odom_pose, rec.odom_pose)
        kc = self.cfg.keyframes
        return bool(np.hypot(d[0], d[1]) >= kc.distance or abs(d[2]) >= kc.rotation
                    or rec.scan.stamp - last.stamp >= kc.interval)

    def step(self, rec: ScanRecord) -> StepResult:
        """Add one scan (stamp order). Returns the keyframe id it became, and closures."""
        if not self._is_keyframe(rec):
            last = len(self.keyframes) - 1
            delta = between(self.keyframes[last].odom_pose, rec.odom_pose)
            if self.graph is not None and self.cfg.slam.track_scans:
                delta = self._track(rec, last, delta)
            self.scan_track.append((rec.scan.stamp, last, delta))
            return StepResult(None)
        k = len(self.keyframes)
        pts = transform_points(rec.mount, rec.scan.endpoints())
        samples = sample_beams(rec.scan, self.sampling, self.rng)
        kf = Keyframe(rec.scan.stamp, rec.odom_pose.copy(), rec.mount, pts, samples, rec)
        self.keyframes.append(kf)
        self.scan_track.append((rec.scan.stamp, k, np.zeros(3)))
        closures: list[LoopClosure] = []
        if self.graph is None:
            self._given.append(rec.odom_pose.copy())
        else:
            t0 = time.perf_counter()
            matching = self._matching_time()
            self._add_to_graph(k, kf)
            closures = self._search_loops(k) if len(pts) else []
            # graph work alone: matching and verification are timed as their own stages
            self.timing["graph"] += time.perf_counter() - t0 - (self._matching_time()
                                                                 - matching)
        self._train(k)
        if closures and self.cfg.map.adapt == "passes":
            self.adapt(self.cfg.map.adapt_passes)
        return StepResult(k, closures)

    def _local_map(self, last: int) -> PointMap | None:
        """The returns of keyframes ``last - local_window + 1 … last`` at their current
        poses (None below 30 points), cached until the graph changes: the scans tracked
        after keyframe k and keyframe k + 1 itself are matched against the same map."""
        key = (last, self.graph.revision)
        if self._local is None or self._local[0] != key:
            ids = range(max(0, last - self.cfg.slam.local_window + 1), last + 1)
            pts = self._points_in_map(ids, self.graph.poses())
            self._local = (key, PointMap(pts) if len(pts) >= 30 else None)
        return self._local[1]

    def _matching_time(self) -> float:
        return self.timing["keyframe matching"] + self.timing["loop verification"]

    def _track(self, rec: ScanRecord, k: int, delta: np.ndarray) -> np.ndarray:
        """Pose of a scan between keyframes relative to keyframe ``k``: matched against the
        local map (the same ICP + search as keyframes) when the match converges on more
        than ``match_min_inliers`` of the scan, else the odometry increment ``delta``."""
        t0 = time.perf_counter()
        target = self._local_map(k)
        pts = transform_points(rec.mount, rec.scan.endpoints())
        if target is not None and len(pts) >= 30:
            kp = self.graph.pose(k)
            res = self._match(pts, target, compose(kp, delta), 0.3, "tracking searches")
            if res.converged and res.inlier_fraction > self.cfg.slam.match_min_inliers:
                delta = between(kp, res.pose)
                self.counts["tracked scans"] += 1
        self.timing["tracking"] += time.perf_counter() - t0
        return delta

    def _match(self, points: np.ndarray, target: PointMap, guess: np.ndarray,
               max_distance: float, counter: str) -> MatchResult:
        """ICP from the odometry guess; when the fit is poor (odometry priors can be
        degrees off in fast turns, or slip), a coarse correlative search then ICP again,
        keeping whichever fit explains more of the scan."""
        s = self.cfg.slam
        res = icp(points, target, guess, max_distance=max_distance)
        if s.front_search_xy > 0 and not _good_fit(res, s):
            start, _ = correlative_match(points, target.points, guess, s.front_search_xy,
                                         s.front_search_theta, coarse=0.05, fine=None)
            alt = icp(points, target, start, max_distance=max_distance)
            self.counts[counter] += 1
            if alt.converged and (alt.inlier_fraction, -alt.rms) > (res.inlier_fraction,
                                                                    -res.rms):
                res = alt
        return res

    def _odometry_cov(self, d: np.ndarray) -> np.ndarray:
        s = self.cfg.slam
        sxy = max(s.odom_trans_noise * np.hypot(d[0], d[1]), s.odom_min_sigma_xy)
        sth = max(s.odom_rot_noise * abs(d[2]) + 0.02 * np.hypot(d[0], d[1]),
                  s.odom_min_sigma_theta)
        return np.diag([sxy**2, sxy**2, sth**2])

    def _add_to_graph(self, k: int, kf: Keyframe) -> None:
        g = self.graph
        s = self.cfg.slam
        if k == 0:
            g.add_keyframe(0, kf.odom_pose, np.diag([1e-6, 1e-6, 1e-8]))
            g.update()
            return
        prev = self.keyframes[k - 1]
        d_odo = between(prev.odom_pose, kf.odom_pose)
        guess = compose(g.pose(k - 1), d_odo)
        g.add_keyframe(k, guess)
        odo_cov = self._odometry_cov(d_odo)
        t0 = time.perf_counter()
        local = self._local_map(k - 1)
        if local is not None and len(kf.points) >= 30:
            res = self._match(kf.points, local, guess, s.icp_max_distance,
                              "front-end searches")
            self.timing["keyframe matching"] += time.perf_counter() - t0
            if res.converged and res.inlier_fraction > s.match_min_inliers:
                # a degenerate match still fixes the directions it constrains; its
                # covariance hands the others (along a corridor) to odometry
                meas = between(g.pose(k - 1), res.pose)
                g.add_between(k - 1, k, meas, res.covariance * s.match_cov_scale)
                self.counts["degenerate scan matches" if res.degenerate else "scan matches"] += 1
                if s.odometry_factor_with_match:
                    g.add_between(k - 1, k, d_odo, odo_cov)
            else:
                self.counts["failed matches (odometry only)"] += 1
                g.add_between(k - 1, k, d_odo, odo_cov)
        else:
            self.counts["too few points to match"] += 1
            g.add_between(k - 1, k, d_odo, odo_cov)
        g.update()

    def _points_in_map(self, ids, poses: np.ndarray) -> np.ndarray:
        parts = [transform_points(poses[i], self.keyframes[i].points) for i in ids
                 if len(self.keyframes[i].points)]
        return np.vstack(parts) if parts else np.zeros((0, 2))

    def _search_loops(self, k: int) -> list[LoopClosure]:
        s = self.cfg.slam
        if self._cooldown > 0:
            self._cooldown -= 1
            return []
        g = self.graph
        poses = g.poses()
        cov_k = g.marginal(k)
        out = []
        for j in candidates(k, poses, cov_k, s):
            t0 = time.perf_counter()
            ids = range(max(0, j - s.loop_submap_half), min(k - s.loop_min_separation + 1,
                                                            j + s.loop_submap_half + 1))
            sub = self._points_in_map(ids, poses)
            cov_rel = relative_covariance(cov_k, g.marginal(int(j)))
            res, score = verify(self.keyframes[k].points, sub, poses[k], cov_rel, s)
            self.timing["loop verification"] += time.perf_counter() - t0
            self.counts["loop candidates"] += 1
            if res is None:
                continue
            if not consistent_with_prior(poses[k], res.pose, cov_rel, s):
                self.counts["closures rejected: inconsistent with the graph"] += 1
                continue
            before = poses[k].copy()
            rel = between(poses[j], res.pose)
            g.add_between(int(j), k, rel, res.covariance * s.match_cov_scale, robust=True)
            try:
                g.update(extra_iterations=s.extra_iterations)
            except SlamHilbertError as exc:
                log.warning("keyframe %d: %s", k, exc)
                self.counts["failed optimisations"] += 1
                continue
            lc = LoopClosure(int(j), k, res.pose, rel, res, score,
                             float(np.hypot(*(g.pose(k)[:2] - before[:2]))))
            out.append(lc)
            self.closures.append(lc)
            self._cooldown = s.loop_cooldown
            log.info("loop closure %d -> %d, correction %.3f m", j, k, lc.correction)
            break
        return out

    # ---- mapping -------------------------------------------------------------------------
    def _world_samples(self, k: int, pose: np.ndarray) -> np.ndarray:
        kf = self.keyframes[k]
        return transform_points(compose(pose, kf.mount), kf.samples.points)

    def _train(self, k: int) -> None:
        kf = self.keyframes[k]
        pose = self.keyframe_poses()[k].copy()
        self._trained_at.append(pose)
        if not len(kf.samples):
            return
        t0 = time.perf_counter()
        self.hmap.partial_fit(self._world_samples(k, pose), kf.samples.labels)
        self.timing["mapping"] += time.perf_counter() - t0

    def adapt(self, passes: int = 1, min_shift: float | None = None,
              distribution: bool | None = None) -> int:
        """Re-present stored keyframes whose pose moved by more than ``min_shift`` since
        they last trained the map, at their current poses, as Gaussian inputs (pose
        marginal + sensor noise) when ``distribution``, for ``passes`` SGD passes (warm
        start; the touched weights' learning-rate clocks are re-warmed). Returns the number
        of keyframes re-presented."""
        m = self.cfg.map
        min_shift = m.adapt_min_shift if min_shift is None else min_shift
        distribution = m.adapt_distribution if distribution is None else distribution
        if not self.keyframes or not self.hmap.is_fitted:
            return 0
        t0 = time.perf_counter()
        poses = self.keyframe_poses()
        old = np.asarray(self._trained_at)
        d = between(old, poses[: len(old)])
        moved = np.flatnonzero((np.hypot(d[:, 0], d[:, 1]) > min_shift)
                               | (np.abs(d[:, 2]) > min_shift))
        moved = [k for k in moved if len(self.keyframes[k].samples)]
        if not moved:
            return 0
        covs_pose = (self.keyframe_covariances()[moved] if distribution and self.graph
                     is not None else np.zeros((len(moved), 3, 3)))
        X, C, y = [], [], []
        for k, pc in zip(moved, covs_pose, strict=True):
            kf = self.keyframes[k]
            means, covs = sample_covariances(poses[k], pc, kf.mount, kf.samples, m.range_sigma)
            X.append(means)
            C.append(covs)
            y.append(kf.samples.labels)
            self._trained_at[k] = poses[k].copy()
        X, C, y = np.vstack(X), np.concatenate(C), np.concatenate(y)
        if distribution:
            C = self._cap_spread(C, m.adapt_max_sigma)
        phi = self.hmap.featurize(X, C if distribution else None)
        self.hmap.rewarm(phi, m.adapt_rewarm_clock)
        self.hmap.partial_fit_features(phi, y, np.ones(len(y)), passes=passes)
        self.counts["adapted keyframes"] += len(moved)
        self.timing["adaptation"] += time.perf_counter() - t0
        return len(moved)

    def _cap_spread(self, covs: np.ndarray, max_sigma: float) -> np.ndarray:
        """Scale covariances whose largest standard deviation exceeds ``max_sigma`` m down
        to it (shape kept): far from the graph's anchor absolute marginals reach metres,
        which would smear a scan over the whole map and make every feature row dense."""
        sig = np.sqrt(np.clip(np.linalg.eigvalsh(covs)[:, -1], 0.0, None))
        wide = sig > max_sigma
        if wide.any():
            covs = covs.copy()
            covs[wide] *= ((max_sigma / sig[wide]) ** 2)[:, None, None]
            self.counts["adaptation inputs narrowed to adapt_max_sigma"] += int(wide.sum())
        return covs

    def finish(self) -> None:
        """End of log: with ``final_map = "rebuild"`` (SLAM), retrain the map in one pass
        over all keyframes at their final poses."""
        if self.graph is None or self.cfg.slam.final_map != "rebuild" or not self.keyframes:
            return
        self.rebuild()

    def rebuild(self) -> None:
        """Retrain the map from scratch: one pass over all keyframes at their current poses
        (the baseline that loop-closure adaptation is measured against)."""
        t0 = time.perf_counter()
        self.hmap.reset()
        poses = self.keyframe_poses()
        for k, kf in enumerate(self.keyframes):
            self._trained_at[k] = poses[k].copy()
            if len(kf.samples):
                self.hmap.partial_fit(self._world_samples(k, poses[k]), kf.samples.labels)
        self.timing["mapping"] += time.perf_counter() - t0
