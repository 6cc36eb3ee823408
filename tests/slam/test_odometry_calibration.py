"""Online odometry calibration: the wheel scale and heading drift a simulated robot's
odometry was given are recovered from matched steps; the prior holds without evidence;
steps that say nothing (short, turns in place, outliers) move nothing; a replay of a
biased simulated log reports the bias the simulator applied."""

from __future__ import annotations

import math

import numpy as np

from slam_hilbert.config import RunConfig
from slam_hilbert.geometry.se2 import compose
from slam_hilbert.pipeline.run import run_replay
from slam_hilbert.sim.world2d import SimConfig, simulate
from slam_hilbert.slam.odometry_calibration import OdometryCalibration

COV_MATCH = np.diag([0.005**2, 0.005**2, 0.002**2])


def _cov_odom(d):
    """The covariance of the odometry noise ``_steps`` adds."""
    dist = math.hypot(d[0], d[1])
    return np.diag([(0.02 * dist) ** 2, (0.01 * dist) ** 2, 0.002**2])


def _steps(n, rng, scale_bias, heading_bias):
    """True keyframe increments, the biased noisy odometry of them and noisy matches."""
    dist = rng.uniform(0.4, 0.6, n)
    turn = rng.normal(0.0, 0.1, n)
    truth = np.column_stack([dist * np.cos(turn / 2), dist * np.sin(turn / 2), turn])
    odom = truth * [1 + scale_bias, 1 + scale_bias, 1.0]
    odom += rng.normal(0.0, 1.0, (n, 3)) * np.column_stack([0.02 * dist, 0.01 * dist,
                                                           np.full(n, 0.002)])
    odom[:, 2] += heading_bias * dist
    match = truth + rng.normal(0.0, 1.0, (n, 3)) * [0.005, 0.005, 0.002]
    return truth, odom, match


def test_wheel_scale_and_heading_drift_are_recovered():
    rng = np.random.default_rng(0)
    truth, odom, match = _steps(400, rng, 0.03, 0.003)
    cal = OdometryCalibration()
    for o, m in zip(odom, match, strict=True):
        assert cal.observe(o, m, _cov_odom(o), COV_MATCH)
    assert abs(cal.scale - 1 / 1.03) < 0.003
    assert abs(cal.heading_per_m - 0.003) < 1e-3  # 3 sigma of the estimate (0.35 mrad/m)
    # dead reckoning over the 200 m: the corrected odometry ends far closer to the truth
    def end(steps):
        pose = np.zeros(3)
        for d in steps:
            pose = compose(pose, d)
        return pose[:2]

    raw = np.hypot(*(end(odom) - end(truth)))
    fixed = np.hypot(*(end([cal.correct(o) for o in odom]) - end(truth)))
    assert raw > 5.0 and fixed < 0.25 * raw


def test_the_prior_holds_without_evidence_and_few_steps_move_it_little():
    cal = OdometryCalibration(prior_scale_sigma=0.05)
    assert cal.scale == 1.0 and cal.heading_per_m == 0.0
    np.testing.assert_array_equal(cal.correct(np.array([0.5, 0.0, 0.1])), [0.5, 0.0, 0.1])
    rng = np.random.default_rng(1)
    _, odom, match = _steps(3, rng, 0.05, 0.0)
    for o, m in zip(odom, match, strict=True):
        cal.observe(o, m, _cov_odom(o), COV_MATCH)
    assert 1 / 1.05 < cal.scale < 1.0  # towards the data, not all the way


