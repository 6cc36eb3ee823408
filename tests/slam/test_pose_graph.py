"""The GTSAM pose graph: estimates and marginals against analytic values."""

from __future__ import annotations

import numpy as np
import pytest

from slam_hilbert.geometry.se2 import compose
from slam_hilbert.slam.pose_graph import PoseGraph


def test_pose_graph_chain_estimate_and_marginals_are_analytic():
    g = PoseGraph()
    g.add_keyframe(0, np.zeros(3), np.diag([1e-10, 1e-10, 1e-12]))
    g.update()
    cov = np.diag([0.01, 0.04, 1e-10])
    for k in range(1, 6):
        g.add_keyframe(k, np.array([k + 0.3, 0.2, 0.0]))
        g.add_between(k - 1, k, np.array([1.0, 0.0, 0.0]), cov)
        g.update()
    np.testing.assert_allclose(g.pose(5), [5, 0, 0], atol=1e-6)
    # no rotation uncertainty: translational covariances add along the chain
    np.testing.assert_allclose(g.marginal(5)[:2, :2], 5 * cov[:2, :2], rtol=1e-4, atol=1e-8)


def _batch(g_factors: list, n: int, initial: np.ndarray):
    """The same factors solved from scratch (Levenberg-Marquardt) with their marginals:
    the truth the incremental graph must agree with."""
    import gtsam

    from slam_hilbert.slam.pose_graph import _pose

    graph = gtsam.NonlinearFactorGraph()
    for f in g_factors:
        graph.add(f)
    values = gtsam.Values()
    for k in range(n):
        values.insert(k, _pose(initial[k]))
    est = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    poses = np.array([[est.atPose2(k).x(), est.atPose2(k).y(), est.atPose2(k).theta()]
                      for k in range(n)])
    return poses, gtsam.Marginals(graph, est)


@pytest.mark.parametrize(("skip", "exact_below"), [(1, 0), (10, 0), (1, 10_000)])
def test_incremental_estimate_and_cached_marginals_match_a_batch_solution(skip, exact_below):
    """Chain steps refresh only the touched poses and keep cached marginals; a loop
    closure and a re-issued factor refresh everything (and relinearise, whatever the
    ``relinearize_skip``). At every stage the poses and the marginals equal a batch solve
    of the same factors (drift kept below a millimetre). Below ``exact_below`` keyframes
    every pose is re-read, and the marginals are cached all the same."""
    import gtsam

    rng = np.random.default_rng(4)
    g = PoseGraph(relinearize_skip=skip, exact_below=exact_below)  # 0: incremental reads
    refreshes = []
    full = g.refresh
    g.refresh = lambda: (refreshes.append(g.size), full())[1]
    g.add_keyframe(0, np.zeros(3), np.diag([1e-6, 1e-6, 1e-8]))
    g.update()
    step, cov = np.array([0.5, 0.0, 0.05]), np.diag([1e-3, 1e-3, 1e-4])
    for k in range(1, 400):
        noisy = step + rng.normal(0, [0.02, 0.02, 0.005])
        g.add_keyframe(k, compose(g.pose(k - 1), noisy))
        g.add_between(k - 1, k, noisy, cov, tag=("odometry", k))
        g.add_between(k - 1, k, noisy + rng.normal(0, 0.002, 3), cov / 4)  # a parallel match
        g.update()
        if k in (150, 300):  # back at the start of a lap: a closure to keyframe k − 125
            g.add_between(k - 125, k, np.array([0.0, 0.0, 0.0]) + rng.normal(0, 0.01, 3),
                          cov / 10)
            g.update(extra_iterations=1)
        if k == 350:  # one factor re-issued
            g.replace(("odometry", 340), 339, 340, step, cov)
            g.update()
        if k in (120, 149, 151, 299, 301, 351, 399):
            factors = [g.isam.getFactorsUnsafe().at(i)
                       for i in range(g.isam.getFactorsUnsafe().size())
                       if g.isam.getFactorsUnsafe().exists(i)]
            poses, marg = _batch(factors, g.size, g.poses())
            err = np.abs(g.poses() - poses)
            assert err[:, :2].max() < 1e-3 and err[:, 2].max() < 1e-3, (k, err.max())
            for j in (0, 40, 74, 100, k - 1, k):  # cached ones from the last check too
                want = marg.marginalCovariance(j)
                assert np.linalg.norm(g.marginal(j) - want) < 0.01 * np.linalg.norm(want)
    # full refreshes: the closures, the re-issue and a geometric schedule, not one a step
    assert len(refreshes) < 40 if exact_below == 0 else len(refreshes) >= 400, refreshes
    assert isinstance(g.isam, gtsam.ISAM2)
