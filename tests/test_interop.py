"""The field's standard tools read what a run writes: evo's TUM reader and its APE agree
with the project's own ATE against the simulator's ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from slam_hilbert.config import RunConfig
from slam_hilbert.geometry.se2 import interpolate_poses
from slam_hilbert.io import index_log
from slam_hilbert.io.tum import write_tum
from slam_hilbert.pipeline.run import run_replay
from slam_hilbert.sim.world2d import SimConfig, simulate


def test_evo_reads_the_trajectories_and_agrees_on_the_ate(tmp_path):
    file_interface = pytest.importorskip("evo.tools.file_interface")
    from evo.core import metrics, sync

    log = tmp_path / "s.mcap"
    simulate(log, SimConfig(seed=5, duration=40.0))
    m = run_replay(log, tmp_path / "run", RunConfig())
    idx = index_log(log)
    est = file_interface.read_tum_trajectory_file(str(tmp_path / "run" / "trajectory.tum"))
    keys = file_interface.read_tum_trajectory_file(str(tmp_path / "run" / "keyframes.tum"))
    assert est.num_poses == m["scans"] and keys.num_poses == m["keyframes"]
    t = est.timestamps
    write_tum(tmp_path / "gt.tum", t, interpolate_poses(t, idx.ground_truth_times,
                                                          idx.ground_truth_poses))
    ref = file_interface.read_tum_trajectory_file(str(tmp_path / "gt.tum"))
    ref, est = sync.associate_trajectories(ref, est, max_diff=1e-4)
    est.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    evo_rmse = ape.get_statistic(metrics.StatisticsType.rmse)
    assert abs(evo_rmse - m["ate_rms_m"]) <= 1e-3
    assert np.isfinite(evo_rmse) and evo_rmse < 0.05
