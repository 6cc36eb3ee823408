"""Scores of a 3D run against a simulated log's truth: the trajectory (aligned and
in the map frame), false closures, and the map's AUC against the true world."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..evaluation.metrics import aligned_position_rms, roc_auc
from ..geometry.se3 import apply, invert, transform_error
from ..io.cloud_log import (
    BASE_FRAME,
    VOXEL_WORLD_ATTACHMENT,
    WORLD3D_ATTACHMENT,
    CloudLogIndex,
    ground_truth_transform,
)
from ..io.tum import write_tum3d
from ..sensors.cloud import CloudRecord, CloudSamplingConfig, ray_samples, sweep_undone
from ..sim.voxel_world import VoxelWorld
from ..sim.world3d import World3D
from ..slam.system3d import SlamSystem3D

log = logging.getLogger(__name__)

TEST_RAYS_PER_CLOUD = 2000  # rays of a test cloud (every fifth) the truth AUC samples
TEST_EVERY = 5  # clouds between test clouds, doubled whenever MAX_TEST_CLOUDS are held
MAX_TEST_CLOUDS = 400  # (2,000 clouds of a 10 Hz lidar; ~0.2 GB of tests at 64 × 1,024)


def truth_metrics(index: CloudLogIndex, times: list[float], base_poses: list[np.ndarray],
                  out_dir: Path, slam: SlamSystem3D | None, tests: WorldTests,
                  occupancy: Callable[[np.ndarray], np.ndarray]
                  ) -> dict[str, Any]:
    """Scores against the simulator's truth: ATE after the best rigid alignment (as
    ``evo_ape --align``; ``ground_truth.tum`` is written beside the trajectory), and
    the AUC against the world on test points along the true rays of every fifth
    cloud (occupied within 0.1 m of a surface, free beyond 0.25 m), carried into the
    map frame by the first cloud's true and estimated poses (the map frame is the
    odometry frame of the first cloud, or that cloud's own without odometry)."""
    if not len(index.ground_truth_times):
        return {}
    times = np.asarray(times)
    truth = [(i, g) for i, t in enumerate(times)
             if (g := ground_truth_transform(index, float(t))) is not None]
    if not truth:
        return {}
    write_tum3d(out_dir / "ground_truth.tum", times[[i for i, _ in truth]],
                np.array([g for _, g in truth]))
    est = np.array([base_poses[i][:3, 3] for i, _ in truth])
    ref = np.array([g[:3, 3] for _, g in truth])
    first, g0 = truth[0]
    world_from_map = g0 @ invert(base_poses[first])
    out: dict[str, Any] = {
        "ate_rms_m": aligned_position_rms(est, ref),
        "ate_unaligned_m": float(np.sqrt(np.mean(np.sum(
            (apply(world_from_map, est) - ref) ** 2, axis=1))))}
    if slam is not None:
        out["false_closures"] = false_closures_3d(slam, index)
    y, scores = tests.scored(occupancy, invert(world_from_map))
    if len(y) and y.min() < y.max():
        out.update(auc=roc_auc(y, scores), auc_test_points=len(y))
    return out


def false_closures_3d(slam: SlamSystem3D, index: CloudLogIndex, max_error_m: float = 0.3,
                      max_error_rad: float = np.radians(3.0)) -> int:
    """Closures whose relative pose is off the true one by more than the bounds."""
    stamps = slam.keyframe_stamps()
    bad = 0
    for c in slam.closures:
        gi = ground_truth_transform(index, float(stamps[c.i]))
        gj = ground_truth_transform(index, float(stamps[c.j]))
        if gi is None or gj is None:
            continue
        dt, dr = transform_error(invert(gi) @ gj, c.relative)
        bad += int(dt > max_error_m or dr > max_error_rad)
    return bad


