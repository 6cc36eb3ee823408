"""Loop-closure adaptation: one pass over corrected data recovers the map."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from slam_hilbert.config import RunConfig
from slam_hilbert.demo import demo_log
from slam_hilbert.evaluation.protocols import world_auc
from slam_hilbert.geometry.se2 import compose, transform_points
from slam_hilbert.io import index_log, read_log, read_world
from slam_hilbert.maps.mapping import make_map, wide_inputs
from slam_hilbert.pipeline.run import run_replay
from slam_hilbert.sim.world2d import World
from slam_hilbert.slam.system import SlamSystem

DEMO = demo_log()


@pytest.mark.slow
@pytest.mark.parametrize("distribution", [True, False], ids=["gaussian", "point"])
def test_one_adaptation_pass_recovers_the_map(distribution):
    idx = index_log(DEMO)
    world = World.from_json(read_world(idx))
    cfg = RunConfig()
    cfg.adaptation.final_map = "online"
    cfg.adaptation.mode = "none"
    backend = SlamSystem(cfg, make_map(cfg))
    for rec in read_log(DEMO, index=idx):
        backend.step(rec)
    scans = [kf.record for kf in backend.keyframes]

    def auc(hmap):
        return world_auc(hmap.occupancy, world, scans, idx.ground_truth_times,
                         idx.ground_truth_poses)

    # the map before loop closure: every keyframe where drifting odometry put it
    stale = make_map(cfg)
    for kf in backend.keyframes:
        stale.partial_fit(transform_points(compose(kf.odom_pose, kf.mount), kf.samples.points),
                          kf.samples.labels)
    backend.hmap = copy.deepcopy(stale)
    backend.mapper._trained_at = [kf.odom_pose.copy() for kf in backend.keyframes]
    moved = backend.mapper.adapt(passes=1, distribution=distribution)
    assert 0.9 * len(backend.keyframes) <= moved <= len(backend.keyframes)
    adapted = auc(backend.hmap)
    backend.mapper.rebuild()
    scratch, before = auc(backend.hmap), auc(stale)
    assert scratch - before > 0.1  # the stale map really is wrong
    assert adapted - before >= 0.9 * (scratch - before)


def test_marginals_wider_than_max_sigma_are_presented_as_points(tmp_path):
    """Absolute marginals of metres would make every expected-feature row cover the map
    (cost grows with the square of the spread): adaptation presents inputs wider than
    ``[adaptation] max_sigma`` as points, counts them, and the map stays right."""
    rot = np.array([[np.cos(0.4), -np.sin(0.4)], [np.sin(0.4), np.cos(0.4)]])
    wide = rot @ np.diag([2.0**2, 0.5**2]) @ rot.T
    narrow = np.diag([0.1**2, 0.05**2])
    assert wide_inputs(np.stack([wide, narrow, np.diag([0.29**2, 0.0])]), 0.3).tolist() == [
        True, False, False]
    cfg = RunConfig()
    cfg.adaptation.distribution = True  # Gaussian inputs asked for ("auto" = points here)
    cfg.adaptation.max_sigma = 1e-4  # every input is wider: all presented as points
    cfg.adaptation.min_shift = 0.002  # the demo's closures move keyframes by millimetres
    m = run_replay(DEMO, tmp_path / "run", cfg)
    counts = m["slam_counts"]
    assert counts["adapted_keyframes"] > 0
    assert counts["adaptation_inputs_wider_than_max_sigma_as_points"] >= 100 * counts[
        "adapted_keyframes"]
    assert m["auc"] > 0.99  # against the simulator's true world


def test_adaptation_budget_presents_the_most_moved_keyframes_first():
    """With ``[adaptation] budget`` a pass re-presents at most budget × the samples
    mapped since the last pass: the keyframes whose samples moved most (translation +
    rotation × mean range) first, the rest deferred (and counted) to the next pass."""
    from collections import Counter

    from slam_hilbert.maps.mapping import MapUpdater
    from slam_hilbert.sensors.keyframes import Keyframe
    from slam_hilbert.sensors.scan import BeamSamples
    from slam_hilbert.telemetry import StageTimer

    cfg = RunConfig()
    rng = np.random.default_rng(0)
    keyframes = []
    for k in range(6):
        n = 100 * (k + 1)
        samples = BeamSamples(rng.uniform(0.5, 5.0, n), rng.uniform(-np.pi, np.pi, n),
                              (rng.random(n) < 0.3).astype(float), np.arange(n))
        keyframes.append(Keyframe(0.0, np.zeros(3), np.zeros(3), np.zeros((0, 2)), samples,
                                  None))
    poses = np.zeros((6, 3))
    counts = Counter()
    updater = MapUpdater(make_map(cfg), cfg.sampling, cfg.adaptation, 0, keyframes,
                         lambda: poses, None, counts, StageTimer())
    for k in range(6):
        updater.train(k)  # 2,100 samples mapped
    poses[:, 0] = [0.3, 0.0, 1.0, 0.2, 0.5, 0.1]  # metres
    poses[1, 2] = 0.2  # radians: its samples move by 0.2 × their mean range
    displacement = np.abs(poses[:, 0]) + 0.2 * np.array([0, 1, 0, 0, 0, 0]) * [
        kf.samples.range.mean() for kf in keyframes]
    sizes = np.array([len(kf.samples) for kf in keyframes])
    order = np.argsort(-displacement)
    fits = order[: np.searchsorted(np.cumsum(sizes[order]), 1100, side="right")]
    assert updater.adapt(budget=1100 / 2100) == len(fits) == 4
    assert counts["adaptation_keyframes_deferred_by_budget"] == 6 - len(fits)
    retrained = [k for k in range(6) if np.allclose(updater._trained_at[k], poses[k])]
    assert retrained == sorted(fits)
    # nothing mapped since: the next pass still takes the most moved of the rest
    assert updater.adapt(budget=1100 / 2100) == 1
    assert np.allclose(updater._trained_at[order[len(fits)]], poses[order[len(fits)]])
    assert updater.adapt(budget=0) == 1  # no limit: the last one


@pytest.mark.parametrize("kind, gaussian", [("sparse", False), ("nystroem_tiled", True)])
def test_auto_distribution_uses_gaussian_inputs_only_with_closed_form_features(
        kind, gaussian, monkeypatch):
    """``[adaptation] distribution = "auto"`` (the default) presents Gaussian inputs where
    the features have closed-form expected features (they paid there, at ≤ 2× the cost,
    experiments/uncertainty.py) and points for the sparse lattice (they never paid)."""
    from slam_hilbert.maps.hilbert_map import HilbertMap

    cfg = RunConfig()
    cfg.features.kind = kind
    cfg.adaptation.mode = "none"
    assert cfg.adaptation.distribution == "auto"
    backend = SlamSystem(cfg, make_map(cfg))
    for i, rec in enumerate(read_log(DEMO)):
        if i == 150:
            break
        backend.step(rec)
    seen = []
    featurize = HilbertMap.featurize
    monkeypatch.setattr(HilbertMap, "featurize", lambda self, X, covariances=None, *a, **k: (
        seen.append(covariances is not None), featurize(self, X, covariances, *a, **k))[1])
    assert backend.mapper.adapt(passes=1, min_shift=-1.0) > 0
    backend.mapper.sync()
    assert any(seen) is gaussian


def test_rewarm_restarts_each_touched_weight_at_the_smallest_clock_of_its_rows():
    """Per-row clocks (``[adaptation] rewarm_scale``): a weight touched by rows asking 5
    and 400 restarts at 5, one touched only by the 400-row at 400 (if it was later),
    untouched weights keep theirs; one clock for all is the old scalar rewarm exactly;
    and the rule gives the full rewarm to a keyframe that moved far against the kernel,
    almost none to one nudged by centimetres."""
    import scipy.sparse as sp

    from slam_hilbert.maps.mapping import rewarm_clocks

    cfg = RunConfig()
    hmap = make_map(cfg)
    rng = np.random.default_rng(0)
    X = rng.uniform(-3, 3, (2000, 2))
    hmap.partial_fit(X, (np.hypot(*X.T) < 2).astype(float))
    st = hmap.sgd_
    st.clock[:] = 1000.0
    phi = sp.csr_matrix(([1.0, 1.0, 1.0], ([0, 1, 1], [3, 3, 7])), shape=(2, len(st.clock)))
    hmap.rewarm(phi, np.array([5.0, 400.0]))
    assert st.clock[3] == 5.0 and st.clock[7] == 400.0
    assert (np.delete(st.clock, [3, 7]) == 1000.0).all()
    same = make_map(cfg)
    same.partial_fit(X, (np.hypot(*X.T) < 2).astype(float))
    other = copy.deepcopy(same)
    same.rewarm(phi, 20.0)
    other.rewarm(phi, np.array([20.0, 20.0]))
    assert np.array_equal(same.sgd_.clock, other.sgd_.clock)
    clocks = rewarm_clocks(20.0, np.array([5.0, 0.5, 0.05]), 0.5)
    assert clocks[0] < 20.3 and clocks[1] == 40.0 and clocks[2] > 2000.0
    assert (rewarm_clocks(20.0, np.array([5.0, 0.05]), 0.0) == 20.0).all()
