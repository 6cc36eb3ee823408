"""The map updater: online training from each keyframe, adaptation when a loop closes, and
the final rebuild; plus ``make_map``, the Hilbert map a run configuration describes."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

import numpy as np

from ..config import AdaptationConfig, RunConfig, SamplesConfig
from ..features import make_features
from ..features.base import stack_rows
from ..geometry.se2 import between, transform_points
from ..sensors.keyframes import Keyframe
from ..sensors.scan import BeamSamples, LaserScan, SamplingConfig, sample_beams
from ..sensors.uncertainty import sample_covariances
from ..telemetry import Count, Stage, StageTimer
from .hilbert_map import HilbertMap
from .map_thread import MapThread


def make_map(cfg: RunConfig) -> HilbertMap:
    """The Hilbert map of ``cfg.features`` and ``cfg.map`` (seeded by ``map.seed``)."""
    f, m = cfg.features, cfg.map
    params = {"sparse": {"radius": f.radius, "spacing_ratio": f.spacing_ratio},
              "nystroem_tiled": {"gamma": f.gamma, "tile": f.tile,
                                 "whitening": f.whitening}}.get(
                  f.kind, {"n_components": f.n_components, "gamma": f.gamma})
    features = make_features(f.kind, random_state=m.seed, **params)
    return HilbertMap(features, alpha=m.alpha, l1_ratio=m.l1_ratio, schedule=m.schedule,
                      average=m.average, average_start=m.average_start,
                      fit_intercept=m.fit_intercept, t0=m.t0,
                      calibration_samples=m.calibration_samples, random_state=m.seed,
                      query_batch=m.query_batch)


ADAPT_CHUNK = 1 << 18  # inputs featurised and presented at a time: bounds memory
# Gaussian inputs make wider rows (tiled Nyström ~100 nonzeros, quadrature more): fewer
# at a time keep a chunk's rows near 50 MB instead of 400
GAUSSIAN_ADAPT_CHUNK = 1 << 15


def _chunked(parts, size: int):
    """Rows of the tuples of aligned arrays in ``parts`` (e.g. ``(X, y)``) regrouped into
    consecutive chunks of ``size`` rows (the last one shorter): the chunks a single
    stacked array would be cut into, without ever stacking it."""
    held: list[list[np.ndarray]] = []
    n = 0
    for arrays in parts:
        held = held or [[] for _ in arrays]
        for h, a in zip(held, arrays, strict=True):
            h.append(a)
        n += len(arrays[0])
        while n >= size:
            whole = [np.concatenate(h) for h in held]
            yield tuple(a[:size] for a in whole)
            held, n = [[a[size:]] for a in whole], n - size
    if n:
        yield tuple(np.concatenate(h) for h in held)


def sample_shifts(d: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """How far keyframes' samples moved (m): the translation of each pose change ``d``
    ``(K, 3)`` (a keyframe's frame) plus its rotation × the samples' mean range
    ``reach`` ``(K,)``."""
    return np.hypot(d[:, 0], d[:, 1]) + np.abs(d[:, 2]) * reach


def rewarm_clocks(clock: float, shifts: np.ndarray, scale: float) -> np.ndarray:
    """The learning-rate clock to restart each keyframe's touched weights at: ``clock``
    when its samples moved far against the kernel ``scale`` (m; the old weights are wrong
    there), growing as (1 + (scale / shift)²) for smaller ``shifts`` (m), so a closure
    that nudges keyframes by centimetres re-presents them without undoing what the weights
    learnt; ``scale`` 0: ``clock`` for every keyframe."""
    shifts = np.asarray(shifts, dtype=np.float64)
    if scale <= 0:
        return np.full(len(shifts), float(clock))
    return clock * (1.0 + (scale / np.maximum(shifts, 1e-9)) ** 2)


def wide_inputs(covs: np.ndarray, max_sigma: float) -> np.ndarray:
    """Mask of covariances ``(N, D, D)`` whose largest standard deviation exceeds
    ``max_sigma`` m. Far from the graph's anchor absolute marginals reach metres: as
    Gaussian inputs they would smear a scan over the map, at a cost (quadrature nodes ×
    lattice cells) that grows with the square of the spread; adaptation presents them
    as points instead, so its cost scales with the number of samples."""
    return np.sqrt(np.clip(np.linalg.eigvalsh(covs)[:, -1], 0.0, None)) > max_sigma


class MapUpdater:
    """Keeps the Hilbert map in step with the keyframes and their current poses.

    ``poses`` gives the current keyframe poses ``(K, 3)``, ``covariances(keys)`` the
    body-frame marginal covariances ``(len(keys), 3, 3)`` of keyframes ``keys``; the
    updater remembers the pose each keyframe last trained the map at, so only keyframes
    that moved are re-presented.

    With ``background``, the SGD work (training, adaptation passes, the rebuild) runs in
    order on one map thread while the caller goes on with SLAM: inputs are fixed when the
    work is queued, so the map is the same as without it. ``hmap`` waits for the queue
    (as does ``sync``); an error on the map thread is raised by the next call.
    """

    def __init__(self, hmap: HilbertMap, sampling: SamplesConfig, cfg: AdaptationConfig,
                 seed: int, keyframes: list[Keyframe], poses: Callable[[], np.ndarray],
                 covariances: Callable[[np.ndarray], np.ndarray] | None, counts: Counter,
                 timer: StageTimer, background: bool = False) -> None:
        self._hmap = hmap
        self.cfg = cfg
        self.sampling = SamplingConfig(sampling.free_per_metre, sampling.hit_margin,
                                       sampling.no_return_length)
        self.rng = np.random.default_rng(seed)
        self.keyframes = keyframes
        self.poses = poses
        self.covariances = covariances  # None: poses are given, no marginals
        self.counts = counts
        self.timer = timer
        self._trained_at: list[np.ndarray] = []
        self._fitted = hmap.is_fitted  # samples were given to the map (maybe still queued)
        self._worker = MapThread(timer, background)
        self._mapped_since_adaptation = 0  # samples trained online since the last pass

    # ---- the map and its thread ------------------------------------------------------------
    @property
    def hmap(self) -> HilbertMap:
        """The map, once every queued update has run."""
        self.sync()
        return self._hmap

    @hmap.setter
    def hmap(self, value: HilbertMap) -> None:
        self.sync()
        self._hmap = value
        self._fitted = value.is_fitted

    def sync(self) -> None:
        """Wait for all queued map work (time charged to ``map_wait``), then raise the
        first error it met, if any."""
        self._worker.sync()

    def close(self) -> None:
        """Finish the queued work and stop the map thread (the updater stays usable,
        without it)."""
        self._worker.close()

    def _run(self, stage: str, work: Callable[[HilbertMap], None], inputs: int) -> None:
        """``work(map)`` on ``inputs`` samples, timed as ``stage``, on the map thread or
        now (``MapThread``: in order, bounded, so memory stays bounded when the map
        falls behind, as in a long log's adaptation passes)."""
        self._worker.run(stage, inputs, work, self._hmap)

    # ---- updates ---------------------------------------------------------------------------
    def samples(self, scan: LaserScan) -> BeamSamples:
        """Training samples of a new keyframe's scan (laser frame; seeded stream)."""
        return sample_beams(scan, self.sampling, self.rng)

    def adopt(self, poses: np.ndarray) -> None:
        """Keyframes 0 … K−1 trained the (prior) map already, at ``poses`` ``(K, 3)``: a
        continued session adapts them when their poses move, as its own."""
        self._trained_at.extend(np.array(poses, float).reshape(-1, 3))

    def train(self, k: int) -> None:
        """One SGD pass over keyframe ``k``'s samples at its current pose."""
        kf = self.keyframes[k]
        pose = self.poses()[k].copy()
        self._trained_at.append(pose)
        if not len(kf.samples):
            return
        X, y = kf.samples_in_map(pose), kf.samples.labels
        self._fitted = True
        self._mapped_since_adaptation += len(X)
        self._run(Stage.MAPPING, lambda hmap: hmap.partial_fit(X, y), len(X))

    def on_closure(self) -> None:
        """After a loop closure: adapt with the configured passes (unless ``mode = none``)."""
        if self.cfg.mode == "passes":
            self.adapt(self.cfg.passes)

    def adapt(self, passes: int = 1, min_shift: float | None = None,
              distribution: bool | str | None = None, budget: float | None = None) -> int:
        """Re-present stored keyframes whose pose moved by more than ``min_shift`` since
        they last trained the map, at their current poses, as Gaussian inputs (pose
        marginal + sensor noise) when ``distribution`` (``"auto"``: for features with
        closed-form expected features, not for the sparse lattice), for ``passes`` SGD passes (warm
        start; the touched weights' learning-rate clocks are re-warmed). With a
        ``budget`` > 0 a pass re-presents at most ``budget`` × the samples mapped since the
        last pass, the keyframes that moved most first; the others wait for the next pass
        (their shift keeps counting from the pose they trained at). Returns the number of
        keyframes re-presented (the SGD work may still be queued)."""
        c = self.cfg
        min_shift = c.min_shift if min_shift is None else min_shift
        distribution = c.distribution if distribution is None else distribution
        if distribution == "auto":  # where they pay: closed-form expected features
            distribution = self._hmap.features.has_exact_gaussian()
        budget = c.budget if budget is None else budget
        if not self.keyframes or not self._fitted:
            return 0
        with self.timer.stage(Stage.ADAPTATION):
            poses = self.poses()
            old = np.asarray(self._trained_at)
            d = between(old, poses[: len(old)])
            moved = np.flatnonzero((np.hypot(d[:, 0], d[:, 1]) > min_shift)
                                   | (np.abs(d[:, 2]) > min_shift))
            moved = [k for k in moved if len(self.keyframes[k].samples)]
            if not moved:
                return 0
            if budget > 0:
                moved = self._within_budget(moved, d, budget * self._mapped_since_adaptation)
            self._mapped_since_adaptation = 0
            for k in moved:
                self._trained_at[k] = poses[k].copy()
            self.counts[Count.ADAPTED_KEYFRAMES] += len(moved)
            clocks = rewarm_clocks(c.rewarm_clock, self._shifts(moved, d), c.rewarm_scale)
            sizes = [len(self.keyframes[k].samples) for k in moved]
            if distribution:
                inputs = (*self._gaussian_inputs(moved, poses), np.repeat(clocks, sizes))
                n_inputs = len(inputs[0])
            else:  # points: built chunk by chunk on the map thread (bounded memory)
                frozen = [(k, poses[k].copy(), t) for k, t in zip(moved, clocks, strict=True)]
                n_inputs = sum(sizes)

        def chunks():
            if distribution:
                for s in range(0, n_inputs, GAUSSIAN_ADAPT_CHUNK):
                    yield (a[s : s + GAUSSIAN_ADAPT_CHUNK] for a in inputs)
                return
            for xs, ys, ts in _chunked(
                    ((self._points_at(k, pose), self.keyframes[k].samples.labels,
                      np.full(len(self.keyframes[k].samples), t)) for k, pose, t in frozen),
                    ADAPT_CHUNK):
                yield xs, None, ys, np.ones(len(xs), bool), ts

        def present(hmap: HilbertMap) -> None:
            # in chunks of inputs (each shuffled), so memory stays bounded on long logs
            for xs, cs, ys, points, ts in chunks():
                rows = [hmap.featurize(xs[points])] if points.any() else []
                if not points.all():
                    rows.append(hmap.featurize(xs[~points], cs[~points]))
                phi = stack_rows(rows, hmap.features.n_features_)
                labels = np.concatenate([ys[points], ys[~points]])
                hmap.rewarm(phi, np.concatenate([ts[points], ts[~points]]))
                hmap.partial_fit_features(phi, labels, np.ones(len(labels)), passes=passes)

        self._run(Stage.ADAPTATION, present, n_inputs)
        return len(moved)

    def _points_at(self, k: int, pose: np.ndarray) -> np.ndarray:
        """Keyframe ``k``'s samples in the map frame with the base at ``pose`` (the means
        of ``sample_covariances``, computed the same way)."""
        kf = self.keyframes[k]
        return transform_points(pose, transform_points(kf.mount, kf.samples.points))

    def _gaussian_inputs(self, moved: list[int], poses: np.ndarray) -> tuple:
        """Means, covariances, labels and the too-wide mask of the moved keyframes'
        samples (pose marginal + sensor noise), all at once: the marginals are read now."""
        c = self.cfg
        covs_pose = (self.covariances(np.asarray(moved)) if self.covariances is not None
                     else np.zeros((len(moved), 3, 3)))
        X, C, y = [], [], []
        for k, pc in zip(moved, covs_pose, strict=True):
            kf = self.keyframes[k]
            means, covs = sample_covariances(poses[k], pc, kf.mount, kf.samples,
                                             c.range_sigma)
            X.append(means)
            C.append(covs)
            y.append(kf.samples.labels)
        X, C, y = np.vstack(X), np.concatenate(C), np.concatenate(y)
        wide = wide_inputs(C, c.max_sigma)
        if wide.any():
            self.counts[Count.ADAPTATION_INPUTS_AS_POINTS] += int(wide.sum())
        return X, C, y, wide

    def _shifts(self, moved: list[int], d: np.ndarray) -> np.ndarray:
        """``sample_shifts`` of the keyframes ``moved``, from all pose changes ``d``."""
        reach = np.array([self.keyframes[k].samples.range.mean() for k in moved])
        return sample_shifts(d[moved], reach)

    def _within_budget(self, moved: list[int], shifts: np.ndarray, allowance: float
                       ) -> list[int]:
        """The keyframes of ``moved`` that moved most (mean displacement of their samples:
        translation + rotation × mean range), as many as fit in ``allowance`` samples
        (always the first), in keyframe order; the rest are counted as deferred."""
        sizes = np.array([len(self.keyframes[k].samples) for k in moved], dtype=np.int64)
        if sizes.sum() <= allowance:
            return moved
        by_shift = np.argsort(-self._shifts(moved, shifts), kind="stable")
        n = max(1, int(np.searchsorted(np.cumsum(sizes[by_shift]), allowance, side="right")))
        self.counts[Count.ADAPTATION_KEYFRAMES_DEFERRED] += len(moved) - n
        return [moved[i] for i in np.sort(by_shift[:n])]

    def finish(self, slam: bool) -> None:
        """End of log: with SLAM and ``final_map = "rebuild"``, retrain the map in one pass
        over all keyframes at their final poses (queued like any update)."""
        if slam and self.cfg.final_map == "rebuild" and self.keyframes:
            self.rebuild()

    def rebuild(self) -> None:
        """Retrain the map from scratch: one pass over all keyframes at their current poses
        (the baseline that loop-closure adaptation is measured against)."""
        poses = self.poses()
        jobs = []  # the inputs are made on the map thread, one keyframe at a time
        for k, kf in enumerate(self.keyframes):
            self._trained_at[k] = poses[k].copy()
            if len(kf.samples):
                jobs.append((k, poses[k].copy()))
        self._fitted = bool(jobs)
        keyframes = self.keyframes

        def retrain(hmap: HilbertMap) -> None:
            hmap.reset()
            for k, pose in jobs:
                kf = keyframes[k]
                hmap.partial_fit(kf.samples_in_map(pose), kf.samples.labels)

        self._run(Stage.MAPPING, retrain, sum(len(keyframes[k].samples) for k, _ in jobs))
