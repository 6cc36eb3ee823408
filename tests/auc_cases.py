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
from slam_hilbert.evaluation import (
    data_root,
    ground_truth_samples,
    load_carmen_posed,
    paper_split,
    world_test_points,
)
from slam_hilbert.io.mcap_log import index_log, read_log, read_world
from slam_hilbert.scan import SamplingConfig
from slam_hilbert.sim import World

DEMO = Path(__file__).resolve().parent.parent / "data" / "demo.mcap"


def simulated_split(seed: int = 0):
    """Training samples (every 6th demo scan at its true pose) and test points labelled
    by the simulator's geometry (within 0.1 m of a wall = occupied, beyond 0.25 m free)."""
    rng = np.random.default_rng(seed)
    idx = index_log(DEMO)
    world = World.from_json(read_world(idx))
    recs = list(read_log(DEMO, index=idx))

    gt = (idx.ground_truth_times, idx.ground_truth_poses)
    train = ground_truth_samples(recs[::6], *gt, SamplingConfig(), rng)
    Xt, yt = world_test_points(world, recs[3::24], *gt, rng)
    return train, Xt, yt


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
