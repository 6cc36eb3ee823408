"""The 2D sensor model of a replay: LaserScan logs through the SLAM system (front end,
pose graph, loop closure, map updates), and their outputs."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, PlacementError, SlamHilbertError
from ..evaluation.protocols import ate_rms, world_auc
from ..geometry.se2 import compose, interpolate_poses, inverse, transform_points
from ..io.mcap_index import LogIndex, index_log, read_world
from ..io.mcap_reader import ScanCache, read_log
from ..io.mcap_records import message_count
from ..io.session_file import Session, write_session
from ..io.window import clip_records
from ..maps.mapping import make_map
from ..sim.world2d import World
from ..slam.odom_lag import resolve_odom_time_offset
from ..slam.system import SlamSystem
from ..telemetry import Skip, Stage, peak_rss_bytes
from .outputs import write_ground_truth, write_map_files, write_trajectories
from .prior import SESSION_FILE, PriorRun, load_prior, with_prior_map_settings
from .replay import ReplayPipeline

log = logging.getLogger(__name__)


SCAN_CLOCK_EVERY = 1000  # scans between the wall-clock readings of metrics.json


class ScanReplayPipeline(ReplayPipeline):
    """A LaserScan log replayed through ``SlamSystem``: poses from SLAM, odometry or the
    log (``cfg.poses``); with ``prior`` (a run folder) the prior session goes on."""

    index: LogIndex | None
    system: SlamSystem | None

    def __init__(self, *args: Any, prior: str | Path | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.prior_dir = prior
        self.prior: PriorRun | None = None
        self.scan_cache = ScanCache()  # the offset estimate's read, for the replay's
        self.scan_clock: list[float] = []  # s from the first scan to every 1,000th

    def check_inputs(self) -> None:
        if self.prior_dir is None:
            return
        if self.cfg.poses != "slam":
            raise InputError("--prior tracks or continues a log with SLAM; it cannot map "
                             "with --poses given")
        self.prior = load_prior(self.prior_dir, self.out)
        self.cfg = with_prior_map_settings(self.cfg, self.prior)

    def make_system(self) -> SlamSystem:
        """The stepper of the log's scans (``replay_scans``)."""
        if self.prior is None:
            return SlamSystem(self.cfg, make_map(self.cfg), self.timer)
        return SlamSystem(self.cfg, self.prior.hmap, self.timer, prior=self.prior.session)

    @property
    def first_scan_row(self) -> int:
        """The row of this log's first scan in the trajectory (after a prior's scans)."""
        return len(self.prior.session.saved.track_stamps) if self.prior is not None else 0

    def index_log(self) -> None:
        inp = self.cfg.input
        self.index = index_log(self.log_path, inp.scan_topic, inp.odom_topic, self.stats,
                               repair_reversing=inp.odom_repair_reversing,
                               max_odom_speed=inp.max_odom_speed,
                               max_odom_turn_rate=inp.max_odom_turn_rate)
        self.expect(message_count(self.log_path, self.index.scan_topic))

    def estimate_odometry_offset(self) -> None:
        with self.timer.stage(Stage.ODOMETRY_OFFSET):
            self.offset = resolve_odom_time_offset(self.log_path, self.index, self.cfg.input,
                                                   self.scan_cache)

    def replay_scans(self) -> None:
        """Step the system through the log, then finish it (final map). A log damaged
        part-way stops the loop early (counted); a stop signal ends it at a scan boundary
        (no final rebuild); any other error is kept in ``failure`` for after the partial
        outputs are written."""
        inp = self.cfg.input
        self.system = self.make_system()
        records = clip_records(read_log(self.log_path, reorder_window=inp.reorder_window,
                                        max_odom_gap=inp.max_odom_gap, stats=self.stats,
                                        index=self.index, odom_time_offset=self.offset,
                                        max_range=inp.max_range, max_beams=inp.max_beams,
                                        scans=self.scan_cache.take()),
                               self.window(), self.stats, lambda rec: rec.scan.stamp)
        started = time.perf_counter()
        try:
            for i, rec in enumerate(records):
                self.system.step(rec)
                if (i + 1) % SCAN_CLOCK_EVERY == 0:
                    self.scan_clock.append(round(time.perf_counter() - started, 3))
                if self.progress:
                    self.progress(i + 1, self.expected_scans)
                if self.stopped_by:
                    break
            if not self.stopped_by:
                self.failure = self._unusable_scans()
                if self.failure is None:
                    self.system.finish()
        except PlacementError as exc:  # nothing of this log was placed: a user error
            self.failure = exc
        except SlamHilbertError as exc:
            log.error("replay stopped early: %s; writing what was computed", exc)
            self.stats.skipped[Skip.STOPPED_EARLY] += 1
        except Exception as exc:  # unexpected: keep it for after the outputs are written
            self.failure = exc
            self.stats.skipped[Skip.STOPPED_EARLY] += 1
        try:  # the threads' queued work (and their error, when the loop had none)
            self.system.close()
        except Exception as exc:
            if self.failure is None:
                self.failure = exc
                self.stats.skipped[Skip.STOPPED_EARLY] += 1

    def write_outputs(self) -> None:
        system, cfg = self.system, self.cfg
        times, poses = system.trajectory()
        key_poses = system.keyframe_poses()
        keyscans = [kf.record for kf in system.keyframes]
        self.metrics = self._metrics()
        write_trajectories(self.out, times, poses,
                           np.array([kf.stamp for kf in system.keyframes]), key_poses)
        self.write_graph(system.graph)
        if system.graph is not None:
            self._write_session(system)
        if system.hmap.is_fitted:
            self.check_fit(system.hmap.occupancy, *self._training_sample(key_poses))
            new = slice(self.first_scan_row, None)  # this log's scans and keyframes
            truth = self._truth_metrics(times[new], poses[new],
                                        keyscans[system.session_start:])
            if truth:  # a simulated log: its true poses beside the trajectory, for evo
                write_ground_truth(self.out, times[new], self.index.ground_truth_times,
                                   self.index.ground_truth_poses)
            self.metrics.update(truth)
            self.metrics["map_picture_resolution_m"] = write_map_files(
                self.out, system.hmap, cfg.to_dict(),
                f"Hilbert map ({cfg.features.kind}, poses: {cfg.poses})",
                cfg.output.render_resolution, times, poses, key_poses, keyscans)
        self.metrics["odom_time_offset_s"] = self.offset
        self.metrics["scan_clock_s"] = {"every": SCAN_CLOCK_EVERY, "seconds": self.scan_clock}

    def _write_session(self, system: SlamSystem) -> None:
        """``keyframes.npz``: what a later ``--prior`` run needs besides the graph."""
        stamps, keys, deltas = system.scan_track_arrays()
        parts = list(self.prior.session.saved.parts) if self.prior is not None else []
        parts.append({"log": str(self.log_path), "scans": len(stamps) - self.first_scan_row,
                      "first_keyframe": system.session_start})
        write_session(self.out / SESSION_FILE,
                      Session([kf.record for kf in system.keyframes], stamps, keys, deltas,
                              parts))

    def _training_sample(self, key_poses: np.ndarray, target: int = 20000
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Training samples of evenly spread keyframes at their final poses (map frame)."""
        kfs = self.system.keyframes
        step = max(1, sum(len(kf.samples) for kf in kfs) // target)  # keyframes apart
        chosen = [i for i in range(0, len(kfs), step) if len(kfs[i].samples)]
        if not chosen:
            return np.zeros((0, 2)), np.zeros(0)
        return (np.vstack([kfs[i].samples_in_map(key_poses[i]) for i in chosen]),
                np.concatenate([kfs[i].samples.labels for i in chosen]))

    def _metrics(self) -> dict[str, Any]:
        system, stats = self.system, self.stats
        prior = ({} if self.prior is None else
                 {"prior": {"run": str(self.prior.folder), "keyframes": system.session_start,
                            "scans": self.first_scan_row},
                  "closures_to_prior": system.closures_to_prior})
        return {**prior, "scans": int(stats.scans), "keyframes": len(system.keyframes),
                "loop_closures": len(system.closures),
                "samples": int(sum(len(kf.samples) for kf in system.keyframes)),
                "skipped": dict(stats.skipped), "repaired": dict(stats.repaired),
                "log_truncated": stats.truncated, "poses": self.cfg.poses,
                "slam_counts": dict(system.counts), "memory_mib": _memory_mib(system),
                "odometry_calibration": system.frontend.calibration_summary(),
                "closures": [{"from": c.j, "to": c.k, "correction_m": round(c.correction, 4),
                              "score": round(c.score, 3),
                              "relative_pose": [round(float(v), 5) for v in c.relative]}
                             for c in system.closures]}

    def _in_map_frame(self, times: np.ndarray, poses: np.ndarray):
        """The map's occupancy of points of the simulator's world: the map frame is the
        odometry frame of the first scan, which leaves the world's where the odometry had
        drifted before it (a replay from ``--start``); the first scan's true and
        estimated poses relate the two."""
        idx, occupancy = self.index, self.system.hmap.occupancy
        inside = (times >= idx.ground_truth_times[0]) & (times <= idx.ground_truth_times[-1])
        if not inside.any():
            return occupancy
        k = int(np.argmax(inside))
        truth = interpolate_poses(times[k : k + 1], idx.ground_truth_times,
                                  idx.ground_truth_poses)[0]
        map_from_world = compose(poses[k], inverse(truth))
        if np.abs(map_from_world).max() < 1e-9:  # the usual case: the frames agree
            return occupancy
        return lambda P: occupancy(transform_points(map_from_world, P))

    def _truth_metrics(self, times: np.ndarray, poses: np.ndarray, keyscans) -> dict:
        """AUC against the true world and ATE, for simulated logs that carry them."""
        idx = self.index
        world_json = read_world(idx)
        if world_json is None or not len(idx.ground_truth_times):
            return {}
        try:
            world = World.from_json(world_json)
        except (KeyError, TypeError, ValueError) as exc:
            log.warning("%s: the world attachment is malformed (%s); no ground-truth scores",
                        self.log_path, exc)
            return {}
        return {"auc": world_auc(self._in_map_frame(times, poses), world, keyscans,
                                 idx.ground_truth_times, idx.ground_truth_poses),
                "ate_rms_m": ate_rms(times, poses, idx.ground_truth_times,
                                     idx.ground_truth_poses),
                "ate_unaligned_m": ate_rms(times, poses, idx.ground_truth_times,
                                           idx.ground_truth_poses, align=False)}


def _memory_mib(system: SlamSystem) -> dict[str, float]:
    """What the run holds at its end, by part (MiB), beside the process's peak RSS: the
    parts that grow with the log, for finding what a long one's memory is made of."""
    kfs = system.keyframes
    state = getattr(system.hmap, "sgd_", None)
    parts = {
        "keyframe_scans": sum(kf.record.scan.ranges.nbytes + kf.points.nbytes for kf in kfs),
        "training_samples": sum(kf.samples.nbytes for kf in kfs),
        "map_sgd_state": state.nbytes if state is not None else 0,
    }
    out = {name: round(n / 2**20, 1) for name, n in parts.items()}
    out["peak_rss"] = round(peak_rss_bytes() / 2**20, 1)
    return out

