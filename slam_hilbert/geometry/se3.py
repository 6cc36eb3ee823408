"""SE(3) for 3D logs: rigid transforms as 4×4 matrices, quaternions (x, y, z, w), and
interpolation of a transform track in time (linear translation, spherical rotation).

Frames follow ROS: ``T_a_b`` maps points of frame b into frame a (``T_a_b @ [p; 1]``).
"""

from __future__ import annotations

import numpy as np


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions ``(..., 4)`` (x, y, z, w);
    the quaternions are normalised first."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = (q[..., i] for i in range(4))
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w ≥ 0, of a rotation matrix ``(3, 3)``."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0, 0.0, 0.0, (R[k, j] - R[j, k]) / s]
        q[i] = s / 4
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q)
    return q if q[3] >= 0 else -q


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Quaternion (x, y, z, w) of the rotation Rz(yaw) Ry(pitch) Rx(roll) (ROS's RPY)."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.array([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy])


def make_transform(translation: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """4×4 transform of a translation (3,) and a quaternion (4,)."""
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(quaternion)
    T[:3, 3] = translation
    return T


def planar_transform(pose: np.ndarray) -> np.ndarray:
    """4×4 transform of a planar pose (x, y, θ) (z = 0, rotation about z)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = pose[:2]
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def apply(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points ``(N, 3)`` of the child frame of ``T`` in its parent frame."""
    return pts @ T[:3, :3].T + T[:3, 3]


def slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions (shortest arc), u in [0, 1]."""
    q0 = q0 / np.linalg.norm(q0)
    q1 = q1 / np.linalg.norm(q1)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:  # nearly equal: linear is exact to rounding
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(d)
    return (np.sin((1 - u) * th) * q0 + np.sin(u * th) * q1) / np.sin(th)


def interpolate_transform(t: float, times: np.ndarray, translations: np.ndarray,
                          quaternions: np.ndarray) -> np.ndarray | None:
    """The 4×4 transform of a track (``times`` increasing) at stamp ``t``; None outside
    the track. A track of one stamp (a static transform) holds at every time."""
    n = len(times)
    if n == 1:
        return make_transform(translations[0], quaternions[0])
    if t < times[0] or t > times[-1]:
        return None
    i = int(np.clip(np.searchsorted(times, t), 1, n - 1))
    dt = times[i] - times[i - 1]
    u = (t - times[i - 1]) / dt if dt > 0 else 0.0
    return make_transform(translations[i - 1] + u * (translations[i] - translations[i - 1]),
                          slerp(quaternions[i - 1], quaternions[i], u))


def skew(v: np.ndarray) -> np.ndarray:
    """[v]ₓ, the cross-product matrix (v × p = [v]ₓ p), of each vector ``(..., 3)``."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def rotation_exp(omega: np.ndarray) -> np.ndarray:
    """The rotation matrix of a rotation vector (axis × angle, radians; Rodrigues)."""
    omega = np.asarray(omega, dtype=np.float64)
    th = float(np.linalg.norm(omega))
    K = skew(omega)
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * (K @ K)


def rotation_log(R: np.ndarray) -> np.ndarray:
    """The rotation vector of a rotation matrix (inverse of ``rotation_exp``)."""
    c = float(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))
    th = np.arccos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-9:
        return 0.5 * w
    if np.pi - th < 1e-6:  # near π: the axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(R) + 1) / 2, 0.0))
        axis *= np.sign(w + (w == 0))
        return th * axis / max(np.linalg.norm(axis), 1e-12)
    return th / (2 * np.sin(th)) * w


def increment(delta: np.ndarray) -> np.ndarray:
    """The 4×4 transform of a small step ``(ω, v)`` (6,) applied on the left: a point p
    goes to exp(ω) p + v (the parametrisation of the registration's Gauss–Newton)."""
    T = np.eye(4)
    T[:3, :3] = rotation_exp(delta[:3])
    T[:3, 3] = delta[3:]
    return T


def adjoint(T: np.ndarray) -> np.ndarray:
    """The 6×6 adjoint of ``T`` for twists ordered (rotation, translation), as GTSAM's
    Pose3: a body-frame twist ξ of T's child frame is Ad_T ξ in T's parent frame."""
    R, t = T[:3, :3], T[:3, 3]
    tx = skew(t)
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = tx @ R
    return A


def transform_error(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (rad) of ``A⁻¹ B``: how far B is from A."""
    D = invert(A) @ B
    return float(np.linalg.norm(D[:3, 3])), float(np.linalg.norm(rotation_log(D[:3, :3])))


def orthonormalised(T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation block projected back onto SO(3) (rounding accumulates in
    long products of transforms)."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    out = T.copy()
    out[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return out
