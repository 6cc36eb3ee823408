"""Repairs of an odometry track before it is interpolated at the scans."""

from __future__ import annotations

import numpy as np

from ..geometry import wrap_angle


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
