"""Evaluation protocols: held-out beams never reach training."""

from __future__ import annotations

import numpy as np
import pytest

from slam_hilbert import LaserScan


def test_removed_beams_split_keeps_test_beams_out_of_training_scans():
    """With beams held out, the training scans a ray-casting baseline sees carry only the
    kept beams: no test return lies on any of their beams."""
    from slam_hilbert.evaluation.protocols import PosedScan, paper_split

    n = 90
    scans = [PosedScan(LaserScan(float(i), 2.0 + 0.01 * np.arange(n) + i, -1.0, 2.0 / n,
                                 0.1, 30.0), np.array([0.0, 0.0, 0.0])) for i in range(3)]
    split = paper_split(scans, seed=1, removed_beams=0.4)
    hits = split.test_X[split.test_y == 1]
    test_ranges = np.round(np.hypot(hits[:, 0], hits[:, 1]), 6)
    for p in split.train_scans:
        assert p.beams is not None and len(p.beams) == n - round(0.4 * n)
        kept = np.round(np.asarray(p.scan.ranges)[p.beams], 6)
        assert not np.isin(kept, test_ranges).any()
    # and every removed beam is tested: 40% of 3 x 90 returns
    assert len(test_ranges) == 3 * round(0.4 * n)


def test_a_blank_map_is_flagged_by_its_own_training_samples():
    """A map that cannot separate its training samples (AUC ~0.5) gets a warning; a map
    that learnt them does not; one class only, or too few samples: a warning saying so."""
    from worlds import disc_world

    from slam_hilbert import HilbertMap
    from slam_hilbert.evaluation.protocols import fit_warning

    X, y = disc_world(4000, 0)
    auc, warning = fit_warning(lambda P: np.full(len(P), 0.5), X, y)
    assert auc == pytest.approx(0.5) and "nearly blank" in warning
    auc, warning = fit_warning(HilbertMap().fit(X, y, epochs=1).occupancy, X, y)
    assert auc > 0.95 and warning is None
    auc, warning = fit_warning(lambda P: np.zeros(len(P)), X, np.ones(len(y)))
    assert auc is None and "all" in warning and "occupied" in warning
    few = np.r_[np.flatnonzero(y == 1)[:5], np.flatnonzero(y == 0)[:5]]
    auc, warning = fit_warning(HilbertMap().fit(X[few], y[few]).occupancy, X[few], y[few])
    assert auc is None and "only 10 samples" in warning


def test_world_auc_in_chunks_equals_all_at_once_and_scores_the_true_world(monkeypatch):
    """The world AUC makes and scores its test points a chunk of scans at a time (bounded
    memory on long logs): the same points and the same AUC as all at once; the world's
    own occupancy scores 1, a map that knows nothing 0.5."""
    from itertools import islice

    from slam_hilbert.demo import demo_log
    from slam_hilbert.evaluation import protocols as evaluation
    from slam_hilbert.io import index_log, read_log, read_world
    from slam_hilbert.sim.world2d import World

    idx = index_log(demo_log())
    world = World.from_json(read_world(idx))
    scans = list(islice(read_log(demo_log(), index=idx), 400))
    gt = idx.ground_truth_times, idx.ground_truth_poses
    rng = np.random.default_rng(3)

    def noisy_truth(P):  # the true distance field, blurred by noise: an imperfect map
        return np.exp(-world.distance(P) / 0.1) + rng.normal(0, 0.2, len(P))

    monkeypatch.setattr(evaluation, "TEST_CHUNK", 7)
    chunked = evaluation.world_auc(noisy_truth, world, scans, *gt)
    rng = np.random.default_rng(3)
    monkeypatch.setattr(evaluation, "TEST_CHUNK", 10**9)
    whole = evaluation.world_auc(noisy_truth, world, scans, *gt)
    assert chunked == whole and 0.8 < whole < 0.999
    assert evaluation.world_auc(lambda P: -world.distance(P), world, scans, *gt) == 1.0
    assert evaluation.world_auc(lambda P: np.full(len(P), 0.5), world, scans, *gt) == 0.5
