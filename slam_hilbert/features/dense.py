"""Dense features of the RBF kernel k(x, x') = exp(−γ‖x − x'‖²): random Fourier (eq. 7)
and Nyström (eq. 8). Both have closed-form expected features of Gaussian inputs."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.cluster.vq import kmeans2

from ..errors import InputError
from ..validation import as_points
from .base import Features


def rbf(X: np.ndarray, C: np.ndarray, gamma: float) -> np.ndarray:
    """RBF kernel matrix exp(−γ‖x − c‖²), ``(N, M)``."""
    d2 = (X**2).sum(1)[:, None] + (C**2).sum(1)[None, :] - 2.0 * X @ C.T
    return np.exp(-gamma * np.clip(d2, 0.0, None))


class RBFFeatures(Features):
    """Shared part of the dense RBF approximations: ``n_components``, ``gamma`` (m⁻²) and
    the seed; the kernel's length scale sizes quadrature rules; closed-form Gaussian
    inputs exist."""

    def __init__(self, n_components: int, gamma: float, random_state: int | None) -> None:
        if n_components < 1 or gamma <= 0:
            raise InputError(f"{type(self).__name__} needs n_components >= 1 and gamma > 0")
        self.n_components = int(n_components)
        self.gamma = float(gamma)
        self.random_state = random_state

    def has_exact_gaussian(self) -> bool:
        return True

    def _kernel_scale(self) -> float:
        return float(np.sqrt(2.0 * self.gamma))

    def _base_state(self) -> dict[str, Any]:
        return {"n_components": self.n_components, "gamma": self.gamma, "dim": self.dim_}


class FourierFeatures(RBFFeatures):
    """Random Fourier features φ_j(x) = √(2/m) cos(s_jᵀx + b_j), s ~ N(0, 2γI), b ~ U[−π, π].

    Their inner products approximate the RBF kernel k(x, x') = exp(−γ‖x − x'‖²) (eq. 7).
    Default γ = 4 m⁻²: on the Intel protocol the Fourier map gains with γ (0.916 AUC at
    γ = 1, 0.933 at 2, 0.949 at 4 with 10,000 components), as the paper's Fig. 8 notes.
    ``dtype="float32"`` evaluates the cosine in single precision (about 10x faster here,
    |error| < 1e-6, phases still formed in float64); ``"float64"`` is exact to rounding.
    """

    kind = "fourier"

    def __init__(
        self, n_components: int = 10000, gamma: float = 4.0, random_state: int | None = 0,
        dtype: str = "float32",
    ) -> None:
        super().__init__(n_components, gamma, random_state)
        if dtype not in ("float32", "float64"):
            raise InputError("dtype must be 'float32' or 'float64'")
        self.dtype = dtype

    def _fit(self, X: np.ndarray) -> None:
        rng = np.random.default_rng(self.random_state)
        self.frequencies_ = rng.normal(
            0.0, np.sqrt(2.0 * self.gamma), (self.dim_, self.n_components)
        )
        self.phases_ = rng.uniform(-np.pi, np.pi, self.n_components)
        self.scale_ = np.sqrt(2.0 / self.n_components)

    @property
    def n_features_(self) -> int:
        return self.n_components

    def _transform(self, X: np.ndarray, allocate: bool) -> np.ndarray:
        phase = self.phases_ + X[:, :1] * self.frequencies_[0]
        for d in range(1, self.dim_):
            phase += X[:, d : d + 1] * self.frequencies_[d]
        if self.dtype == "float64":
            return self.scale_ * np.cos(phase)
        out = np.cos(phase.astype(np.float32))
        out *= np.float32(self.scale_)
        return out.astype(np.float64)

    def _transform_gaussian_exact(self, means: np.ndarray, covs: np.ndarray,
                                  allocate: bool = False) -> np.ndarray:
        s = self.frequencies_
        damp = np.exp(-0.5 * np.einsum("im,nij,jm->nm", s, covs, s))
        return self.scale_ * damp * np.cos(means @ s + self.phases_)

    def gradient_dot(self, X: np.ndarray, w: np.ndarray) -> np.ndarray:
        X = self._check(X)
        sin = np.sin(X @ self.frequencies_ + self.phases_)
        return -self.scale_ * (sin * w) @ self.frequencies_.T

    def state(self) -> dict[str, Any]:
        return {**self._base_state(), "dtype": self.dtype, "frequencies": self.frequencies_,
                "phases": self.phases_}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> FourierFeatures:
        obj = cls(int(state["n_components"]), float(state["gamma"]), None,
                  str(state.get("dtype", "float64")))
        obj.dim_ = int(state["dim"])
        obj.frequencies_ = np.asarray(state["frequencies"], dtype=np.float64)
        obj.phases_ = np.asarray(state["phases"], dtype=np.float64)
        obj.scale_ = np.sqrt(2.0 / obj.n_components)
        return obj


class NystroemFeatures(RBFFeatures):
    """Nyström features Φ(x) = D^{-1/2} Vᵀ k(x, C) of the RBF kernel exp(−γ‖x − c‖²) (eq. 8).

    Inducing points ``C`` come from k-means++ on (a subsample of) the fitted data unless
    ``centers`` is given; eigenvalues below ``rank_tol`` × the largest are truncated.
    Default γ = 2 m⁻² (Intel protocol, 1,000 centres: 0.917 AUC at γ = 1, 0.935 at 2,
    0.932 at 4).
    """

    kind = "nystroem"

    def __init__(
        self,
        n_components: int = 1000,
        gamma: float = 2.0,
        random_state: int | None = 0,
        centers: np.ndarray | None = None,
        rank_tol: float = 1e-8,
        max_fit_samples: int = 20000,
    ) -> None:
        super().__init__(n_components, gamma, random_state)
        self.centers = None if centers is None else as_points(centers, name="centers")
        self.rank_tol = float(rank_tol)
        self.max_fit_samples = int(max_fit_samples)

    def _fit(self, X: np.ndarray) -> None:
        rng = np.random.default_rng(self.random_state)
        if self.centers is not None:
            centers = self.centers
        else:
            uniq = np.unique(X, axis=0)
            if len(uniq) > self.max_fit_samples:
                uniq = uniq[rng.choice(len(uniq), self.max_fit_samples, replace=False)]
            k = min(self.n_components, len(uniq))
            centers, _ = kmeans2(uniq, k, iter=10, minit="++", seed=rng)
        self._set_centers(np.asarray(centers, dtype=np.float64))

    def _set_centers(self, centers: np.ndarray) -> None:
        self.centers_ = centers
        evals, evecs = np.linalg.eigh(rbf(centers, centers, self.gamma))
        keep = evals > self.rank_tol * evals.max()
        evals, evecs = evals[keep][::-1], evecs[:, keep][:, ::-1]
        self.projection_ = (evecs / np.sqrt(evals)).T  # (r, m)

    @property
    def n_features_(self) -> int:
        return self.projection_.shape[0]

    def _transform(self, X: np.ndarray, allocate: bool) -> np.ndarray:
        return rbf(X, self.centers_, self.gamma) @ self.projection_.T

    # the projection is linear: average the kernel vectors, then project once
    def _linear_basis(self, X: np.ndarray, allocate: bool) -> np.ndarray:
        return rbf(X, self.centers_, self.gamma)

    def _from_linear_basis(self, B: np.ndarray) -> np.ndarray:
        return B @ self.projection_.T

    def _transform_gaussian_exact(self, means: np.ndarray, covs: np.ndarray,
                                  allocate: bool = False) -> np.ndarray:
        d = self.dim_
        a = np.eye(d) + 2.0 * self.gamma * covs  # (N, D, D)
        ainv = np.linalg.inv(a)
        norm = 1.0 / np.sqrt(np.linalg.det(a))
        diff = means[:, None, :] - self.centers_[None, :, :]  # (N, M, D)
        quad = np.einsum("nmi,nij,nmj->nm", diff, ainv, diff)
        return (norm[:, None] * np.exp(-self.gamma * quad)) @ self.projection_.T

    def gradient_dot(self, X: np.ndarray, w: np.ndarray) -> np.ndarray:
        X = self._check(X)
        u = self.projection_.T @ w  # weights on the kernel columns
        ku = rbf(X, self.centers_, self.gamma) * u
        return -2.0 * self.gamma * (ku.sum(1)[:, None] * X - ku @ self.centers_)

    def state(self) -> dict[str, Any]:
        return {**self._base_state(), "centers": self.centers_, "rank_tol": self.rank_tol}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> NystroemFeatures:
        obj = cls(int(state["n_components"]), float(state["gamma"]), None)
        obj.rank_tol = float(state["rank_tol"])
        obj.dim_ = int(state["dim"])
        obj._set_centers(np.asarray(state["centers"], dtype=np.float64))
        return obj
