"""3D SLAM, one cloud at a time: the lidar front end, keyframes on a Pose3 graph, loop
closures; the map frame is the odometry frame of the first cloud (the first keyframe is
anchored at its odometry pose, as in 2D).

``step`` returns the new keyframe's index when the cloud became one (the caller maps it),
else None; ``closed`` says whether that step closed a loop (the keyframes moved).
Between keyframes a cloud's pose is its keyframe's estimate composed with the front-end
motion since, so every cloud follows a correction.
"""

from __future__ import annotations

import logging
from collections import Counter

import numpy as np

from ..config import Lidar3DConfig
from ..geometry.se3 import invert, rotation_log
from ..sensors.cloud import CloudRecord
from .icp3d import first_per_voxel
from .lidar_odometry import FrontEndCloud, LidarOdometry, LidarOdometryConfig
from .loop_closure3d import (
    LoopClosure3DConfig,
    LoopResult,
    body_covariance,
    candidates,
    submap,
    verify,
)
from .pose_graph3d import PoseGraph3D

log = logging.getLogger(__name__)

LOOP_ITERATIONS = 3  # iSAM2 updates after a closure (its correction settles)
CHI2_6_999 = 22.46  # χ² of 6 degrees of freedom at 99.9 %
ODOM_WINDOW = 50  # keyframes whose odometry disagreement sets its spread
ODOM_MIN_KEYFRAMES = 10  # before this many, the odometry is not trusted at all
ODOM_FLOOR = np.array([1e-4, 1e-4, 1e-4, 5e-4, 5e-4, 5e-4])  # rad, m
ODOM_ADVANTAGE = 4.0  # variance ratio to the front end's below which an axis is used
UNINFORMATIVE = 1e6  # variance of an axis the odometry factor leaves to the others


