"""Metrics: ROC AUC, the relations metric and ATE alignment against analytic values."""

from __future__ import annotations

import numpy as np
import pytest

from slam_hilbert import InputError, roc_auc
from slam_hilbert.evaluation.metrics import average_ranks, relations_error
from slam_hilbert.evaluation.protocols import ate_rms
from slam_hilbert.geometry.se2 import compose


def _brute_auc(y, s):
    pos, neg = s[y == 1], s[y == 0]
    gt = (pos[:, None] > neg[None, :]).sum()
    eq = (pos[:, None] == neg[None, :]).sum()
    return (gt + 0.5 * eq) / (len(pos) * len(neg))


def test_roc_auc_equals_pairwise_count_with_ties():
    rng = np.random.default_rng(0)
    for _ in range(5):
        y = rng.integers(0, 2, 500)
        s = np.round(rng.normal(y * 0.7, 1.0), 1)  # rounding creates many ties
        assert roc_auc(y, s) == pytest.approx(_brute_auc(y, s), abs=1e-12)
    assert roc_auc([0, 1], [0.2, 0.2]) == 0.5
    assert roc_auc([0, 0, 1], [0.1, 0.2, 0.9]) == 1.0
    with pytest.raises(InputError):
        roc_auc([1, 1], [0.1, 0.2])
    # ties share the mean of their ranks
    assert average_ranks(np.array([3.0, 1.0, 3.0, 2.0])).tolist() == [3.5, 1.0, 3.5, 2.0]


def test_relations_metric_on_a_trajectory_with_known_error():
    t = np.arange(10.0)
    truth = np.column_stack([t, np.zeros(10), np.zeros(10)])
    est = truth.copy()
    est[:, 0] *= 1.1  # every 1 m step is 1.1 m: a 0.1 m error per relation
    rel = np.column_stack([t[:-1], t[1:], np.ones(9), np.zeros(9), np.zeros(9)])
    r = relations_error(t, est, rel)
    assert r["trans_mean_m"] == pytest.approx(0.1) and r["trans_std_m"] == pytest.approx(0)
    assert r["rot_mean_deg"] == pytest.approx(0) and r["count"] == 9
    est[:, 2] = np.radians(2.0) * t  # plus a 2 degree turn per step
    assert relations_error(t, est, rel)["rot_mean_deg"] == pytest.approx(2.0)


def test_ate_alignment_removes_a_rigid_offset():
    t = np.linspace(0, 10, 50)
    gt = np.column_stack([np.cos(t), np.sin(t), t])
    moved = compose(np.array([3.0, -1.0, 0.7]), gt)
    assert ate_rms(t, moved, t, gt) < 1e-9
