"""Laser/odometry clock offset estimated from the scans, against a known shift and the
relations of the real logs."""

from __future__ import annotations

import numpy as np
import pytest

from slam_hilbert.config import RunConfig
from slam_hilbert.errors import ConfigError
from slam_hilbert.io.carmen import read_relations
from slam_hilbert.io.convert import carmen_to_mcap
from slam_hilbert.io.mcap_log import LogWriter, index_log, read_log
from slam_hilbert.metrics import odometry_offset_errors
from slam_hilbert.replay import resolve_odom_time_offset
from slam_hilbert.sim import SimConfig, simulate
from slam_hilbert.slam.odom_lag import estimate_odom_time_offset


def _shift_odometry(src, dst, shift: float) -> None:
    """Copy a log with every odometry message stamped ``shift`` s late."""
    idx = index_log(src)
    with LogWriter(dst) as w:
        w.write_mount(idx.odom_times[0], idx.mount)
        for t, p in zip(idx.odom_times, idx.odom_poses, strict=True):
            w.write_odometry(t + shift, p)
        for rec in read_log(src, index=idx):
            s = rec.scan
            w.write_scan(s.stamp, s.ranges, s.angle_min, s.angle_increment, s.range_min,
                         s.range_max)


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
    assert resolve_odom_time_offset(log, idx, RunConfig()) == est.offset  # "auto" default


def test_too_few_turns_give_no_estimate(sim_log):
    idx = index_log(sim_log)
    few = list(read_log(sim_log, index=idx))[:25]  # fewer pairs than min_pairs
    est = estimate_odom_time_offset(few, idx.odom_times, idx.odom_poses)
    assert not est.reliable and est.pairs < 30


def test_offset_setting_is_seconds_or_auto(sim_log):
    cfg = RunConfig()
    cfg.input.odom_time_offset = -0.05
    assert resolve_odom_time_offset(sim_log, index_log(sim_log), cfg) == -0.05
    cfg.input.odom_time_offset = "guess"
    with pytest.raises(ConfigError, match="auto"):
        resolve_odom_time_offset(sim_log, index_log(sim_log), cfg)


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
