"""The 3D pose graph: GTSAM ``Pose3`` keyframes joined by ``BetweenFactorPose3`` (front-end
odometry, loop closures under a robust kernel), solved incrementally by iSAM2.

Covariances are GTSAM's: 6×6 in the body frame, ordered (rotation, translation).
"""

from __future__ import annotations

import gtsam
import numpy as np

from ..errors import SlamHilbertError
from ..geometry.se3 import adjoint, invert


def pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(np.asarray(T, dtype=np.float64))


def gaussian6(cov: np.ndarray) -> gtsam.noiseModel.Base:
    """A Gaussian noise model of a (symmetrised, regularised) 6×6 covariance."""
    c = np.asarray(cov, float)
    return gtsam.noiseModel.Gaussian.Covariance(0.5 * (c + c.T) + 1e-12 * np.eye(6))


class PoseGraph3D:
    """Incremental Pose3 graph over keyframe indices 0, 1, 2, …"""

    def __init__(self, robust_k: float = 1.0) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.01)
        params.relinearizeSkip = 1
        self.isam = gtsam.ISAM2(params)
        self.robust_k = robust_k
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._estimate: list[np.ndarray] = []
        self.n_factors = 0

    def __len__(self) -> int:
        return len(self._estimate)

    def add_first(self, T: np.ndarray, sigma: float = 1e-4) -> None:
        """Keyframe 0 at ``T``, held by a tight prior (it anchors the map frame)."""
        if len(self):
            raise SlamHilbertError("the graph already has its first keyframe")
        self._values.insert(0, pose3(T))
        self._graph.add(gtsam.PriorFactorPose3(0, pose3(T),
                                               gtsam.noiseModel.Isotropic.Sigma(6, sigma)))
        self._estimate.append(np.asarray(T, float))
        self.n_factors += 1

    def add_keyframe(self, guess: np.ndarray, relative: np.ndarray, cov: np.ndarray) -> int:
        """A new keyframe at ``guess`` (4×4, map frame) tied to the previous one by
        ``relative`` = T_prev_new with covariance ``cov`` (6×6); returns its index."""
        k = len(self)
        self._values.insert(k, pose3(guess))
        self._graph.add(gtsam.BetweenFactorPose3(k - 1, k, pose3(relative), gaussian6(cov)))
        self._estimate.append(np.asarray(guess, float))
        self.n_factors += 1
        return k

    def add_between(self, i: int, j: int, relative: np.ndarray, cov: np.ndarray) -> None:
        """Another measurement T_i_j between existing keyframes (e.g. wheel odometry)."""
        self._graph.add(gtsam.BetweenFactorPose3(i, j, pose3(relative), gaussian6(cov)))
        self.n_factors += 1

    def add_loop(self, i: int, j: int, relative: np.ndarray, cov: np.ndarray,
                 robust: bool = False) -> None:
        """A loop closure T_i_j between keyframes ``i`` and ``j``. A loop that passed the
        consistency test (``consistent``) is added as it is: a robust kernel scaled by
        the loop's own covariance would take the drift it is there to remove for an
        outlier. ``robust`` wraps it in a Cauchy kernel of scale ``robust_k`` σ."""
        noise = gaussian6(cov)
        if robust:
            noise = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Cauchy.Create(self.robust_k), noise)
        self._graph.add(gtsam.BetweenFactorPose3(i, j, pose3(relative), noise))
        self.n_factors += 1

    def relative_covariance(self, i: int, j: int) -> np.ndarray:
        """Covariance (6×6, body frame of ``j``) of T_i_j by the joint marginal of ``i``
        and ``j``: how far a true closure may lie from the estimate."""
        keys = gtsam.KeyVector([i, j])
        marg = gtsam.Marginals(self.isam.getFactorsUnsafe(), self.isam.calculateEstimate())
        J = marg.jointMarginalCovariance(keys).fullMatrix()
        Tij = invert(self._estimate[i]) @ self._estimate[j]
        A = adjoint(invert(Tij))  # i's body-frame error seen in j's body frame
        B = np.hstack([-A, np.eye(6)])
        return B @ J @ B.T

    def update(self, iterations: int = 1) -> None:
        """Hand the pending keyframes and factors to iSAM2 and read the new estimate."""
        self.isam.update(self._graph, self._values)
        for _ in range(iterations - 1):
            self.isam.update()
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        est = self.isam.calculateEstimate()
        self._estimate = [est.atPose3(k).matrix() for k in range(len(self._estimate))]

    def pose(self, k: int) -> np.ndarray:
        return self._estimate[k]

    def poses(self) -> np.ndarray:
        """All keyframe poses ``(K, 4, 4)`` in the map frame."""
        return np.array(self._estimate).reshape(-1, 4, 4)

    def marginal(self, k: int) -> np.ndarray:
        """Marginal covariance (6×6, body frame of ``k``) of keyframe ``k``."""
        return np.asarray(self.isam.marginalCovariance(k))
