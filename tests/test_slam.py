"""SLAM against analytic values and the simulator's ground truth."""

from __future__ import annotations

import json

import numpy as np
import pytest
from worlds import copy_log

from slam_hilbert.config import RunConfig
from slam_hilbert.evaluation import ate_rms, false_closures
from slam_hilbert.geometry import compose, transform_points
from slam_hilbert.io.mcap_log import index_log
from slam_hilbert.metrics import relations_error
from slam_hilbert.replay import run_replay
from slam_hilbert.sim import SimConfig, World, laser_ranges, office_world, simulate
from slam_hilbert.slam.pose_graph import PoseGraph
from slam_hilbert.slam.scan_matching import PointMap, correlative_match, icp


def test_pose_graph_chain_estimate_and_marginals_are_analytic():
    g = PoseGraph()
    g.add_keyframe(0, np.zeros(3), np.diag([1e-10, 1e-10, 1e-12]))
    g.update()
    cov = np.diag([0.01, 0.04, 1e-10])
    for k in range(1, 6):
        g.add_keyframe(k, np.array([k + 0.3, 0.2, 0.0]))
        g.add_between(k - 1, k, np.array([1.0, 0.0, 0.0]), cov)
        g.update()
    np.testing.assert_allclose(g.pose(5), [5, 0, 0], atol=1e-6)
    # no rotation uncertainty: translational covariances add along the chain
    np.testing.assert_allclose(g.marginal(5)[:2, :2], 5 * cov[:2, :2], rtol=1e-4, atol=1e-8)


def _scan_points(world: World, pose: np.ndarray, seed: int = 0) -> np.ndarray:
    cfg = SimConfig(range_noise=0.005, dropout=0.0)
    r = laser_ranges(world, pose, cfg, np.random.default_rng(seed))
    a = -0.5 * cfg.fov + cfg.fov / (cfg.beams - 1) * np.arange(cfg.beams)
    ok = np.isfinite(r)
    return np.column_stack([r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])])


def test_icp_and_correlative_search_recover_a_known_pose():
    w = office_world()
    p0, p1 = np.array([6.0, 2.0, 0.1]), np.array([6.4, 2.1, 0.15])
    target = PointMap(transform_points(p0, _scan_points(w, p0, 1)))
    src = _scan_points(w, p1, 2)
    res = icp(src, target, p1 + np.array([0.15, -0.1, 0.05]))
    assert res.converged and not res.degenerate
    assert np.all(np.abs(res.pose - p1) < [0.01, 0.01, np.radians(0.3)])
    assert np.all(np.sqrt(np.diag(res.covariance)) < [0.02, 0.02, 0.01])
    best, score = correlative_match(src, target.points, p1 + np.array([0.6, -0.5, 0.2]), 1.0, 0.35)
    assert np.all(np.abs(best - p1) < [0.04, 0.04, np.radians(1.0)])
    assert score > 0.5


def test_icp_flags_a_featureless_corridor_as_degenerate():
    corridor = World("corridor", np.array([[-50, -1, 50, -1], [-50, 1, 50, 1]], float),
                     np.zeros((1, 2)))
    p = np.array([0.0, 0.0, 0.0])
    target = PointMap(transform_points(p, _scan_points(corridor, p, 1)))
    res = icp(_scan_points(corridor, p, 2), target, np.array([0.3, 0.0, 0.0]))
    assert res.degenerate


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


def _replay(tmp_path, log, poses="slam", odom_topic=None, name="run"):
    cfg = RunConfig()
    cfg.poses = poses
    cfg.input.odom_topic = odom_topic
    return run_replay(log, tmp_path / name, cfg)


@pytest.mark.slow
@pytest.mark.parametrize("world,duration", [("office", 180.0), ("campus", 240.0)])
def test_slam_on_simulated_worlds_beats_raw_odometry(tmp_path, world, duration):
    log = tmp_path / "w.mcap"
    simulate(log, SimConfig(world=world, seed=1, duration=duration))
    slam = _replay(tmp_path, log, name="slam")
    raw = _replay(tmp_path, log, poses="given", name="raw")
    assert slam["ate_rms_m"] <= 0.05
    assert slam["auc"] >= 0.95
    assert slam["loop_closures"] >= 2  # at least one per loop driven
    assert raw["ate_rms_m"] > 3 * slam["ate_rms_m"]
    assert raw["auc"] < slam["auc"] - 0.05


@pytest.mark.slow
def test_identical_rooms_give_nofalse_closures(tmp_path):
    for seed in (2, 3):
        log = tmp_path / f"twins{seed}.mcap"
        simulate(log, SimConfig(world="twin_rooms", seed=seed, duration=200.0))
        m = _replay(tmp_path, log, name=f"twins{seed}")
        assert m["loop_closures"] >= 1
        assert false_closures(tmp_path / f"twins{seed}", log) == 0
        assert m["ate_rms_m"] < 0.1


def test_truncated_log_and_odometry_gap_still_write_every_output(tmp_path):
    log = tmp_path / "w.mcap"
    simulate(log, SimConfig(seed=4, duration=40.0))
    data = log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    m = _replay(tmp_path, cut, name="cut")
    assert m["log_truncated"] and m["scans"] > 50
    for name in ("map.npz", "trajectory.tum", "keyframes.tum", "map.png", "map.mcap",
                 "metrics.json", "config.toml"):
        assert (tmp_path / "cut" / name).exists()
    # an odometry gap: scans inside it are skipped and counted, the rest mapped
    idx = index_log(log)
    gap = tmp_path / "gap.mcap"
    outside = ~((idx.odom_times > 1010.0) & (idx.odom_times < 1020.0))
    copy_log(log, gap, idx.odom_times[outside], idx.odom_poses[outside])
    m = _replay(tmp_path, gap, name="gap")
    assert m["skipped"]["inside an odometry gap"] > 50
    assert json.loads((tmp_path / "gap" / "metrics.json").read_text())["scans"] == m["scans"]


def test_ate_alignment_removes_a_rigid_offset():
    t = np.linspace(0, 10, 50)
    gt = np.column_stack([np.cos(t), np.sin(t), t])
    moved = compose(np.array([3.0, -1.0, 0.7]), gt)
    assert ate_rms(t, moved, t, gt) < 1e-9


@pytest.mark.realdata
@pytest.mark.slow
@pytest.mark.parametrize("name,target_m", [("fr079/fr079", 0.06), ("intel/intel", 0.035)])
def test_raw_public_logs_meet_the_relations_targets(shared_data, tmp_path, name, target_m):
    """Raw CARMEN log → MCAP → replay with defaults, scored by the published relations
    (Kümmerle 2009): translational mean within target, rotational mean ≤ 1.5°."""
    from slam_hilbert.io.carmen import read_relations
    from slam_hilbert.io.convert import carmen_to_mcap
    from slam_hilbert.io.tum import read_tum

    log = tmp_path / "log.mcap"
    carmen_to_mcap(shared_data / f"{name}.clf.bz2", log)
    m = run_replay(log, tmp_path / "run", RunConfig())
    times, poses = read_tum(tmp_path / "run" / "trajectory.tum")
    r = relations_error(times, poses, read_relations(shared_data / f"{name}.relations"))
    assert r["left_out"] == 0 and m["loop_closures"] > 50
    assert r["trans_mean_m"] <= target_m and r["rot_mean_deg"] <= 1.5
