"""``run_replay``: the replay of one log with the sensor model its topics call for."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..config import RunConfig
from ..io.cloud_log import is_cloud_log
from ..slam.system import SlamSystem
from .clouds import CloudReplayPipeline
from .replay import Progress, ReplayPipeline
from .scans import ScanReplayPipeline


def run_replay(log_path: str | Path, out_dir: str | Path, cfg: RunConfig,
               progress: Progress | None = None,
               on_finish: Callable[[SlamSystem], None] | None = None,
               overwrite: bool = False, notify: Callable[[str], None] | None = None
               ) -> dict[str, Any]:
    """Map a whole log and write map.npz, trajectory.tum, keyframes.tum, map.png,
    map.mcap, metrics.json, config.toml and manifest.json into ``out_dir``; returns the
    metrics. ``on_finish`` gets the SLAM system once the outputs are written. Logs of
    PointCloud2 without LaserScan are mapped in 3D with their own poses
    (``pipeline.clouds``)."""
    if is_cloud_log(log_path):
        pipeline: ReplayPipeline = CloudReplayPipeline(log_path, out_dir, cfg, progress,
                                                       overwrite, notify)
    else:
        pipeline = ScanReplayPipeline(log_path, out_dir, cfg, progress, overwrite, notify)
    metrics = pipeline.run()
    if on_finish:
        on_finish(pipeline.system)
    return metrics
