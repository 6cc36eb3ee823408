"""Acceptance by agreement in the loop closer, on a real iSAM2 graph: a closure near the
thresholds is held until others agree (then all enter the graph and pull it to the
truth); a wrong one that agrees with nothing is refused and counted, and never reaches
the graph; two wrong ones that repeat one mistake are not enough when three must agree."""

from __future__ import annotations

from collections import Counter

import numpy as np

from slam_hilbert.config import LoopClosureConfig
from slam_hilbert.geometry.se2 import between, compose
from slam_hilbert.slam.loop_closure import Hypothesis, LoopCloser, near_threshold
from slam_hilbert.slam.pose_graph import PoseGraph
from slam_hilbert.slam.scan_matching import MatchResult
from slam_hilbert.telemetry import Count, StageTimer


def _out_and_back():
    """Truth: 20 m out, 1 m across, 20 m back; the graph's chain of odometry puts the
    way back 3 m east (drift beyond any 3-sigma window)."""
    x = np.linspace(0, 20, 21)
    out = np.column_stack([x, np.zeros_like(x), np.zeros_like(x)])
    back = np.column_stack([x[::-1], np.full_like(x, 1.0), np.full_like(x, np.pi)])
    truth = np.vstack([out, back])
    drifted = truth.copy()
    drifted[21:, 0] += 3.0
    g = PoseGraph()
    g.add_keyframe(0, drifted[0], np.diag([1e-6, 1e-6, 1e-8]))
    for k in range(1, len(truth)):
        g.add_keyframe(k, drifted[k])
        g.add_between(k - 1, k, between(drifted[k - 1], drifted[k]),
                      np.diag([0.1**2, 0.1**2, 0.02**2]))
    g.update()
    return truth, g


def _hypothesis(j, k, truth, offset=(0.0, 0.0, 0.0), inliers=0.62):
    rel = compose(between(truth[j], truth[k]), np.asarray(offset, float))
    match = MatchResult(compose(truth[j], rel), np.diag([1e-4, 1e-4, 1e-5]), 0.01,
                        inliers, False, True, 5)
    return Hypothesis(j, k, compose(truth[j], rel), rel, match, 0.6)


def _closer(g, agreement_size=2):
    cfg = LoopClosureConfig(hold_margin=0.1, agreement_window=5, agreement_size=agreement_size)
    return LoopCloser(cfg, g, [], Counter(), StageTimer()), cfg


def test_near_threshold_means_within_the_margin_of_either_limit():
    cfg = LoopClosureConfig(hold_margin=0.1)
    m = MatchResult(np.zeros(3), np.eye(3), 0.01, 0.95, False, True, 5)
    assert not near_threshold(m, 0.9, cfg)
    assert near_threshold(m, cfg.min_score + 0.05, cfg)
    m.inlier_fraction = cfg.min_inliers + 0.05
    assert near_threshold(m, 0.9, cfg)
    assert not near_threshold(m, 0.9, LoopClosureConfig(hold_margin=0.0))


def test_a_closure_near_the_threshold_waits_for_a_second_that_agrees():
    truth, g = _out_and_back()
    closer, _ = _closer(g)
    factors = g.n_factors
    assert closer._confirm(_hypothesis(2, 39, truth), g.poses()) == []
    assert g.n_factors == factors  # held: nothing in the graph yet
    assert closer.counts[Count.CLOSURES_AWAITING_AGREEMENT] == 1
    found = closer._confirm(_hypothesis(8, 33, truth), g.poses())
    assert [(c.j, c.k) for c in found] == [(2, 39), (8, 33)]
    assert closer.counts[Count.CLOSURES_BY_AGREEMENT] == 2
    assert g.n_factors == factors + 2
    err = np.hypot(*(g.poses()[33:40, :2] - truth[33:40, :2]).T)
    assert err.max() < 0.3  # from 3 m: the graph follows the two agreeing loops


def test_a_wrong_closure_that_agrees_with_nothing_is_refused():
    truth, g = _out_and_back()
    closer, cfg = _closer(g)
    factors = g.n_factors
    wrong = _hypothesis(5, 36, truth, (1.0, 0.0, 0.0))
    assert closer._confirm(wrong, g.poses()) == []
    # a correct one arrives: it does not agree with the wrong one, so it waits too
    assert closer._confirm(_hypothesis(8, 39, truth), g.poses()) == []
    assert g.n_factors == factors
    closer._expire(39 + cfg.agreement_window + 1)
    assert closer.counts[Count.CLOSURES_WITHOUT_AGREEMENT] == 2
    assert closer._pending == [] and g.n_factors == factors


def test_two_closures_repeating_one_mistake_wait_for_a_third_that_agrees():
    """A look-alike seen from two neighbouring keyframes gives two wrong closures that
    agree with each other (the same 1 m slip along the corridor): as a pair they would
    enter the graph; with three required (the default) they wait, and three correct ones
    go in together."""
    truth, g = _out_and_back()
    pair, _ = _closer(g, agreement_size=2)
    slip = (1.0, 0.0, 0.0)
    assert pair._confirm(_hypothesis(5, 36, truth, slip), g.poses()) == []
    assert len(pair._confirm(_hypothesis(9, 32, truth, slip), g.poses())) == 2  # accepted

    truth, g = _out_and_back()
    cfg = LoopClosureConfig(hold_margin=0.1, agreement_window=8)
    assert cfg.agreement_size == 3
    closer = LoopCloser(cfg, g, [], Counter(), StageTimer())
    factors = g.n_factors
    assert closer._confirm(_hypothesis(5, 36, truth, slip), g.poses()) == []
    assert closer._confirm(_hypothesis(9, 32, truth, slip), g.poses()) == []
    assert g.n_factors == factors  # the wrong pair is held, not added
    assert closer._confirm(_hypothesis(2, 39, truth), g.poses()) == []
    assert closer._confirm(_hypothesis(12, 29, truth), g.poses()) == []
    found = closer._confirm(_hypothesis(16, 25, truth), g.poses())
    assert sorted((c.j, c.k) for c in found) == [(2, 39), (12, 29), (16, 25)]
    assert g.n_factors == factors + 3
    err = np.hypot(*(g.poses()[25:40, :2] - truth[25:40, :2]).T)
    assert err.max() < 0.3
