"""Replay of a 3D log (PointCloud2 + TF / odometry) into a 3D Hilbert map with the log's
own poses: the run folder, stages, signals and failure handling of ``ReplayPipeline``,
with 3D stages and outputs.

Writes ``map.npz`` (with 3D bounds), ``trajectory.tum`` (base_link, full 3D),
``map.png`` (slices at a few heights and a 3D overview), ``map.mcap`` (occupied cells as
``foxglove.PointCloud`` with the probability as a field on ``/map``, the trajectory on
``/trajectory``), ``metrics.json`` (AUC against the true world for simulated logs) and
``config.toml``.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import replace
from typing import Any

import numpy as np

from ..errors import InputError, LogFormatError, SlamHilbertError
from ..geometry.se3 import invert
from ..io.cloud_log import (
    BASE_FRAME,
    CloudLogIndex,
    index_cloud_log,
    read_clouds,
)
from ..io.mcap_records import message_count
from ..io.prefetch import prefetched
from ..io.tum import write_tum3d
from ..io.window import clip_records
from ..maps.cloud_mapping import sampling_of
from ..maps.map_thread import MapThread
from ..maps.mapping import make_map
from ..sensors.cloud import CloudRecord, CloudSamplingConfig, ray_samples, sweep_undone
from ..slam.lidar_odometry import DOUBT_BELOW, MIN_CLOUD_POINTS, FrontEndCloud
from ..slam.system3d import SlamSystem3D
from ..telemetry import Skip, Stage
from ..viz.foxglove import FoxgloveWriter
from ..viz.render3d import occupied_voxels, save_slices_png, slice_heights, voxel_resolution
from .cloud_truth import WorldTests, truth_metrics
from .replay import ReplayPipeline

log = logging.getLogger(__name__)

TRAIN_BATCH = 1 << 16  # samples per partial_fit: clouds are gathered up to this many
FAILED_SHARE = 0.1  # clouds whose registration failed, as a share, before a warning


def budget_index(points: np.ndarray, sampling: CloudSamplingConfig,
                 rng: np.random.Generator) -> np.ndarray | None:
    """Which points ``(N, 3)`` of a cloud (sensor frame) to keep, in order, when their rays
    would give more than ``sampling.budget`` samples (a hit and ``free_per_metre`` free
    samples per metre of each ray): a random subset, so that a dense cloud costs the map
    a bounded time and memory; None when all fit."""
    reach = np.minimum(np.sqrt(np.einsum("ij,ij->i", points, points)), sampling.max_range)
    expected = len(points) + sampling.free_per_metre * float(reach.sum())
    if expected <= sampling.budget:
        return None
    keep = max(1, int(len(points) * sampling.budget / expected))
    return np.sort(rng.choice(len(points), keep, replace=False))


def thin_points(points: np.ndarray, sampling: CloudSamplingConfig,
                rng: np.random.Generator) -> np.ndarray:
    """The points of a cloud within its sample budget (``budget_index``)."""
    keep = budget_index(points, sampling, rng)
    return points if keep is None else points[keep]


class CloudReplayPipeline(ReplayPipeline):
    """A 3D log mapped with its own poses (``--poses given``); see the module docstring."""

    index: CloudLogIndex | None

    def index_log(self) -> None:
        inp = self.cfg.input
        self.index = index_cloud_log(self.log_path, inp.scan_topic, inp.odom_topic,
                                     self.stats)
        self.expect(message_count(self.log_path, self.index.cloud_topic))

    def estimate_odometry_offset(self) -> None:
        pass  # clouds are placed by the transform tree at their own stamps

    def replay_scans(self) -> None:
        self.hmap = make_map(self.cfg)
        self.rng = np.random.default_rng(self.cfg.map.seed)
        self.sampling = sampling_of(self.cfg)
        self.times: list[float] = []
        self.base_poses: list[np.ndarray] = []
        self.hit_z: list[np.ndarray] = []
        self.tests = WorldTests.of_log(self.index, self.sampling, self.log_path)
        self.fit_X: list[np.ndarray] = []
        self.fit_y: list[np.ndarray] = []
        self.point_counts: Counter = Counter()
        self._tree_deskews = self._slam_deskews = 0  # counted by each thread apart
        self.n_samples = 0
        self.slam = (SlamSystem3D(self.cfg, self.timer) if self.cfg.poses == "slam"
                     else None)
        self.system = self.slam  # what ``run_replay``'s on_finish gets in 3D
        # the log's poses: the pipeline trains the map itself (SLAM's system does so)
        self._map = MapThread(self.timer, self.cfg.map.background)
        self._train_rng = np.random.default_rng([self.cfg.map.seed, 1])
        pending: list[tuple[np.ndarray, np.ndarray]] = []
        n_pending = 0
        try:
            clouds = read_clouds(self.log_path, self.index, self.stats,
                                 self.cfg.input.reorder_window, self.cfg.input.max_points)
            records = clip_records(repeats_dropped(clouds, self.stats), self.window(),
                                   self.stats)
            # read, decoded, windowed, thinned and (mostly) deskewed on a thread of their
            # own while SLAM registers the cloud before
            for i, (rec, keep, cloud) in enumerate(prefetched(self._ready(records))):
                if cloud is None and self.slam is not None:  # its sweep waited for SLAM
                    motion = self.slam.motion()
                    if motion is not None:
                        rec = self._deskewed(rec, motion)
                        self._slam_deskews += 1
                points = rec.points if keep is None else rec.points[keep]
                if len(points) < len(rec.points):
                    self.stats.skipped[Skip.THINNED_POINTS] += len(rec.points) - len(points)
                if self.slam is not None:
                    self._slam_step(rec, points, cloud)
                else:
                    X, y, counts = ray_samples(points, rec.sensor_pose, self.sampling,
                                               self.rng)
                    self.point_counts.update(counts)
                    self.times.append(rec.stamp)
                    self.base_poses.append(rec.base_pose)
                    self._keep_fit_sample(X, y, i)
                    pending.append((X, y))
                    n_pending += len(y)
                    if n_pending >= TRAIN_BATCH:
                        self._queue_training(pending)
                        n_pending = 0
                if self.progress:
                    self.progress(i + 1, self.expected_scans)
                if self.stopped_by:
                    break
            self._queue_training(pending)
        except SlamHilbertError as exc:
            log.error("replay stopped early: %s; writing what was computed", exc)
            self.stats.skipped[Skip.STOPPED_EARLY] += 1
        except Exception as exc:  # unexpected: kept for after the outputs are written
            self.failure = exc
            self.stats.skipped[Skip.STOPPED_EARLY] += 1
        try:  # what was mapped is kept, stopped early or not
            if self.slam is not None:
                self._slam_finish(rebuild=self.failure is None and not self.stopped_by)
            else:
                with self.step("training the map on the last clouds"):
                    self._map.close()
        except Exception as exc:
            self.failure = self.failure or exc
            self.stats.skipped[Skip.STOPPED_EARLY] += 1
        if self.point_counts["too_close"]:
            self.stats.skipped[Skip.CLOSE_POINTS] += self.point_counts["too_close"]
        if self.failure is None and not self.stopped_by and self.n_samples == 0:
            self.failure = self._nothing_to_map()

    def _ready(self, records):
        """(record, the indices its map samples keep or None for all, its front-end form
        or None) of each record, in order, for the reader's thread: the budget drawn
        from a generator of its own (the main thread's draws stay as they were), the
        sweep undone by the transform tree's motion (``[lidar] deskew``, clouds with
        point times), the cloud prepared for the front end. A sweep whose motion only
        SLAM knows (no odometry) is left as it is, with no front-end form, for the main
        thread to deskew by SLAM's last motion when its turn comes."""
        thin_rng = np.random.default_rng([self.cfg.map.seed, 2])
        for rec in records:
            keep = budget_index(rec.points, self.sampling, thin_rng)
            self.tests.offer(rec)  # test rays of the true world, as the log has it
            skewed = self._skewed(rec)
            motion = self._tree_motion(rec) if skewed else None
            if motion is not None:
                rec = self._deskewed(rec, motion)
                self._tree_deskews += 1
            elif skewed and self.slam is not None:
                yield rec, keep, None
                continue
            yield rec, keep, (self.slam.frontend.prepare(rec.points, rec.mount)
                              if self.slam is not None else None)

    def _skewed(self, rec: CloudRecord) -> bool:
        """Whether ``rec``'s sweep is to be undone: point times and ``[lidar] deskew``."""
        return self.cfg.lidar.deskew and rec.point_times is not None and len(rec.points) > 0

    @staticmethod
    def _deskewed(rec: CloudRecord, motion: tuple[np.ndarray, float]) -> CloudRecord:
        """``rec`` (a sweep) undone, the sensor taken to move at a constant velocity
        through it: ``motion`` is base_link's (4×4, its own frame) over the seconds
        given."""
        step, dt = motion
        return replace(rec, points=sweep_undone(rec.points, rec.point_times,
                                                invert(rec.mount) @ step @ rec.mount, dt))

    def _tree_motion(self, rec: CloudRecord) -> tuple[np.ndarray, float] | None:
        """base_link's motion over ``rec``'s sweep from the transform tree: in the
        odometry's frame for SLAM, the fixed frame for given poses; None where the tree
        does not cover the sweep."""
        tree = self.index.tree
        sweep = float(rec.point_times.max())
        try:
            frame = (tree.parent(BASE_FRAME) if self.slam is not None
                     else tree.root(BASE_FRAME))
        except LogFormatError:  # a cycle: the tree cannot say
            return None
        if sweep <= 0 or frame is None or frame == BASE_FRAME:
            return None
        a = tree.lookup(frame, BASE_FRAME, rec.stamp)
        b = tree.lookup(frame, BASE_FRAME, rec.stamp + sweep)
        return (invert(a) @ b, sweep) if a is not None and b is not None else None

    def _keep_fit_sample(self, X: np.ndarray, y: np.ndarray, i: int) -> None:
        """Heights of returns for the picture's slices; a thin sample for check_fit."""
        self.hit_z.append(X[y == 1, 2][::10])
        if i % 5 == 0:
            self.fit_X.append(X[::50])
            self.fit_y.append(y[::50])

    def _slam_step(self, rec: CloudRecord, points: np.ndarray,
                   cloud: FrontEndCloud | None = None) -> None:
        """One cloud through 3D SLAM (which trains the map with a keyframe's rays to
        ``points``); a keyframe's samples are kept for the pictures and ``check_fit``."""
        made = self.slam.step(rec, points, cloud)
        if made.keyframe is not None:
            self._keep_fit_sample(made.X, made.y, made.keyframe)

    def _slam_finish(self, rebuild: bool) -> None:
        """The trajectory at the final estimate; the map rebuilt there when asked."""
        self.times, poses = (list(v) for v in self.slam.trajectory())
        self.base_poses = poses
        mapper = self.slam.mapper
        self.point_counts.update(mapper.point_counts)
        with self.step("finishing the map thread's queued work"):
            self.slam.close()
        self.hmap = self.slam.hmap  # the online map, kept should the rebuild fail
        if rebuild and self.cfg.adaptation.final_map == "rebuild" and mapper.samples:
            with self.step(f"rebuilding the map at the final poses of "
                           f"{len(mapper.samples)} keyframes"):
                self.slam.rebuild_map()
        self.hmap = self.slam.hmap
        self.n_samples = mapper.n_samples

    def _nothing_to_map(self) -> InputError:
        """The error for a log none of whose clouds gave a training sample."""
        counts = ", ".join(f"{n} {why}" for why, n in sorted(self.stats.skipped.items()))
        what = "cloud" if self.stats.scans == 0 else "point (every point was dropped)"
        return InputError(f"{self.log_path}: no usable {what} in {self.stats.scans} clouds "
                          f"placed (skipped: {counts or 'none'})")

    def _queue_training(self, pending: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """The clouds gathered so far (``--poses given``) to the map: their samples
        shuffled together and trained in chunks of at most ``TRAIN_BATCH`` (a large
        cloud's 250 k samples in one call leave the compiled feature search's bounded
        path), on the map thread when ``[map] background``."""
        if not pending:
            return
        X = np.vstack([p[0] for p in pending])
        y = np.concatenate([p[1] for p in pending])
        pending.clear()
        order = self._train_rng.permutation(len(y))
        self.n_samples += len(y)
        self._map.run(Stage.MAPPING, len(y), self._train, X[order], y[order])

    def _train(self, X: np.ndarray, y: np.ndarray) -> None:
        for s in range(0, len(y), TRAIN_BATCH):
            self.hmap.partial_fit(X[s : s + TRAIN_BATCH], y[s : s + TRAIN_BATCH])

    # ---- outputs -------------------------------------------------------------------------
    def bounds(self, margin: float = 0.5) -> tuple[float, ...]:
        """(xmin, xmax, ymin, ymax, zmin, zmax): the occupied lattice nodes' extent (the
        returns' reach), with ``margin``."""
        f = self.hmap.features
        pos = f.center_positions(np.flatnonzero(self.hmap.coef_ > 0)) if hasattr(
            f, "center_positions") else np.zeros((0, 3))
        traj = np.array([T[:3, 3] for T in self.base_poses]).reshape(-1, 3)
        allp = np.vstack([pos, traj]) if len(pos) else traj
        lo, hi = allp.min(0) - margin, allp.max(0) + margin
        return tuple(float(v) for pair in zip(lo, hi, strict=True) for v in pair)

    def write_outputs(self) -> None:
        cfg = self.cfg
        self.metrics = self._metrics()
        self._front_end_warning()
        if self.index is not None and self.index.warnings:
            self.metrics.setdefault("warnings", []).extend(self.index.warnings)
        if not self.times:
            return
        times = np.asarray(self.times)
        poses = np.asarray(self.base_poses)
        write_tum3d(self.out / "trajectory.tum", times, poses)
        self.write_graph(self.slam.graph if self.slam is not None else None)
        if not self.hmap.is_fitted:
            return
        self.check_fit(self.hmap.occupancy, np.vstack(self.fit_X), np.concatenate(self.fit_y))
        self.metrics.update(truth_metrics(
            self.index, self.times, self.base_poses, self.out, self.slam, self.tests,
            self.hmap.occupancy))
        bounds = self.bounds()
        z = np.concatenate(self.hit_z) if self.hit_z else np.zeros(0)
        heights = slice_heights(z)  # stored, so that ``render`` draws the same slices
        self.hmap.save(self.out / "map.npz", extra={"config": cfg.to_dict(), "bounds": bounds,
                                                    "slice_heights": heights})
        with self.step("drawing map.png and map.mcap"):
            self._pictures(times, poses, bounds, heights)

    def _pictures(self, times: np.ndarray, poses: np.ndarray, bounds: tuple[float, ...],
                  heights: list[float]) -> None:
        cfg = self.cfg
        res = save_slices_png(self.hmap.occupancy, bounds, heights,
                              cfg.output.render_resolution, self.out / "map.png",
                              f"3D Hilbert map ({cfg.features.kind}, poses: {cfg.poses})",
                              poses[:, :3, 3])
        self.metrics["map_picture_resolution_m"] = res
        vres = voxel_resolution(bounds, cfg.output.voxel_resolution)
        pts, prob = occupied_voxels(self.hmap.occupancy, bounds, vres)
        self.metrics["map_occupied_cells"] = len(pts)
        self.metrics["map_cell_resolution_m"] = vres
        with FoxgloveWriter(self.out / "map.mcap") as fw:
            fw.point_cloud(float(times[-1]), pts, prob)
            fw.poses(float(times[-1]), poses)

    def _front_end_warning(self) -> None:
        """A warning when the front end kept its motion prior on many clouds (the
        trajectory is then mostly odometry or constant velocity, not scan matching), and
        one for any cloud whose best fit held poorly (a track that may have turned wrong
        there: never left silent)."""
        if self.slam is None:
            return
        fe, n = self.slam.frontend, max(int(self.stats.scans), 1)
        warnings = []
        if fe.failures > max(2, FAILED_SHARE * n):
            why = (f", {fe.empty_clouds} of them with fewer than {MIN_CLOUD_POINTS} points "
                   "in range" if fe.empty_clouds else "")
            warnings.append(f"scan matching failed on {fe.failures} of {n} clouds{why}: the "
                            "trajectory there is the motion prior's (odometry or constant "
                            "velocity), check [lidar] and [input] max_range / min_range")
        if fe.doubtful:
            warnings.append(f"{fe.doubtful} of {n} clouds fit the local map poorly (under "
                            f"{DOUBT_BELOW:.0%} of the usual share of points within a voxel, "
                            "even after a heading search; the first is cloud "
                            f"{fe.first_doubtful}): the track may be wrong there "
                            "(frames far apart without odometry, or a scene that changed)")
        for warning in warnings:
            self.metrics.setdefault("warnings", []).append(warning)
            log.warning("%s: %s", self.log_path, warning)

    def _metrics(self) -> dict[str, Any]:
        st = self.stats
        slam = self.slam
        return {"scans": int(st.scans),
                "keyframes": len(slam.kf_front) if slam else int(st.scans),
                "loop_closures": len(slam.closures) if slam else 0,
                "slam_counts": dict(slam.counts) if slam else {},
                "frontend_failures": slam.frontend.failures if slam else 0,
                "frontend_empty_clouds": slam.frontend.empty_clouds if slam else 0,
                "frontend_heading_searches": slam.frontend.searches if slam else 0,
                "frontend_doubtful_fits": slam.frontend.doubtful if slam else 0,
                "deskewed_clouds": self._tree_deskews + self._slam_deskews,
                "frontend_prior_switches": slam.frontend.prior_switches if slam else 0,
                "closures": [{"from": c.i, "to": c.j,
                              "inliers": round(c.registration.inliers, 3),
                              "rms_m": round(c.registration.rms, 4)}
                             for c in slam.closures] if slam else [],
                "samples": int(self.n_samples), "dimension": 3, "poses": self.cfg.poses,
                "pose_source": self.index.pose_source if self.index else None,
                "no_returns_as_free": int(self.point_counts["no_return"]),
                "skipped": dict(st.skipped), "repaired": dict(st.repaired),
                "log_truncated": st.truncated}


def repeats_dropped(clouds, stats):
    """The clouds, without one that repeats the previous cloud's points exactly (a driver
    re-sending stale data: registered, it would hold the robot still against its
    odometry); each counted in ``stats``."""
    previous = None
    for rec in clouds:
        if previous is not None and rec.points.shape == previous.shape and \
                np.array_equal(rec.points, previous):
            stats.skipped[Skip.REPEATED_CLOUD] += 1
            stats.scans -= 1
            continue
        previous = rec.points
        yield rec
