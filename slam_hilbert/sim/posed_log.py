"""A 3D log of a lidar carried along given poses (any motion, any frame spacing): for
what a driving robot does not do — a hand-held sensor's sway, frames 0.5 s apart with
sharp turns between them — in a box world or in a real building's cells.

Layout as ``simulate_3d``'s: ``/points`` in the ``lidar`` frame (base_link's own here),
``/ground_truth``, the world attached, and, when given, odometry on ``/odom`` and
``/tf``; without it the log has no odometry at all.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry.se3 import (
    euler_to_quaternion,
    increment,
    invert,
    make_transform,
)
from .voxel_world import VoxelWorld
from .world3d import LidarSimConfig, World3D, lidar_directions, lidar_points, pose7

START_STAMP = 1000.0  # s: the first frame's stamp


def walked_poses(steps: list[tuple[float, float]], start: tuple[float, float, float],
                 height: float, sway: float = np.radians(8.0),
                 tilt: float = np.radians(2.0), seed: int = 0) -> np.ndarray:
    """True poses ``(F, 4, 4)`` of a sensor carried by a walker: one per ``(forward m,
    turn rad)`` step from ``start`` (x, y, heading), at ``height`` m, its heading swaying
    by up to ``sway`` while walking (a sine over frames) and tilted by roll and pitch
    drawn with std ``tilt`` (rad) at every frame."""
    rng = np.random.default_rng(seed)
    x, y, heading = start
    poses = []
    for k, (forward, turn) in enumerate(steps):
        heading += turn
        x += forward * np.cos(heading)
        y += forward * np.sin(heading)
        yaw = heading + (sway * np.sin(0.7 * k) if forward else 0.0)
        roll, pitch = rng.normal(0.0, tilt, 2)
        poses.append(make_transform(np.array([x, y, height]),
                                    euler_to_quaternion(roll, pitch, yaw)))
    return np.array(poses)


def drifting(poses: np.ndarray, trans_sigma: float, rot_sigma: float, seed: int = 0
             ) -> np.ndarray:
    """Odometry ``(F, 4, 4)`` of ``poses``: each true increment followed by a random
    step on the body side (std ``trans_sigma`` m and ``rot_sigma`` rad per axis), so
    every frame's relative error has exactly that size."""
    rng = np.random.default_rng(seed)
    odom = [poses[0].copy()]
    for k in range(1, len(poses)):
        walk = increment(np.concatenate([rng.normal(0, rot_sigma, 3),
                                         rng.normal(0, trans_sigma, 3)]))
        odom.append(odom[-1] @ (invert(poses[k - 1]) @ poses[k]) @ walk)
    return np.array(odom)


def write_posed_log(path: str | Path, world: World3D | VoxelWorld, poses: np.ndarray,
                    lidar: LidarSimConfig, frame_dt: float,
                    odometry: np.ndarray | None = None, seed: int = 0) -> int:
    """Write one cloud per true base_link pose ``(F, 4, 4)`` (world frame), ``frame_dt``
    s apart, with ``odometry`` ``(F, 4, 4)`` (T_odom_base) when given; returns the number
    of clouds. Frames are snapshots (no sweep)."""
    from ..io.cloud_log import VOXEL_WORLD_ATTACHMENT, WORLD3D_ATTACHMENT
    from ..io.mcap_writer import LogWriter

    rng = np.random.default_rng(seed)
    dirs = lidar_directions(lidar)
    with LogWriter(path) as w:
        w.write_tf3d(START_STAMP, "base_link", "lidar", np.zeros(3),
                     np.array([0.0, 0.0, 0.0, 1.0]), topic="/tf_static")
        if isinstance(world, VoxelWorld):
            w.write_attachment(VOXEL_WORLD_ATTACHMENT, world.to_bytes(),
                               media_type="application/x-npz", stamp=START_STAMP)
        else:
            w.write_attachment(WORLD3D_ATTACHMENT, world.to_json().encode(),
                               stamp=START_STAMP)
        for k, T in enumerate(poses):
            t = START_STAMP + k * frame_dt
            if odometry is not None:
                odom7 = pose7(odometry[k])
                w.write_odometry(t, odom7)
                w.write_tf3d(t, "odom", "base_link", odom7[:3], odom7[3:])
            w.write_odometry(t, pose7(T), topic="/ground_truth", frame_id="map")
            w.write_cloud(t, lidar_points(world, T, dirs, lidar, rng), frame_id="lidar",
                          height=lidar.rings)
    return len(poses)
