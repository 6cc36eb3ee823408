"""SE(2) in batch: composing poses, moving points between frames, interpolating.

Poses are ``(x, y, θ)`` arrays (metres, radians); ``(N, 3)`` for batches.
"""

from __future__ import annotations

import math

import numpy as np

TWO_PI = 2.0 * math.pi


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) wrapped to [−π, π)."""
    if type(a) is float or type(a) is np.float64:  # one angle: the same arithmetic, no array
        return np.float64(_wrap(a))
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def _wrap(t: float) -> float:
    return (t + math.pi) % TWO_PI - math.pi


def _single(p: object) -> bool:
    """Whether ``p`` is one pose as a 1-D array (the per-scan calls, taken without the
    batch's array overhead: the same operations on floats, bit for bit)."""
    return type(p) is np.ndarray and p.shape == (3,)


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a ⊕ b for poses ``(..., 3)`` (b expressed in a's frame)."""
    if _single(a) and _single(b):
        return np.array(_compose(*a.tolist(), *b.tolist()))
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], axis=-1)


def _compose(ax: float, ay: float, at: float, bx: float, by: float, bt: float
             ) -> tuple[float, float, float]:
    c, s = math.cos(at), math.sin(at)
    return ax + c * bx - s * by, ay + s * bx + c * by, _wrap(at + bt)


def _inverse(ax: float, ay: float, at: float) -> tuple[float, float, float]:
    c, s = math.cos(at), math.sin(at)
    return -c * ax - s * ay, s * ax - c * ay, _wrap(-at)


def inverse(a: np.ndarray) -> np.ndarray:
    """⊖a for poses ``(..., 3)``."""
    if _single(a):
        return np.array(_inverse(*a.tolist()))
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -c * a[..., 0] - s * a[..., 1]
    y = s * a[..., 0] - c * a[..., 1]
    return np.stack([x, y, wrap_angle(-a[..., 2])], axis=-1)


def between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a⁻¹ ⊕ b: the pose of b in a's frame."""
    if _single(a) and _single(b):
        return np.array(_compose(*_inverse(*a.tolist()), *b.tolist()))
    return compose(inverse(a), b)


def transform_points(pose: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points ``(N, 2)`` from the frame of ``pose`` (3,) into the parent frame; with
    poses ``(N, 3)``, each point from its own pose's frame (the same arithmetic)."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.ndim == 2:
        x, y, c, s = pose[:, 0], pose[:, 1], np.cos(pose[:, 2]), np.sin(pose[:, 2])
    else:
        x, y, c, s = pose[0], pose[1], math.cos(pose[2]), math.sin(pose[2])
    out = np.empty_like(pts, dtype=np.float64)
    out[:, 0] = x + c * pts[:, 0] - s * pts[:, 1]
    out[:, 1] = y + s * pts[:, 0] + c * pts[:, 1]
    return out


def interpolate_poses(t: np.ndarray, times: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """SE(2) interpolation of a pose track (``times`` increasing) at stamps ``t``.

    Stamp t uses the interval ``times[i-1] <= t <= times[i]`` with i the first index where
    ``times[i] >= t``; translation is linear, heading follows the shortest arc. Stamps
    outside the track are clamped to its ends (callers decide whether to skip them).
    """
    t = np.asarray(t, dtype=np.float64)
    if len(times) == 1:
        return np.repeat(poses[:1], len(t), axis=0)
    j = np.searchsorted(times, t)
    i = np.clip(j, 1, len(times) - 1)
    t0, t1 = times[i - 1], times[i]
    dt = t1 - t0
    u = np.clip(np.where(dt > 0, (t - t0) / np.where(dt > 0, dt, 1.0), 0.0), 0.0, 1.0)
    p0, p1 = poses[i - 1], poses[i]
    out = np.empty((len(t), 3))
    out[:, :2] = p0[:, :2] + u[:, None] * (p1[:, :2] - p0[:, :2])
    out[:, 2] = wrap_angle(p0[:, 2] + u * wrap_angle(p1[:, 2] - p0[:, 2]))
    out[j == 0] = poses[0]  # at or before the first stamp: the track's ends as they are
    out[j == len(times)] = poses[-1]
    return out


def interpolate_pose(t: float, times: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """``interpolate_poses`` at one stamp (same interval rule and arithmetic, bit for bit),
    without the array overhead: the reader calls it once per scan."""
    n = len(times)
    i = int(np.searchsorted(times, t))
    if i == 0 or n == 1:
        return poses[0].copy()
    if i >= n:
        return poses[-1].copy()
    t0, t1 = times[i - 1], times[i]
    u = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
    p0, p1 = poses[i - 1], poses[i]
    dth = wrap_angle(p1[2] - p0[2])
    return np.array([p0[0] + u * (p1[0] - p0[0]), p0[1] + u * (p1[1] - p0[1]),
                     wrap_angle(p0[2] + u * dth)])


def yaw_to_quaternion(yaw: np.ndarray) -> np.ndarray:
    """Yaw-only quaternions ``(N, 4)`` as (qx, qy, qz, qw)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    z = np.zeros_like(yaw)
    return np.stack([z, z, np.sin(0.5 * yaw), np.cos(0.5 * yaw)], axis=-1)


def quaternion_to_yaw(qx: float, qy: float, qz: float, qw: float) -> float:
    """Heading of a quaternion (rotation about z; roll and pitch ignored)."""
    return float(np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz)))
