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
from ..errors import InputError
from ..geometry.se2 import between, compose, transform_points
from ..maps.hilbert_map import HilbertMap
from ..maps.mapping import MapUpdater
from ..sensors.keyframes import Keyframe, points_in_map
from ..sensors.scan import BeamSamples, ScanRecord
from ..telemetry import Stage, StageTimer
from .frontend import ANCHOR_COVARIANCE, FrontEnd
from .loop_closure import LoopCloser, LoopClosure
from .placement import Placement
from .pose_graph import PoseGraph
from .prior import PriorSession

MAX_QUEUED_TRACKS = 64  # tracked scans waiting for the tracking thread at most
NO_SAMPLES = BeamSamples(np.zeros(0), np.zeros(0), np.zeros(0, bool), np.zeros(0, np.int32))


@dataclass
class StepResult:
    keyframe: int | None  # the keyframe id the scan became, None if it was tracked
    closures: list[LoopClosure] = field(default_factory=list)


class SlamSystem:
    """The stepper: ``step(record)`` per scan in stamp order, ``finish()`` at the end."""

    def __init__(self, cfg: RunConfig, hmap: HilbertMap, timer: StageTimer | None = None,
                 prior: PriorSession | None = None, localize: bool = False) -> None:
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
        self.session_start = 0  # keyframes before it come from the prior session
        self.localize = localize  # the prior's keyframes pinned, its map not trained
        self._placement: Placement | None = None
        if prior is not None:
            self._start_from(prior)

    def _start_from(self, prior: PriorSession) -> None:
        """Start from the prior session: its keyframes, and the map it made (``hmap``).
        Continued, its graph and scan track go on and the map keeps training; localized
        (``localize``), its keyframes are pinned where they are and only this log's scans
        are tracked, closing loops against them like SLAM (slam_toolbox's localization
        mode). Either way this log's first keyframe is placed by the global search."""
        if self.graph is None:
            raise InputError("--prior tracks or continues with SLAM; it cannot map with "
                             "--poses given")
        saved = prior.saved
        for rec in saved.records:
            self.keyframes.append(self._keyframe(
                rec, transform_points(rec.mount, rec.scan.endpoints())))
        if self.localize:
            self.graph.pin(prior.poses, ANCHOR_COVARIANCE)
        else:
            self.graph.seed(prior.factors, prior.poses, ANCHOR_COVARIANCE)
            self.mapper.adopt(prior.poses)
            self.scan_track = [(float(t), int(k), np.asarray(d, float)) for t, k, d in zip(
                saved.track_stamps, saved.track_keyframes, saved.track_deltas, strict=True)]
        self.session_start = self.frontend.session_start = prior.size
        self._placement = Placement(points_in_map(self.keyframes, range(prior.size),
                                                  prior.poses),
                                    self.cfg.localization, self.counts, self.timer)

    def _keyframe(self, rec: ScanRecord, points: np.ndarray) -> Keyframe:
        """A keyframe of ``rec`` with its returns (base frame) and training samples (none
        when localizing: the map is not trained)."""
        samples = NO_SAMPLES if self.localize else self.mapper.samples(rec.scan)
        return Keyframe(rec.scan.stamp, rec.odom_pose.copy(), rec.mount, points, samples, rec)

    def _train(self, k: int, closed: bool = False) -> None:
        """Keyframe ``k`` into the map (and adaptation after a closure), unless localizing."""
        if self.localize:
            return
        self.mapper.train(k)
        if closed:
            self.mapper.on_closure()

    @property
    def hmap(self) -> HilbertMap:
        return self.mapper.hmap

    @hmap.setter
    def hmap(self, value: HilbertMap) -> None:
        self.mapper.hmap = value

    @property
    def closures_to_prior(self) -> int:
        """This log's closures that reach a keyframe of the prior session."""
        return sum(c.j < self.session_start for c in self.closures)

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
        t, k, d = self.scan_track_arrays()
        if not len(t):
            return t, np.empty((0, 3))
        return t, compose(self.keyframe_poses()[k], d)

    def scan_track_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every scan's stamp ``(S,)``, keyframe ``(S,)`` and increment from it ``(S, 3)``
        (the session file's scan track)."""
        self._collect_tracks(0)
        rows = self.scan_track
        return (np.array([r[0] for r in rows], float), np.array([r[1] for r in rows], int),
                np.array([r[2] for r in rows], float).reshape(-1, 3))

    # ---- stepping ----------------------------------------------------------------------
    def step(self, rec: ScanRecord) -> StepResult:
        """Add one scan (stamp order): tracked against the latest keyframe, or a new
        keyframe that joins the graph, may close a loop and trains the map. After a prior
        session, scans are dropped (counted) until one is placed in its map."""
        if self._placement is not None:
            return self._first_of_session(rec)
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
        self.keyframes.append(self._keyframe(rec, pts))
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
        if closures:
            self.frontend.loop_closed()
        self._train(k, closed=bool(closures))
        return StepResult(k, closures)

    def _first_of_session(self, rec: ScanRecord) -> StepResult:
        """This log's first keyframe, once the global search places it in the prior's
        map: joined to the nearest prior keyframe by the placement's match."""
        pts = transform_points(rec.mount, rec.scan.endpoints())
        res = self._placement.place_next(pts, rec.odom_pose)
        if res is None:
            return StepResult(None)
        self._placement = None
        k = len(self.keyframes)
        self.keyframes.append(self._keyframe(rec, pts))
        poses = self.graph.poses()
        j = int(np.argmin(np.hypot(*(poses[:, :2] - res.pose[:2]).T)))
        with self.timer.stage(Stage.GRAPH):
            self.graph.add_keyframe(k, res.pose)
            self.graph.add_match(j, k, between(poses[j], res.pose), res.covariance)
            self.graph.update()
        self.scan_track.append((rec.scan.stamp, k, np.zeros(3)))
        self._train(k)
        return StepResult(k)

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
        """End of log: the exact final estimate, then ``MapUpdater.finish``, then ``close``;
        a ``PlacementError`` when the log found no place in its prior."""
        if self._placement is not None:
            raise self._placement.refusal()
        if self.graph is not None:
            self.graph.refresh()
        if not self.localize:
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
