"""The 3D map under SLAM: keyframe samples kept in base_link's frame, trained at the
keyframe's estimate when it is made, re-presented where a loop closure moved them, and
(``final_map = "rebuild"``) learnt anew at the final poses.

Re-presented samples are Gaussian inputs where the features have a closed form (the
keyframe's 6×6 marginal carried to each point: for a base-frame point p at pose
T = (R, t), a body-frame error ξ = (ω, ρ) moves it by R(ω × p + ρ), so Σ_p = J Σ Jᵀ with
J = R [−[p]ₓ, I]); points otherwise, as in 2D.
"""

from __future__ import annotations

import numpy as np

from ..config import RunConfig
from ..geometry.se3 import apply, skew, transform_error
from ..maps.hilbert_map import HilbertMap
from ..maps.mapping import make_map

CHUNK = 1 << 16  # samples per partial_fit
CLOSED_FORM_KINDS = ("fourier", "nystroem", "nystroem_tiled")


def point_covariances(points: np.ndarray, T: np.ndarray, cov6: np.ndarray,
                      range_sigma: float) -> np.ndarray:
    """3×3 covariances ``(N, 3, 3)`` in the map frame of base-frame ``points`` at pose
    ``T`` whose body-frame covariance is ``cov6`` (rotation, translation)."""
    R = T[:3, :3]
    px = skew(points)
    J = np.concatenate([-(R @ px), np.broadcast_to(R, px.shape)], axis=2)  # (N, 3, 6)
    return J @ cov6 @ J.transpose(0, 2, 1) + range_sigma**2 * np.eye(3)


class CloudMapper:
    """The keyframes' samples and the Hilbert map trained on them."""

    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.hmap: HilbertMap = make_map(cfg)
        self.samples: list[tuple[np.ndarray, np.ndarray]] = []  # base frame, compact
        self.trained_at: list[np.ndarray] = []  # the pose each keyframe was last shown at
        self.n_samples = 0
        self.rng = np.random.default_rng(cfg.map.seed)
        a = cfg.adaptation
        kind = cfg.features.kind
        self.gaussian = (a.distribution is True
                         or (a.distribution == "auto" and kind in CLOSED_FORM_KINDS))

    def add(self, X_base: np.ndarray, y: np.ndarray, pose: np.ndarray) -> None:
        """A new keyframe's samples, trained at ``pose`` (4×4, map frame); kept for
        re-presentation as float32 points (base frame, within the sensor's range: 10 µm
        steps at 100 m) and byte labels, a third of float64's memory over a long log."""
        self.samples.append((X_base.astype(np.float32), y.astype(np.uint8)))
        self.trained_at.append(pose.copy())
        self._fit(apply(pose, X_base), y)
        self.n_samples += len(y)

    def adapt(self, poses: np.ndarray, marginal) -> int:
        """Re-present the keyframes that moved more than ``min_shift`` since they were
        last shown (``marginal(k)``: keyframe k's 6×6 covariance); returns how many."""
        a = self.cfg.adaptation
        if a.mode == "none":
            return 0
        moved = [k for k, T in enumerate(self.trained_at)
                 if max(transform_error(T, poses[k])) > a.min_shift]
        for _ in range(a.passes):
            for k in self.rng.permutation(moved):
                X_base, y = self.samples[k]
                X = apply(poses[k], X_base)
                cov = None
                if self.gaussian:
                    cov = point_covariances(X_base, poses[k], marginal(int(k)), a.range_sigma)
                    if np.sqrt(np.linalg.eigvalsh(cov).max(axis=1)).max() > a.max_sigma:
                        cov = None  # too uncertain to help: points, as in 2D
                self._fit(X, y, cov)
        for k in moved:
            self.trained_at[k] = poses[k].copy()
        return len(moved)

    def rebuild(self, poses: np.ndarray) -> None:
        """A new map from every keyframe at ``poses``, in shuffled chunks."""
        self.hmap = make_map(self.cfg)
        X = np.vstack([apply(poses[k], s[0]) for k, s in enumerate(self.samples)])
        y = np.concatenate([s[1] for s in self.samples])
        order = self.rng.permutation(len(y))
        for s in range(0, len(y), CHUNK):
            idx = order[s : s + CHUNK]
            self.hmap.partial_fit(X[idx], y[idx])

    def _fit(self, X: np.ndarray, y: np.ndarray, cov: np.ndarray | None = None) -> None:
        for s in range(0, len(y), CHUNK):
            self.hmap.partial_fit(X[s : s + CHUNK], y[s : s + CHUNK],
                                  covariances=None if cov is None else cov[s : s + CHUNK])
