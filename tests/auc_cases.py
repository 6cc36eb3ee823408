"""The map-quality cases guarded by ``test_regression_auc.py`` (also run by
``experiments/auc_report.py``): each returns the AUC it measures against independent truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from slam_hilbert import (
    FourierFeatures,
    HilbertMap,
    NystroemFeatures,
    OccupancyGrid,
    SparseFeatures,
    roc_auc,
)
from slam_hilbert.evaluation import data_root, load_carmen_posed, paper_split
from slam_hilbert.geometry import compose, interpolate_poses, transform_points
from slam_hilbert.io.mcap_log import index_log, read_log, read_world
from slam_hilbert.scan import SamplingConfig, sample_beams
from slam_hilbert.sim import World

DEMO = Path(__file__).resolve().parent.parent / "data" / "demo.mcap"


def simulated_split(seed: int = 0):
    """Training samples (every 6th demo scan at its true pose) and test points labelled
    by the simulator's geometry (within 0.1 m of a wall = occupied, beyond 0.25 m free)."""
    rng = np.random.default_rng(seed)
    idx = index_log(DEMO)
    world = World.from_json(read_world(idx))
    recs = list(read_log(DEMO, index=idx))

    def draw(rs, cfg):
        X, y = [], []
        for rec in rs:
            gt = interpolate_poses(np.array([rec.scan.stamp]), idx.ground_truth_times,
                                   idx.ground_truth_poses)[0]
            s = sample_beams(rec.scan, cfg, rng)
            X.append(transform_points(compose(gt, rec.mount), s.points))
            y.append(s.labels)
        return X, y

    Xs, ys = draw(recs[::6], SamplingConfig())
    Pt, _ = draw(recs[3::24], SamplingConfig(free_per_metre=2.0, hit_margin=0.0))
    P = np.vstack(Pt)
    d = world.distance(P)
    keep = (d <= 0.1) | (d > 0.25)
    return list(zip(Xs, ys, strict=True)), P[keep], (d[keep] <= 0.1).astype(float)


def features(kind: str, X: np.ndarray):
    if kind == "sparse":
        return SparseFeatures()
    if kind == "fourier":
        return FourierFeatures(n_components=2000)
    return NystroemFeatures(n_components=300).fit(X)


def hilbert_auc(train, Xt, yt, kind: str, shuffle_labels: bool = False) -> float:
    X = np.vstack([x for x, _ in train])
    m = HilbertMap(features(kind, X))
    rng = np.random.default_rng(1)
    for x, y in train:
        m.partial_fit(x, rng.permutation(y) if shuffle_labels else y)
    return roc_auc(yt, m.occupancy(Xt))


def grid_auc(train, Xt, yt, resolution: float = 0.1) -> float:
    g = OccupancyGrid(resolution)
    for x, y in train:
        g.add_points(x, y)
    return roc_auc(yt, g.occupancy(Xt))


def intel_quick_auc() -> float | None:
    """Sparse map on the Intel corrected log, paper protocol, seed 0 (None without data)."""
    path = data_root() / "intel" / "intel.gfs.log"
    if not path.exists():
        return None
    split = paper_split(load_carmen_posed(path), seed=0)
    m = HilbertMap(SparseFeatures())
    for x, y in split.train:
        m.partial_fit(x, y)
    return roc_auc(split.test_y, m.occupancy(split.test_X))
