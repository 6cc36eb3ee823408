"""Laser/odometry clock offset estimated from the scans, against a known shift and the
relations of the real logs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from worlds import copy_log

from slam_hilbert.config import RunConfig
from slam_hilbert.errors import ConfigError
from slam_hilbert.evaluation.metrics import odometry_offset_errors
from slam_hilbert.io import index_log, read_log
from slam_hilbert.io.carmen import read_relations
from slam_hilbert.io.convert import carmen_to_mcap
from slam_hilbert.sim.world2d import SimConfig, simulate
from slam_hilbert.slam.odom_lag import (
    _PairPicker,
    estimate_odom_time_offset,
    resolve_odom_time_offset,
)


def _shift_odometry(src, dst, shift: float) -> None:
    """Copy a simulated log with every odometry message stamped ``shift`` s late."""
    idx = index_log(src)
    copy_log(src, dst, idx.odom_times + shift, idx.odom_poses)


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    log = tmp_path_factory.mktemp("lag") / "sim.mcap"
    simulate(log, SimConfig(seed=5, duration=80.0))
    return log


@pytest.mark.parametrize("shift", [0.0, 0.12, -0.2])
def test_offset_recovers_a_known_odometry_shift(sim_log, tmp_path, shift):
    log = tmp_path / "shifted.mcap"
    _shift_odometry(sim_log, log, shift)
    idx = index_log(log)
    est = estimate_odom_time_offset(read_log(log, index=idx), idx.odom_times, idx.odom_poses)
    assert est.reliable and est.pairs >= 30
    assert est.offset == pytest.approx(shift, abs=0.02)
    assert resolve_odom_time_offset(log, idx, RunConfig().input) == est.offset  # "auto" default


def test_fast_laser_pairs_scans_far_enough_apart(tmp_path):
    """At 40 Hz consecutive scans turn by well under the 2° a pair needs; pairing each
    scan with the first one 0.15 s later still recovers the shift."""
    src, log = tmp_path / "fast.mcap", tmp_path / "fast_late.mcap"
    simulate(src, SimConfig(seed=6, duration=40.0, scan_rate=40.0, odom_rate=50.0))
    _shift_odometry(src, log, -0.08)
    idx = index_log(log)
    est = estimate_odom_time_offset(read_log(log, index=idx), idx.odom_times, idx.odom_poses)
    assert est.reliable and est.offset == pytest.approx(-0.08, abs=0.02)


def test_pair_picker_stays_bounded_and_spread():
    times = np.linspace(0.0, 1000.0, 2001)
    poses = np.column_stack([np.zeros_like(times), np.zeros_like(times), 0.5 * times])
    picker = _PairPicker(np.array([0.0]), times, poses, np.radians(2.0), max_pairs=50)
    cloud = np.zeros((1, 2))
    for t in np.arange(0.0, 999.0, 0.2):  # 4,995 pairs, all turning (0.1 rad each)
        picker.offer(t, t + 0.2, cloud, cloud)
        assert len(picker.kept) <= 101
    pairs = picker.pairs()
    t1 = np.array([p[0] for p in pairs])
    assert len(pairs) == 50 and t1.min() < 50.0 and t1.max() > 900.0


def test_too_few_turns_give_no_estimate(sim_log):
    idx = index_log(sim_log)
    few = list(read_log(sim_log, index=idx))[:25]  # fewer pairs than min_pairs
    est = estimate_odom_time_offset(few, idx.odom_times, idx.odom_poses)
    assert not est.reliable and est.pairs < 30


def test_offset_setting_is_seconds_or_auto(sim_log):
    cfg = RunConfig()
    cfg.input.odom_time_offset = -0.05
    assert resolve_odom_time_offset(sim_log, index_log(sim_log), cfg.input) == -0.05
    cfg.input.odom_time_offset = "guess"
    with pytest.raises(ConfigError, match="auto"):
        cfg.validate()


@pytest.mark.realdata
@pytest.mark.parametrize("name", ["intel/intel", "fr079/fr079"])
def test_offset_matches_the_relations_on_real_logs(shared_data, tmp_path, name):
    """Without the relations, the scans give the offset the relations support (within
    0.02 s; FR079's odometry lags by about 0.13 s, Intel's is in step)."""
    log = tmp_path / "log.mcap"
    carmen_to_mcap(shared_data / f"{name}.clf.bz2", log)
    idx = index_log(log)
    est = estimate_odom_time_offset(read_log(log, index=idx), idx.odom_times, idx.odom_poses)
    offsets = np.round(np.arange(-0.3, 0.101, 0.01), 3)
    err = odometry_offset_errors(read_relations(shared_data / f"{name}.relations"),
                                 idx.odom_times, idx.odom_poses, offsets)
    assert est.reliable
    assert est.offset == pytest.approx(offsets[np.argmin(err)], abs=0.02)


def test_replay_applies_and_reports_the_estimated_offset(sim_log, tmp_path, capsys):
    """End to end through the command line: a log whose odometry runs 0.12 s late maps
    as the original does (ATE and AUC against the simulator's truth) with the default
    "auto"; forced to zero, the trajectory lands off the true one (the first keyframe is
    anchored at the odometry pose of 0.12 s earlier). The world AUC is scored in the
    frame the first scan's true pose gives the map, so that rigid offset alone does
    not show there; the unaligned trajectory error does."""
    from slam_hilbert.cli.main import main

    log = tmp_path / "late.mcap"
    _shift_odometry(sim_log, log, 0.12)
    assert main(["replay", str(log), "--out", str(tmp_path / "auto")]) == 0
    assert "+0.120 s" in capsys.readouterr().out
    zero_cfg = tmp_path / "zero.toml"
    zero_cfg.write_text("[input]\nodom_time_offset = 0.0\n")
    assert main(["replay", str(log), "--out", str(tmp_path / "zero"),
                 "--config", str(zero_cfg)]) == 0
    assert main(["replay", str(sim_log), "--out", str(tmp_path / "orig")]) == 0
    auto, zero, orig = (json.loads((tmp_path / d / "metrics.json").read_text())
                        for d in ("auto", "zero", "orig"))
    assert auto["odom_time_offset_s"] == pytest.approx(0.12)
    assert auto["ate_rms_m"] == pytest.approx(orig["ate_rms_m"], abs=1e-3)
    assert auto["auc"] == pytest.approx(orig["auc"], abs=1e-3) and auto["auc"] > 0.99
    assert zero["ate_unaligned_m"] > auto["ate_unaligned_m"] + 0.03