class SlamSystem3D:
    """Keyframes every ``kf_distance`` m or ``kf_rotation`` rad of front-end motion."""

    def __init__(self, frontend: LidarOdometryConfig | None = None,
                 loops: LoopClosure3DConfig | None = None, kf_distance: float = 1.0,
                 kf_rotation: float = 0.35, trans_sigma_per_m: float = 0.005,
                 rot_sigma_per_m: float = 0.0005, loop_every: int = 2,
                 odometry_factors: bool = False) -> None:
        self.frontend = LidarOdometry(frontend)
        self.loops = loops or LoopClosure3DConfig()
        self.kf_distance, self.kf_rotation = kf_distance, kf_rotation
        self.trans_sigma_per_m, self.rot_sigma_per_m = trans_sigma_per_m, rot_sigma_per_m
        self.loop_every = loop_every
        self.odometry_factors = odometry_factors
        self.graph = PoseGraph3D()
        self.kf_front: list[np.ndarray] = []  # front-end pose of each keyframe
        self.kf_odom: list[np.ndarray | None] = []  # the log's odometry at each keyframe
        self._odom_disagreement: list[np.ndarray] = []
        self._odom_pending: list[tuple[int, int, np.ndarray]] = []
        self.kf_clouds: list[np.ndarray] = []  # base-frame points for loop closure
        self.travelled: list[float] = []
        self.stamps: list[float] = []
        self.cloud_kf: list[int] = []  # per cloud: its keyframe
        self.cloud_front: list[np.ndarray] = []
        self.closures: list[LoopResult] = []
        self.counts: Counter = Counter()
        self.closed = False
        self._anchor: np.ndarray | None = None  # odometry pose of the first cloud
        self._front0 = np.eye(4)  # the front end's pose of the first cloud

    @classmethod
    def from_config(cls, cfg: Lidar3DConfig) -> SlamSystem3D:
        fe = LidarOdometryConfig(voxel=cfg.voxel, max_range=cfg.map_radius,
                                 min_range=cfg.min_range, max_per_voxel=cfg.max_per_voxel,
                                 initial_threshold=cfg.initial_threshold,
                                 max_threshold=cfg.max_threshold,
                                 prior_rot_sigma=cfg.odom_prior_rot,
                                 prior_trans_sigma=cfg.odom_prior_trans)
        loops = LoopClosure3DConfig(min_travel=cfg.loop_min_travel, radius=cfg.loop_radius,
                                    min_inliers=cfg.loop_min_inliers,
                                    max_rms=cfg.loop_max_rms, voxel=cfg.voxel)
        return cls(fe, loops, cfg.keyframe_distance, cfg.keyframe_rotation,
                   odometry_factors=cfg.odometry_factors)

    def step(self, rec: CloudRecord, prepared: FrontEndCloud | None = None) -> int | None:
        """One cloud (``prepared``: its ``frontend.prepare`` form, when made already)."""
        self.closed = False
        front = self.frontend.step(rec.points, rec.mount, rec.odom_pose, prepared)
        if self._anchor is None:
            self._anchor = rec.odom_pose.copy() if rec.odom_pose is not None else np.eye(4)
            self._front0 = front.copy()
        made = None
        if self._is_keyframe(front):
            made = self._add_keyframe(rec, front)
        self.stamps.append(rec.stamp)
        self.cloud_kf.append(len(self.kf_front) - 1)
        self.cloud_front.append(front)
        return made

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

    def _add_keyframe(self, rec: CloudRecord, front: np.ndarray) -> int:
        self.kf_clouds.append(first_per_voxel(self.frontend.last_cloud, self.loops.voxel))
        if not self.kf_front:
            self.graph.add_first(self._in_map(front))
            self.travelled.append(0.0)
        else:
            rel = invert(self.kf_front[-1]) @ front
            dist = float(np.linalg.norm(rel[:3, 3]))
            self.travelled.append(self.travelled[-1] + dist)
            st = 0.001 + self.trans_sigma_per_m * dist
            sr = 0.0002 + self.rot_sigma_per_m * dist
            cov = np.diag([sr**2] * 3 + [st**2] * 3)
            guess = self.graph.pose(len(self.graph) - 1) @ rel
            self.graph.add_keyframe(guess, rel, cov)
            self._add_odometry_factor(rec.odom_pose, rel, cov)
        self.kf_front.append(front)
        self.kf_odom.append(rec.odom_pose)
        self.graph.update()
        k = len(self.kf_front) - 1
        if k % self.loop_every == 0:
            self._close_loops(k)
        return k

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

    def _close_loops(self, j: int) -> None:
        poses = self.graph.poses()
        cov = self.graph.marginal(j)
        sigma_xy = float(np.sqrt(max(cov[3, 3], cov[4, 4])))
        sigma_yaw = float(np.sqrt(cov[2, 2]))
        for i in candidates(poses[:, :3, 3], np.asarray(self.travelled), j, sigma_xy,
                            self.loops):
            self.counts["loop_candidates"] += 1
            guess = invert(poses[i]) @ poses[j]
            reg = verify(self.kf_clouds[j], submap(self.kf_clouds, poses, i, self.loops),
                         guess, sigma_xy, sigma_yaw, self.loops)
            if reg is None:
                self.counts["loop_rejected"] += 1
                continue
            loop = LoopResult(i, j, reg.pose, body_covariance(reg), reg)
            if not self._consistent(loop, guess):
                self.counts["loop_inconsistent"] += 1
                continue
            self.graph.add_loop(i, j, loop.relative, loop.covariance)
            self.graph.update(LOOP_ITERATIONS)
            self.closures.append(loop)
            self.closed = True
            log.debug("loop %d -> %d: %d%% inliers, rms %.3f m", i, j,
                      round(100 * reg.inliers), reg.rms)
            return  # one closure per keyframe; the estimate has moved

    def _consistent(self, loop: LoopResult, estimate: np.ndarray) -> bool:
        """χ² test (6 dof, 99.9 %) of the closure against the estimate T_i_j under the
        graph's joint marginal and the registration's own covariance."""
        cov = self.graph.relative_covariance(loop.i, loop.j) + loop.covariance
        d = invert(estimate) @ loop.relative
        r = np.concatenate([rotation_log(d[:3, :3]), d[:3, 3]])
        return float(r @ np.linalg.solve(cov, r)) <= CHI2_6_999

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
