"""Loop-closure adaptation: one pass over corrected data recovers the map."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from slam_hilbert.config import RunConfig
from slam_hilbert.demo import demo_log
from slam_hilbert.evaluation import world_auc
from slam_hilbert.geometry import compose, transform_points
from slam_hilbert.io import index_log, read_log, read_world
from slam_hilbert.mapping import make_map, wide_inputs
from slam_hilbert.pipeline import run_replay
from slam_hilbert.sim import World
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
    cfg.adaptation.max_sigma = 1e-4  # every input is wider: all presented as points
    cfg.adaptation.min_shift = 0.002  # the demo's closures move keyframes by millimetres
    m = run_replay(DEMO, tmp_path / "run", cfg)
    counts = m["slam_counts"]
    assert counts["adapted_keyframes"] > 0
    assert counts["adaptation_inputs_wider_than_max_sigma_as_points"] >= 100 * counts[
        "adapted_keyframes"]
    assert m["auc"] > 0.99  # against the simulator's true world
