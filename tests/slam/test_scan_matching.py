"""Scan matching: ICP and correlative search recover known poses; corridors are degenerate."""

from __future__ import annotations

import numpy as np

from slam_hilbert.geometry.se2 import transform_points
from slam_hilbert.sim.world2d import SimConfig, World, laser_ranges, office_world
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


def _stacked(world: World, poses: list[np.ndarray], noise: float, seed: int) -> np.ndarray:
    """A local map: scans of ``world`` with ``noise`` m range noise, stacked at ``poses``."""
    cfg = SimConfig(range_noise=noise, dropout=0.0)
    a = -0.5 * cfg.fov + cfg.fov / (cfg.beams - 1) * np.arange(cfg.beams)
    parts = []
    for i, p in enumerate(poses):
        r = laser_ranges(world, p, cfg, np.random.default_rng(seed + i))
        ok = np.isfinite(r)
        parts.append(transform_points(p, np.column_stack([r[ok] * np.cos(a[ok]),
                                                          r[ok] * np.sin(a[ok])])))
    return np.vstack(parts)


def test_span_information_leaves_a_bare_corridor_its_length_unmeasured():
    """A straight 4 m corridor constrains nothing along it (analytically: zero
    information). Against a 20-scan local map with 1 cm range noise, normals of 6
    neighbours tilt enough to claim millimetres along it; normals fitted over 0.25 m do
    not: the match is degenerate and its along-corridor deviation is the weak prior's.
    In a room (walls every way) the span information keeps every direction constrained
    and the pose is where the deviations say."""
    corridor = World("corridor", np.array([[-60, -2, 60, -2], [-60, 2, 60, 2]], float),
                     np.zeros((1, 2)))
    poses = [np.array([-5.0 + 0.25 * i, 0.0, 0.0]) for i in range(20)]
    target = PointMap(_stacked(corridor, poses, 0.01, 0))
    p = np.array([0.2, 0.05, 0.01])
    src = _stacked(corridor, [np.zeros(3)], 0.01, 100)
    knn = icp(src, target, p, max_distance=0.3)
    span = icp(src, target, p, max_distance=0.3, information_radius=0.25)
    assert np.sqrt(knn.covariance[0, 0]) < 0.005  # the claimed length precision
    assert span.degenerate and np.sqrt(span.covariance[0, 0]) > 0.1
    assert np.sqrt(span.covariance[1, 1]) < 0.01  # across it: still the walls' precision
    assert np.array_equal(span.pose, knn.pose)  # the iterations are the same
    room = World("room", np.array([[0, 0, 10, 0], [10, 0, 10, 8], [10, 8, 0, 8],
                                   [0, 8, 0, 0]], float), np.zeros((1, 2)))
    p0, p1 = np.array([4.0, 3.0, 0.1]), np.array([4.4, 3.1, 0.15])
    step = np.array([0.1, 0.0, 0.0])
    walls = PointMap(_stacked(room, [p0 + i * step for i in range(10)], 0.01, 7))
    c, s = np.cos(p1[2]), np.sin(p1[2])
    src = (_stacked(room, [p1], 0.01, 200) - p1[:2]) @ np.array([[c, -s], [s, c]])
    res = icp(src, walls, p1 + np.array([0.1, -0.1, 0.03]), information_radius=0.25)
    sd = np.sqrt(np.diag(res.covariance))
    assert res.converged and not res.degenerate and np.all(sd < [0.01, 0.01, 0.005])
    assert np.all(np.abs(res.pose - p1) < 4 * sd)


def test_a_slipping_spin_is_recovered_when_the_rotational_search_follows_the_turn():
    """Odometry that over-reports a 1.2 rad spin by 0.9 rad (wheel slip) puts the guess
    beyond the ±0.3 rad search: the match stays wrong. With ``search_turn_share`` 0.6
    the rotational window covers 1.26 rad of that turn and the true pose is found."""
    from collections import Counter

    from slam_hilbert.config import FrontendConfig, KeyframeConfig
    from slam_hilbert.geometry.se2 import compose
    from slam_hilbert.slam.frontend import FrontEnd
    from slam_hilbert.slam.pose_graph import PoseGraph
    from slam_hilbert.telemetry import StageTimer

    w = office_world()
    p0 = np.array([6.0, 2.0, 0.1])
    truth = compose(p0, np.array([0.0, 0.0, 1.2]))
    target = PointMap(_stacked(w, [p0, compose(p0, np.array([0.0, 0.0, 0.6])), truth], 0.01, 3))
    src = _scan_points(w, truth, 9)
    guess = compose(p0, np.array([0.0, 0.0, 2.1]))  # the odometry's 2.1 rad
    found = {}
    for share in (0.0, 0.6):
        front = FrontEnd(FrontendConfig(background=False, search_turn_share=share),
                         KeyframeConfig(), PoseGraph(), [], Counter(), StageTimer())
        res = front._match(src, target, guess, 0.5, "searches", Counter(), turn=2.1)
        found[share] = abs(np.remainder(res.pose[2] - truth[2] + np.pi, 2 * np.pi) - np.pi)
    assert found[0.0] > 0.2  # the ±0.3 rad window cannot reach it
    assert found[0.6] < np.radians(1.0)
