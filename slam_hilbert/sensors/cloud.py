"""3D observations: point clouds and the training samples of their rays (paper, section 2,
in 3D; the sampling rules are the 2D ones of ``scan``).

Each return is an occupied sample; free samples are drawn uniformly along the ray from
the sensor origin, about ``free_per_metre`` per metre, stopping ``hit_margin`` short of
the return. Returns beyond ``max_range`` are no-returns: free evidence along their
direction up to ``no_return_length`` only, never obstacles. Returns closer than
``min_range`` (drivers write (0, 0, 0) for a beam without a return) are dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..geometry.se3 import apply, rotation_log, skew
from .scan import SamplingConfig, free_along_rays


@dataclass
class CloudRecord:
    """One cloud: finite points ``(N, 3)`` in the sensor frame, the sensor's pose
    ``T_fixed_sensor`` (4×4) and base_link's ``T_fixed_base`` in the log's fixed frame;
    for SLAM the sensor's mounting ``T_base_sensor`` and the odometry ``T_odom_base``
    (base_link in its parent frame; None when the log has no base_link), and each
    point's time in the sweep when the driver gives it."""

    stamp: float
    points: np.ndarray
    frame_id: str
    sensor_pose: np.ndarray
    base_pose: np.ndarray
    mount: np.ndarray = field(default_factory=lambda: np.eye(4))
    odom_pose: np.ndarray | None = None
    point_times: np.ndarray | None = None  # s of each point after the first (a sweep)


@dataclass(frozen=True)
class CloudSamplingConfig(SamplingConfig):
    """How samples are drawn from 3D rays: the beam rules of ``SamplingConfig`` plus the
    sensor's range limits and voxel down-sampling (metres; ``voxel`` 0 keeps every return)."""

    max_range: float = 100.0
    min_range: float = 0.05
    voxel: float = 0.0
    budget: int = 4_000_000  # samples one cloud may give (``thin_points``)

    def __post_init__(self) -> None:
        super().__post_init__()
        if min(self.min_range, self.voxel) < 0 or not self.max_range > self.min_range:
            raise InputError("sampling lengths must be non-negative and max_range > min_range")


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied ``voxel``-sized cube: the centroid of the points in it (in
    the order of first appearance); ``voxel`` 0 returns the points unchanged."""
    if voxel <= 0 or len(points) == 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    counts = np.bincount(inverse)
    sums = np.stack([np.bincount(inverse, weights=points[:, d]) for d in range(3)], axis=1)
    order = np.argsort(first, kind="stable")
    return (sums / counts[:, None])[order]


def ray_samples(points: np.ndarray, sensor_pose: np.ndarray,
                cfg: CloudSamplingConfig | None = None,
                rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Labelled samples ``(M, 3)`` (fixed frame) and labels ``(M,)`` of the rays from the
    sensor to ``points`` ``(N, 3)`` (sensor frame), and counts of what was set aside
    (``too_close``, ``no_return``)."""
    cfg = cfg or CloudSamplingConfig()
    rng = rng if rng is not None else np.random.default_rng(0)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    r = np.linalg.norm(pts, axis=1)
    close = r < cfg.min_range
    far = ~close & (r > cfg.max_range)
    hits = apply(sensor_pose, pts[~close & ~far])
    hits = voxel_downsample(hits, cfg.voxel)
    origin = sensor_pose[:3, 3]
    ends = np.vstack([hits, apply(sensor_pose, pts[far] / r[far, None])])  # far: unit rays
    length = np.linalg.norm(ends - origin, axis=1)
    is_hit = np.arange(len(ends)) < len(hits)
    free_len = np.where(is_hit, np.maximum(length - cfg.hit_margin, 0.0),
                        min(cfg.no_return_length, cfg.max_range))
    ray, dist = free_along_rays(free_len, cfg.free_per_metre, rng)
    direction = (ends - origin) / np.maximum(length, 1e-12)[:, None]
    free = origin + direction[ray] * dist[:, None]
    X = np.vstack([hits, free])
    y = np.concatenate([np.ones(len(hits)), np.zeros(len(free))])
    return X, y, {"too_close": int(close.sum()), "no_return": int(far.sum())}


def deskewed(points: np.ndarray, times: np.ndarray, omega: np.ndarray,
             velocity: np.ndarray) -> np.ndarray:
    """A sweep's points ``(N, 3)``, each measured in the sensor's frame at its own time
    ``times`` (s after the sweep's first point), carried into the frame at the first
    point: the sensor moving at the constant body velocity ``omega`` (rad/s) and
    ``velocity`` (m/s), both in its own frame (first order in the motion over a sweep:
    R(ω t) p + v t). The rotation's axis is the same for every point, so Rodrigues'
    formula needs one cross-product matrix and a sine and cosine per point."""
    speed = float(np.linalg.norm(omega))
    rotated = points
    if speed > 1e-12:
        axis = omega / speed
        angle = times * speed
        c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
        across = points @ skew(axis).T  # axis × p
        along = (points @ axis)[:, None] * axis  # (axis · p) axis
        rotated = points * c + across * s + along * (1.0 - c)
    return rotated + times[:, None] * velocity[None, :]


def sweep_undone(points: np.ndarray, times: np.ndarray, motion: np.ndarray,
                 seconds: float) -> np.ndarray:
    """``deskewed`` for a sensor that moved by ``motion`` (4×4, in its own frame at the
    sweep's start) over ``seconds``, at a constant velocity."""
    return deskewed(points, times, rotation_log(motion[:3, :3]) / seconds,
                    motion[:3, 3] / seconds)
