"""``run_replay``: the replay of one log with the sensor model its topics call for."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..config import RunConfig
from ..errors import InputError
from ..io.cloud_log import is_cloud_log
from ..io.frame_folder import is_frame_folder
from ..slam.system import SlamSystem
from .clouds import CloudReplayPipeline
from .localize import LocalizeReplayPipeline
from .replay import Progress, ReplayPipeline
from .scans import ScanReplayPipeline


def run_replay(log_path: str | Path, out_dir: str | Path, cfg: RunConfig,
               progress: Progress | None = None,
               on_finish: Callable[[SlamSystem], None] | None = None,
               overwrite: bool = False, notify: Callable[[str], None] | None = None,
               prior: str | Path | None = None, localize: bool = False) -> dict[str, Any]:
    """Map a whole log and write map.npz, trajectory.tum, keyframes.tum, map.png,
    map.mcap, metrics.json, config.toml and manifest.json into ``out_dir``; returns the
    metrics. ``on_finish`` gets the SLAM system once the outputs are written. Logs of
    PointCloud2 without LaserScan, and folders of lidar frames, are mapped in 3D
    (``pipeline.clouds``). ``prior`` (a run folder of a 2D log) is continued, or with
    ``localize`` tracked in without being changed."""
    if localize and prior is None:
        raise InputError("--localize needs --prior RUN_DIR: the map to localize in")
    if prior is not None and Path(log_path).exists() and (is_frame_folder(log_path)
                                                          or is_cloud_log(log_path)):
        raise InputError(f"{log_path}: --prior works with 2D laser logs; 3D logs cannot "
                         "use a prior yet")
    if is_frame_folder(log_path):
        return _replay_frames(Path(log_path), out_dir, cfg, progress, on_finish, overwrite,
                              notify)
    if is_cloud_log(log_path):
        pipeline: ReplayPipeline = CloudReplayPipeline(log_path, out_dir, cfg, progress,
                                                       overwrite, notify)
    elif localize:
        pipeline = LocalizeReplayPipeline(log_path, out_dir, cfg, progress, overwrite, notify,
                                          prior=prior)
    else:
        pipeline = ScanReplayPipeline(log_path, out_dir, cfg, progress, overwrite, notify,
                                      prior=prior)
    metrics = pipeline.run()
    if on_finish:
        on_finish(pipeline.system)
    return metrics


def _replay_frames(folder: Path, out_dir: str | Path, cfg: RunConfig,
                   progress: Progress | None, on_finish, overwrite: bool,
                   notify: Callable[[str], None] | None) -> dict[str, Any]:
    """A folder of frames (``io.frame_folder``) replayed through a temporary MCAP log
    of it: ``poses.txt`` is the truth it is scored against, or with ``--poses given``
    the poses it is mapped at."""
    import tempfile

    from ..io.frame_folder import frame_folder_to_mcap

    given = cfg.poses == "given"
    if given and not (folder / "poses.txt").exists():
        raise InputError(f"{folder}: --poses given needs the frames' poses.txt (a 3 x 4 "
                         "pose a line); without it the frames are mapped by SLAM")
    with tempfile.TemporaryDirectory(prefix="slam_hilbert_frames_") as tmp:
        log = Path(tmp) / f"{folder.name or 'frames'}.mcap"
        info = frame_folder_to_mcap(folder, log, as_tf=given)
        if notify:
            notify(f"{folder}: {info['scans']} {info['format']} frames, stamps from "
                   f"{info['stamps']}" + (f", poses.txt as {info['poses']}"
                                          if info["poses"] else ""))
        return run_replay(log, out_dir, cfg, progress, on_finish, overwrite, notify)
