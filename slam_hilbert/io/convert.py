"""CARMEN → MCAP conversion into the project's input layout."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry import compose, inverse
from .carmen import read_carmen
from .mcap_writer import LogWriter

log = logging.getLogger(__name__)

RANGE_MIN = 0.01  # CARMEN has no minimum range; zero readings are not returns


def carmen_to_mcap(src: str | Path, out: str | Path, pose_source: str = "auto",
                   scan_period: float = 1.0) -> dict:
    """Convert a CARMEN log. ``pose_source``: ``scan`` (the raw odometry pose each laser
    message carries, taken at the laser's own time), ``odom`` (the separate ODOM track,
    interpolated at the scan stamps), ``laser`` (the laser messages' own, possibly
    corrected, poses minus the mounting) or ``auto`` (``laser`` for a corrected log, whose
    laser poses differ from odometry, else ``odom``; on Intel the interpolated ODOM track
    maps far better than the per-scan poses). Logs without usable stamps (all
    zero) get evenly spaced ones, ``scan_period`` apart (1 s: such logs are usually
    subsampled by distance, ~1 m per scan for Freiburg campus, and a walking pace keeps
    the odometry plausible for the input conditioning)."""
    lg = read_carmen(src)
    if not lg.scans:
        raise InputError(f"{src}: no laser messages (FLASER / RLASER / ROBOTLASER1)")
    if pose_source == "auto":
        pose_source = "laser" if lg.corrected_poses_differ() else "odom"
    if pose_source not in ("scan", "odom", "laser"):
        raise InputError("pose_source must be auto, scan, odom or laser")
    order = np.argsort([s.stamp for s in lg.scans], kind="stable")
    if pose_source == "scan":  # one odometry message per scan: keep them in stamp order
        lg.scans = [lg.scans[i] for i in order]
    stamps = np.array([s.stamp for s in lg.scans])
    synthetic = len(stamps) > 1 and bool(np.all(stamps == stamps[0]))
    if synthetic:
        log.warning("%s: scans carry no timestamps; using %.3f s spacing", src, scan_period)
        stamps = np.arange(len(stamps)) * scan_period
        pose_source = "laser"
    if pose_source == "odom" and len(lg.odom_times) == 0:
        pose_source = "laser"
    mount = lg.laser_offset
    unmount = inverse(mount)
    with LogWriter(out) as w:
        w.write_mount(float(stamps.min()), mount)
        w.write_metadata("slam_hilbert.carmen", {"source": str(src), "pose_source": pose_source})
        if pose_source == "odom":
            for t, p, v in zip(lg.odom_times, lg.odom_poses, lg.odom_velocities,
                               strict=True):
                w.write_odometry(float(t), p, velocity=(float(v[0]), float(v[1])))
        for s, t in zip(lg.scans, stamps, strict=True):
            if pose_source == "laser":
                w.write_odometry(float(t), compose(s.laser_pose, unmount))
            elif pose_source == "scan":
                w.write_odometry(float(t), s.robot_pose)
            w.write_scan(float(t), s.ranges, s.angle_min, s.angle_increment, RANGE_MIN,
                         s.max_range)
    return {"scans": len(lg.scans), "odometry": pose_source, "synthetic_stamps": synthetic,
            "skipped_lines": dict(lg.skipped)}

