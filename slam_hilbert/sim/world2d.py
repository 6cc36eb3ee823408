"""A 2D simulator: worlds of wall segments, a robot driving loops, a laser, drifting odometry.

It makes the bundled demo log and gives tests an independent truth: the exact geometry
(``World.occupied``) and the true trajectory (``/ground_truth``). Ray casting is exact
against the segments and vectorised over beams × segments.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from functools import cached_property
from itertools import pairwise
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry.se2 import compose, wrap_angle

WALL_HALF_THICKNESS = 0.05  # metres: a point this close to a wall is occupied


@dataclass
class World:
    """Wall segments ``(M, 4)`` as x0 y0 x1 y1 (metres) and a closed driving route."""

    name: str
    segments: np.ndarray
    route: np.ndarray  # (K, 2) waypoints of one lap, closed implicitly

    def to_json(self) -> str:
        return json.dumps({"name": self.name, "segments": self.segments.tolist(),
                           "route": self.route.tolist(),
                           "wall_half_thickness": WALL_HALF_THICKNESS})

    @classmethod
    def from_json(cls, text: str | dict) -> World:
        d = json.loads(text) if isinstance(text, str) else text
        return cls(d["name"], np.asarray(d["segments"], float), np.asarray(d["route"], float))

    def distance(self, pts: np.ndarray, within: float = np.inf) -> np.ndarray:
        """Distance (m) from each point ``(N, 2)`` to the nearest wall; with ``within``,
        exact up to that distance and inf beyond (in large worlds only the walls near
        each 32 m block of points are then measured: the labels of a test set need no
        more)."""
        pts = np.asarray(pts, dtype=np.float64)
        if len(self.segments) <= 64 or not np.isfinite(within):
            out = self._distance_to(self.segments, pts)
            return np.where(out <= within, out, np.inf)
        out = np.full(len(pts), np.inf)
        lo, hi = self._boxes
        cells = np.floor(pts / 32.0)
        order = np.lexsort((cells[:, 1], cells[:, 0]))
        starts = np.flatnonzero(np.r_[True, (np.diff(cells[order], axis=0) != 0).any(1)])
        for idx in np.split(order, starts[1:]):
            q = pts[idx]  # one block: the walls whose box comes within ``within`` of it
            near = ((lo <= q.max(0) + within) & (hi >= q.min(0) - within)).all(1)
            if near.any():
                out[idx] = self._distance_to(self.segments[near], q)
        return np.where(out <= within, out, np.inf)

    @cached_property
    def _boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """Each wall's bounding box, lower and upper corners ``(M, 2)``."""
        p0, p1 = self.segments[:, :2], self.segments[:, 2:]
        return np.minimum(p0, p1), np.maximum(p0, p1)

    @staticmethod
    def _distance_to(segments: np.ndarray, pts: np.ndarray) -> np.ndarray:
        p0, d = segments[:, :2], segments[:, 2:] - segments[:, :2]
        out = np.full(len(pts), np.inf)
        for s in range(0, len(pts), 4096):
            q = pts[s : s + 4096, None, :] - p0[None]
            u = np.clip((q * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0, 1)
            out[s : s + 4096] = np.linalg.norm(q - u[..., None] * d, axis=-1).min(1)
        return out

    def occupied(self, pts: np.ndarray, half_thickness: float = WALL_HALF_THICKNESS):
        """True occupancy of points ``(N, 2)``: within ``half_thickness`` of a wall."""
        return self.distance(pts) <= half_thickness

    def raycast(self, origin: np.ndarray, angles: np.ndarray, max_range: float) -> np.ndarray:
        """Exact range to the first wall along each world-frame angle (inf if none)."""
        d = np.column_stack([np.cos(angles), np.sin(angles)])  # (B, 2)
        p0, p1 = self.segments[:, :2], self.segments[:, 2:]
        if len(p0) > 64:  # large worlds: only the walls whose bounding box is in range
            lo, hi = self._boxes
            gap = np.maximum(lo - origin[:2], origin[:2] - hi)
            near = np.hypot(*np.maximum(gap, 0.0).T) <= max_range
            p0, p1 = p0[near], p1[near]
        e = p1 - p0  # (M, 2)
        w = p0 - origin[:2]  # (M, 2)
        den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]  # (B, M)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[None, :, 0] * e[None, :, 1] - w[None, :, 1] * e[None, :, 0]) / den
            u = (w[None, :, 0] * d[:, None, 1] - w[None, :, 1] * d[:, None, 0]) / den
        ok = (np.abs(den) > 1e-12) & (t > 1e-9) & (u >= 0) & (u <= 1)
        r = np.where(ok, t, np.inf).min(axis=1, initial=np.inf)
        return np.where(r <= max_range, r, np.inf)


