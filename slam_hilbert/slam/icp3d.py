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

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .._jit import HAVE_NUMBA
from ..geometry.se3 import apply, increment, invert, skew
from .icp3d_kernels import plane_fits, point_to_plane_system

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


def plane_normals(points: np.ndarray, neighbours: np.ndarray, compiled: bool | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals ``(N, 3)`` of the planes through each point's neighbours ``(N, k)``
    (rows of ``points``), and their planarity in [0, 1] (1: a plane, 0: a line); by the
    compiled kernel when numba is there (``compiled`` None), 13× faster than NumPy's
    batched ``eigh``."""
    if HAVE_NUMBA if compiled is None else compiled:
        return plane_fits(points, neighbours)
    nb = points[neighbours]
    centred = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred) / neighbours.shape[1]
    vals, vecs = np.linalg.eigh(cov)
    # 1 − λ₀/λ₁: near 1 for a plane, near 0 for a line (one ring of one sweep: its two
    # smallest spreads are alike and its normal is any direction across the line)
    planarity = 1.0 - vals[:, 0] / np.maximum(vals[:, 1], 1e-12)
    return vecs[:, :, 0], np.clip(planarity, 0.0, 1.0)


class GrowingRows:
    """An array's rows appended in place: a buffer that doubles when full, the rows in use
    a view of it, so that a map of 0.3 M points is not copied whole for each cloud's few
    thousand new ones."""

    def __init__(self, width: int, dtype: type = np.float64) -> None:
        self._buf = np.zeros((16, width) if width else 16, dtype)
        self._n = 0

    @property
    def rows(self) -> np.ndarray:
        return self._buf[: self._n]

    def append(self, rows: np.ndarray) -> None:
        end = self._n + len(rows)
        if end > len(self._buf):
            grown = np.zeros((max(end, 2 * len(self._buf)), *self._buf.shape[1:]),
                             self._buf.dtype)
            grown[: self._n] = self._buf[: self._n]
            self._buf = grown
        self._buf[self._n : end] = rows
        self._n = end

    def keep(self, mask: np.ndarray) -> None:
        """Only the rows where ``mask`` is true, in order (a new buffer: views of the old
        one, such as a k-d tree's data, stay as they were)."""
        kept = self.rows[mask]
        self._buf = np.zeros((max(16, 2 * len(kept)), *self._buf.shape[1:]), self._buf.dtype)
        self._n = 0
        self.append(kept)


class VoxelCounts:
    """How many map points each voxel key holds: sorted unique keys and their counts, so
    a cloud's thousands of voxels are looked up and updated in a few array operations."""

    def __init__(self) -> None:
        self.keys = np.zeros(0, np.int64)
        self.counts = np.zeros(0, np.int64)

    def _locate(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where each of ``keys`` is (or would go) in the sorted keys, and whether it is there."""
        pos = np.searchsorted(self.keys, keys)
        if not len(self.keys):
            return pos, np.zeros(len(keys), bool)
        return pos, self.keys[np.minimum(pos, len(self.keys) - 1)] == keys

    def count(self, keys: np.ndarray) -> np.ndarray:
        """Points held in each of ``keys`` (0 for a voxel not in the map)."""
        pos, found = self._locate(keys)
        held = np.zeros(len(keys), np.int64)
        held[found] = self.counts[pos[found]]
        return held

    def add(self, keys: np.ndarray, n: np.ndarray) -> None:
        """``n`` more points in each of the sorted unique ``keys``."""
        keys, n = keys[n > 0], n[n > 0]
        pos, found = self._locate(keys)
        self.counts[pos[found]] += n[found]
        self.keys = np.insert(self.keys, pos[~found], keys[~found])
        self.counts = np.insert(self.counts, pos[~found], n[~found])

    def remove(self, keys: np.ndarray) -> None:
        """One point fewer for each entry of ``keys`` (keys held in the map)."""
        uniq, n = np.unique(keys, return_counts=True)
        pos = np.searchsorted(self.keys, uniq)
        self.counts[pos] -= n
        kept = self.counts > 0
        self.keys, self.counts = self.keys[kept], self.counts[kept]


class VoxelHashMap:
    """Points ``(N, 3)`` in the odometry frame with their normals; see the module text."""

    def __init__(self, voxel: float, max_per_voxel: int = 20, max_distance: float = 100.0
                 ) -> None:
        self.voxel = voxel
        self.max_per_voxel = max_per_voxel
        self.max_distance = max_distance
        self._points, self._normals = GrowingRows(3), GrowingRows(3)
        self._planarity, self._keys = GrowingRows(0), GrowingRows(0, np.int64)
        self._voxels = VoxelCounts()  # points per voxel key
        self._adds = 0
        self._settled: cKDTree | None = None  # over points[:_n_settled]
        self._recent: cKDTree | None = None  # over points[_n_settled:]
        self._n_settled = 0

    def __len__(self) -> int:
        return len(self._points.rows)

    @property
    def points(self) -> np.ndarray:
        """The map's points ``(N, 3)`` (odometry frame; a view: read, never write)."""
        return self._points.rows

    @property
    def normals(self) -> np.ndarray:
        """Each point's unit normal ``(N, 3)``."""
        return self._normals.rows

    @property
    def planarity(self) -> np.ndarray:
        """How planar each point's neighbourhood is ``(N,)``, in [0, 1]."""
        return self._planarity.rows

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
                self._voxels.remove(self._keys.rows[~near])
                for rows in (self._points, self._normals, self._planarity, self._keys):
                    rows.keep(near)
                self._settled = None  # indices moved: both trees are rebuilt below
        keys = voxel_keys(points, self.voxel)
        order = np.argsort(keys, kind="stable")
        uniq, first, n_in = np.unique(keys[order], return_index=True, return_counts=True)
        room = self.max_per_voxel - self._voxels.count(uniq)
        rank = np.arange(len(order)) - np.repeat(first, n_in)
        take = order[rank < np.repeat(room, n_in)]
        if not len(take) and self.ready:
            return
        take = np.sort(take)
        self._voxels.add(uniq, np.minimum(n_in, np.maximum(room, 0)))
        added = points[take]
        self._points.append(added)
        self._keys.append(keys[take])
        self._rebuild()
        k = min(NORMAL_NEIGHBOURS, len(self.points))
        normals = np.tile([0.0, 0.0, 1.0], (len(added), 1))
        planarity = np.zeros(len(added))
        if k >= 3 and len(added):
            nb = self.neighbours(added, k)
            normals, planarity = plane_normals(self.points, nb)
        self._normals.append(normals)
        self._planarity.append(planarity)


@dataclass
class Registration:
    """A registration's result: ``pose`` (4×4, source frame → map frame), the
    Gauss–Newton information ``hessian`` (6×6, (ω, v) on the left, m⁻² / rad⁻²) of the
    data alone, ``rms`` of the inlier distances (m), the ``inliers`` share of source
    points within the threshold, ``iterations``, and each source point's distance to its
    nearest map point at the last iteration's pose (m, inf beyond the threshold; the
    final step is under the tolerance, so these are the result's up to 0.1 mm)."""

    pose: np.ndarray
    hessian: np.ndarray
    rms: float
    inliers: float
    iterations: int
    distances: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def share_within(self, reach: float) -> float:
        """The share of source points within ``reach`` (≤ the threshold) of the map."""
        return float((self.distances <= reach).mean()) if len(self.distances) else 0.0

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
             max_iterations: int = 30, tol: float = 1e-4, compiled: bool | None = None,
             point_weight: float = 0.0) -> Registration:
    """Point-to-plane ICP of ``source`` points ``(N, 3)`` (their own frame) onto
    ``target`` from ``guess`` (4×4); correspondences farther than ``threshold`` (m) are
    ignored. ``prior_sigma`` (rad, m) holds the result near the guess where the data say
    nothing (none: ``(inf, inf)``). A step under ``tol`` (rad and m) ends it: KISS-ICP's
    criterion, 0.1 mm (a tenth of that took 8.4 iterations a cloud instead of 6.0 on the
    64-beam log, for the same track). ``point_weight`` > 0 adds point-to-point terms
    for the correspondences whose neighbourhood is not planar (GenZ-ICP's idea: edges and
    clutter pin the directions a corridor's planes leave open). Each iteration's system
    is summed by a compiled loop when numba is there (``compiled`` None), else by NumPy."""
    T = guess.copy()
    compiled = HAVE_NUMBA if compiled is None else compiled
    prior = np.diag([prior_sigma[0] ** -2] * 3 + [prior_sigma[1] ** -2] * 3)
    scale2 = (threshold / 3.0) ** 2
    H = np.zeros((6, 6))
    rms, share, it = np.inf, 0.0, 0
    dist = np.zeros(0)
    if not target.ready or not len(source):
        return Registration(T, H, rms, share, 0)
    for it in range(1, max_iterations + 1):  # noqa: B007 - reported below
        P = apply(T, source)
        dist, idx = target.nearest(P, distance_upper_bound=threshold)
        if compiled:
            H_it, g, rms_it, matched = point_to_plane_system(
                P, dist, idx, target.points, target.normals, target.planarity, scale2,
                point_weight)
        else:
            H_it, g, rms_it, matched = _point_to_plane_system(P, dist, idx, target, scale2,
                                                              point_weight)
        share = matched / len(P)
        if matched < 6:
            break
        H, rms = H_it, float(rms_it)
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
    return Registration(T, H, rms, share, it, dist)


def _point_to_plane_system(P: np.ndarray, dist: np.ndarray, idx: np.ndarray,
                           target: VoxelHashMap, scale2: float, point_weight: float = 0.0
                           ) -> tuple[np.ndarray, np.ndarray, float, int]:
    """``icp3d_kernels.point_to_plane_system`` in NumPy (the interpreted path)."""
    ok = np.isfinite(dist)
    if ok.sum() < 6:
        return np.zeros((6, 6)), np.zeros(6), np.inf, int(ok.sum())
    P, idx = P[ok], idx[ok]
    n = target.normals[idx]
    r = np.einsum("ij,ij->i", P - target.points[idx], n)
    J = np.hstack([np.cross(P, n), n])  # d r / d(ω, v) for p → exp(ω) p + v
    w = scale2 / (scale2 + r * r) ** 2 * target.planarity[idx]
    rms = float(np.sqrt(np.average(r * r, weights=w + 1e-12)))
    H, g = J.T @ (J * w[:, None]), J.T @ (w * r)
    if point_weight > 0:
        planarity = target.planarity[idx]
        alpha = max(planarity.mean(), 1e-3)
        e = P - target.points[idx]
        wp = (point_weight * (1 - alpha) / alpha * scale2
              / (scale2 + np.einsum("ij,ij->i", e, e)) ** 2 * (1 - planarity))
        Jp = np.concatenate([-skew(P), np.broadcast_to(np.eye(3), (len(P), 3, 3))], axis=2)
        H = H + np.einsum("n,nki,nkj->ij", wp, Jp, Jp)
        g = g + np.einsum("n,nki,nk->i", wp, Jp, e)
    return H, g, rms, int(ok.sum())


def _vee(R: np.ndarray) -> np.ndarray:
    """The small-angle rotation vector of ``R`` (exact to first order)."""
    return 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
