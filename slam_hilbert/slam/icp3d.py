"""3D scan matching: a local voxel-hash map and point-to-plane ICP in SE(3).

The map keeps at most ``max_per_voxel`` points in each voxel of ``voxel`` metres (the
first ones seen: a voxel fills once and then stops moving), within ``max_distance`` of
the sensor, each with the normal of its neighbourhood (a plane fitted to its 16 nearest
map points when it is added). Registration is Gauss–Newton on the point-to-plane
distances, with a Geman–McClure weight of scale ``threshold / 3`` so correspondences far
beyond the expected motion error count little (the design of KISS-ICP, Vizzo et al.
2023, with planes instead of points), and a prior on the initial guess so a direction
the geometry leaves open (a long aisle) keeps the motion prior instead of sliding.
Nearest neighbours come from SciPy's compiled k-d trees: one over the settled map and
one over the points added since it was built, which is rebuilt with each insertion; the
settled tree is rebuilt only when the recent one reaches ``RECENT_SHARE`` of it (or the
map is pruned), so a cloud costs a tree over a few thousand points instead of the whole
map (a hall-sized map of 0.8 M points took 120 ms a cloud to rebuild). The two answers
are merged exactly: the nearest of both is the nearest of the union.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.se3 import apply, increment, invert

NORMAL_NEIGHBOURS = 16
MAX_ROTATION_STEP = 0.2  # rad per Gauss–Newton iteration
PRUNE_EVERY = 10  # insertions between drops of the points out of range
KEY_MASK = (1 << 21) - 1  # voxel index bits per axis of a packed key
RECENT_SHARE = 0.05  # recent points, as a share of the settled ones, before a full rebuild


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 per point naming its voxel: each axis's voxel index modulo 2**21, so any
    coordinate packs without spilling into the next axis's bits, and two voxels share a
    key only when 2**21 voxels (629 km at 0.3 m) apart on an axis, never within one cloud
    or local map."""
    c = np.floor(points / voxel).astype(np.int64) & KEY_MASK
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


def first_per_voxel(points: np.ndarray, voxel: float) -> np.ndarray:
    """The first point of each voxel, in input order: real returns (not centroids, as
    ``sensors.cloud.voxel_downsample`` gives for the map), from one packed key per point."""
    if voxel <= 0 or len(points) == 0:
        return points
    _, first = np.unique(voxel_keys(points, voxel), return_index=True)
    return points[np.sort(first)]


