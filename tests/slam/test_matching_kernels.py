"""The compiled scan matcher against its NumPy / KD-tree reference on fixed inputs."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from slam_hilbert._jit import HAVE_NUMBA
from slam_hilbert.geometry.se2 import transform_points
from slam_hilbert.sim.world2d import SimConfig, laser_ranges, office_world
from slam_hilbert.slam.matching_kernels import (
    _nearest,
    cell_index,
    knn_normals,
    sorted_cells,
)
from slam_hilbert.slam.scan_matching import LikelihoodGrid, PointMap, _rotated, icp

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="the compiled path needs numba")


def _scan(pose: np.ndarray, seed: int) -> np.ndarray:
    cfg = SimConfig(range_noise=0.01, dropout=0.0)
    r = laser_ranges(office_world(), pose, cfg, np.random.default_rng(seed))
    a = -0.5 * cfg.fov + cfg.fov / (cfg.beams - 1) * np.arange(cfg.beams)
    ok = np.isfinite(r)
    return np.column_stack([r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])])


def test_cell_index_nearest_neighbour_is_the_kd_trees_for_any_cell_and_gate():
    rng = np.random.default_rng(0)
    wall = np.column_stack([np.linspace(0, 8, 2000), 3 + 0.002 * rng.normal(size=2000)])
    pts = np.vstack([rng.uniform(0, 8, (300, 2)), wall])
    queries = rng.uniform(-1, 9, (1500, 2))
    tree = cKDTree(pts)
    for cell in (0.03, 0.1, 0.37):
        order, start, origin, c, nx, ny = cell_index(pts, cell)
        for gate in (0.1, 0.5):
            d, i = tree.query(queries, distance_upper_bound=gate)
            rows = [_nearest(x, y, pts[order], start, origin, c, nx, ny, gate * gate)
                    for x, y in queries]
            mine = np.array([order[r] if r >= 0 else -1 for r in rows])
            assert np.array_equal(mine, np.where(np.isfinite(d), i, -1))


def test_normals_do_not_depend_on_the_finer_index_they_are_searched_through():
    """Dense maps (overlapping scans: dozens of points per matcher cell) find each point's
    neighbours through a finer index; the scatter is still summed in the matcher cells'
    order, so normals are bit-identical whatever that index, and match the KD-tree's."""
    rng = np.random.default_rng(5)
    wall = np.column_stack([rng.uniform(0, 6, 4000), 2 + 3e-4 * rng.normal(size=4000)])
    ties = np.round(rng.uniform(0, 6, (1000, 2)), 2)  # centimetre-quantised: many ties
    pts = np.vstack([wall, ties, rng.uniform(-3, 9, (50, 2))])  # and isolated points
    order, start, origin, cell, _, ny = cell_index(pts, 0.1)
    sp = pts[order]
    cells = sorted_cells(start, ny)
    normals = [knn_normals(sp, cells, origin, cell, *cell_index(sp, fine), 6)
               for fine in (0.1, 0.05, 0.013)]
    assert all(np.array_equal(normals[0], n) for n in normals[1:])
    reference = PointMap(pts, compiled=False).normals[order]
    assert np.abs((normals[0] * reference).sum(1)).min() > 1 - 1e-9
    on_wall = order < 4000
    assert np.abs(normals[0][on_wall, 1]).mean() > 0.95  # across the wall: ±y


def test_compiled_icp_equals_the_numpy_reference():
    rng = np.random.default_rng(1)
    worst_pose, worst_cov, iterations = 0.0, 0.0, []
    for trial in range(12):
        p0 = np.array([6.0, 2.0, 0.1]) + rng.normal(0, 0.3, 3)
        p1 = p0 + rng.normal(0, 0.2, 3)
        poses = [p0 + np.array([0.1 * j, 0.0, 0.0]) for j in range(3)]
        target = np.vstack([transform_points(p, _scan(p, 3 * trial + j))
                            for j, p in enumerate(poses)])
        compiled, reference = PointMap(target, compiled=True), PointMap(target, compiled=False)
        # normals agree up to a sign (which point-to-line ICP does not see)
        assert np.abs((compiled.normals * reference.normals).sum(1)).min() > 1 - 1e-9
        guess = p1 + rng.normal(0, 0.1, 3)
        a = icp(_scan(p1, 100 + trial), compiled, guess)
        b = icp(_scan(p1, 100 + trial), reference, guess)
        assert (a.iterations, a.converged, a.degenerate) == (b.iterations, b.converged,
                                                             b.degenerate)
        worst_pose = max(worst_pose, np.abs(a.pose - b.pose).max())
        worst_cov = max(worst_cov, np.abs(a.covariance - b.covariance).max())
        iterations.append(a.iterations)
    assert worst_pose < 1e-9 and worst_cov < 1e-12
    assert len(set(iterations)) > 2  # the cases differ: early and late convergence


def test_stamped_likelihood_grid_and_window_scores_match_the_distance_transform():
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 10, (2000, 2))
    src = rng.uniform(-5, 5, (120, 2))
    for res in (0.03, 0.1):
        fast = LikelihoodGrid(pts, res, 1.5 * res, 0.7, compiled=True)
        exact = LikelihoodGrid(pts, res, 1.5 * res, 0.7, compiled=False)
        assert fast.grid.shape == exact.grid.shape
        assert np.abs(fast.grid - exact.grid).max() < 1e-6  # the truncated tail
        sets = _rotated(src, np.linspace(-0.3, 0.3, 7)) + 5.0
        base = np.array([-0.2, -0.2])
        scores = fast.window_scores(sets, base, 9)
        steps = base + res * np.stack(np.meshgrid(np.arange(9), np.arange(9), indexing="ij"),
                                      -1).reshape(-1, 2)
        reference = exact.score(sets[:, None, :, :] + steps[None, :, None, :])
        assert scores.shape == (7, 81)
        assert np.abs(scores - reference).max() < 1e-6


def test_span_information_compiled_equals_the_reference():
    """The compiled span rows and the KD-tree reference give the same information."""
    from slam_hilbert.slam.scan_matching import span_information

    rng = np.random.default_rng(3)
    for trial in range(3):
        target = _scan(np.array([0.0, 0.0, 0.0]), 10 + trial)
        target = np.vstack([target + rng.normal(0, 0.005, target.shape) for _ in range(5)])
        src = _scan(np.array([0.3, 0.1, 0.05]), 20 + trial)
        pose = np.array([0.3, 0.1, 0.05])
        a = span_information(src, PointMap(target, compiled=True), pose, 0.25, 0.1)
        b = span_information(src, PointMap(target, compiled=False), pose, 0.25, 0.1)
        assert np.abs(a).max() > 1.0
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