def _box(x0, y0, x1, y1) -> list[list[float]]:
    return [[x0, y0, x1, y0], [x1, y0, x1, y1], [x1, y1, x0, y1], [x0, y1, x0, y0]]


def _wall_with_door(x0, y0, x1, y1, at: float, width: float = 1.0) -> list[list[float]]:
    """A straight wall with a door gap centred at fraction ``at`` of its length."""
    p, q = np.array([x0, y0], float), np.array([x1, y1], float)
    L = np.linalg.norm(q - p)
    u = (q - p) / L
    a, b = p + u * (at * L - width / 2), p + u * (at * L + width / 2)
    return [[*p, *a], [*b, *q]]


def office_world() -> World:
    """A 24 × 16 m office floor: a ring corridor around a central block, rooms off it."""
    segs: list[list[float]] = []
    segs += _box(0, 0, 24, 16)  # outer walls
    # central block (corridor ring around it) with doors at x = 8 south and north
    segs += _wall_with_door(4, 4, 20, 4, 0.25)
    segs += _wall_with_door(4, 12, 20, 12, 0.25)
    segs += [[4, 4, 4, 12], [20, 4, 20, 12]]
    # four rooms inside it; the left pair shares a door on x = 8
    segs += _wall_with_door(4, 8, 12, 8, 0.5)
    segs += [[12, 4, 12, 12]]
    segs += _wall_with_door(12, 8, 20, 8, 0.3)
    # furniture and pillars in the corridor ring (structure for scan matching)
    for cx, cy in [(1, 1), (23, 1), (23, 15), (1, 15), (12, 0.7), (12, 15.3)]:
        segs += _box(cx - 0.3, cy - 0.3, cx + 0.3, cy + 0.3)
    segs += [[0, 6, 1.5, 6], [22.5, 10, 24, 10], [8, 16, 8, 15], [16, 0, 16, 1]]
    # a figure of eight: the east ring, down through the rooms, the west ring, down again
    route = np.array([[8, 2], [19, 2], [22, 4.5], [22, 11.5], [19, 14], [8, 14], [8, 8],
                      [8, 2], [5, 2], [2, 4.5], [2, 11.5], [5, 14], [8, 14], [8, 8]], float)
    return World("office", np.asarray(segs, float), route)


def campus_world() -> World:
    """A 60 × 40 m outdoor-like world: sparse buildings and short walls along a loop road."""
    segs: list[list[float]] = []
    for x0, y0, x1, y1 in [(8, 8, 20, 16), (28, 6, 34, 14), (42, 10, 52, 18), (10, 24, 18, 32),
                           (26, 24, 36, 34), (44, 26, 50, 32)]:
        segs += _box(x0, y0, x1, y1)
    segs += [[0, 0, 60, 0], [0, 40, 60, 40], [0, 0, 0, 40], [60, 0, 60, 40]]
    route = np.array([[4, 4], [4, 20], [4, 36], [22, 36], [40, 36], [56, 36], [56, 20],
                      [56, 4], [38, 4], [22, 4]], float)
    road = World("road", np.hstack([route, np.roll(route, -1, axis=0)]), route)
    rng = np.random.default_rng(11)
    trees = rng.uniform([2, 2], [58, 38], (60, 2))
    trees = trees[road.distance(trees) > 2.0][:25]  # trees and posts off the road
    for c in trees:
        segs += _box(c[0] - 0.2, c[1] - 0.2, c[0] + 0.2, c[1] + 0.2)
    return World("campus", np.asarray(segs, float), route)