def plane_normals(points: np.ndarray, neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals ``(N, 3)`` of the planes through each point's neighbours ``(N, k)``
    (rows of ``points``), and their planarity in [0, 1] (1: a plane, 0: a line)."""
    nb = points[neighbours]
    centred = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred) / neighbours.shape[1]
    vals, vecs = np.linalg.eigh(cov)
    # 1 − λ₀/λ₁: near 1 for a plane, near 0 for a line (one ring of one sweep: its two
    # smallest spreads are alike and its normal is any direction across the line)
    planarity = 1.0 - vals[:, 0] / np.maximum(vals[:, 1], 1e-12)
    return vecs[:, :, 0], np.clip(planarity, 0.0, 1.0)


class VoxelHashMap:
    """Points ``(N, 3)`` in the odometry frame with their normals; see the module text."""

    def __init__(self, voxel: float, max_per_voxel: int = 20, max_distance: float = 100.0
                 ) -> None:
        self.voxel = voxel
        self.max_per_voxel = max_per_voxel
        self.max_distance = max_distance
        self.points = np.zeros((0, 3))
        self.normals = np.zeros((0, 3))
        self.planarity = np.zeros(0)
        self._keys = np.zeros(0, np.int64)
        self._counts: dict[int, int] = {}  # points per voxel key
        self._adds = 0
        self._settled: cKDTree | None = None  # over points[:_n_settled]
        self._recent: cKDTree | None = None  # over points[_n_settled:]
        self._n_settled = 0

    def __len__(self) -> int:
        return len(self.points)

    @property
    def ready(self) -> bool:
        """Whether the map has points to match against."""
        return self._settled is not None

    def _rebuild(self) -> None:
        """Trees over the settled and recent points (all settled after a prune or once
        the recent ones outgrow ``RECENT_SHARE``)."""
        n = len(self.points)
        if self._settled is None or self._n_settled > n \
                or n - self._n_settled > RECENT_SHARE * self._n_settled:
            self._settled = cKDTree(self.points, balanced_tree=False, compact_nodes=False)
            self._n_settled = n
        recent = self.points[self._n_settled:]
        self._recent = (cKDTree(recent, balanced_tree=False, compact_nodes=False)
                        if len(recent) else None)

    def nearest(self, query: np.ndarray, distance_upper_bound: float = np.inf
                ) -> tuple[np.ndarray, np.ndarray]:
        """Distance and index (into ``points``) of each query point's nearest map point,
        ``inf`` and ``len(self)`` beyond ``distance_upper_bound``, like ``cKDTree.query``."""
        dist, idx = self._settled.query(query, distance_upper_bound=distance_upper_bound)
        idx = np.where(np.isfinite(dist), idx, len(self.points))
        if self._recent is not None:
            d2, i2 = self._recent.query(query, distance_upper_bound=distance_upper_bound)
            closer = d2 < dist
            dist = np.where(closer, d2, dist)
            idx = np.where(closer, i2 + self._n_settled, idx)
        return dist, idx

    def neighbours(self, query: np.ndarray, k: int) -> np.ndarray:
        """Indices ``(N, k)`` into ``points`` of each query point's ``k`` nearest (k ≤
        ``len(self)``), nearest first."""
        dist, idx = self._settled.query(query, k=k)
        dist, idx = dist.reshape(len(query), -1), idx.reshape(len(query), -1)
        if self._recent is not None:
            d2, i2 = self._recent.query(query, k=min(k, len(self.points) - self._n_settled))
            dist = np.hstack([dist, d2.reshape(len(query), -1)])
            idx = np.hstack([idx, i2.reshape(len(query), -1) + self._n_settled])
            order = np.argsort(dist, axis=1, kind="stable")[:, :k]
            idx = np.take_along_axis(idx, order, axis=1)
        return idx[:, :k]

    def add(self, points: np.ndarray, origin: np.ndarray) -> None:
        """Insert ``points`` (odometry frame) into voxels with room left; every
        ``PRUNE_EVERY`` insertions drop what lies beyond ``max_distance`` of ``origin``
        (the sensor); fit the new points' normals. (Refitting every point's normal as
        later sweeps fill its voxel was measured: the same drift at a quarter the speed.)"""
        self._adds += 1
        if self._adds % PRUNE_EVERY == 0 and len(self.points):
            near = np.linalg.norm(self.points - origin, axis=1) <= self.max_distance
            if not near.all():
                for key, n in zip(*np.unique(self._keys[~near], return_counts=True),
                                  strict=True):
                    self._counts[int(key)] -= int(n)
                self.points, self.normals = self.points[near], self.normals[near]
                self.planarity, self._keys = self.planarity[near], self._keys[near]
                self._settled = None  # indices moved: both trees are rebuilt below
        keys = voxel_keys(points, self.voxel)
        order = np.argsort(keys, kind="stable")
        uniq, first, n_in = np.unique(keys[order], return_index=True, return_counts=True)
        room = np.array([self.max_per_voxel - self._counts.get(int(k), 0) for k in uniq],
                        dtype=np.int64).reshape(-1)
        rank = np.arange(len(order)) - np.repeat(first, n_in)
        take = order[rank < np.repeat(room, n_in)]
        if not len(take) and self.ready:
            return
        take = np.sort(take)
        for k, n in zip(uniq, np.minimum(n_in, np.maximum(room, 0)), strict=True):
            if n > 0:
                self._counts[int(k)] = self._counts.get(int(k), 0) + int(n)
        added = points[take]
        self.points = np.vstack([self.points, added])
        self._keys = np.concatenate([self._keys, keys[take]])
        self._rebuild()
        k = min(NORMAL_NEIGHBOURS, len(self.points))
        normals = np.tile([0.0, 0.0, 1.0], (len(added), 1))
        planarity = np.zeros(len(added))
        if k >= 3 and len(added):
            nb = self.neighbours(added, k)
            normals, planarity = plane_normals(self.points, nb)
        self.normals = np.vstack([self.normals, normals])
        self.planarity = np.concatenate([self.planarity, planarity])


@dataclass
class Registration:
    """A registration's result: ``pose`` (4×4, source frame → map frame), the
    Gauss–Newton information ``hessian`` (6×6, (ω, v) on the left, m⁻² / rad⁻²) of the
    data alone, ``rms`` of the inlier distances (m), the ``inliers`` share of source
    points within the threshold, and ``iterations``."""

    pose: np.ndarray
    hessian: np.ndarray
    rms: float
    inliers: float
    iterations: int

    def covariance(self, floor_m: float = 0.005, floor_rad: float = 0.001) -> np.ndarray:
        """6×6 covariance (ω, v) on the left: σ² H⁻¹ with σ the rms distance, plus floors
        (a match is never believed beyond the map's own resolution)."""
        sigma2 = max(self.rms, 0.01) ** 2
        H = self.hessian + 1e-9 * np.eye(6)
        cov = sigma2 * np.linalg.inv(H)
        cov = 0.5 * (cov + cov.T)
        cov[np.diag_indices(3)] += floor_rad**2
        cov[3:, 3:][np.diag_indices(3)] += floor_m**2
        return cov


def register(source: np.ndarray, target: VoxelHashMap, guess: np.ndarray,
             threshold: float, prior_sigma: tuple[float, float] = (0.05, 0.5),
             max_iterations: int = 30, tol: float = 1e-5) -> Registration:
    """Point-to-plane ICP of ``source`` points ``(N, 3)`` (their own frame) onto
    ``target`` from ``guess`` (4×4); correspondences farther than ``threshold`` (m) are
    ignored. ``prior_sigma`` (rad, m) holds the result near the guess where the data say
    nothing (none: ``(inf, inf)``)."""
    T = guess.copy()
    prior = np.diag([prior_sigma[0] ** -2] * 3 + [prior_sigma[1] ** -2] * 3)
    scale2 = (threshold / 3.0) ** 2
    H = np.zeros((6, 6))
    rms, share, it = np.inf, 0.0, 0
    if not target.ready or not len(source):
        return Registration(T, H, rms, share, 0)
    for it in range(1, max_iterations + 1):  # noqa: B007 - reported below
        P = apply(T, source)
        dist, idx = target.nearest(P, distance_upper_bound=threshold)
        ok = np.isfinite(dist)
        share = float(ok.mean())
        if ok.sum() < 6:
            break
        P, idx = P[ok], idx[ok]
        n = target.normals[idx]
        r = np.einsum("ij,ij->i", P - target.points[idx], n)
        J = np.hstack([np.cross(P, n), n])  # d r / d(ω, v) for p → exp(ω) p + v
        w = scale2 / (scale2 + r * r) ** 2 * target.planarity[idx]
        H = J.T @ (J * w[:, None])
        g = J.T @ (w * r)
        rms = float(np.sqrt(np.average(r * r, weights=w + 1e-12)))
        # the prior, on the accumulated step from the guess (small-angle form)
        D = T @ invert(guess)
        dev = np.concatenate([_vee(D[:3, :3]), D[:3, 3]])
        try:
            delta = -np.linalg.solve(H + prior, g + prior @ dev)
        except np.linalg.LinAlgError:
            break
        if not np.isfinite(delta).all():
            break
        # a Gauss–Newton step longer than the threshold is outside the linearisation
        delta *= min(1.0, threshold / max(np.linalg.norm(delta[3:]), 1e-12),
                     MAX_ROTATION_STEP / max(np.linalg.norm(delta[:3]), 1e-12))
        T = increment(delta) @ T
        if np.linalg.norm(delta[:3]) < tol and np.linalg.norm(delta[3:]) < tol:
            break
    return Registration(T, H, rms, share, it)


def _vee(R: np.ndarray) -> np.ndarray:
    """The small-angle rotation vector of ``R`` (exact to first order)."""
    return 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
