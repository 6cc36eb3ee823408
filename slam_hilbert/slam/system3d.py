"""``SlamSystem3D``: one call per cloud; composes the lidar front end, the Pose3 graph, the
loop closer and the map updater (the 3D ``SlamSystem``). The map frame is the odometry
frame of the first cloud (the first keyframe is anchored at its odometry pose, as in 2D).

Keyframes are made every ``keyframe_distance`` m or ``keyframe_rotation`` rad of
front-end motion; each trains the map at its estimate (on the map thread with
``[map] background``), and a closure re-presents the keyframes it moved. Between
keyframes a cloud's pose is its keyframe's estimate composed with the front-end motion
since, so every cloud follows a correction.

The parts side by side (2D → 3D): ``frontend.FrontEnd`` → ``lidar_odometry.LidarOdometry``
(on ``icp3d``), ``pose_graph.PoseGraph`` → ``pose_graph3d.PoseGraph3D``,
``loop_closure.LoopCloser`` → ``loop_closure3d.LoopCloser3D``, ``maps.mapping.MapUpdater``
→ ``maps.cloud_mapping.CloudMapUpdater``.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from ..config import RunConfig
from ..geometry.se3 import apply, invert, rotation_log
from ..maps.cloud_mapping import CloudMapUpdater
from ..maps.hilbert_map import HilbertMap
from ..sensors.cloud import CloudRecord
from ..telemetry import Stage, StageTimer
from .icp3d import first_per_voxel
from .lidar_odometry import FrontEndCloud, LidarOdometry, LidarOdometryConfig
from .loop_closure3d import LoopCloser3D, LoopClosure3DConfig, LoopResult
from .pose_graph3d import PoseGraph3D

ODOM_WINDOW = 50  # keyframes whose odometry disagreement sets its spread
ODOM_MIN_KEYFRAMES = 10  # before this many, the odometry is not trusted at all
ODOM_FLOOR = np.array([1e-4, 1e-4, 1e-4, 5e-4, 5e-4, 5e-4])  # rad, m
ODOM_ADVANTAGE = 4.0  # variance ratio to the front end's below which an axis is used
UNINFORMATIVE = 1e6  # variance of an axis the odometry factor leaves to the others
TRANS_SIGMA_PER_M = 0.005  # front-end factor's spread per metre between keyframes
ROT_SIGMA_PER_M = 0.0005  # rad per metre


@dataclass
class CloudStep:
    """What one cloud did: the keyframe it became (None: only tracked), the closure it
    made, and (a keyframe) its map samples in the map frame at its estimate then."""

    keyframe: int | None = None
    closures: list[LoopResult] = field(default_factory=list)
    X: np.ndarray | None = None  # (M, 3) samples, map frame
    y: np.ndarray | None = None  # (M,) labels (1 occupied, 0 free)


class SlamSystem3D:
    """The stepper: ``step(record, points)`` per cloud in stamp order; ``close`` at the
    end (and ``rebuild_map`` for ``final_map = "rebuild"``)."""

    def __init__(self, cfg: RunConfig, timer: StageTimer | None = None) -> None:
        lc = cfg.lidar
        self.cfg = cfg
        self.timer = timer or StageTimer()
        self.frontend = LidarOdometry(LidarOdometryConfig(
            voxel=lc.voxel, max_range=lc.map_radius, min_range=lc.min_range,
            max_per_voxel=lc.max_per_voxel, initial_threshold=lc.initial_threshold,
            max_threshold=lc.max_threshold, prior_rot_sigma=lc.odom_prior_rot,
            prior_trans_sigma=lc.odom_prior_trans, point_weight=lc.point_to_point))
        self.kf_distance, self.kf_rotation = lc.keyframe_distance, lc.keyframe_rotation
        self.odometry_factors = lc.odometry_factors
        self.graph = PoseGraph3D()
        self.counts: Counter = Counter()
        self.kf_front: list[np.ndarray] = []  # front-end pose of each keyframe
        self.kf_odom: list[np.ndarray | None] = []  # the log's odometry at each keyframe
        self._odom_disagreement: list[np.ndarray] = []
        self._odom_pending: list[tuple[int, int, np.ndarray]] = []
        self.kf_clouds: list[np.ndarray] = []  # base-frame points for loop closure
        self.travelled: list[float] = []
        self.loop_closer = LoopCloser3D(
            LoopClosure3DConfig(min_travel=lc.loop_min_travel, radius=lc.loop_radius,
                                min_inliers=lc.loop_min_inliers, max_rms=lc.loop_max_rms,
                                voxel=lc.voxel),
            self.graph, self.kf_clouds, self.travelled, self.counts)
        self.mapper = CloudMapUpdater(cfg, self.timer)
        self.stamps: list[float] = []
        self.cloud_kf: list[int] = []  # per cloud: its keyframe
        self.cloud_front: list[np.ndarray] = []
        self._anchor: np.ndarray | None = None  # odometry pose of the first cloud
        self._front0 = np.eye(4)  # the front end's pose of the first cloud

    @property
    def closures(self) -> list[LoopResult]:
        return self.loop_closer.closures

    @property
    def hmap(self) -> HilbertMap:
        """The map, once the map thread's queued work has run."""
        return self.mapper.hmap

    def step(self, rec: CloudRecord, points: np.ndarray | None = None,
             prepared: FrontEndCloud | None = None) -> CloudStep:
        """One cloud in stamp order: tracked by the front end (``prepared``: its
        ``frontend.prepare`` form, when made already); a keyframe also joins the graph,
        may close a loop, and trains the map with the rays to ``points`` (sensor frame;
        default all of the cloud's, fewer within a sample budget)."""
        with self.timer.stage(Stage.TRACKING):
            front = self.frontend.step(rec.points, rec.mount, rec.odom_pose, prepared)
            if self._anchor is None:
                self._anchor = (rec.odom_pose.copy() if rec.odom_pose is not None
                                else np.eye(4))
                self._front0 = front.copy()
            made = self._is_keyframe(front)
            if made:
                closures = self._add_keyframe(rec, front)
            self.stamps.append(rec.stamp)
            self.cloud_kf.append(len(self.kf_front) - 1)
            self.cloud_front.append(front)
        if not made:
            return CloudStep()
        k = len(self.kf_front) - 1
        X_base, y = self.mapper.ray_samples(rec.points if points is None else points,
                                            rec.mount)
        pose = self.graph.pose(k)
        self.mapper.train(X_base, y, pose)
        if closures:
            poses = self.graph.poses()  # a new array: the estimate moves on
            marginals = ([self.graph.marginal(i) for i in range(len(poses))]
                         if self.mapper.gaussian else None)  # iSAM2 is not shared
            self.mapper.on_closure(poses, marginals.__getitem__ if marginals else None)
        return CloudStep(k, closures, apply(pose, X_base), y)

    def motion(self) -> tuple[np.ndarray, float] | None:
        """base_link's last motion between clouds (4×4, in its own frame) and the seconds
        it took: the constant-velocity guess of the motion during the next sweep."""
        if len(self.cloud_front) < 2 or not self.stamps[-1] > self.stamps[-2]:
            return None
        return (invert(self.cloud_front[-2]) @ self.cloud_front[-1],
                self.stamps[-1] - self.stamps[-2])

    def _is_keyframe(self, front: np.ndarray) -> bool:
        if not self.kf_front:
            return True
        d = invert(self.kf_front[-1]) @ front
        return bool(np.linalg.norm(d[:3, 3]) >= self.kf_distance
                    or np.linalg.norm(rotation_log(d[:3, :3])) >= self.kf_rotation)

    def _in_map(self, front: np.ndarray) -> np.ndarray:
        """A front-end pose in the map frame, before any correction."""
        return self._anchor @ invert(self._front0) @ front

    def _add_keyframe(self, rec: CloudRecord, front: np.ndarray) -> list[LoopResult]:
        """A keyframe at front-end pose ``front``: its factors, then a loop search."""
        self.kf_clouds.append(first_per_voxel(self.frontend.last_cloud,
                                              self.loop_closer.cfg.voxel))
        if not self.kf_front:
            self.graph.add_first(self._in_map(front))
            self.travelled.append(0.0)
        else:
            rel = invert(self.kf_front[-1]) @ front
            dist = float(np.linalg.norm(rel[:3, 3]))
            self.travelled.append(self.travelled[-1] + dist)
            st = 0.001 + TRANS_SIGMA_PER_M * dist
            sr = 0.0002 + ROT_SIGMA_PER_M * dist
            cov = np.diag([sr**2] * 3 + [st**2] * 3)
            guess = self.graph.pose(len(self.graph) - 1) @ rel
            self.graph.add_keyframe(guess, rel, cov)
            self._add_odometry_factor(rec.odom_pose, rel, cov)
        self.kf_front.append(front)
        self.kf_odom.append(rec.odom_pose)
        self.graph.update()
        return self.loop_closer.search(len(self.kf_front) - 1)

    def _add_odometry_factor(self, odom: np.ndarray | None, front_rel: np.ndarray,
                             front_cov: np.ndarray) -> None:
        """The log's odometry between the last two keyframes as a second factor, with a
        per-axis spread learnt from its disagreement with the front end (a robust RMS of
        the last ``ODOM_WINDOW`` keyframes): wheels on a floor know height, roll and pitch
        far better than any scan matcher, and know nothing useful once they slip."""
        prev = self.kf_odom[-1]
        if odom is None or prev is None or not self.odometry_factors:
            return
        odom_rel = invert(prev) @ odom
        d = invert(odom_rel) @ front_rel
        self._odom_disagreement.append(np.concatenate([rotation_log(d[:3, :3]), d[:3, 3]]))
        k = len(self.graph) - 1
        self._odom_pending.append((k - 1, k, odom_rel))
        recent = np.asarray(self._odom_disagreement[-ODOM_WINDOW:])
        if len(recent) < ODOM_MIN_KEYFRAMES:
            return  # held until the spread is known, then added for these keyframes too
        # median of squares / 0.455 (χ²₁'s median): a variance that slips do not inflate
        var = np.median(recent**2, axis=0) / 0.455 + ODOM_FLOOR**2
        # odometry drifts by biases (a wheel radius, a heading), which a variance does not
        # describe: it is only used on the axes where it is far better than the front end
        useful = var < np.diag(front_cov) / ODOM_ADVANTAGE
        var[~useful] = UNINFORMATIVE
        for i, j, rel in self._odom_pending:
            if useful.any():
                self.graph.add_between(i, j, rel, np.diag(var))
                self.counts["odometry_factors"] += 1
        self._odom_pending.clear()

    def rebuild_map(self) -> None:
        """The map learnt anew from every keyframe at the final estimate."""
        with self.timer.stage(Stage.MAPPING):
            self.mapper.rebuild(self.keyframe_poses())

    def close(self) -> None:
        """Wait for the map thread's queued work and stop it; raises its first error."""
        self.mapper.close()

    # ---- poses ---------------------------------------------------------------------------
    def keyframe_poses(self) -> np.ndarray:
        """Keyframe base_link poses ``(K, 4, 4)`` in the map frame (current estimate)."""
        return self.graph.poses()

    def keyframe_stamps(self) -> np.ndarray:
        """The stamp of each keyframe's own cloud."""
        first = np.flatnonzero(np.diff(np.concatenate([[-1], self.cloud_kf])) > 0)
        return np.asarray(self.stamps)[first]

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Every cloud's stamp and base_link pose: its keyframe's estimate and the
        front-end motion since that keyframe."""
        kf = self.graph.poses()
        poses = [kf[k] @ invert(self.kf_front[k]) @ f
                 for k, f in zip(self.cloud_kf, self.cloud_front, strict=True)]
        return np.asarray(self.stamps), np.asarray(poses).reshape(-1, 4, 4)