def district_world() -> World:
    """A 540 × 250 m campus district (the extent of a large real building log): a grid
    of streets with buildings in every block and posts along the streets; the route, a
    2 km lap, runs round the district and back through its middle, so the far side is
    seen again only after a kilometre."""
    xs, ys = [8.0, 95.0, 182.0, 270.0, 357.0, 445.0, 532.0], [8.0, 125.0, 242.0]
    rng = np.random.default_rng(17)
    segs: list[list[float]] = _box(0, 0, 540, 250)
    for (x0, x1), (y0, y1) in ((xb, yb) for xb in pairwise(xs) for yb in pairwise(ys)):
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2  # each block: four buildings, 7 m back,
        for west in (True, False):  # of their own depth towards the yard between them
            for south in (True, False):
                ix = rng.uniform(2, 0.4 * (x1 - x0))  # the yard side, set back
                iy = rng.uniform(2, 0.4 * (y1 - y0))
                bx = (x0 + 7, cx - ix) if west else (cx + ix, x1 - 7)
                by = (y0 + 7, cy - iy) if south else (cy + iy, y1 - 7)
                segs += _box(bx[0], by[0], bx[1], by[1])
    for y in ys:  # posts along the streets, uneven, either side
        for x in np.arange(20.0, 530.0, 23.0) + rng.uniform(-4, 4, 23):
            c = (x, y + rng.choice([-1, 1]) * rng.uniform(3.5, 5.0))
            segs += _box(c[0] - 0.25, c[1] - 0.25, c[0] + 0.25, c[1] + 0.25)
    for x in xs:
        for y in np.arange(20.0, 240.0, 23.0) + rng.uniform(-4, 4, 10):
            c = (x + rng.choice([-1, 1]) * rng.uniform(3.5, 5.0), y)
            segs += _box(c[0] - 0.25, c[1] - 0.25, c[0] + 0.25, c[1] + 0.25)
    route = np.array([[8, 8], [532, 8], [532, 242], [8, 242], [8, 125], [270, 125],
                      [270, 8]], float)
    return World("district", np.asarray(segs, float), route)


def _row_of_rooms(identical: bool) -> World:
    """A 32 × 12 m floor: a corridor loop around a block, four rooms off the north side.

    With ``identical`` the rooms are copies of one another (same door, same furniture):
    every room looks like a loop closure with every other, the trap a matcher must not
    fall into. Otherwise each room has its own furniture."""
    segs: list[list[float]] = []
    segs += _box(0, 0, 32, 12)
    segs += _box(4, 3, 28, 5)  # the central block; corridor 3 m wide around it
    rng = np.random.default_rng(5)
    for i in range(4):
        x0 = 4 + 6 * i
        segs += _wall_with_door(x0, 8, x0 + 6, 8, 0.5, 1.2)  # room front with a door
        segs += [[x0, 8, x0, 12]]
        furniture = [(1.0, 2.5), (4.5, 3.0)] if identical else [
            tuple(rng.uniform([0.8, 1.8], [5.2, 3.2])) for _ in range(2)]
        for fx, fy in furniture:
            segs += _box(x0 + fx - 0.3, 8 + fy - 0.3, x0 + fx + 0.3, 8 + fy + 0.3)
    segs += [[28, 8, 28, 12]]
    route = np.array([[2, 1.5], [30, 1.5], [30, 6.5], [2, 6.5]], float)
    return World("twin_rooms" if identical else "distinct_rooms", np.asarray(segs, float),
                 route)


