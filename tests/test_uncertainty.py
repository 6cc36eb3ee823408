"""Per-point covariances against Monte Carlo through GTSAM's Pose2.retract."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from slam_hilbert.geometry.se2 import transform_points
from slam_hilbert.sensors.scan import BeamSamples
from slam_hilbert.sensors.uncertainty import sample_covariances


def test_point_covariances_match_monte_carlo_through_retract():
    rng = np.random.default_rng(0)
    pose = np.array([2.0, -1.0, 0.7])
    L = rng.normal(size=(3, 3)) * np.array([0.05, 0.05, 0.02])[:, None]
    pose_cov = L @ L.T + np.diag([1e-4, 1e-4, 1e-5])
    mount = np.array([0.1, 0.05, 0.2])
    samples = BeamSamples(np.array([1.0, 4.0, 8.0]), np.array([-0.5, 0.3, 1.2]),
                          np.array([1.0, 0.0, 1.0]), np.arange(3))
    means, covs = sample_covariances(pose, pose_cov, mount, samples, range_sigma=0.0)
    # Monte Carlo: perturb the pose in GTSAM's tangent space and move the points
    p = gtsam.Pose2(*pose)
    xi = rng.multivariate_normal(np.zeros(3), pose_cov, 40000)
    body = transform_points(mount, samples.points)
    pts = []
    for d in xi:
        q = p.retract(d)
        pts.append(transform_points(np.array([q.x(), q.y(), q.theta()]), body))
    pts = np.array(pts)  # (S, N, 2)
    for n in range(3):
        mc = np.cov(pts[:, n, :].T)
        np.testing.assert_allclose(covs[n], mc, rtol=0.05, atol=2e-5)
        # the first-order mean misses the second-order shift |q| σθ² / 2 (plus MC error)
        bound = np.linalg.norm(body[n]) * pose_cov[2, 2] + 3 * np.sqrt(mc.max() / 40000)
        assert np.linalg.norm(means[n] - pts[:, n, :].mean(0)) < bound


def test_sensor_noise_is_radial_and_tangential():
    samples = BeamSamples(np.array([5.0]), np.array([0.0]), np.array([1.0]), np.arange(1))
    _, cov = sample_covariances(np.zeros(3), np.zeros((3, 3)), np.zeros(3), samples,
                                range_sigma=0.02, bearing_sigma=0.01)
    np.testing.assert_allclose(cov[0], np.diag([0.02**2, (5 * 0.01) ** 2]), atol=1e-12)


def test_rotated_rank_deficient_covariances_are_accepted_but_negative_ones_are_not():
    """A zero pose covariance leaves only the radial range noise, R S Rᵀ of rank one,
    whose zero variance rounds to ~-1e-21: a valid input. A real negative variance is not."""
    from slam_hilbert.errors import InputError
    from slam_hilbert.validation import as_covariances

    a = 0.7
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    S = np.diag([1e-4, 0.0])
    tiny = np.array([R @ S @ R.T, [[1e-4, 0.0], [0.0, -1e-21]]])
    assert as_covariances(tiny, 2, 2).shape == (2, 2, 2)
    with pytest.raises(InputError, match="negative variances"):
        as_covariances(np.array([[[1e-4, 0.0], [0.0, -1e-6]]]), 1, 2)
