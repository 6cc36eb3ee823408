"""3D loop closure: candidates gated by the graph's Pose3 marginals, verified by
registration over a search that covers the gate.

A keyframe is a candidate for the newest one when it is at least ``min_travel`` metres
of path back and its position, by the current estimate, lies within ``radius`` plus
three standard deviations of the newest keyframe's marginal position. Verification
registers the newest keyframe's cloud against the candidate's submap (its neighbours'
clouds placed by the estimate) from a grid of initial guesses spanning the gate in x, y
and heading, keeps the best by inlier share, refines it with a tight threshold and
accepts it only when most of the cloud lies on the submap (``min_inliers``) at a small
``max_rms``: a wrong place that happens to look alike rarely fits everywhere at once.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass

import numpy as np

from ..geometry.se3 import adjoint, apply, invert, rotation_exp, rotation_log
from .icp3d import Registration, VoxelHashMap, register
from .pose_graph3d import PoseGraph3D

log = logging.getLogger(__name__)

LOOP_ITERATIONS = 3  # iSAM2 updates after a closure (its correction settles)
CHI2_6_999 = 22.46  # χ² of 6 degrees of freedom at 99.9 %


@dataclass
class LoopClosure3DConfig:
    """Candidate gate and verification (metres, radians)."""

    min_travel: float = 15.0
    radius: float = 2.0
    submap_keyframes: int = 5  # on each side of the candidate
    grid_step: float = 1.0  # m between initial guesses across the gate
    max_grid: int = 2  # at most this many steps each way
    heading_step: float = np.radians(10.0)
    coarse_threshold: float = 1.0
    fine_threshold: float = 0.3
    min_inliers: float = 0.7
    max_rms: float = 0.06
    voxel: float = 0.3
    every: int = 2  # keyframes searched: every this many


@dataclass
class LoopResult:
    """A verified closure: keyframes ``i`` (old) and ``j`` (new), T_i_j and its 6×6
    covariance in the body frame of ``j`` (GTSAM's convention), the registration."""

    i: int
    j: int
    relative: np.ndarray
    covariance: np.ndarray
    registration: Registration


def candidates(positions: np.ndarray, travelled: np.ndarray, j: int, sigma_xy: float,
               cfg: LoopClosure3DConfig, limit: int = 3) -> list[int]:
    """Keyframes within the gate of keyframe ``j``, nearest first (at most ``limit``)."""
    old = np.flatnonzero(travelled[j] - travelled[:j] >= cfg.min_travel)
    if not len(old):
        return []
    d = np.linalg.norm(positions[old, :2] - positions[j, :2], axis=1)
    gate = cfg.radius + 3.0 * sigma_xy
    near = old[d <= gate]
    return [int(k) for k in near[np.argsort(d[d <= gate])][:limit]]


def submap(clouds: list[np.ndarray], poses: np.ndarray, i: int, cfg: LoopClosure3DConfig
           ) -> VoxelHashMap:
    """The clouds of keyframes around ``i`` in the frame of ``i`` (by the estimate)."""
    vm = VoxelHashMap(cfg.voxel, max_distance=np.inf)
    lo, hi = max(0, i - cfg.submap_keyframes), min(len(clouds), i + cfg.submap_keyframes + 1)
    to_i = invert(poses[i])
    pts = np.vstack([apply(to_i @ poses[k], clouds[k]) for k in range(lo, hi)])
    vm.add(pts, np.zeros(3))
    return vm


def verify(source: np.ndarray, target: VoxelHashMap, guess: np.ndarray, sigma_xy: float,
           sigma_yaw: float, cfg: LoopClosure3DConfig) -> Registration | None:
    """Register ``source`` onto ``target`` from guesses covering the gate around ``guess``
    (T_i_j by the estimate); the refined best fit, or None when it does not verify."""
    reach = min(cfg.max_grid, int(np.ceil(3.0 * sigma_xy / cfg.grid_step)))
    turns = min(3, int(np.ceil(3.0 * sigma_yaw / cfg.heading_step)))
    best: Registration | None = None
    coarse = source[:: max(1, len(source) // 1500)]
    for dx in range(-reach, reach + 1):
        for dy in range(-reach, reach + 1):
            for dh in range(-turns, turns + 1):
                start = guess.copy()
                start[:3, :3] = rotation_exp([0, 0, dh * cfg.heading_step]) @ guess[:3, :3]
                start[:2, 3] += np.array([dx, dy]) * cfg.grid_step
                r = register(coarse, target, start, cfg.coarse_threshold, (np.inf, np.inf),
                             max_iterations=15)
                if best is None or r.inliers > best.inliers:
                    best = r
    if best is None:
        return None
    fine = register(source, target, best.pose, cfg.fine_threshold, (np.inf, np.inf))
    if fine.inliers < cfg.min_inliers or fine.rms > cfg.max_rms:
        return None
    return fine


def body_covariance(reg: Registration) -> np.ndarray:
    """The registration's covariance (left, in the target's frame) in the body frame of
    its result, as a ``BetweenFactorPose3`` wants it."""
    A = adjoint(invert(reg.pose))
    return A @ reg.covariance() @ A.T


class LoopCloser3D:
    """Searches every ``cfg.every``-th new keyframe for a closure with an earlier one and
    adds the first verified, consistent one to the graph (the 3D ``LoopCloser``).

    ``clouds`` are the keyframes' base-frame points (voxel-thinned), ``travelled`` the
    path length at each keyframe: both lists grow with the system's keyframes."""

    def __init__(self, cfg: LoopClosure3DConfig, graph: PoseGraph3D,
                 clouds: list[np.ndarray], travelled: list[float], counts: Counter) -> None:
        self.cfg = cfg
        self.graph = graph
        self.clouds = clouds
        self.travelled = travelled
        self.counts = counts
        self.closures: list[LoopResult] = []

    def search(self, j: int) -> list[LoopResult]:
        """The closure found for keyframe ``j`` (at most one; already optimised)."""
        if j % self.cfg.every:
            return []
        poses = self.graph.poses()
        cov = self.graph.marginal(j)
        sigma_xy = float(np.sqrt(max(cov[3, 3], cov[4, 4])))
        sigma_yaw = float(np.sqrt(cov[2, 2]))
        for i in candidates(poses[:, :3, 3], np.asarray(self.travelled), j, sigma_xy,
                            self.cfg):
            self.counts["loop_candidates"] += 1
            guess = invert(poses[i]) @ poses[j]
            reg = verify(self.clouds[j], submap(self.clouds, poses, i, self.cfg), guess,
                         sigma_xy, sigma_yaw, self.cfg)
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
            log.debug("loop %d -> %d: %d%% inliers, rms %.3f m", i, j,
                      round(100 * reg.inliers), reg.rms)
            return [loop]  # one closure per keyframe; the estimate has moved
        return []

    def _consistent(self, loop: LoopResult, estimate: np.ndarray) -> bool:
        """χ² test (6 dof, 99.9 %) of the closure against the estimate T_i_j under the
        graph's joint marginal and the registration's own covariance."""
        cov = self.graph.relative_covariance(loop.i, loop.j) + loop.covariance
        d = invert(estimate) @ loop.relative
        r = np.concatenate([rotation_log(d[:3, :3]), d[:3, 3]])
        return float(r @ np.linalg.solve(cov, r)) <= CHI2_6_999