def _ring_shell() -> tuple[list[list[float]], np.ndarray]:
    """Walls of a 100 × 62 m building with a 6 m corridor round its central block, and
    the 300 m route along the corridor's middle."""
    segs = _box(0, 0, 100, 62) + _box(6, 6, 94, 56)
    return segs, np.array([[3, 3], [97, 3], [97, 59], [3, 59]], float)


def ring_world() -> World:
    """A 100 × 62 m corridor ring, 6 m wide, around one block: a 300 m lap whose start
    is seen again only at its end (the late return after a long excursion). Pillars
    every 9 m on alternating sides, recesses and side rooms make the corridor's stretches
    tell apart (no two alike), as in real buildings; the long straight runs still leave
    odometry bias to accumulate."""
    segs, route = _ring_shell()
    rng = np.random.default_rng(23)
    lap = np.vstack([route, route[:1]])
    for a, b in pairwise(lap):
        length = float(np.linalg.norm(b - a))
        u = (b - a) / length
        n = np.array([-u[1], u[0]])
        for k, d in enumerate(np.arange(6.0, length - 4.0, 9.0)):
            side = 1 if k % 2 else -1
            offset = side * rng.uniform(1.6, 2.4)
            c = a + u * (d + rng.uniform(-1.5, 1.5)) + n * offset
            size = rng.uniform(0.2, 0.5)
            segs += _box(c[0] - size, c[1] - size, c[0] + size, c[1] + size)
    segs += [[20, 62, 20, 60.5], [47, 62, 47, 60.5], [70, 0, 70, 1.5]]  # wall notches
    return World("ring", np.asarray(segs, float), route)


def plain_ring_world() -> World:
    """The ring's corridor with bare walls: nothing along its straight 88 m and 50 m
    runs tells one stretch from the next, so scan matching fixes the across-corridor
    position and heading but not the distance travelled along it (a hospital or office
    corridor). Only the four corners, and a few pillars by the start, are landmarks."""
    segs, route = _ring_shell()
    for cx, cy in [(9.0, 1.2), (14.0, 4.8), (1.2, 10.0)]:  # by the start only
        segs += _box(cx - 0.3, cy - 0.3, cx + 0.3, cy + 0.3)
    return World("plain_ring", np.asarray(segs, float), route)


def excursion_world() -> World:
    """A furnished start room, a bare 4 m corridor 100 m out, a furnished far room, and a
    furnished corridor back to the start, walled off from the bare one: on the way out
    matching cannot fix the distance along the corridor (biased wheels move the estimate
    metres along it), on the way back it can, and the start room is seen again only at
    the end of the 230 m lap (the late return)."""
    segs: list[list[float]] = []
    segs += _box(0, 0, 124, 16)  # outer shell
    segs += [[12, 4, 112, 4], [12, 6, 112, 6]]  # the wall pair between the corridors
    rng = np.random.default_rng(31)
    for x0, x1 in [(0.5, 11.5), (112.5, 123.5)]:  # the two rooms: boxes and pillars
        for _ in range(10):
            c = rng.uniform([x0 + 0.8, 1.0], [x1 - 0.8, 15.0])
            if min(abs(c[1] - 2.0), abs(c[1] - 11.0), abs(c[0] - 4.0),
                   abs(c[0] - 118.0)) < 1.3:
                continue  # keep the route clear
            size = rng.uniform(0.2, 0.6)
            segs += _box(c[0] - size, c[1] - size, c[0] + size, c[1] + size)
    for x in np.arange(16.0, 110.0, 5.5):  # the way back: posts on both sides, uneven
        y = 7.2 if int(x) % 2 else 14.8
        size = rng.uniform(0.15, 0.4)
        segs += _box(x + rng.uniform(-1, 1) - size, y - size, x + size, y + size)
    # the start room's fixed furniture, in view both leaving along y = 2 and returning
    # down x = 4 (the random boxes above mostly fall behind one view or the other, which
    # left the return's matches degenerate along x even at the true pose)
    segs += _box(6.8, 0.0, 8.0, 1.0) + _box(10.4, 0.0, 10.55, 1.2)  # cabinet, partition
    segs += _box(8.95, 3.45, 9.45, 3.95) + _box(6.2, 5.2, 6.8, 5.8)  # two pillars
    route = np.array([[4, 2], [118, 2], [118, 11], [4, 11]], float)
    return World("excursion", np.asarray(segs, float), route)


