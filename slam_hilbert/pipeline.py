"""Offline replay of a log into a Hilbert map: named stages, their timing, the run's files.

``ReplayPipeline.run()`` lists the stages in order; the SLAM system below it steps one scan
at a time and neither prints nor writes files. Results already computed are written even
when the log turns out damaged part-way.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from .conditioning import resolve_odom_time_offset
from .config import RunConfig, to_toml
from .errors import InputError, SlamHilbertError
from .evaluation import ate_rms, fit_warning, world_auc
from .io.files import write_text_atomic
from .io.mcap_index import LogIndex, index_log, read_world
from .io.mcap_reader import read_log
from .io.mcap_records import ReadStats, message_count
from .io.run_folder import prepare_run_folder, write_manifest
from .io.run_outputs import (
    write_ground_truth,
    write_json,
    write_map_files,
    write_trajectories,
)
from .mapping import make_map
from .progress import CompileWatch
from .sim import World
from .slam.system import SlamSystem
from .telemetry import Skip, Stage, StageTimer

log = logging.getLogger(__name__)

Progress = Callable[[int, int], None]

STOP_SIGNALS = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}
EXIT_STATUS = {"SIGINT": 130, "SIGTERM": 143}  # 128 + signal number, as shells report


class ReplayFailed(SlamHilbertError):
    """An unexpected error inside the replay; the partial outputs were written first."""


class ReplayInterrupted(SlamHilbertError):
    """SIGINT / SIGTERM stopped the replay; ``metrics`` of the partial outputs written."""

    def __init__(self, signal_name: str, metrics: dict[str, Any]) -> None:
        super().__init__(f"stopped by {signal_name} after {metrics.get('scans', 0)} scans")
        self.signal_name = signal_name
        self.metrics = metrics


class ReplayPipeline:
    """One replay of ``log_path`` into ``out_dir`` with ``cfg``.

    ``progress(i, n)`` is called after each scan; after ``run()`` the ``system`` (poses,
    keyframes, map) and ``metrics`` stay available for benchmarks and experiments.
    SIGINT / SIGTERM (when run in the main thread) stop the replay at the next scan
    boundary; what was computed is written (``metrics["interrupted"]``), then
    ``ReplayInterrupted`` is raised.
    """

    def __init__(self, log_path: str | Path, out_dir: str | Path, cfg: RunConfig,
                 progress: Progress | None = None, overwrite: bool = False,
                 notify: Callable[[str], None] | None = None) -> None:
        self.log_path = Path(log_path)
        self.out = Path(out_dir)
        self.cfg = cfg.validate()
        self.progress = progress
        self.notify = notify  # one-line notes for a person (kernel compilation)
        self.expected_scans: int | None = None  # from the file's summary, when it says
        self.compile = CompileWatch(notify)  # kernel compilation seconds of this run
        self.overwrite = overwrite
        self.stopped_by: str | None = None  # the signal that stopped the replay
        self.failure: BaseException | None = None
        self.timer = StageTimer()
        self.stats = ReadStats()
        self.index: LogIndex | None = None
        self.offset = 0.0
        self.system: SlamSystem | None = None
        self.metrics: dict[str, Any] = {}

    def run(self) -> dict[str, Any]:
        """Every stage in order; returns the metrics written to ``metrics.json``. Raises
        ``ReplayInterrupted`` (stop signal), ``ReplayFailed`` or the input error after
        writing the partial outputs when the replay could not finish."""
        self._started = time.perf_counter()
        if not self.log_path.exists():  # before the run folder: nothing to leave behind
            raise InputError(f"{self.log_path}: no such file or folder")
        with self._stop_on_signals(), self.compile:
            with self.timer.stage(Stage.IO):  # what no inner stage claims: reading, writing
                self.prepare_outputs()
                try:
                    self.index_log()
                    self.estimate_odometry_offset()
                except BaseException as exc:  # nothing was replayed: say so in the folder
                    write_manifest(self.out, "failed", {"error": " ".join(str(exc).split())})
                    raise
                self.replay_scans()
                self.write_outputs()
            self.write_metrics()
        if self.stopped_by:
            raise ReplayInterrupted(self.stopped_by, self.metrics)
        if isinstance(self.failure, SlamHilbertError):
            raise self.failure
        if self.failure is not None:
            raise ReplayFailed(f"replay failed after {self.stats.scans} scans "
                               f"({type(self.failure).__name__}: {self.failure}); what was "
                               f"computed is in {self.out}") from self.failure
        return self.metrics

    @contextmanager
    def _stop_on_signals(self) -> Iterator[None]:
        """First SIGINT / SIGTERM: finish the current scan, then stop and write; a second
        one acts as usual (abort). Only the main thread can take signals."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def stop(signum, _frame) -> None:
            self.stopped_by = STOP_SIGNALS[signum]
            log.warning("%s: stopping after the current scan and writing what was computed "
                        "(again to abort)", self.stopped_by)
            for sig, old in previous.items():
                signal.signal(sig, old)

        previous = {sig: signal.signal(sig, stop) for sig in STOP_SIGNALS}
        try:
            yield
        finally:
            for sig, old in previous.items():
                signal.signal(sig, old)

    # ---- stages --------------------------------------------------------------------------
    def prepare_outputs(self) -> None:
        """The run folder (see ``io.run_folder``) and the configuration used."""
        prepare_run_folder(self.out, self.overwrite)
        write_manifest(self.out, "running")
        write_text_atomic(self.out / "config.toml", to_toml(self.cfg.to_dict()))

    def index_log(self) -> None:
        inp = self.cfg.input
        self.index = index_log(self.log_path, inp.scan_topic, inp.odom_topic, self.stats,
                               repair_reversing=inp.odom_repair_reversing,
                               max_odom_speed=inp.max_odom_speed,
                               max_odom_turn_rate=inp.max_odom_turn_rate)
        self.expected_scans = message_count(self.log_path, self.index.scan_topic)

    def estimate_odometry_offset(self) -> None:
        with self.timer.stage(Stage.ODOMETRY_OFFSET):
            self.offset = resolve_odom_time_offset(self.log_path, self.index, self.cfg.input)

    def replay_scans(self) -> None:
        """Step the system through the log, then finish it (final map). A log damaged
        part-way stops the loop early (counted); a stop signal ends it at a scan boundary
        (no final rebuild); any other error is kept in ``failure`` for after the partial
        outputs are written."""
        inp = self.cfg.input
        self.system = SlamSystem(self.cfg, make_map(self.cfg), self.timer)
        records = read_log(self.log_path, reorder_window=inp.reorder_window,
                           max_odom_gap=inp.max_odom_gap, stats=self.stats,
                           index=self.index, odom_time_offset=self.offset,
                           max_range=inp.max_range, max_beams=inp.max_beams)
        try:
            for i, rec in enumerate(records):
                self.system.step(rec)
                if self.progress:
                    self.progress(i + 1, self.expected_scans)
                if self.stopped_by:
                    break
            if not self.stopped_by:
                self.failure = self._unusable_scans()
                if self.failure is None:
                    self.system.finish()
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

    def _unusable_scans(self) -> InputError | None:
        """The error for a log that gave no usable scan, or only one stamp; else None."""
        st = self.stats
        counts = ", ".join(f"{n} {why}" for why, n in sorted(st.skipped.items())) or "none"
        if st.scans == 0:
            return InputError(f"{self.log_path}: no usable scan (skipped: {counts})")
        if st.scans == 1 and st.skipped.get(Skip.DUPLICATE_SCAN):
            return InputError(f"{self.log_path}: all {1 + st.skipped[Skip.DUPLICATE_SCAN]} "
                              f"scans share one stamp (skipped: {counts})")
        return None

    def write_outputs(self) -> None:
        system, cfg = self.system, self.cfg
        times, poses = system.trajectory()
        key_poses = system.keyframe_poses()
        keyscans = [kf.record for kf in system.keyframes]
        self.metrics = self._metrics()
        write_trajectories(self.out, times, poses,
                           np.array([kf.stamp for kf in system.keyframes]), key_poses)
        if system.hmap.is_fitted:
            self.check_fit(system.hmap.occupancy, *self._training_sample(key_poses))
            truth = self._truth_metrics(times, poses, keyscans)
            if truth:  # a simulated log: its true poses beside the trajectory, for evo
                write_ground_truth(self.out, times, self.index.ground_truth_times,
                                   self.index.ground_truth_poses)
            self.metrics.update(truth)
            self.metrics["map_picture_resolution_m"] = write_map_files(
                self.out, system.hmap, cfg.to_dict(),
                f"Hilbert map ({cfg.features.kind}, poses: {cfg.poses})",
                cfg.output.render_resolution, times, poses, key_poses, keyscans)
        self.metrics["odom_time_offset_s"] = self.offset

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

    def check_fit(self, occupancy, X: np.ndarray, y: np.ndarray) -> None:
        """The map's AUC on its own training samples (``training_auc``) and a warning in
        ``metrics["warnings"]`` and the log when it is near chance."""
        auc, warning = fit_warning(occupancy, X, y)
        self.metrics["training_auc"] = auc
        if warning:
            self.metrics.setdefault("warnings", []).append(warning)
            log.warning("%s: %s", self.log_path, warning)

    def write_metrics(self) -> None:
        """``metrics.json`` with the stage times (disjoint within a thread; see
        ``telemetry.MAP_THREAD``) and the wall time, and the manifest with the run's
        status."""
        self.metrics["stage_s"] = self.timer.rounded()
        self.metrics["map_thread"] = self.cfg.map.background
        self.metrics["map_train_s"] = round(self.timer.totals[Stage.MAPPING], 3)
        self.metrics["wall_time_s"] = round(time.perf_counter() - self._started, 3)
        # inside the stages' times, on whichever thread first ran a kernel; 0 once cached
        self.metrics["kernel_compilation_s"] = round(self.compile.seconds, 3)
        status = "complete"
        if self.stopped_by:
            self.metrics.update(interrupted=True, stopped_by=self.stopped_by)
            status = "interrupted"
        if self.failure is not None:
            self.metrics["error"] = f"{type(self.failure).__name__}: {self.failure}"
            status = "failed"
        write_json(self.out / "metrics.json", self.metrics)
        write_manifest(self.out, status)

    # ---- metrics -------------------------------------------------------------------------
    def _metrics(self) -> dict[str, Any]:
        system, stats = self.system, self.stats
        return {"scans": int(stats.scans), "keyframes": len(system.keyframes),
                "loop_closures": len(system.closures),
                "samples": int(sum(len(kf.samples) for kf in system.keyframes)),
                "skipped": dict(stats.skipped), "repaired": dict(stats.repaired),
                "log_truncated": stats.truncated, "poses": self.cfg.poses,
                "slam_counts": dict(system.counts),
                "odometry_calibration": system.frontend.calibration_summary(),
                "closures": [{"from": c.j, "to": c.k, "correction_m": round(c.correction, 4),
                              "score": round(c.score, 3),
                              "relative_pose": [round(float(v), 5) for v in c.relative]}
                             for c in system.closures]}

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
        return {"auc": world_auc(self.system.hmap.occupancy, world, keyscans,
                                 idx.ground_truth_times, idx.ground_truth_poses),
                "ate_rms_m": ate_rms(times, poses, idx.ground_truth_times,
                                     idx.ground_truth_poses)}


def run_replay(log_path: str | Path, out_dir: str | Path, cfg: RunConfig,
               progress: Progress | None = None,
               on_finish: Callable[[SlamSystem], None] | None = None,
               overwrite: bool = False, notify: Callable[[str], None] | None = None
               ) -> dict[str, Any]:
    """Map a whole log and write map.npz, trajectory.tum, keyframes.tum, map.png,
    map.mcap, metrics.json, config.toml and manifest.json into ``out_dir``; returns the
    metrics. ``on_finish`` gets the SLAM system once the outputs are written. Logs of
    PointCloud2 without LaserScan are mapped in 3D with their own poses
    (``pipeline3d``)."""
    from .io.cloud_log import is_cloud_log

    if is_cloud_log(log_path):
        from .pipeline3d import CloudReplayPipeline

        pipeline: ReplayPipeline = CloudReplayPipeline(log_path, out_dir, cfg, progress,
                                                       overwrite, notify)
    else:
        pipeline = ReplayPipeline(log_path, out_dir, cfg, progress, overwrite, notify)
    metrics = pipeline.run()
    if on_finish:
        on_finish(pipeline.system)
    return metrics
