"""The GTSAM pose graph: estimates and marginals against analytic values."""

from __future__ import annotations

import numpy as np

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
