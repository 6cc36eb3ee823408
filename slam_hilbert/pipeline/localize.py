"""``replay LOG --prior RUN --localize``: a LaserScan log tracked in a previous run's map
(``SlamSystem`` with the prior's keyframes pinned and its map untrained); the prior's
files are read, never written."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..evaluation.protocols import ate_rms
from ..slam.system import SlamSystem
from ..viz.render2d import rasterize, replay_picture_resolution, save_png
from .outputs import write_ground_truth, write_trajectories
from .scans import ScanReplayPipeline


class LocalizeReplayPipeline(ScanReplayPipeline):
    """The scans of a log localized in ``prior``'s map: ``trajectory.tum`` and
    ``keyframes.tum`` in its map frame, ``map.png`` (the prior's map with this log's
    path), the truth's error for simulated logs, ``metrics.json``."""

    def make_system(self) -> SlamSystem:
        return SlamSystem(self.cfg, self.prior.hmap, self.timer, prior=self.prior.session,
                          localize=True)

    @property
    def first_scan_row(self) -> int:
        return 0  # the trajectory holds this log's scans alone

    def write_outputs(self) -> None:
        system = self.system
        times, poses = system.trajectory()
        own = slice(system.session_start, None)
        write_trajectories(self.out, times, poses,
                           np.array([kf.stamp for kf in system.keyframes[own]]),
                           system.keyframe_poses()[own])
        self.metrics = self._localization_metrics()
        idx = self.index
        if len(times) and len(idx.ground_truth_times):
            write_ground_truth(self.out, times, idx.ground_truth_times, idx.ground_truth_poses)
            self.metrics["ate_unaligned_m"] = ate_rms(times, poses, idx.ground_truth_times,
                                                      idx.ground_truth_poses, align=False)
            self.metrics["ate_rms_m"] = ate_rms(times, poses, idx.ground_truth_times,
                                                idx.ground_truth_poses)
        self.metrics["odom_time_offset_s"] = self.offset
        if len(poses):
            self._picture(poses)

    def _localization_metrics(self) -> dict[str, Any]:
        system, stats = self.system, self.stats
        start = system.session_start
        return {"scans": int(stats.scans), "localized_scans": len(system.scan_track),
                "keyframes": len(system.keyframes) - start,
                "loop_closures": len(system.closures),
                "closures_to_prior": system.closures_to_prior,
                "poses": "localized", "prior": {"run": str(self.prior.folder),
                                                "keyframes": start},
                "skipped": dict(stats.skipped), "repaired": dict(stats.repaired),
                "log_truncated": stats.truncated, "slam_counts": dict(system.counts)}

    def _picture(self, poses: np.ndarray) -> None:
        """``map.png``: the prior's map over its own extent and this log's path."""
        bounds = self.prior.hmap.map_metadata_.get("bounds")
        if bounds is None:
            lo, hi = poses[:, :2].min(0) - 5.0, poses[:, :2].max(0) + 5.0
            bounds = (lo[0], hi[0], lo[1], hi[1])
        bounds = tuple(float(b) for b in bounds)
        used = replay_picture_resolution(bounds, self.cfg.output.render_resolution)
        save_png(rasterize(self.prior.hmap.occupancy, bounds, used), self.out / "map.png",
                 f"localized in {self.prior.folder.name}", poses)