def hall_world() -> World:
    """A 40 × 30 m hall with six pillars: from its middle a short-range laser sees a
    pillar or two and little else (the degenerate-matching case)."""
    segs: list[list[float]] = []
    segs += _box(0, 0, 40, 30)
    for cx, cy in [(10, 8), (20, 8), (30, 8), (10, 22), (20, 22), (30, 22)]:
        segs += _box(cx - 0.4, cy - 0.4, cx + 0.4, cy + 0.4)
    route = np.array([[6, 15], [15, 12], [25, 18], [34, 15], [25, 12], [15, 18]], float)
    return World("hall", np.asarray(segs, float), route)


WORLDS = {
    "office": office_world,
    "campus": campus_world,
    "district": district_world,
    "twin_rooms": lambda: _row_of_rooms(True),
    "distinct_rooms": lambda: _row_of_rooms(False),
    "ring": ring_world,
    "plain_ring": plain_ring_world,
    "excursion": excursion_world,
    "hall": hall_world,
}


@dataclass
class SimConfig:
    """Robot, laser and odometry-noise parameters (SI units, radians)."""

    world: str = "office"
    duration: float = 180.0
    speed: float = 0.8
    scan_rate: float = 10.0
    odom_rate: float = 20.0
    beams: int = 180
    fov: float = 1.5 * np.pi
    max_range: float = 15.0
    range_noise: float = 0.01
    dropout: float = 0.01
    odom_trans_noise: float = 0.02  # std per metre travelled (fraction)
    odom_rot_noise: float = 0.02  # rad std per rad turned
    odom_rot_per_metre: float = 0.005  # rad std per metre travelled
    heading_bias: float = 0.0015  # rad per metre, systematic
    wheel_radius_bias: float = 0.0  # fraction: odometry reports (1 + b) × the distance
    mount: tuple[float, float, float] = (0.1, 0.0, 0.0)
    odom_origin: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the world in the odometry frame
    seed: int = 0
    smoothing: float = 1.0  # metres: corner rounding of the route
    extra: dict = field(default_factory=dict)


def route_poses(world: World, cfg: SimConfig, times: np.ndarray) -> np.ndarray:
    """True base_link poses along the smoothed, closed route at constant speed."""
    pts = np.vstack([world.route, world.route[:1]])
    seg = np.diff(pts, axis=0)
    seglen = np.linalg.norm(seg, axis=1)
    dense_s = np.arange(0, seglen.sum(), 0.02)
    cum = np.concatenate([[0], np.cumsum(seglen)])
    i = np.clip(np.searchsorted(cum, dense_s, side="right") - 1, 0, len(seg) - 1)
    dense = pts[i] + seg[i] * ((dense_s - cum[i]) / seglen[i])[:, None]
    k = max(1, int(cfg.smoothing / 0.02))
    kernel = np.ones(2 * k + 1) / (2 * k + 1)
    wrapped = np.vstack([dense[-k:], dense, dense[:k]])
    smooth = np.column_stack([np.convolve(wrapped[:, j], kernel, "valid") for j in range(2)])
    step = np.linalg.norm(np.diff(np.vstack([smooth, smooth[:1]]), axis=0), axis=1)
    arc = np.concatenate([[0], np.cumsum(step)])
    lap = arc[-1]
    s = (cfg.speed * times) % lap
    j = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(smooth) - 1)
    nxt = (j + 1) % len(smooth)
    f = ((s - arc[j]) / np.maximum(step[j], 1e-12))[:, None]
    xy = smooth[j] + (smooth[nxt] - smooth[j]) * f
    ahead = smooth[(j + 10) % len(smooth)] - smooth[(j - 10) % len(smooth)]
    return np.column_stack([xy, np.arctan2(ahead[:, 1], ahead[:, 0])])