def test_steps_that_say_nothing_are_ignored():
    cal = OdometryCalibration()
    short = np.array([0.02, 0.0, 0.0])
    assert not cal.observe(short, 0.5 * short, _cov_odom(short), COV_MATCH)
    step = np.array([0.5, 0.0, 0.0])
    assert not cal.observe(step, np.array([0.3, 0.0, 0.0]), _cov_odom(step), COV_MATCH)
    assert not cal.observe(step, np.array([0.5, 0.0, 0.2]), _cov_odom(step), COV_MATCH)
    assert not cal.observe(step, np.array([np.nan, 0.0, 0.0]), _cov_odom(step), COV_MATCH)
    assert cal.observations == 0 and cal.scale == 1.0
    # turns on the spot by odometry 3 % off in rotation, with the rotational noise the
    # front end gives them (0.1 per radian turned): 0.5 rad/m each, but they weigh little
    turn = np.array([0.06, 0.0, 0.35])
    cov = np.diag([0.02**2, 0.02**2, (0.1 * 0.35) ** 2])
    for _ in range(50):
        assert cal.observe(turn, turn * [1.0, 1.0, 0.97], cov, COV_MATCH)
    assert abs(cal.heading_per_m) < 1e-3


def test_a_biased_log_reports_the_bias_the_simulator_applied(tmp_path):
    """The office world with 3 % long wheels and 3 mrad/m heading drift: the replay's
    calibration (``metrics.json``) is the inverse of the simulated bias within a few
    tenths of a percent, and the run is no less accurate than without it."""
    log = tmp_path / "biased.mcap"
    simulate(log, SimConfig(world="office", duration=90.0, seed=11, wheel_radius_bias=0.03,
                            heading_bias=0.003))
    cfg = RunConfig()
    cfg.frontend.odometry_calibration = True
    on = run_replay(log, tmp_path / "on", cfg)
    cfg.frontend.odometry_calibration = False
    off = run_replay(log, tmp_path / "off", cfg)
    cal = on["odometry_calibration"]
    assert abs(cal["wheel_scale"] - 1 / 1.03) < 0.005
    assert abs(cal["heading_rad_per_m"] - 0.003) < 0.001
    assert off["odometry_calibration"] is None
    assert on["ate_rms_m"] <= off["ate_rms_m"] * 1.05


def test_odometry_issued_before_the_calibration_converged_is_reissued():
    """A 100 m run of biased wheels (+4 %) whose steps nothing but odometry measures: the
    chain issued with the uncalibrated steps ends 4 m long. Once the calibration has
    learnt the scale (from matched steps elsewhere), the factors since the last loop
    closure are re-issued (real iSAM2 graph): the chain's end moves to exactly what the
    learnt scale says, within 3σ of the scale's precision (0.1 m per 100 m from 400 noisy
    steps) of the truth, and a loop closure stops older factors from being re-issued."""
    from collections import Counter

    from slam_hilbert.config import FrontendConfig, KeyframeConfig
    from slam_hilbert.slam.frontend import FrontEnd
    from slam_hilbert.slam.pose_graph import PoseGraph
    from slam_hilbert.telemetry import Count, StageTimer

    g = PoseGraph()
    front = FrontEnd(FrontendConfig(background=False), KeyframeConfig(), g, [], Counter(),
                     StageTimer())
    g.add_keyframe(0, np.zeros(3), np.diag([1e-6, 1e-6, 1e-8]))
    g.update()
    raw = np.array([0.5 * 1.04, 0.0, 0.0])
    for k in range(1, 201):  # 100 m straight
        g.add_keyframe(k, compose(g.pose(k - 1), raw))
        front._add_odometry(k, raw)
        g.update()
    assert abs(g.pose(200)[0] - 104.0) < 1e-6
    rng = np.random.default_rng(0)
    _, odom, match = _steps(400, rng, 0.04, 0.0)
    for o, m in zip(odom, match, strict=True):
        front.calibration.observe(o, m, _cov_odom(o), COV_MATCH)
    front._reissue_if_moved()
    g.update(extra_iterations=3)  # the re-issued chain bends: a few relinearisations
    assert front.counts[Count.ODOMETRY_REISSUES] == 1
    expected = np.zeros(3)
    for _ in range(200):
        expected = compose(expected, front.calibration.correct(raw))
    assert np.allclose(g.pose(200), expected, atol=1e-6)
    assert abs(g.pose(200)[0] - 100.0) < 0.3
    factors = g.n_factors
    front.loop_closed()
    front._reissue_if_moved()  # nothing left to re-issue, nothing moved
    assert front.counts[Count.ODOMETRY_REISSUES] == 1 and g.n_factors == factors
