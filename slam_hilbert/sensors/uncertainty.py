"""Map-frame covariances of training points from pose and sensor uncertainty.

A point p measured in the laser frame at range r and bearing b lands at
x = T_pose ⊕ (mount ⊕ p). With the pose perturbed in GTSAM's body-frame tangent space,
pose' = pose ∘ Exp(ξ), ξ = (vx, vy, ω) ~ N(0, Σ_pose), first order:

    x ≈ x̄ + R (v + ω J q),    q = mount ⊕ p in the body frame,  J = [[0, −1], [1, 0]],

so Cov(x) = A Σ_pose Aᵀ with A = R [I | J q] (2 × 3), plus the range/bearing noise of the
sensor rotated into the map frame. Free-space samples are treated the same way (their
position along the beam is exactly as uncertain as the pose makes it).
"""

from __future__ import annotations

import numpy as np

from ..geometry.se2 import compose, transform_points
from .scan import BeamSamples


def point_jacobians(pose: np.ndarray, body_points: np.ndarray) -> np.ndarray:
    """∂x/∂ξ ``(N, 2, 3)`` of map-frame points w.r.t. the body-frame pose perturbation."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    R = np.array([[c, -s], [s, c]])
    A = np.empty((len(body_points), 2, 3))
    A[:, :, :2] = R
    Jq = np.column_stack([-body_points[:, 1], body_points[:, 0]])  # J q
    A[:, :, 2] = Jq @ R.T
    return A


def sensor_covariances(samples: BeamSamples, range_sigma: float,
                       bearing_sigma: float) -> np.ndarray:
    """Range/bearing noise of each sample as a laser-frame covariance ``(N, 2, 2)``."""
    r, b = samples.range, samples.bearing
    c, s = np.cos(b), np.sin(b)
    radial = np.stack([c, s], -1)
    tangential = np.stack([-s, c], -1)
    return (range_sigma**2 * radial[:, :, None] * radial[:, None, :]
            + (r * bearing_sigma)[:, None, None] ** 2
            * tangential[:, :, None] * tangential[:, None, :])


def sample_covariances(pose: np.ndarray, pose_cov: np.ndarray, mount: np.ndarray,
                       samples: BeamSamples, range_sigma: float = 0.01,
                       bearing_sigma: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Map-frame means ``(N, 2)`` and covariances ``(N, 2, 2)`` of a scan's samples taken
    at base_link ``pose`` with marginal covariance ``pose_cov`` (body frame, x y θ)."""
    body = transform_points(mount, samples.points)
    means = transform_points(pose, body)
    A = point_jacobians(pose, body)
    cov = A @ pose_cov @ np.swapaxes(A, 1, 2)
    if range_sigma > 0 or bearing_sigma > 0:
        rot = compose(pose, mount)[2]
        c, s = np.cos(rot), np.sin(rot)
        R = np.array([[c, -s], [s, c]])
        cov = cov + R @ sensor_covariances(samples, range_sigma, bearing_sigma) @ R.T
    return means, cov