def drifting_odometry(truth: np.ndarray, cfg: SimConfig, rng: np.random.Generator):
    """Odometry integrating noisy increments of the true path (noise ∝ motion, plus bias)."""
    odo = np.empty_like(truth)
    odo[0] = truth[0]
    for k in range(1, len(truth)):
        c, s = np.cos(truth[k - 1, 2]), np.sin(truth[k - 1, 2])
        dx, dy = truth[k, :2] - truth[k - 1, :2]
        local = np.array([c * dx + s * dy, -s * dx + c * dy,
                          wrap_angle(truth[k, 2] - truth[k - 1, 2])])
        dist = np.hypot(local[0], local[1])
        noisy = local * np.array([1.0 + cfg.wheel_radius_bias] * 2 + [1.0]) + np.array([
            rng.normal(0, cfg.odom_trans_noise * dist),
            rng.normal(0, cfg.odom_trans_noise * dist * 0.5),
            rng.normal(0, cfg.odom_rot_noise * abs(local[2]) + cfg.odom_rot_per_metre * dist)
            + cfg.heading_bias * dist,
        ])
        odo[k] = compose(odo[k - 1], noisy)
    return odo


def laser_ranges(world: World, sensor_pose: np.ndarray, cfg: SimConfig,
                 rng: np.random.Generator) -> np.ndarray:
    """One scan from ``sensor_pose``: noisy ranges, inf without a return, NaN dropouts."""
    angles = -0.5 * cfg.fov + cfg.fov / (cfg.beams - 1) * np.arange(cfg.beams)
    r = world.raycast(sensor_pose, sensor_pose[2] + angles, cfg.max_range)
    r = r + rng.normal(0, cfg.range_noise, r.shape)
    r[rng.random(r.shape) < cfg.dropout] = np.nan
    return r


def simulate(out: str | Path, cfg: SimConfig | None = None) -> dict:
    """Drive the robot and write an MCAP log in the input layout; returns a summary."""
    from ..io.mcap_index import WORLD_ATTACHMENT
    from ..io.mcap_writer import LogWriter

    cfg = cfg or SimConfig()
    if cfg.world not in WORLDS:
        raise InputError(f"unknown world {cfg.world!r}; choose one of {sorted(WORLDS)}")
    if cfg.duration <= 0 or cfg.beams < 2:
        raise InputError("duration must be > 0 and beams >= 2")
    world = WORLDS[cfg.world]()
    rng = np.random.default_rng(cfg.seed)
    t_odom = np.arange(0, cfg.duration, 1.0 / cfg.odom_rate)
    truth = route_poses(world, cfg, t_odom)
    odom = compose(np.asarray(cfg.odom_origin, float), drifting_odometry(truth, cfg, rng))
    per = round(cfg.odom_rate / cfg.scan_rate)
    mount = np.asarray(cfg.mount, float)
    inc = cfg.fov / (cfg.beams - 1)
    t0 = 1000.0  # stamps start at 1000 s, so no message sits at the zero time
    with LogWriter(out) as w:
        w.write_mount(t0, mount)
        meta = {k: str(v) for k, v in asdict(cfg).items() if k != "extra"}
        w.write_metadata("slam_hilbert.sim", meta)
        w.write_attachment(WORLD_ATTACHMENT, world.to_json().encode(), stamp=t0)
        for k, t in enumerate(t_odom):
            w.write_odometry(t0 + t, odom[k])
            if k % per == 0:
                w.write_odometry(t0 + t, truth[k], topic="/ground_truth", frame_id="map")
                sensor = compose(truth[k], mount)
                ranges = laser_ranges(world, sensor, cfg, rng)
                w.write_scan(t0 + t, ranges, -0.5 * cfg.fov, inc, 0.05, cfg.max_range)
    return {"scans": len(range(0, len(t_odom), per)), "world": world.name,
            "duration_s": cfg.duration}
