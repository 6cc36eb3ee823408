"""Input conditioning: what is done to a log's odometry before scans are placed on it.

Two defects of real logs, both reported in ``metrics.json``:

* odometry that integrates |v| while the robot reverses (``resign_reversing``, applied
  when the log is indexed; ``repaired`` counts the steps);
* a clock offset between laser and odometry (``resolve_odom_time_offset``: the configured
  seconds, or estimated from the scans with ``"auto"``, see ``slam.odom_lag``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .config import InputConfig
from .geometry import wrap_angle

if TYPE_CHECKING:
    from .io.mcap_index import LogIndex

log = logging.getLogger(__name__)


def resign_reversing(poses: np.ndarray, forward_velocity: np.ndarray,
                     min_speed: float = 0.02, consistency: float = 0.9
                     ) -> tuple[np.ndarray, int]:
    """Undo odometry that integrates the speed instead of the velocity.

    Some drivers (the Freiburg 079 log's among them) advance the pose along the heading by
    |v| dt even while the robot reverses, so backing up 0.5 m reads as 0.5 m forward. A
    step ``i-1 → i`` that moves forward (along the mean heading) while message ``i``
    reports a forward velocity below ``-min_speed`` m/s has its translation negated, and
    the track is re-integrated; headings are left as they are. Velocities of zero (logs
    that do not fill the twist) never trigger it, and neither does a log in which the
    negative-velocity steps do not move forward almost always (at least ``consistency``
    of them): a driver that integrates correctly moves backward then, and one that fills
    the twist in the odometry frame instead of the robot's gives a mix.

    ``poses`` (N, 3) odometry-frame (x, y, θ); ``forward_velocity`` (N,) m/s. Returns the
    repaired poses and the number of steps re-signed.
    """
    poses = np.asarray(poses, dtype=np.float64)
    v = np.asarray(forward_velocity, dtype=np.float64)
    if len(poses) < 2:
        return poses.copy(), 0
    step = np.diff(poses[:, :2], axis=0)
    heading = poses[:-1, 2] + 0.5 * wrap_angle(np.diff(poses[:, 2]))
    along = step[:, 0] * np.cos(heading) + step[:, 1] * np.sin(heading)
    reversing = v[1:] < -min_speed
    flip = reversing & (along > 0)
    backward = reversing & (along < 0)
    if not flip.any() or flip.sum() < consistency * (flip.sum() + backward.sum()):
        return poses.copy(), 0
    step[flip] *= -1.0
    out = poses.copy()
    out[1:, :2] = poses[0, :2] + np.cumsum(step, axis=0)
    return out, int(flip.sum())


def resolve_odom_time_offset(log_path: str | Path, idx: LogIndex, cfg: InputConfig) -> float:
    """``odom_time_offset`` in seconds: the configured number, or with ``"auto"`` the
    estimate from the log's own scans (``slam.odom_lag``), zero when it is not reliable."""
    from .io.mcap_reader import read_log
    from .slam.odom_lag import estimate_odom_time_offset

    value = cfg.odom_time_offset
    if not isinstance(value, str):
        return float(value)
    records = read_log(log_path, reorder_window=cfg.reorder_window,
                       max_odom_gap=cfg.max_odom_gap, index=idx)
    est = estimate_odom_time_offset(records, idx.odom_times, idx.odom_poses)
    if not est.reliable:
        log.info("odometry time offset: no clear estimate from %d scan pairs; using 0 s",
                 est.pairs)
        return 0.0
    log.info("odometry time offset: %+.3f s (from %d scan pairs in turns)", est.offset,
             est.pairs)
    return est.offset
