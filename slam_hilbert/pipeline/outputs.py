"""The files of a run folder (CONTRACT.md, *Outputs*): trajectories, map file, picture,
Foxglove MCAP, metrics and configuration."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from ..geometry.se2 import compose, interpolate_poses, transform_points
from ..io.tum import write_tum
from ..maps.hilbert_map import HilbertMap
from ..sensors.scan import ScanRecord
from ..viz.foxglove import FoxgloveWriter
from ..viz.render2d import rasterize, replay_picture_resolution, save_png

log = logging.getLogger(__name__)


def write_trajectories(out: Path, times: np.ndarray, poses: np.ndarray,
                       key_times: np.ndarray, key_poses: np.ndarray) -> None:
    """``trajectory.tum`` (every scan) and ``keyframes.tum`` (keyframes alone)."""
    if len(times):
        write_tum(out / "trajectory.tum", times, poses)
        write_tum(out / "keyframes.tum", key_times, key_poses)


def write_ground_truth(out: Path, times: np.ndarray, gt_times: np.ndarray,
                       gt_poses: np.ndarray) -> None:
    """``ground_truth.tum``: a simulated log's true poses at the trajectory's stamps (those
    inside the ground truth's span), so ``evo_ape tum ground_truth.tum trajectory.tum
    --align`` reproduces ``ate_rms_m``."""
    inside = times[(times >= gt_times[0]) & (times <= gt_times[-1])]
    if len(inside):
        write_tum(out / "ground_truth.tum", inside, interpolate_poses(inside, gt_times,
                                                                      gt_poses))


def map_bounds(poses: np.ndarray, keyscans: list[ScanRecord], margin: float = 1.0
               ) -> tuple[float, float, float, float]:
    """(xmin, xmax, ymin, ymax) of the trajectory and the returns of (up to ~300 of) the
    keyframes at ``poses``, plus ``margin`` metres."""
    pts = [poses[:, :2]] if len(poses) else []
    step = max(1, len(keyscans) // 300)
    for rec, pose in zip(keyscans[::step], poses[::step], strict=True):
        e = rec.scan.endpoints()
        if len(e):
            pts.append(transform_points(compose(pose, rec.mount), e))
    allp = np.vstack(pts) if pts else np.zeros((1, 2))
    lo, hi = allp.min(0) - margin, allp.max(0) + margin
    return (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))


def write_map_files(out: Path, hmap: HilbertMap, config: dict[str, Any], title: str,
                    resolution: float, times: np.ndarray, poses: np.ndarray,
                    key_poses: np.ndarray, keyscans: list[ScanRecord]) -> float:
    """``map.npz`` (with the config and the bounds), ``map.png`` with the trajectory and
    ``map.mcap`` for Foxglove (grid, keyframe poses, the keyframes' scans placed by
    transforms). The picture and grid are drawn at ``resolution`` m per pixel, or coarser
    for a map too large for it (``render.replay_picture_resolution``, logged); returns
    the resolution used."""
    bounds = map_bounds(key_poses, keyscans)
    hmap.save(out / "map.npz", extra={"config": config, "bounds": bounds})
    used = replay_picture_resolution(bounds, resolution)
    if used > resolution:
        log.warning("map.png and the Foxglove grid at %.3g m per pixel: a %.0f m x %.0f m "
                    "map at %g m would be too large a picture (slam-hilbert render draws "
                    "finer)", used,
                    bounds[1] - bounds[0], bounds[3] - bounds[2], resolution)
    raster = rasterize(hmap.occupancy, bounds, used)
    save_png(raster, out / "map.png", title, poses)
    with FoxgloveWriter(out / "map.mcap") as fw:
        t_end = float(times[-1]) if len(times) else 0.0
        fw.grid(t_end, raster)
        fw.poses(t_end, key_poses)
        for rec, kp in zip(keyscans, key_poses, strict=True):
            t = rec.scan.stamp
            frame = rec.scan.frame_id or "laser"
            fw.transform(t, "map", "base_link", kp)
            fw.transform(t, "base_link", frame, rec.mount)
            fw.scan(t, rec.scan.ranges, rec.scan.angle_min, rec.scan.angle_increment, frame)
    return used
