"""End-to-end replays: SLAM against the simulator's truth and the public logs' relations."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from worlds import copy_log

from slam_hilbert.config import RunConfig
from slam_hilbert.evaluation.metrics import relations_error
from slam_hilbert.evaluation.protocols import false_closures
from slam_hilbert.io import index_log
from slam_hilbert.maps.hilbert_map import HilbertMap
from slam_hilbert.pipeline.replay import ReplayFailed
from slam_hilbert.pipeline.run import run_replay
from slam_hilbert.sim.world2d import SimConfig, simulate


def _replay(tmp_path, log, poses="slam", odom_topic=None, name="run"):
    cfg = RunConfig()
    cfg.poses = poses
    cfg.input.odom_topic = odom_topic
    return run_replay(log, tmp_path / name, cfg)


@pytest.mark.slow
@pytest.mark.parametrize("world,duration", [
    ("office", 180.0), pytest.param("campus", 240.0, marks=pytest.mark.long)])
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
    clock = slam["scan_clock_s"]  # the scan loop's wall clock at every 1,000th scan
    assert clock["every"] == 1000 and len(clock["seconds"]) == slam["scans"] // 1000
    assert 0 < clock["seconds"][0] and np.all(np.diff(clock["seconds"]) > 0)
    assert clock["seconds"][-1] <= slam["wall_time_s"]


@pytest.mark.slow
@pytest.mark.long
def test_a_closed_place_stops_drawing_closures_and_the_trajectory_holds(tmp_path):
    """``[loop_closure] settled_spacing``: on laps of one route, a place closed
    ``settled_closures`` times before and closed again by less than a centimetre waits
    ``settled_spacing`` m for the next search, so closures follow the area revisited;
    the trajectory stays as close to the simulator's truth."""
    log = tmp_path / "laps.mcap"
    simulate(log, SimConfig(world="office", seed=1, duration=300.0))  # ~3 laps
    every = _replay(tmp_path, log, name="every")
    cfg = RunConfig()
    cfg.loop_closure.settled_spacing = 20.0
    cfg.loop_closure.settled_closures = 4
    settled = run_replay(log, tmp_path / "settled", cfg)
    assert settled["slam_counts"]["loop_searches_skipped_stretch_closed"] > 0
    assert settled["loop_closures"] <= 0.6 * every["loop_closures"]
    assert settled["ate_rms_m"] <= max(0.01, 1.5 * every["ate_rms_m"])


@pytest.mark.slow
@pytest.mark.long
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
    assert m["skipped"]["inside_odometry_gap"] > 50
    assert json.loads((tmp_path / "gap" / "metrics.json").read_text())["scans"] == m["scans"]


@pytest.mark.realdata
@pytest.mark.slow
@pytest.mark.parametrize("name,target_m", [("fr079/fr079", 0.06), ("intel/intel", 0.035)])
def test_raw_public_logs_meet_the_relations_targets(shared_data, tmp_path, name, target_m):
    """Raw CARMEN log → MCAP → replay with defaults, scored by the published relations
    (Kümmerle 2009): translational mean within target, rotational mean ≤ 1.5°, and both
    within 3 % of the committed figures of the SLAM accuracy table
    (``tests/slam_baselines.json``, ``experiments/bench_slam.py --update``)."""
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
    committed = json.loads((Path(__file__).parent / "slam_baselines.json").read_text())[
        Path(name).name]
    assert r["trans_mean_m"] <= committed["relations_m"] * 1.03
    assert r["rot_mean_deg"] <= committed["relations_deg"] * 1.03


def test_tracking_and_map_threads_give_the_serial_result(tmp_path):
    """The second core changes when work runs, not what it computes: trajectory, closures
    and every map weight equal the serial replay's; the threads' busy time is reported."""
    log = tmp_path / "w.mcap"
    simulate(log, SimConfig(seed=5, duration=60.0))
    runs = {}
    for background in (False, True):
        cfg = RunConfig()
        cfg.map.background = cfg.frontend.background = background
        runs[background] = run_replay(log, tmp_path / str(background), cfg)
    serial, threaded = runs[False], runs[True]
    assert serial["loop_closures"] >= 1 and serial["slam_counts"]["tracked_scans"] > 100
    assert threaded["slam_counts"] == serial["slam_counts"]
    assert threaded["closures"] == serial["closures"]
    for name in ("trajectory.tum", "keyframes.tum"):
        assert (tmp_path / "True" / name).read_bytes() == (tmp_path / "False" / name).read_bytes()
    a, b = (np.load(tmp_path / str(bg) / "map.npz") for bg in (False, True))
    assert all(np.array_equal(a[k], b[k]) for k in a.files if k != "meta")
    assert threaded["map_thread"] and threaded["stage_s"]["mapping"] > 0


def test_an_error_on_the_map_thread_ends_the_replay_with_the_outputs_written(tmp_path,
                                                                             monkeypatch):
    """A fault injected into map training (the map thread's work) stops the replay like
    an error of the main thread: ReplayFailed, partial outputs, the error in metrics."""
    log = tmp_path / "w.mcap"
    simulate(log, SimConfig(seed=6, duration=30.0))
    calls = []

    def failing_partial_fit(self, X, y, *args, **kwargs):
        calls.append(len(X))
        if len(calls) == 5:
            raise FloatingPointError("weights overflowed")
        return original(self, X, y, *args, **kwargs)

    original = HilbertMap.partial_fit
    monkeypatch.setattr(HilbertMap, "partial_fit", failing_partial_fit)
    with pytest.raises(ReplayFailed, match="weights overflowed"):
        run_replay(log, tmp_path / "run", RunConfig())
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    # raised at the next keyframe after the fifth one's training failed: the replay stops
    # there, long before the log's end, and what was computed is written
    assert "FloatingPointError" in metrics["error"] and metrics["keyframes"] >= 5
    assert metrics["skipped"]["stopped_early"] == 1
    assert metrics["scans"] < len(index_log(log).ground_truth_times) / 2
    assert (tmp_path / "run" / "trajectory.tum").exists()


@pytest.mark.slow
def test_the_interpreted_fallback_replays_as_well(tmp_path):
    """``SLAM_HILBERT_NO_NUMBA=1``: every kernel runs as plain Python / NumPy (the matcher
    its KD-tree reference path); the replay still maps the true world and tracks it."""
    import os
    import subprocess
    import sys

    log = tmp_path / "s.mcap"
    simulate(log, SimConfig(seed=4, duration=12.0))
    r = subprocess.run([sys.executable, "-m", "slam_hilbert", "replay", str(log), "--out",
                        str(tmp_path / "run")], capture_output=True, text=True,
                       env={**os.environ, "SLAM_HILBERT_NO_NUMBA": "1"})
    assert r.returncode == 0, r.stderr
    assert "compiled kernels off" in r.stderr and "compiling kernels" not in r.stderr
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["scans"] == 120 and m["auc"] > 0.99 and m["ate_rms_m"] < 0.02
    assert m["kernel_compilation_s"] == 0
