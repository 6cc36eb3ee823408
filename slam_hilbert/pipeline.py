"""Offline replay of a log into a Hilbert map: named stages, their timing, the run's files.

``ReplayPipeline.run()`` lists the stages in order; the SLAM system below it steps one scan
at a time and neither prints nor writes files. Results already computed are written even
when the log turns out damaged part-way.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .conditioning import resolve_odom_time_offset
from .config import RunConfig, to_toml
from .errors import SlamHilbertError
from .evaluation import ate_rms, world_auc
from .io.mcap_index import LogIndex, index_log, read_world
from .io.mcap_reader import read_log
from .io.mcap_records import ReadStats
from .io.run_outputs import write_json, write_map_files, write_trajectories
from .mapping import make_map
from .sim import World
from .slam.system import SlamSystem
from .telemetry import Skip, Stage, StageTimer

log = logging.getLogger(__name__)

Progress = Callable[[int, int], None]


class ReplayPipeline:
    """One replay of ``log_path`` into ``out_dir`` with ``cfg``.

    ``progress(i, n)`` is called after each scan; after ``run()`` the ``system`` (poses,
    keyframes, map) and ``metrics`` stay available for benchmarks and experiments.
    """

    STAGES = ("write_config", "index_log", "estimate_odometry_offset", "replay_scans",
              "write_outputs", "write_metrics")

    def __init__(self, log_path: str | Path, out_dir: str | Path, cfg: RunConfig,
                 progress: Progress | None = None) -> None:
        self.log_path = Path(log_path)
        self.out = Path(out_dir)
        self.cfg = cfg.validate()
        self.progress = progress
        self.timer = StageTimer()
        self.stats = ReadStats()
        self.index: LogIndex | None = None
        self.offset = 0.0
        self.system: SlamSystem | None = None
        self.metrics: dict[str, Any] = {}

    def run(self) -> dict[str, Any]:
        """Every stage in order; returns the metrics written to ``metrics.json``."""
        with self.timer.stage(Stage.IO):  # what no inner stage claims: reading, writing
            self.write_config()
            self.index_log()
            self.estimate_odometry_offset()
            self.replay_scans()
            self.write_outputs()
        self.write_metrics()
        return self.metrics

    # ---- stages --------------------------------------------------------------------------
    def write_config(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "config.toml").write_text(to_toml(self.cfg.to_dict()))

    def index_log(self) -> None:
        inp = self.cfg.input
        self.index = index_log(self.log_path, inp.scan_topic, inp.odom_topic, self.stats,
                               repair_reversing=inp.odom_repair_reversing)
        self.system = SlamSystem(self.cfg, make_map(self.cfg), self.timer)

    def estimate_odometry_offset(self) -> None:
        with self.timer.stage(Stage.ODOMETRY_OFFSET):
            self.offset = resolve_odom_time_offset(self.log_path, self.index, self.cfg.input)

    def replay_scans(self) -> None:
        """Step the system through the log, then finish it (final map); a damaged log
        stops the loop early and what was computed is kept."""
        inp = self.cfg.input
        records = read_log(self.log_path, reorder_window=inp.reorder_window,
                           max_odom_gap=inp.max_odom_gap, stats=self.stats,
                           index=self.index, odom_time_offset=self.offset)
        try:
            for i, rec in enumerate(records):
                self.system.step(rec)
                if self.progress:
                    self.progress(i + 1, self.stats.scans)
            self.system.finish()
        except SlamHilbertError as exc:
            log.error("replay stopped early: %s; writing what was computed", exc)
            self.stats.skipped[Skip.STOPPED_EARLY] += 1

    def write_outputs(self) -> None:
        system, cfg = self.system, self.cfg
        times, poses = system.trajectory()
        key_poses = system.keyframe_poses()
        keyscans = [kf.record for kf in system.keyframes]
        self.metrics = self._metrics()
        write_trajectories(self.out, times, poses,
                           np.array([kf.stamp for kf in system.keyframes]), key_poses)
        if system.hmap.is_fitted:
            self.metrics.update(self._truth_metrics(times, poses, keyscans))
            write_map_files(self.out, system.hmap, cfg.to_dict(),
                            f"Hilbert map ({cfg.features.kind}, poses: {cfg.poses})",
                            cfg.output.render_resolution, times, poses, key_poses, keyscans)
        self.metrics["odom_time_offset_s"] = self.offset

    def write_metrics(self) -> None:
        """``metrics.json`` with the stage times (disjoint; their sum is the wall time)."""
        self.metrics["stage_s"] = self.timer.rounded()
        self.metrics["map_train_s"] = round(self.timer.totals[Stage.MAPPING], 3)
        self.metrics["wall_time_s"] = round(sum(self.timer.totals.values()), 3)
        write_json(self.out / "metrics.json", self.metrics)

    # ---- metrics -------------------------------------------------------------------------
    def _metrics(self) -> dict[str, Any]:
        system, stats = self.system, self.stats
        return {"scans": int(stats.scans), "keyframes": len(system.keyframes),
                "loop_closures": len(system.closures),
                "samples": int(sum(len(kf.samples) for kf in system.keyframes)),
                "skipped": dict(stats.skipped), "repaired": dict(stats.repaired),
                "log_truncated": stats.truncated, "poses": self.cfg.poses,
                "slam_counts": dict(system.counts),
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
        world = World.from_json(world_json)
        return {"auc": world_auc(self.system.hmap.occupancy, world, keyscans,
                                 idx.ground_truth_times, idx.ground_truth_poses),
                "ate_rms_m": ate_rms(times, poses, idx.ground_truth_times,
                                     idx.ground_truth_poses)}


def run_replay(log_path: str | Path, out_dir: str | Path, cfg: RunConfig,
               progress: Progress | None = None,
               on_finish: Callable[[SlamSystem], None] | None = None) -> dict[str, Any]:
    """Map a whole log and write map.npz, trajectory.tum, keyframes.tum, map.png,
    map.mcap, metrics.json and config.toml into ``out_dir``; returns the metrics.
    ``on_finish`` gets the SLAM system once the outputs are written."""
    pipeline = ReplayPipeline(log_path, out_dir, cfg, progress)
    metrics = pipeline.run()
    if on_finish:
        on_finish(pipeline.system)
    return metrics
