"""Scan matching: ICP and correlative search recover known poses; corridors are degenerate."""

from __future__ import annotations

import numpy as np

from slam_hilbert.geometry import transform_points
from slam_hilbert.sim import SimConfig, World, laser_ranges, office_world
from slam_hilbert.slam.scan_matching import PointMap, correlative_match, icp


def _scan_points(world: World, pose: np.ndarray, seed: int = 0) -> np.ndarray:
    cfg = SimConfig(range_noise=0.005, dropout=0.0)
    r = laser_ranges(world, pose, cfg, np.random.default_rng(seed))
    a = -0.5 * cfg.fov + cfg.fov / (cfg.beams - 1) * np.arange(cfg.beams)
    ok = np.isfinite(r)
    return np.column_stack([r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])])


def test_icp_and_correlative_search_recover_a_known_pose():
    w = office_world()
    p0, p1 = np.array([6.0, 2.0, 0.1]), np.array([6.4, 2.1, 0.15])
    target = PointMap(transform_points(p0, _scan_points(w, p0, 1)))
    src = _scan_points(w, p1, 2)
    res = icp(src, target, p1 + np.array([0.15, -0.1, 0.05]))
    assert res.converged and not res.degenerate
    assert np.all(np.abs(res.pose - p1) < [0.01, 0.01, np.radians(0.3)])
    assert np.all(np.sqrt(np.diag(res.covariance)) < [0.02, 0.02, 0.01])
    best, score = correlative_match(src, target.points, p1 + np.array([0.6, -0.5, 0.2]), 1.0, 0.35)
    assert np.all(np.abs(best - p1) < [0.04, 0.04, np.radians(1.0)])
    assert score > 0.5


def test_icp_flags_a_featureless_corridor_as_degenerate():
    corridor = World("corridor", np.array([[-50, -1, 50, -1], [-50, 1, 50, 1]], float),
                     np.zeros((1, 2)))
    p = np.array([0.0, 0.0, 0.0])
    target = PointMap(transform_points(p, _scan_points(corridor, p, 1)))
    res = icp(_scan_points(corridor, p, 2), target, np.array([0.3, 0.0, 0.0]))
    assert res.degenerate


def test_searches_against_one_map_reuse_its_likelihood_grids():
    """Scans tracked against one local map share its likelihood grids (kept on the
    map): the searches find the same poses as with fresh grids, and the true one."""
    w = office_world()
    p0 = np.array([6.0, 2.0, 0.1])
    target = PointMap(transform_points(p0, _scan_points(w, p0, 1)))
    for seed, p1 in enumerate([np.array([6.4, 2.1, 0.15]), np.array([6.2, 1.8, 0.0])]):
        src = _scan_points(w, p1, 10 + seed)
        guess = p1 + np.array([0.3, -0.2, 0.1])
        fresh = correlative_match(src, target.points, guess, 1.0, 0.35)
        kept = correlative_match(src, target.points, guess, 1.0, 0.35, grids=target.grids)
        assert np.array_equal(fresh[0], kept[0]) and fresh[1] == kept[1]
        assert np.all(np.abs(kept[0] - p1) < [0.04, 0.04, np.radians(1.0)])
    assert len(target.grids) == 2  # the coarse and the fine grid, built once
