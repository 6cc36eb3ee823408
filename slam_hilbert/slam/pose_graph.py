"""The pose graph: GTSAM ``Pose2`` keyframes, odometry / scan-match / loop factors, iSAM2.

Covariances are GTSAM's: body frame, ordered (x, y, θ).

Work per keyframe stays small as the graph grows (a log of hours): an update that only
extends the graph as a tree (new keyframes hanging off the old ones, each by factors to
one keyframe) changes neither the old poses nor their marginals, so it keeps the cached
marginals and reads the estimate of the keys its factors touched (in graphs of
``EXACT_BELOW`` keyframes or more; smaller ones re-read every pose); an update that
closes a loop, removes factors or
relinearises older keys (a correction settling) re-reads everything, as does every
eighth of growth. Relinearisation runs every
``relinearize_skip`` updates, and at every update that closes a loop or removes factors.
"""

from __future__ import annotations

import logging

import gtsam
import numpy as np

from ..config import GraphConfig
from ..errors import SlamHilbertError

log = logging.getLogger(__name__)

# Below this many keyframes every update re-reads all poses (under ~1.5 ms, less than a
# keyframe's scan match, and the estimate stays the exact one); beyond it the read grows
# to 7.7 ms at 8,000 keyframes, so tree-extending updates read what they touched.
EXACT_BELOW = 2048


def _pose(p: np.ndarray) -> gtsam.Pose2:
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


def gaussian(cov: np.ndarray) -> gtsam.noiseModel.Base:
    """A Gaussian noise model from a (symmetrised, regularised) 3x3 covariance."""
    c = 0.5 * (np.asarray(cov, float) + np.asarray(cov, float).T) + 1e-12 * np.eye(3)
    return gtsam.noiseModel.Gaussian.Covariance(c)


