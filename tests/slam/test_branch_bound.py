"""Branch-and-bound correlative matching: the exhaustive search's optimum over the same
discrete poses, and a loop found far outside the window the covariance allows."""

from __future__ import annotations

import time

import numpy as np

from slam_hilbert.geometry import compose, transform_points
from slam_hilbert.sim import WORLDS, SimConfig, laser_ranges
from slam_hilbert.slam.branch_bound import PooledGrids, branch_and_bound
from slam_hilbert.slam.scan_matching import _rotated, correlative_match


def _scan(world, pose, rng, beams=360):
    cfg = SimConfig(beams=beams, max_range=15.0, dropout=0.0)
    r = laser_ranges(world, pose, cfg, rng)
    ang = -0.5 * cfg.fov + cfg.fov / (cfg.beams - 1) * np.arange(cfg.beams)
    ok = np.isfinite(r)
    return np.column_stack([r[ok] * np.cos(ang[ok]), r[ok] * np.sin(ang[ok])])


def _submap(world, poses, rng):
    return np.vstack([transform_points(p, _scan(world, p, rng)) for p in poses])


def test_branch_and_bound_is_the_exhaustive_optimum():
    rng = np.random.default_rng(0)
    world = WORLDS["office"]()
    truth = np.array([12.0, 6.0, 0.4])
    target = _submap(world, [truth + np.array([0.5, 0.2, 0.1]),
                             truth - np.array([0.4, 0.3, 0.2])], rng)
    source = _scan(world, truth, rng)[::4]
    grids = PooledGrids(target, 0.05, 2.0, 5)
    center = truth + np.array([0.3, -0.2, 0.05])
    pose, score = branch_and_bound(source, grids, center, 0.6, 0.1, theta_step=0.02)
    # the same poses, every one scored
    thetas = center[2] + np.arange(-0.1, 0.1 + 1e-12, 0.02)
    width = int(np.floor(1.2 / 0.05)) + 1
    corner = center[:2] - 0.6
    cells = np.floor((_rotated(source, thetas) + corner - grids.origin) / 0.05).astype(int)
    base = grids.levels[0]
    best = -1.0
    for r in range(len(thetas)):
        for a in range(width):
            for b in range(width):
                c = cells[r] + [a, b]
                inside = ((c >= 0) & (c < base.shape)).all(1)
                s = np.where(inside, base[np.where(inside, c[:, 0], 0),
                                          np.where(inside, c[:, 1], 0)], 0).mean()
                best = max(best, s)
    assert score == np.float64(best) or abs(score - best) < 1e-12
    assert np.hypot(*(pose[:2] - truth[:2])) < 0.08 and abs(pose[2] - truth[2]) < 0.03


def test_a_loop_1_5_m_outside_the_3_sigma_window_is_found():
    """Drift the covariance does not model: the estimate is 2.1 m and 8° off while 3σ
    is 0.45 m. The gated search (today's verification window) cannot reach the true pose;
    the wide branch-and-bound search over 3 m finds it, and in well under a second."""
    rng = np.random.default_rng(1)
    world = WORLDS["office"]()
    truth = np.array([15.0, 2.5, 0.1])
    target = _submap(world, [compose(truth, [d, 0.0, 0.0]) for d in (-1.5, -0.5, 0.5, 1.5)],
                     rng)
    source = _scan(world, truth, rng)
    estimate = truth + np.array([1.9, 0.9, np.radians(8.0)])
    window_3sigma = 0.45
    gated, gated_score = correlative_match(source, target, estimate, window_3sigma, 0.15)
    assert np.hypot(*(gated[:2] - truth[:2])) > 1.0  # out of its reach
    grids = PooledGrids(target, 0.05, 3.5, 6)
    branch_and_bound(source, grids, estimate, 3.0, 0.3)  # compile
    t = time.perf_counter()
    pose, score = branch_and_bound(source, grids, estimate, 3.0, 0.3)
    took = time.perf_counter() - t
    assert np.hypot(*(pose[:2] - truth[:2])) < 0.06 and abs(pose[2] - truth[2]) < 0.02
    assert score > gated_score + 0.2
    assert took < 1.0
