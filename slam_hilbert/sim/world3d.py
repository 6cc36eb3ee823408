"""A 3D simulator: worlds of boxes, vertical cylinders and planes, a robot driving a loop
with a rotating multi-beam lidar (16 rings by default), drifting odometry.

The log it writes is a 3D log as robots record them: ``/points`` PointCloud2 (organised,
rings × azimuths, NaN where a beam has no return, ``is_dense`` false), ``/tf`` map → odom
→ base_link (the odometry, and the correction that makes map → base_link the true pose),
``/tf_static`` base_link → lidar (offset and tilt), ``/odom`` and ``/ground_truth``
Odometry, and the world as the ``world3d.json`` attachment: the independent truth of the
tests (``World3D.occupied``).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry.se3 import (
    euler_to_quaternion,
    increment,
    invert,
    make_transform,
    matrix_to_quaternion,
    planar_transform,
)
from .world2d import World, drifting_odometry, route_poses


@dataclass
class World3D:
    """Solids in metres: ``boxes`` ``(B, 6)`` axis-aligned (x0 y0 z0 x1 y1 z1),
    ``cylinders`` ``(C, 5)`` vertical (cx cy radius z0 z1), ``planes`` ``(P, 4)``
    half-spaces n·x ≤ d (n a unit normal; the floor is n = (0, 0, 1), d = 0), and a
    closed driving ``route`` ``(K, 2)`` on the floor."""

    name: str
    boxes: np.ndarray
    cylinders: np.ndarray
    planes: np.ndarray
    route: np.ndarray

    def to_json(self) -> str:
        return json.dumps({"name": self.name, "boxes": self.boxes.tolist(),
                           "cylinders": self.cylinders.tolist(),
                           "planes": self.planes.tolist(), "route": self.route.tolist()})

    @classmethod
    def from_json(cls, text: str | dict) -> World3D:
        d = json.loads(text) if isinstance(text, str) else text
        return cls(d["name"], *(np.asarray(d[k], float).reshape(-1, n) for k, n in
                                (("boxes", 6), ("cylinders", 5), ("planes", 4),
                                 ("route", 2))))

    def signed_distance(self, pts: np.ndarray) -> np.ndarray:
        """Signed distance (m) from points ``(N, 3)`` to the nearest solid (negative
        inside); exact for boxes, cylinders and half-spaces."""
        out = np.full(len(pts), np.inf)
        for s in range(0, len(pts), 8192):
            p = pts[s : s + 8192]
            d = [np.full(len(p), np.inf)]
            if len(self.boxes):
                lo, hi = self.boxes[:, :3], self.boxes[:, 3:]
                c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
                q = np.abs(p[:, None, :] - c[None]) - h[None]
                outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
                d.append((outside + np.minimum(q.max(-1), 0.0)).min(1))
            if len(self.cylinders):
                cy = self.cylinders
                radial = np.hypot(p[:, None, 0] - cy[None, :, 0],
                                  p[:, None, 1] - cy[None, :, 1]) - cy[None, :, 2]
                zc, zh = 0.5 * (cy[:, 3] + cy[:, 4]), 0.5 * (cy[:, 4] - cy[:, 3])
                axial = np.abs(p[:, None, 2] - zc[None]) - zh[None]
                q = np.stack([radial, axial], -1)
                d.append((np.linalg.norm(np.maximum(q, 0.0), axis=-1)
                          + np.minimum(q.max(-1), 0.0)).min(1))
            if len(self.planes):
                d.append((p @ self.planes[:, :3].T - self.planes[:, 3]).min(1))
            out[s : s + 8192] = np.min(d, axis=0)
        return out

    def occupied(self, pts: np.ndarray, within: float = 0.05) -> np.ndarray:
        """True occupancy: inside a solid or within ``within`` m of its surface."""
        return self.signed_distance(pts) <= within

    def raycast(self, origin: np.ndarray, dirs: np.ndarray, max_range: float) -> np.ndarray:
        """Exact range along unit directions ``(R, 3)`` from ``origin`` to the first
        surface (inf beyond ``max_range`` or without a hit)."""
        o = np.asarray(origin, float)
        best = np.full(len(dirs), np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            if len(self.boxes):  # slabs
                inv = 1.0 / dirs
                t0 = (self.boxes[None, :, :3] - o) * inv[:, None, :]
                t1 = (self.boxes[None, :, 3:] - o) * inv[:, None, :]
                near = np.nanmax(np.minimum(t0, t1), axis=-1)
                far = np.nanmin(np.maximum(t0, t1), axis=-1)
                ok = (near <= far) & (near > 1e-9)
                best = np.minimum(best, np.where(ok, near, np.inf).min(1))
            if len(self.cylinders):
                cy = self.cylinders
                dx, dy = dirs[:, None, 0], dirs[:, None, 1]
                ox, oy = o[0] - cy[None, :, 0], o[1] - cy[None, :, 1]
                a = dx * dx + dy * dy
                b = 2 * (ox * dx + oy * dy)
                c = ox * ox + oy * oy - cy[None, :, 2] ** 2
                disc = b * b - 4 * a * c
                t = (-b - np.sqrt(disc)) / (2 * a)
                z = o[2] + t * dirs[:, None, 2]
                ok = (disc >= 0) & (t > 1e-9) & (z >= cy[None, :, 3]) & (z <= cy[None, :, 4])
                best = np.minimum(best, np.where(ok, t, np.inf).min(1))
                for zc in (3, 4):  # end caps
                    t = (cy[None, :, zc] - o[2]) / dirs[:, None, 2]
                    x = ox + t * dx
                    y = oy + t * dy
                    ok = (t > 1e-9) & (x * x + y * y <= cy[None, :, 2] ** 2)
                    best = np.minimum(best, np.where(ok, t, np.inf).min(1))
            if len(self.planes):
                n, dd = self.planes[:, :3], self.planes[:, 3]
                den = dirs @ n.T
                t = (dd[None] - o @ n.T) / den
                ok = (den < 0) & (t > 1e-9)
                best = np.minimum(best, np.where(ok, t, np.inf).min(1))
        return np.where(best <= max_range, best, np.inf)


def _walls(x0, y0, x1, y1, height, thick=0.2) -> list[list[float]]:
    return [[x0, y0, 0, x1, y0 + thick, height], [x0, y1 - thick, 0, x1, y1, height],
            [x0, y0, 0, x0 + thick, y1, height], [x1 - thick, y0, 0, x1, y1, height]]


def warehouse_world() -> World3D:
    """A 24 × 16 m hall, 3 m high: outer walls, two rows of shelves, pillars, a table on
    four thin legs, a low crate and a ramp-like step; the route loops round the shelves."""
    boxes = _walls(0, 0, 24, 16, 3.0)
    boxes += [[5, 6, 0, 11, 7, 2.2], [13, 6, 0, 19, 7, 1.6],  # shelf rows
              [5, 9, 0, 11, 10, 1.2], [13, 9, 0, 19, 10, 2.6],
              [2.0, 12.5, 0.72, 3.6, 13.5, 0.78],  # table top
              [20.5, 2.0, 0, 21.5, 3.0, 0.5],  # crate
              [11.5, 12.8, 0, 12.5, 13.2, 1.0]]  # box post
    legs = [[2.05, 12.55], [3.55, 12.55], [2.05, 13.45], [3.55, 13.45]]
    cylinders = [[x, y, 0.03, 0.0, 0.72] for x, y in legs]
    cylinders += [[8, 3, 0.25, 0, 3.0], [16, 3, 0.25, 0, 3.0], [8, 13, 0.25, 0, 3.0],
                  [16, 13, 0.25, 0, 3.0], [12, 8, 0.15, 0, 1.8]]
    planes = [[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, -1.0, -3.0]]  # floor, ceiling at 3 m
    route = np.array([[3, 3], [21, 3], [21, 8], [21, 13], [3, 13], [3, 8]], float)
    return World3D("warehouse", np.asarray(boxes, float), np.asarray(cylinders, float),
                   np.asarray(planes, float), route)


def aisles_world() -> World3D:
    """A 48 × 30 m hall, 5 m high, with three rows of racks (each of sections of
    different heights, so an aisle is not the same everywhere), pillars and pallets; the
    route runs down all four aisles in turn and back along the left wall to the start:
    204 m, crossing its own path at the left end of the middle aisles."""
    boxes = _walls(0, 0, 48, 30, 5.0)
    heights = ([2.5, 4.0, 1.8, 3.2, 2.2], [3.6, 1.5, 2.8, 4.2, 2.0], [1.9, 3.0, 4.4, 2.4, 3.4])
    for row, y in enumerate((6.25, 12.75, 19.25)):
        for sec, h in enumerate(heights[row]):
            x0 = 7.0 + sec * 7.0
            boxes.append([x0, y - 0.5, 0, x0 + 6.4, y + 0.5, h])
    boxes += [[46.0, 24.0, 0, 47.5, 25.5, 1.2], [23.0, 26.5, 0, 24.2, 27.7, 0.9],
              [1.0, 17.0, 0, 2.0, 18.5, 1.6], [30.0, 1.0, 0, 31.5, 1.8, 2.0]]  # pallets
    cylinders = [[x, y, 0.3, 0, 5.0] for x, y in
                 ((14, 28.5), (28, 28.5), (42, 28.5), (46.5, 16), (10, 1.2), (38, 1.2))]
    planes = [[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, -1.0, -5.0]]
    lanes = (3.0, 9.5, 16.0, 22.5)
    right, left = 45.5, 3.5
    route = [[left, lanes[0]], [right, lanes[0]], [right, lanes[1]], [left, lanes[1]],
             [left, lanes[2]], [right, lanes[2]], [right, lanes[3]], [left, lanes[3]]]
    return World3D("aisles", np.asarray(boxes, float), np.asarray(cylinders, float),
                   np.asarray(planes, float), np.asarray(route, float))


def offices_world() -> World3D:
    """A 30 m corridor, 2.4 m wide and 2.6 m high, between two rows of six 5 × 5 m
    offices, most doors open (1 m gaps), each office furnished differently (desks,
    cabinets, chairs, a plant; drawn from a fixed seed): a corridor that is degenerate
    along its axis but for door frames and what is seen through the doors, as real
    office floors are. The route walks the corridor and back."""
    rng = np.random.default_rng(7)
    h, boxes, cylinders = 2.6, [], []
    boxes += [[-0.2, -5.2, 0, 0, 7.8, h], [30, -5.2, 0, 30.2, 7.8, h],  # end walls
              [-0.2, -5.2, 0, 30.2, -5.0, h], [-0.2, 7.6, 0, 30.2, 7.8, h]]  # outer walls
    for side, (y0, y1) in enumerate(((-0.2, 0.0), (2.4, 2.6))):  # corridor walls, doors
        x = 0.0
        for room in range(6):
            door = 5.0 * room + 1.5 + rng.uniform(0, 2.0)
            closed = (room + side) % 4 == 3
            if not closed:
                boxes.append([x, y0, 0, door, y1, h])
                x = door + 1.0
            boxes.append([5.0 * room + 4.9, -5.0 if side == 0 else 2.6, 0,
                          5.0 * room + 5.1, 0.0 if side == 0 else 7.6, h])  # partitions
        boxes.append([x, y0, 0, 30.0, y1, h])
        for room in range(6):  # furniture
            ox, oy = 5.0 * room, (-5.0 if side == 0 else 2.6)
            for _ in range(rng.integers(2, 5)):
                kind = rng.integers(3)
                cx, cy = ox + rng.uniform(0.9, 4.1), oy + rng.uniform(0.9, 4.1)
                if kind == 0:  # a desk, turned either way
                    wx, wy = (1.6, 0.8) if rng.random() < 0.5 else (0.8, 1.6)
                    boxes.append([cx - wx / 2, cy - wy / 2, 0.7, cx + wx / 2, cy + wy / 2,
                                  0.75])
                    cylinders += [[cx + sx * (wx / 2 - 0.05), cy + sy * (wy / 2 - 0.05),
                                   0.03, 0.0, 0.7] for sx in (-1, 1) for sy in (-1, 1)]
                elif kind == 1:  # a cabinet
                    boxes.append([cx - 0.25, cy - 0.5, 0, cx + 0.25, cy + 0.5,
                                  rng.uniform(0.8, 2.0)])
                else:  # a chair, a bin, a plant
                    cylinders.append([cx, cy, rng.uniform(0.15, 0.35), 0.0,
                                      rng.uniform(0.4, 1.2)])
    planes = [[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, -1.0, -h]]
    route = np.array([[1.5, 1.2], [28.5, 1.2]], float)
    return World3D("offices", np.asarray(boxes, float), np.asarray(cylinders, float),
                   np.asarray(planes, float), route)


WORLDS_3D = {"warehouse": warehouse_world, "aisles": aisles_world, "offices": offices_world}


@dataclass
class LidarSimConfig:
    """Robot, lidar and odometry noise (SI units, radians). The lidar sits at
    ``mount_xyz`` on base_link, tilted by ``mount_rpy`` (roll, pitch, yaw)."""

    world: str = "warehouse"
    duration: float = 40.0
    speed: float = 0.8
    scan_rate: float = 10.0  # Hz, a real lidar's
    odom_rate: float = 20.0
    rings: int = 16
    fov_up: float = np.radians(15.0)
    fov_down: float = np.radians(-15.0)
    azimuths: int = 360
    max_range: float = 30.0
    range_noise: float = 0.01
    dropout: float = 0.01
    odom_trans_noise: float = 0.02
    odom_rot_noise: float = 0.02
    odom_rot_per_metre: float = 0.005
    heading_bias: float = 0.0015
    mount_xyz: tuple[float, float, float] = (0.2, 0.0, 0.6)
    mount_rpy: tuple[float, float, float] = (0.0, np.radians(8.0), 0.0)
    seed: int = 0
    smoothing: float = 1.0
    wheel_radius_bias: float = 0.0  # fraction, as ``SimConfig.wheel_radius_bias``
    # a 6-DoF random walk on the odometry, one step per cloud (std of each axis, m / rad):
    # odometry far worse than wheels', for testing what scan matching recovers
    odom_walk_trans: float = 0.0
    odom_walk_rot: float = 0.0
    # a spinning lidar's sweep: each azimuth column measured at its own time while the
    # robot moves (motion-distorted clouds), with the time in an Ouster ``t`` field (ns
    # after the sweep's first column, which the cloud's stamp is); off: every beam of a
    # cloud at its stamp
    sweep: bool = False


# common lidars: rings, azimuth steps, vertical field of view (rad), range (m)
LIDAR_MODELS = {
    "vlp16": {"rings": 16, "azimuths": 360, "fov_up": np.radians(15.0),
              "fov_down": np.radians(-15.0), "max_range": 30.0},
    "os1-64": {"rings": 64, "azimuths": 1024, "fov_up": np.radians(22.5),
               "fov_down": np.radians(-22.5), "max_range": 60.0, "sweep": True},
}


def lidar_model(name: str) -> dict:
    """The ``LidarSimConfig`` fields of a lidar in ``LIDAR_MODELS``."""
    if name not in LIDAR_MODELS:
        raise InputError(f"unknown lidar {name!r}; choose one of {sorted(LIDAR_MODELS)}")
    return dict(LIDAR_MODELS[name])


def lidar_directions(cfg: LidarSimConfig) -> np.ndarray:
    """Unit beam directions ``(rings · azimuths, 3)`` in the lidar frame, ring-major."""
    elev = np.linspace(cfg.fov_down, cfg.fov_up, cfg.rings)
    az = 2 * np.pi * np.arange(cfg.azimuths) / cfg.azimuths
    e, a = np.meshgrid(elev, az, indexing="ij")
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)


def lidar_points(world: World3D, sensor_pose: np.ndarray, dirs: np.ndarray,
                 cfg: LidarSimConfig, rng: np.random.Generator) -> np.ndarray:
    """One sweep ``(R, 3)`` in the lidar frame: noisy returns, NaN rows without one."""
    r = world.raycast(sensor_pose[:3, 3], dirs @ sensor_pose[:3, :3].T, cfg.max_range)
    r = r + rng.normal(0, cfg.range_noise, r.shape)
    r[rng.random(r.shape) < cfg.dropout] = np.nan
    r[~np.isfinite(r)] = np.nan
    return dirs * r[:, None]


SWEEP_SLICES = 32  # azimuth slices of a sweep that share one sensor pose (~3 ms at 10 Hz)


def _sweep(world: World3D, planar: World, cfg: LidarSimConfig, t: float,
           mount: np.ndarray, dirs: np.ndarray, rng: np.random.Generator
           ) -> tuple[np.ndarray, np.ndarray]:
    """One motion-distorted sweep starting at ``t``: column ``a`` of ``A`` measured at
    ``t + a / (A · scan_rate)`` from the sensor's true pose then, in that pose's frame;
    returns the points ``(R, 3)`` (ring-major, NaN without a return) and their times
    after ``t``."""
    col = np.tile(np.arange(cfg.azimuths), cfg.rings)  # ring-major, as lidar_directions
    times = col / (cfg.azimuths * cfg.scan_rate)
    slice_of = col * SWEEP_SLICES // cfg.azimuths
    mid = (np.arange(SWEEP_SLICES) + 0.5) / (SWEEP_SLICES * cfg.scan_rate)
    poses = route_poses(planar, cfg, t + mid)
    pts = np.empty((len(dirs), 3))
    for k, pose in enumerate(poses):
        rows = slice_of == k
        pts[rows] = lidar_points(world, planar_transform(pose) @ mount, dirs[rows], cfg, rng)
    return pts, times


MAX_SIM_BYTES = 8 * 2**30  # bytes of clouds a simulated 3D log may hold


def simulate_3d(out: str | Path, cfg: LidarSimConfig | None = None) -> dict:
    """Drive the robot and write a 3D MCAP log (layout in the module docstring)."""
    from ..io.cloud_log import WORLD3D_ATTACHMENT
    from ..io.mcap_writer import LogWriter

    cfg = cfg or LidarSimConfig()
    if cfg.world not in WORLDS_3D:
        raise InputError(f"unknown 3D world {cfg.world!r}; choose one of {sorted(WORLDS_3D)}")
    if cfg.duration <= 0 or cfg.rings < 1 or cfg.azimuths < 1:
        raise InputError("duration must be > 0, rings and azimuths >= 1")
    size = cfg.duration * cfg.scan_rate * cfg.rings * cfg.azimuths * 12  # float32 x y z
    if size > MAX_SIM_BYTES:
        raise InputError(f"{cfg.duration:g} s of a {cfg.rings} x {cfg.azimuths} lidar at "
                         f"{cfg.scan_rate:g} Hz is ~{size / 2**30:,.1f} GiB of clouds (at most "
                         f"{MAX_SIM_BYTES / 2**30:.0f} GiB): simulate "
                         f"{MAX_SIM_BYTES / size * cfg.duration:,.0f} s or less")
    world = WORLDS_3D[cfg.world]()
    rng = np.random.default_rng(cfg.seed)
    t_odom = np.arange(0, cfg.duration, 1.0 / cfg.odom_rate)
    planar = World(world.name, np.zeros((0, 4)), world.route)
    truth = route_poses(planar, cfg, t_odom)  # uses route, speed, smoothing
    odom = drifting_odometry(truth, cfg, rng)
    per = max(1, round(cfg.odom_rate / cfg.scan_rate))
    mount_q = euler_to_quaternion(*cfg.mount_rpy)
    mount = make_transform(np.asarray(cfg.mount_xyz, float), mount_q)
    dirs = lidar_directions(cfg)
    t0 = 1000.0
    n_clouds = 0
    with LogWriter(out) as w:
        w.write_tf3d(t0, "base_link", "lidar", np.asarray(cfg.mount_xyz, float), mount_q,
                     topic="/tf_static")
        w.write_metadata("slam_hilbert.sim3d", {k: str(v) for k, v in asdict(cfg).items()})
        w.write_attachment(WORLD3D_ATTACHMENT, world.to_json().encode(), stamp=t0)
        walk = np.eye(4)
        for k, t in enumerate(t_odom):
            if k % per == 0 and k and (cfg.odom_walk_trans or cfg.odom_walk_rot):
                walk = walk @ increment(np.concatenate([
                    rng.normal(0, cfg.odom_walk_rot, 3), rng.normal(0, cfg.odom_walk_trans, 3)]))
            T_odom = planar_transform(odom[k]) @ walk  # on the body: each cloud's error
            T_true = planar_transform(truth[k])
            odom7, correction7 = pose7(T_odom), pose7(T_true @ invert(T_odom))
            w.write_odometry(t0 + t, odom7)
            w.write_tf3d(t0 + t, "odom", "base_link", odom7[:3], odom7[3:])
            w.write_tf3d(t0 + t, "map", "odom", correction7[:3], correction7[3:])
            if k % per == 0:
                w.write_odometry(t0 + t, pose7(T_true), topic="/ground_truth", frame_id="map")
                if cfg.sweep:
                    pts, times = _sweep(world, planar, cfg, t, mount, dirs, rng)
                    w.write_cloud(t0 + t, pts, frame_id="lidar", height=cfg.rings,
                                  extra={"t": np.round(times * 1e9).astype(np.uint32)})
                else:
                    pts = lidar_points(world, T_true @ mount, dirs, cfg, rng)
                    w.write_cloud(t0 + t, pts, frame_id="lidar", height=cfg.rings)
                n_clouds += 1
    return {"scans": n_clouds, "world": world.name, "duration_s": cfg.duration,
            "rays_per_cloud": len(dirs)}


def pose7(T: np.ndarray) -> np.ndarray:
    """A 4×4 transform as (x y z, qx qy qz qw), as odometry messages and TF carry it."""
    return np.concatenate([T[:3, 3], matrix_to_quaternion(T[:3, :3])])
