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
from slam_hilbert.mapping import cap_spread, make_map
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


def test_wide_marginals_are_narrowed_before_featurising():
    """Absolute marginals of metres would make every expected-feature row cover the map;
    adaptation scales such inputs down to ``[adaptation] max_sigma`` keeping their shape."""
    rot = np.array([[np.cos(0.4), -np.sin(0.4)], [np.sin(0.4), np.cos(0.4)]])
    wide = rot @ np.diag([2.0**2, 0.5**2]) @ rot.T
    narrow = np.diag([0.1**2, 0.05**2])
    out, narrowed = cap_spread(np.stack([wide, narrow]), 0.3)
    evals, evecs = np.linalg.eigh(out[0])
    np.testing.assert_allclose(np.sqrt(evals), [0.075, 0.3], atol=1e-12)  # ratio 4 kept
    assert abs(abs(evecs[:, 1] @ rot[:, 0]) - 1.0) < 1e-12  # same principal axis
    np.testing.assert_array_equal(out[1], narrow)
    assert narrowed == 1
