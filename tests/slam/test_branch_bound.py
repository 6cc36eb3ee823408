"""Branch-and-bound correlative matching: the exhaustive search's optimum over the same
discrete poses, and a loop found far outside the window the covariance allows."""

from __future__ import annotations

import time

import numpy as np
import pytest

from slam_hilbert.geometry.se2 import compose, transform_points
from slam_hilbert.sim.world2d import WORLDS, SimConfig, laser_ranges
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


@pytest.mark.parametrize("margin", [2.0, 0.0])
def test_branch_and_bound_is_the_exhaustive_optimum(margin):
    """Also when the window is wider than the grid's margin (a global search over a whole
    prior map): points left of the grid at a block's corner still bound the block."""
    rng = np.random.default_rng(0)
    world = WORLDS["office"]()
    truth = np.array([12.0, 6.0, 0.4])
    target = _submap(world, [truth + np.array([0.5, 0.2, 0.1]),
                             truth - np.array([0.4, 0.3, 0.2])], rng)
    source = _scan(world, truth, rng)[::4]
    grids = PooledGrids(target, 0.05, margin, 5)
    center = truth + np.array([0.3, -0.2, 0.05])
    pose, score = branch_and_bound(source, grids, center, 0.6, 0.1, theta_step=0.02)
    # the same poses, every one scored
    thetas = center[2] + np.arange(-0.1, 0.1 + 1e-12, 0.02)
    width = int(np.floor(1.2 / 0.05)) + 1
    corner = center[:2] - 0.6
    cells = np.floor((_rotated(source, thetas) + corner - grids.origin) / 0.05).astype(int)
    base = grids.base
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


def _hypothesis(j, k, truth, offset=(0.0, 0.0, 0.0)):
    """A loop hypothesis measuring k in j's frame as the truth says, plus ``offset``."""
    from slam_hilbert.geometry.se2 import between
    from slam_hilbert.slam.loop_closure import Hypothesis
    from slam_hilbert.slam.scan_matching import MatchResult

    rel = compose(between(truth[j], truth[k]), np.asarray(offset, float))
    match = MatchResult(truth[k], np.eye(3) * 1e-4, 0.01, 0.9, False, True, 5)
    return Hypothesis(j, k, compose(truth[j], rel), rel, match, 0.9)


def test_two_loops_agree_only_when_the_graph_chains_them_consistently():
    """Truth: a path out and back; the graph has drifted 3 m east on the way back (a
    rigid offset: locally right). Two correct closures agree although both are far from
    the graph's estimate; a closure 1 m off agrees with neither; two from keyframes closer
    than ``min_stretch`` never confirm each other."""
    from slam_hilbert.slam.loop_closure import agree

    x = np.linspace(0, 20, 21)
    out = np.column_stack([x, np.zeros_like(x), np.zeros_like(x)])
    back = np.column_stack([x[::-1], np.full_like(x, 1.0), np.full_like(x, np.pi)])
    truth = np.vstack([out, back])
    graph = truth.copy()
    graph[21:, 0] += 3.0  # drift beyond any 3-sigma window
    a = _hypothesis(2, 39, truth)
    b = _hypothesis(8, 33, truth)
    wrong = _hypothesis(5, 36, truth, (1.0, 0.0, 0.0))
    assert agree(a, b, graph, 0.3, 0.05, min_stretch=2.0)
    assert not agree(a, wrong, graph, 0.3, 0.05, min_stretch=2.0)
    assert not agree(wrong, b, graph, 0.3, 0.05, min_stretch=2.0)
    near = _hypothesis(3, 38, truth)
    assert agree(a, near, graph, 0.3, 0.05) and not agree(a, near, graph, 0.3, 0.05,
                                                         min_stretch=2.0)


def test_candidates_are_grouped_into_distinct_submaps_nearest_first():
    from slam_hilbert.slam.loop_closure import distinct_submaps

    ids = np.array([3, 4, 5, 6, 40, 41, 42, 90])
    d = np.array([2.0, 1.5, 1.8, 2.5, 0.7, 0.9, 1.1, 3.0])
    assert distinct_submaps(ids, d, half=5) == [40, 4, 90]
    assert distinct_submaps(np.array([], dtype=int), np.array([]), half=5) == []
