"""Stress logs for SLAM: simulated runs whose odometry is worse than its own covariance
says, with the truth (trajectory, world) to score them against.

Each entry is a ``SimConfig``: long loops (300 m) with a wheel-radius bias and a heading
bias, a late return to the start after the whole lap, corridors too bare for matching to
fix the distance along them, sensors of 180 / 360 / 1,080 beams
over 180° / 270° and 30 / 50 / 80 m, a large hall where a short-range laser sees little.
``stress_log(name, folder)`` writes the log once (the seed fixes it) and returns its path;
``experiments/bench_slam.py`` replays them all beside the real logs.
"""

from __future__ import annotations

import math
from pathlib import Path

from .world2d import SimConfig, simulate

RING_LAP_S = 300.0 / 0.8  # one lap of the ring world at the default speed

STRESS_LOGS: dict[str, SimConfig] = {
    # 300 m lap, 2.5 % wheel-radius bias and 4 mrad/m heading bias; the start is seen
    # again only after the whole lap (the late return), then once more part-way
    "ring_bias": SimConfig(world="ring", duration=1.25 * RING_LAP_S, seed=1,
                           wheel_radius_bias=0.025, heading_bias=0.004,
                           beams=180, fov=math.pi, max_range=30.0),
    # the same ring, 3 % the other way and a 270° 50 m laser of 360 beams
    "ring_late": SimConfig(world="ring", duration=1.1 * RING_LAP_S, seed=2,
                           wheel_radius_bias=-0.03, heading_bias=-0.003,
                           beams=360, fov=1.5 * math.pi, max_range=50.0),
    # the ring with bare corridor walls: matching cannot fix the distance along them, so
    # the wheel-radius bias moves the estimate (drift beyond the model: the hard case)
    "plain_ring": SimConfig(world="plain_ring", duration=1.1 * RING_LAP_S, seed=6,
                            wheel_radius_bias=0.025, heading_bias=0.003,
                            beams=180, fov=math.pi, max_range=30.0),
    # the late return the gated search alone gets wrong: 100 m of bare corridor out with
    # 4 % biased wheels (the estimate ends ~3 m along it), a furnished corridor back; at
    # the start room the drift is beyond the 3-sigma window
    "excursion": SimConfig(world="excursion", duration=246.0 / 0.8 + 25.0, seed=7,
                           wheel_radius_bias=0.04, beams=180, fov=math.pi, max_range=30.0),
    # an office with a dense 1,080-beam 270° 80 m scanner and biased wheels
    "office_dense": SimConfig(world="office", duration=240.0, seed=3,
                              wheel_radius_bias=0.02, beams=1080, fov=1.5 * math.pi,
                              max_range=80.0),
    # a 180° 30 m laser in the office, heading bias three times the default
    "office_narrow": SimConfig(world="office", duration=240.0, seed=4, heading_bias=0.0045,
                               beams=180, fov=math.pi, max_range=30.0),
    # a 40 x 30 m hall, an 8 m laser: most scans see a pillar or two, or nothing
    "hall": SimConfig(world="hall", duration=240.0, seed=5, max_range=8.0,
                      wheel_radius_bias=0.02),
}


def stress_log(name: str, folder: str | Path) -> Path:
    """The MCAP of stress log ``name`` in ``folder`` (written if missing)."""
    if name not in STRESS_LOGS:
        raise KeyError(f"unknown stress log {name!r}; choose one of {sorted(STRESS_LOGS)}")
    path = Path(folder) / f"{name}.mcap"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        simulate(path, STRESS_LOGS[name])
    return path
