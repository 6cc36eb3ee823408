"""The 3D map updater (the counterpart of ``mapping.MapUpdater``): keyframe samples drawn
from each keyframe's rays and kept in base_link's frame, trained at the keyframe's
estimate when it is made, re-presented where a loop closure moved them, and
(``final_map = "rebuild"``) learnt anew at the final poses.

Re-presented samples are Gaussian inputs where the features have a closed form (the
keyframe's 6×6 marginal carried to each point: for a base-frame point p at pose
T = (R, t), a body-frame error ξ = (ω, ρ) moves it by R(ω × p + ρ), so Σ_p = J Σ Jᵀ with
J = R [−[p]ₓ, I]); points otherwise, as in 2D.

With ``[map] background`` the SGD work runs in order on the map thread while SLAM goes
on (``MapThread``): inputs are fixed when queued, so the map is the one a single thread
would give.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

import numpy as np

from ..config import RunConfig
from ..geometry.se3 import apply, skew, transform_error
from ..sensors.cloud import CloudSamplingConfig, ray_samples
from ..telemetry import Stage, StageTimer
from .hilbert_map import HilbertMap
from .map_thread import MapThread
from .mapping import make_map

CHUNK = 1 << 16  # samples per partial_fit
CLOSED_FORM_KINDS = ("fourier", "nystroem", "nystroem_tiled")


def sampling_of(cfg: RunConfig) -> CloudSamplingConfig:
    """The 3D sampling rules of a run configuration."""
    s = cfg.sampling
    return CloudSamplingConfig(s.free_per_metre, s.hit_margin, s.no_return_length,
                               cfg.input.max_range, cfg.input.min_range, voxel=s.voxel,
                               budget=s.cloud_budget)


def point_covariances(points: np.ndarray, T: np.ndarray, cov6: np.ndarray,
                      range_sigma: float) -> np.ndarray:
    """3×3 covariances ``(N, 3, 3)`` in the map frame of base-frame ``points`` at pose
    ``T`` whose body-frame covariance is ``cov6`` (rotation, translation)."""
    R = T[:3, :3]
    px = skew(points)
    J = np.concatenate([-(R @ px), np.broadcast_to(R, px.shape)], axis=2)  # (N, 3, 6)
    return J @ cov6 @ J.transpose(0, 2, 1) + range_sigma**2 * np.eye(3)


class CloudMapUpdater:
    """The keyframes' samples and the Hilbert map trained on them (``hmap`` waits for the
    map thread's queue)."""

    def __init__(self, cfg: RunConfig, timer: StageTimer | None = None) -> None:
        self.cfg = cfg
        self._hmap: HilbertMap = make_map(cfg)
        self.sampling = sampling_of(cfg)
        self.samples: list[tuple[np.ndarray, np.ndarray]] = []  # base frame, compact
        self.trained_at: list[np.ndarray] = []  # the pose each keyframe was last shown at
        self.n_samples = 0
        self.point_counts: Counter = Counter()  # rays set aside (too close, no return)
        # two streams of one seed: rays are drawn on the caller's thread, adaptation
        # order and the rebuild's shuffle on the map thread
        self._ray_rng = np.random.default_rng(cfg.map.seed)
        self.rng = np.random.default_rng(cfg.map.seed)
        a = cfg.adaptation
        kind = cfg.features.kind
        self.gaussian = (a.distribution is True
                         or (a.distribution == "auto" and kind in CLOSED_FORM_KINDS))
        self._worker = MapThread(timer or StageTimer(), cfg.map.background)

    @property
    def hmap(self) -> HilbertMap:
        """The map, once every queued update has run."""
        self._worker.sync()
        return self._hmap

    def ray_samples(self, points: np.ndarray, mount: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
        """A keyframe's labelled samples ``(M, 3)`` in base_link's frame and labels
        ``(M,)``, from its points ``(N, 3)`` (sensor frame) and the sensor's mount."""
        X_base, y, counts = ray_samples(points, mount, self.sampling, self._ray_rng)
        self.point_counts.update(counts)
        return X_base, y

    def train(self, X_base: np.ndarray, y: np.ndarray, pose: np.ndarray) -> None:
        """A new keyframe's samples (base frame), trained at ``pose`` (4×4, map frame;
        copied here, the estimate moves on)."""
        self._worker.run(Stage.MAPPING, len(y), self._add, X_base, y, pose.copy())

    def on_closure(self, poses: np.ndarray,
                   marginal: Callable[[int], np.ndarray] | None) -> None:
        """Adaptation after a loop closure, at keyframe ``poses`` ``(K, 4, 4)`` (a new
        array) with ``marginal(k)`` keyframe k's 6×6 covariance (read by the caller, when
        ``gaussian``)."""
        self._worker.run(Stage.ADAPTATION, 0, self.adapt, poses, marginal)

    def _add(self, X_base: np.ndarray, y: np.ndarray, pose: np.ndarray) -> None:
        """Kept for re-presentation as float32 points (base frame, within the sensor's
        range: 10 µm steps at 100 m) and byte labels, a third of float64's memory over a
        long log."""
        self.samples.append((X_base.astype(np.float32), y.astype(np.uint8)))
        self.trained_at.append(pose)
        self._fit(apply(pose, X_base), y)
        self.n_samples += len(y)

    def adapt(self, poses: np.ndarray, marginal: Callable[[int], np.ndarray] | None) -> int:
        """Re-present the keyframes that moved more than ``min_shift`` since they were
        last shown; returns how many."""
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
                if self.gaussian and marginal is not None:
                    cov = point_covariances(X_base, poses[k], marginal(int(k)), a.range_sigma)
                    if np.sqrt(np.linalg.eigvalsh(cov).max(axis=1)).max() > a.max_sigma:
                        cov = None  # too uncertain to help: points, as in 2D
                self._fit(X, y, cov)
        for k in moved:
            self.trained_at[k] = poses[k].copy()
        return len(moved)

    def rebuild(self, poses: np.ndarray) -> None:
        """A new map from every keyframe at ``poses``, in chunks of one shuffle of all
        their samples (after the queued work). Each chunk is gathered from the keyframes
        and placed when its turn comes, so the rebuild holds one chunk of map-frame
        samples, not all of them (26 M samples of a 10-minute 64-beam log: 0.6 GB)."""
        self._worker.sync()
        self._hmap = make_map(self.cfg)
        starts = np.cumsum([0] + [len(s[1]) for s in self.samples])
        order = self.rng.permutation(int(starts[-1]))
        for s in range(0, len(order), CHUNK):
            X, y = self._gathered(order[s : s + CHUNK], starts, poses)
            self._hmap.partial_fit(X, y)

    def _gathered(self, idx: np.ndarray, starts: np.ndarray, poses: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Samples ``idx`` (positions in all keyframes' samples laid end to end, ``starts``
        the first of each keyframe) in the map frame at ``poses``, in the order given."""
        k = np.searchsorted(starts, idx, side="right") - 1
        local = idx - starts[k]
        X = np.empty((len(idx), 3))
        y = np.empty(len(idx), np.uint8)
        by_keyframe = np.argsort(k, kind="stable")
        bounds = np.flatnonzero(np.diff(k[by_keyframe])) + 1
        for rows in np.split(by_keyframe, bounds):
            kf = int(k[rows[0]])
            X_base, labels = self.samples[kf]
            X[rows] = apply(poses[kf], X_base[local[rows]])
            y[rows] = labels[local[rows]]
        return X, y

    def close(self) -> None:
        """Finish the queued work and stop the map thread; raises its first error."""
        self._worker.close()

    def _fit(self, X: np.ndarray, y: np.ndarray, cov: np.ndarray | None = None) -> None:
        for s in range(0, len(y), CHUNK):
            self._hmap.partial_fit(X[s : s + CHUNK], y[s : s + CHUNK],
                                   covariances=None if cov is None else cov[s : s + CHUNK])