class PoseGraph:
    """Incremental pose graph over keyframe indices 0, 1, 2, …"""

    def __init__(self, relinearize_threshold: float = 0.01, robust: str = "cauchy",
                 robust_k: float = 1.0, match_cov_scale: float = 1.0,
                 closure_iterations: int = 0, relinearize_skip: int = 1,
                 exact_below: int = EXACT_BELOW) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(relinearize_threshold)
        params.relinearizeSkip = relinearize_skip  # updates that close loops: every time
        params.setFactorization("QR")  # robust to the ill-conditioning of corridor matches
        self.isam = gtsam.ISAM2(params)
        if robust not in ("cauchy", "huber"):
            raise SlamHilbertError(f"robust kernel must be cauchy or huber, not {robust!r}")
        self.robust = robust
        self.robust_k = robust_k
        self.match_cov_scale = match_cov_scale
        self.closure_iterations = closure_iterations  # extra relinearisations after a loop
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._pending_tags: list = []  # per pending factor: its tag (see add_between) or None
        self._pending_keys: list[tuple[int, ...]] = []  # per pending factor: its keys
        self._removals: list[int] = []
        self._tagged: dict = {}  # tag -> index of the factor inside iSAM2
        self._estimate: np.ndarray = np.zeros((0, 3))
        self._marginals: dict[int, np.ndarray] = {}
        self._fresh_at = 0  # graph size at the last full refresh of the estimate
        self.exact_below = exact_below  # keyframes: smaller graphs re-read every pose
        self.n_factors = 0
        self.revision = 0  # counts updates: anything derived from the estimate keys on it

    @classmethod
    def from_config(cls, cfg: GraphConfig) -> PoseGraph:
        return cls(robust=cfg.robust, match_cov_scale=cfg.match_cov_scale,
                   closure_iterations=cfg.extra_iterations,
                   relinearize_skip=cfg.relinearize_skip)

    @property
    def size(self) -> int:
        return len(self._estimate)

    def add_keyframe(self, k: int, initial: np.ndarray, prior_cov: np.ndarray | None = None):
        """Insert keyframe ``k`` at ``initial``; the first keyframe gets a prior (anchor)."""
        if k != self.size + self._values.size():
            raise SlamHilbertError(f"keyframes must be added in order (got {k})")
        self._values.insert(k, _pose(initial))
        if prior_cov is not None:
            self._graph.add(gtsam.PriorFactorPose2(k, _pose(initial), gaussian(prior_cov)))
            self._pending_tags.append(None)
            self._pending_keys.append((k,))
            self.n_factors += 1

    def seed(self, factors: gtsam.NonlinearFactorGraph, poses: np.ndarray,
             anchor_cov: np.ndarray) -> None:
        """Start from a saved graph (``graph_file.read_g2o_2d``): keyframes 0 … K−1 at
        ``poses``, the first anchored with ``anchor_cov``, every factor as saved; one
        update."""
        if self.size or self._values.size():
            raise SlamHilbertError("a pose graph is seeded before its first keyframe")
        for k, p in enumerate(poses):
            self.add_keyframe(k, p, anchor_cov if k == 0 else None)
        for i in range(factors.size()):
            f = factors.at(i)
            self._graph.add(f)
            self._pending_tags.append(None)
            self._pending_keys.append(tuple(int(k) for k in f.keys()))
            self.n_factors += 1
        self.update()

    def pin(self, poses: np.ndarray, cov: np.ndarray) -> None:
        """Start from keyframes 0 … K−1 held at ``poses`` (each by a prior of ``cov``): a
        map to localize in, which the new keyframes' factors cannot move; one update."""
        if self.size or self._values.size():
            raise SlamHilbertError("a pose graph is pinned before its first keyframe")
        for k, p in enumerate(poses):
            self.add_keyframe(k, p, cov)
        self.update()

    def add_between(self, i: int, j: int, measured: np.ndarray, cov: np.ndarray,
                    robust: bool = False, tag: object = None) -> None:
        """A relative-pose factor: the pose of ``j`` in ``i``'s frame is ``measured``.
        A ``tag`` names it for ``replace``."""
        noise = gaussian(cov)
        if robust:
            est = (gtsam.noiseModel.mEstimator.Cauchy.Create(self.robust_k)
                   if self.robust == "cauchy"
                   else gtsam.noiseModel.mEstimator.Huber.Create(self.robust_k))
            noise = gtsam.noiseModel.Robust.Create(est, noise)
        self._graph.add(gtsam.BetweenFactorPose2(i, j, _pose(measured), noise))
        self._pending_tags.append(tag)
        self._pending_keys.append((i, j))
        self.n_factors += 1

    def replace(self, tag: object, i: int, j: int, measured: np.ndarray,
                cov: np.ndarray) -> None:
        """Swap the factor added with ``tag`` for a new one (at the next ``update``):
        odometry re-issued once its calibration has moved."""
        if tag in self._tagged:
            self._removals.append(self._tagged.pop(tag))
            self.n_factors -= 1
        self.add_between(i, j, measured, cov, tag=tag)

    def add_match(self, i: int, j: int, measured: np.ndarray, icp_cov: np.ndarray,
                  robust: bool = False) -> None:
        """A scan-match factor: ICP covariances are optimistic, so they enter the graph
        inflated by ``match_cov_scale``."""
        self.add_between(i, j, measured, icp_cov * self.match_cov_scale, robust)

    def update(self, extra_iterations: int = 0) -> None:
        """Fold pending factors and values into iSAM2 (plus extra relinearisation steps)."""
        extends_tree = self._extends_tree() and not extra_iterations
        try:
            result = self.isam.update(self._graph, self._values, self._removals,
                                      force_relinearize=not extends_tree)
            for _ in range(extra_iterations):
                self.isam.update(force_relinearize=True)
        except RuntimeError as exc:  # indeterminant system and similar
            raise SlamHilbertError(f"pose-graph optimisation failed: {exc}") from exc
        for tag, index in zip(self._pending_tags, result.getNewFactorsIndices(), strict=True):
            if tag is not None:
                self._tagged[tag] = index
        n_new = self._values.size()
        touched = {k for keys in self._pending_keys for k in keys}
        marked = {int(k) for k in result.getMarkedKeys()}  # relinearised by this update
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._pending_tags = []
        self._pending_keys = []
        self._removals = []
        if not extends_tree:
            self.refresh()
            self._marginals.clear()
        elif self.size + n_new < self.exact_below:  # small graphs: every pose read exactly
            self.refresh()
            if not marked <= touched:
                self._marginals.clear()  # older keys relinearised: their marginals moved
        else:
            self._refresh_touched(n_new, touched, marked)
        self.revision += 1

    def _extends_tree(self) -> bool:
        """Whether the pending factors only hang new keyframes off the graph (each new
        keyframe joined to the rest by factors to one keyframe; no loop, prior or
        removal): then no old pose or marginal changes."""
        old = self.size
        if self._removals or not old:
            return False
        parent = {}  # union-find over the new keys and one node (-1) for the whole old graph

        def root(key: int) -> int:
            key = -1 if key < old else key
            while parent.get(key, key) != key:
                key = parent[key]
            return key

        for i, j in {tuple(sorted(keys)) for keys in self._pending_keys if len(keys) == 2}:
            a, b = root(i), root(j)
            if a == b:
                return False  # this factor closes a loop
            parent[a] = b
        return all(len(keys) == 2 for keys in self._pending_keys)

    def _refresh_touched(self, n_new: int, touched: set[int], marked: set[int]) -> None:
        """Read the estimate of the new keys and of the keys their factors touched: the
        others stayed where they were. Everything when iSAM2 also relinearised older keys
        (a closure's correction still settling: the keys below them move too, unreported)
        or when the graph has grown an eighth since the last full refresh (bounds what
        moved below iSAM2's wildfire threshold; O(1) amortised per keyframe)."""
        old, size = self.size, self.size + n_new
        if not marked <= touched or size - self._fresh_at > max(32, size // 8):
            self.refresh()
            return
        est = np.vstack([self._estimate, np.zeros((n_new, 3))])
        for k in marked | set(range(old, size)):
            p = self.isam.calculateEstimatePose2(k)
            est[k] = (p.x(), p.y(), p.theta())
        self._estimate = est

    def refresh(self) -> None:
        """Read every pose from iSAM2 (the exact current estimate)."""
        est = self.isam.calculateEstimate()
        # keys are the keyframe indices 0 … n−1, so key order is keyframe order
        self._estimate = np.asarray(gtsam.utilities.extractPose2(est)).reshape(-1, 3)
        self._fresh_at = self.size

    def pose(self, k: int) -> np.ndarray:
        return self._estimate[k].copy()

    def poses(self) -> np.ndarray:
        return self._estimate.copy()

    def marginal(self, k: int) -> np.ndarray:
        """Marginal covariance of keyframe ``k`` (body frame), cached until an update that
        changes it (one that closes a loop or removes factors)."""
        if k not in self._marginals:
            self._marginals[k] = np.asarray(self.isam.marginalCovariance(k))
        return self._marginals[k]

    def marginals(self, keys: np.ndarray | None = None) -> np.ndarray:
        """Marginal covariances ``(K, 3, 3)`` of ``keys`` (default all keyframes)."""
        ks = range(self.size) if keys is None else keys
        return np.array([self.marginal(int(k)) for k in ks]).reshape(-1, 3, 3)
