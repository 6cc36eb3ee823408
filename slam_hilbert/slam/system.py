"""``SlamSystem``: one call per scan; composes the front end, the pose graph, the loop
closer and the map updater.

Poses: ``"slam"`` (keyframes optimised in a GTSAM iSAM2 graph of odometry, scan-match and
loop factors) or ``"given"`` (the log's own poses). Keyframes are stored in the sensor
frame, so every stored scan can be re-projected at any time with the current pose and
marginal covariance (``keyframe_poses`` / ``keyframe_covariances``).
"""

from __future__ import annotations

from collections import Counter, deque
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from ..config import RunConfig
from ..geometry.se2 import compose, transform_points
from ..maps.hilbert_map import HilbertMap
from ..maps.mapping import MapUpdater
from ..sensors.keyframes import Keyframe
from ..sensors.scan import ScanRecord
from ..telemetry import Stage, StageTimer
from .frontend import FrontEnd
from .loop_closure import LoopCloser, LoopClosure
from .pose_graph import PoseGraph

MAX_QUEUED_TRACKS = 64  # tracked scans waiting for the tracking thread at most


@dataclass
class StepResult:
    keyframe: int | None  # the keyframe id the scan became, None if it was tracked
    closures: list[LoopClosure] = field(default_factory=list)


class SlamSystem:
    """The stepper: ``step(record)`` per scan in stamp order, ``finish()`` at the end."""

    def __init__(self, cfg: RunConfig, hmap: HilbertMap, timer: StageTimer | None = None
                 ) -> None:
        cfg.validate()
        self.cfg = cfg
        self.timer = timer or StageTimer()
        self.counts: Counter = Counter()
        self.keyframes: list[Keyframe] = []
        self.scan_track: list[tuple[float, int, np.ndarray]] = []  # stamp, keyframe, delta
        self._tracking: deque[int] = deque()  # scan_track rows whose delta is a future
        self._given: list[np.ndarray] = []
        slam = cfg.poses == "slam"
        self.graph = PoseGraph.from_config(cfg.graph) if slam else None
        self.frontend = FrontEnd(cfg.frontend, cfg.keyframes, self.graph, self.keyframes,
                                 self.counts, self.timer)
        self.loop_closer = (LoopCloser(cfg.loop_closure, self.graph, self.keyframes,
                                       self.counts, self.timer) if slam else None)
        self.mapper = MapUpdater(hmap, cfg.sampling, cfg.adaptation, cfg.map.seed,
                                 self.keyframes, self.keyframe_poses,
                                 self.keyframe_covariances if slam else None, self.counts,
                                 self.timer, background=cfg.map.background)

    @property
    def hmap(self) -> HilbertMap:
        return self.mapper.hmap

    @hmap.setter
    def hmap(self, value: HilbertMap) -> None:
        self.mapper.hmap = value

    @property
    def closures(self) -> list[LoopClosure]:
        return self.loop_closer.closures if self.loop_closer else []

    # ---- poses -----------------------------------------------------------------------
    def keyframe_poses(self) -> np.ndarray:
        """Current map-frame poses of all keyframes ``(K, 3)`` (base_link)."""
        if self.graph is None:
            return np.asarray(self._given).reshape(-1, 3)
        return self.graph.poses()

    def keyframe_covariances(self, keys: np.ndarray | None = None) -> np.ndarray:
        """Marginal covariances ``(K, 3, 3)`` of keyframes ``keys`` (default all), body
        frame (zeros with given poses)."""
        if self.graph is None:
            return np.zeros((len(self.keyframes) if keys is None else len(keys), 3, 3))
        return self.graph.marginals(keys)

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Every scan's pose: its keyframe's current pose ⊕ the tracked (or odometry)
        increment since it."""
        self._collect_tracks(0)
        if not self.scan_track:
            return np.empty(0), np.empty((0, 3))
        kp = self.keyframe_poses()
        t = np.array([s[0] for s in self.scan_track])
        k = np.array([s[1] for s in self.scan_track])
        d = np.array([s[2] for s in self.scan_track])
        return t, compose(kp[k], d)

    # ---- stepping ----------------------------------------------------------------------
    def step(self, rec: ScanRecord) -> StepResult:
        """Add one scan (stamp order): tracked against the latest keyframe, or a new
        keyframe that joins the graph, may close a loop and trains the map."""
        if not self.frontend.is_keyframe(rec):
            last = len(self.keyframes) - 1
            delta = self.frontend.odometry_increment(self.keyframes[last].odom_pose,
                                                     rec.odom_pose)
            if self.graph is not None and self.cfg.frontend.track_scans:
                delta = self.frontend.track(rec, last, delta)
                if isinstance(delta, Future):
                    self._tracking.append(len(self.scan_track))
            self.scan_track.append((rec.scan.stamp, last, delta))
            self._collect_tracks(MAX_QUEUED_TRACKS)
            return StepResult(None)
        k = len(self.keyframes)
        pts = transform_points(rec.mount, rec.scan.endpoints())
        kf = Keyframe(rec.scan.stamp, rec.odom_pose.copy(), rec.mount, pts,
                      self.mapper.samples(rec.scan), rec)
        self.keyframes.append(kf)
        closures: list[LoopClosure] = []
        if self.graph is None:
            self._given.append(rec.odom_pose.copy())
        else:
            try:
                with self.timer.stage(Stage.GRAPH):
                    self.frontend.add_keyframe(k)
            except BaseException:  # not in the graph: not a keyframe (state stays whole)
                self.keyframes.pop()
                raise
            closures = self._search_loops(k)
        self.scan_track.append((rec.scan.stamp, k, np.zeros(3)))
        self.mapper.train(k)
        if closures:
            self.frontend.loop_closed()
            self.mapper.on_closure()
        return StepResult(k, closures)

    def _search_loops(self, k: int) -> list[LoopClosure]:
        with self.timer.stage(Stage.GRAPH):
            return self.loop_closer.search(k)

    def _collect_tracks(self, keep: int) -> None:
        """Store the finished background matches in order, waiting for the oldest while
        more than ``keep`` are queued (each holds its local map); raises their error."""
        while self._tracking and (len(self._tracking) > keep
                                  or self.scan_track[self._tracking[0]][2].done()):
            row = self._tracking.popleft()
            stamp, k, future = self.scan_track[row]
            with self.timer.stage(Stage.TRACKING):
                delta, counts = future.result()
            self.counts.update(counts)
            self.scan_track[row] = (stamp, k, delta)

    def finish(self) -> None:
        """End of log: the exact final estimate, then ``MapUpdater.finish``, then ``close``."""
        if self.graph is not None:
            self.graph.refresh()
        self.mapper.finish(slam=self.graph is not None)
        self.close()

    def close(self) -> None:
        """Wait for the tracking and map threads and stop them; raises the first error
        either met (the system's state stays readable)."""
        try:
            self._collect_tracks(0)
        finally:
            self.frontend.close()
            self.mapper.close()