class WorldTests:
    """Test points along the rays of a simulated log's clouds, cast from the true sensor
    pose (ground truth ∘ the sensor's mounting; a sweep undone by the true motion over
    it, so the test does not depend on the run's own deskew) and labelled by the world's signed
    distance (occupied within ``occupied_within`` of a surface, free beyond
    ``free_beyond``), gathered cloud by cloud as the log is read, so that the end of a
    run only has the map to query. Without a world (or with a malformed one, warned
    about) nothing is gathered."""

    def __init__(self, world: World3D | VoxelWorld | None, index: CloudLogIndex,
                 sampling: CloudSamplingConfig, seed: int = 0, occupied_within: float = 0.1,
                 free_beyond: float = 0.25) -> None:
        self.world, self.index = world, index
        self.within, self.beyond = occupied_within, free_beyond
        self.rng = np.random.default_rng(seed)
        self.rays = CloudSamplingConfig(2.0, 0.0, sampling.no_return_length,
                                        sampling.max_range, sampling.min_range)
        self._P: list[np.ndarray] = []
        self._y: list[np.ndarray] = []
        self._offered, self._every = 0, TEST_EVERY

    @classmethod
    def of_log(cls, index: CloudLogIndex, sampling: CloudSamplingConfig, log_path: Path
               ) -> WorldTests:
        """The tests of the world attached to the log (solids, or a ``VoxelWorld``), if
        any."""
        solids = index.attachments.get(WORLD3D_ATTACHMENT)
        voxels = index.attachments.get(VOXEL_WORLD_ATTACHMENT)
        world = None
        if len(index.ground_truth_times):
            try:
                if solids is not None:
                    world = World3D.from_json(solids.decode())
                elif voxels is not None:
                    world = VoxelWorld.from_bytes(voxels)
            except (InputError, KeyError, TypeError, ValueError, UnicodeDecodeError) as exc:
                log.warning("%s: the world attachment is malformed (%s)", log_path, exc)
        return cls(world, index, sampling)

    def offer(self, rec: CloudRecord) -> None:
        """The next cloud of the log: tested when it is one of every ``TEST_EVERY``; once
        ``MAX_TEST_CLOUDS`` are held, every second one held is dropped and the spacing
        doubles, so a log of hours is tested evenly in bounded memory."""
        self._offered += 1
        if (self._offered - 1) % self._every:
            return
        self.add(rec)
        if len(self._P) > MAX_TEST_CLOUDS:
            self._P, self._y = self._P[::2], self._y[::2]
            self._every *= 2

    def add(self, rec: CloudRecord) -> None:
        """The test points of one cloud's rays (``TEST_RAYS_PER_CLOUD`` of them)."""
        if self.world is None:
            return
        gt = ground_truth_transform(self.index, rec.stamp)
        mount = self.index.tree.lookup(BASE_FRAME, rec.frame_id, rec.stamp)
        if gt is None or mount is None:
            return
        step = -(-len(rec.points) // TEST_RAYS_PER_CLOUD)
        pts = rec.points[::step]
        if rec.point_times is not None and len(pts):  # a sweep: each ray where it was cast
            times = rec.point_times[::step]
            end = ground_truth_transform(self.index, rec.stamp + float(times.max()))
            if end is not None and times.max() > 0:  # the sensor's true motion over it
                pts = sweep_undone(pts, times, invert(gt @ mount) @ end @ mount,
                                   float(times.max()))
        X, _y, _ = ray_samples(pts, gt @ mount, self.rays, self.rng)
        d = self.world.signed_distance(X)
        keep = (d <= self.within) | (d > self.beyond)
        self._P.append(X[keep].astype(np.float32))  # a long log's tests, at a third
        self._y.append(d[keep] <= self.within)  # of float64's memory

    def scored(self, occupancy: Callable[[np.ndarray], np.ndarray], map_from_world: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """The labels ``(M,)`` and the map's occupancy at each test point, carried into
        the map's frame by ``map_from_world`` (4×4), a cloud's points at a time."""
        moved = np.abs(map_from_world - np.eye(4)).max() > 1e-9  # frames that differ
        scores = [occupancy(apply(map_from_world, P) if moved else P.astype(np.float64))
                  for P in self._P]
        if not scores:
            return np.zeros(0), np.zeros(0)
        return np.concatenate(self._y).astype(float), np.concatenate(scores)

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """All test points ``(M, 3)`` (world frame) and their labels ``(M,)``."""
        if not self._P:
            return np.zeros((0, 3)), np.zeros(0)
        return np.vstack(self._P).astype(np.float64), np.concatenate(self._y).astype(float)


def world_test_points(world: World3D | VoxelWorld, clouds: list[CloudRecord], index: CloudLogIndex,
                      sampling: CloudSamplingConfig, seed: int = 0
                      ) -> tuple[np.ndarray, np.ndarray]:
    """``WorldTests`` of ``clouds``: points and labels."""
    tests = WorldTests(world, index, sampling, seed)
    for rec in clouds:
        tests.add(rec)
    return tests.points()
