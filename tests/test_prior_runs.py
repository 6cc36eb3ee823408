"""Runs that outlive a replay (``replay --prior``): the session files, localization in a
saved map and a session continued, scored against the simulator's ground truth."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from slam_hilbert.cli.main import main
from slam_hilbert.config import RunConfig
from slam_hilbert.errors import InputError
from slam_hilbert.geometry.se2 import between, interpolate_poses
from slam_hilbert.io.mcap_index import index_log
from slam_hilbert.io.mcap_reader import read_log
from slam_hilbert.io.session_file import read_session, write_session
from slam_hilbert.io.tum import read_tum
from slam_hilbert.maps.mapping import make_map
from slam_hilbert.maps.registration import register_scan
from slam_hilbert.pipeline.prior import load_prior
from slam_hilbert.pipeline.run import run_replay
from slam_hilbert.sim.world2d import SimConfig, simulate
from slam_hilbert.slam.graph_file import read_g2o_2d
from slam_hilbert.slam.pose_graph import PoseGraph
from slam_hilbert.telemetry import Count

DURATION = 40.0  # s of the office loop: one lap and a half
MOVED = (3.0, -2.0, np.radians(30.0))  # the second robot's odometry frame in the world


def _digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.iterdir()}


@pytest.fixture(scope="module")
def prior_pair(tmp_path_factory):
    """A SLAM run of one simulated office log (the prior) and a second log of the same
    world by another seed whose odometry starts in a frame turned 30° and moved 3.6 m."""
    tmp = tmp_path_factory.mktemp("prior")
    first, second = tmp / "first.mcap", tmp / "second.mcap"
    simulate(first, SimConfig(seed=3, duration=DURATION))
    simulate(second, SimConfig(seed=4, duration=DURATION, odom_origin=MOVED))
    run_replay(first, tmp / "prior", RunConfig())
    return tmp, second


def _truth_error(run: Path, log: Path) -> float:
    """RMS position error of ``run``'s trajectory against the log's truth, no alignment."""
    t, poses = read_tum(run / "trajectory.tum")
    idx = index_log(log)
    inside = (t >= idx.ground_truth_times[0]) & (t <= idx.ground_truth_times[-1])
    truth = interpolate_poses(t[inside], idx.ground_truth_times, idx.ground_truth_poses)
    return float(np.sqrt(np.mean(np.sum((poses[inside, :2] - truth[:, :2]) ** 2, axis=1))))


def test_session_file_round_trip(tmp_path, prior_pair):
    tmp, _ = prior_pair
    session = read_session(tmp / "prior" / "keyframes.npz")
    keyframes = json.loads((tmp / "prior" / "metrics.json").read_text())["keyframes"]
    assert len(session.records) == keyframes
    assert len(session.track_stamps) == json.loads(
        (tmp / "prior" / "metrics.json").read_text())["scans"]
    write_session(tmp_path / "again.npz", session)
    again = read_session(tmp_path / "again.npz")
    for a, b in zip(session.records, again.records, strict=True):
        np.testing.assert_array_equal(a.scan.ranges, b.scan.ranges)
        np.testing.assert_array_equal(a.odom_pose, b.odom_pose)
        assert a.scan.angle_increment == b.scan.angle_increment
    # the trajectory re-posed from the session equals the written one
    _, poses = read_g2o_2d(tmp / "prior" / "graph.g2o")
    t, traj = read_tum(tmp / "prior" / "trajectory.tum")
    from slam_hilbert.geometry.se2 import compose

    again_traj = compose(poses[session.track_keyframes], session.track_deltas)
    np.testing.assert_allclose(session.track_stamps, t, atol=1e-6)
    np.testing.assert_allclose(again_traj[:, :2], traj[:, :2], atol=1e-6)


def test_saved_graph_seeds_the_same_estimate(prior_pair):
    tmp, _ = prior_pair
    factors, poses = read_g2o_2d(tmp / "prior" / "graph.g2o")
    g = PoseGraph()
    g.seed(factors, poses, np.diag([1e-6, 1e-6, 1e-8]))
    assert g.size == len(poses)
    d = between(poses, g.poses())
    assert np.abs(d[:, :2]).max() < 1e-4 and np.abs(d[:, 2]).max() < 1e-5


def test_map_registration_lands_near_the_truth(prior_pair):
    """Gauss–Newton on the Hilbert map from a guess 7.8 cm / 1.7° off at least halves the
    error against the simulator's pose: its optimum sits 2–4 cm from the truth (the map's
    occupied ridge lies behind the walls' surface; measured, ``maps.registration``), so
    ICP on the returns refines it (``map+keyframes``)."""
    tmp, second = prior_pair
    hmap = load_prior(tmp / "prior", tmp / "elsewhere").hmap
    idx = index_log(second)
    errors = []
    for i, rec in enumerate(read_log(second)):
        if i % 40 or i == 0:
            continue
        truth = interpolate_poses(np.array([rec.scan.stamp]), idx.ground_truth_times,
                                  idx.ground_truth_poses)[0]
        fit = register_scan(hmap, rec.scan.endpoints(), rec.mount,
                            truth + np.array([0.06, -0.05, 0.03]))
        errors.append(between(truth, fit.pose))
    e = np.array(errors)
    assert np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1))) < 0.5 * np.hypot(0.06, 0.05)
    assert np.degrees(np.sqrt(np.mean(e[:, 2] ** 2))) < 0.5 * np.degrees(0.03)


def test_localize_in_the_prior_frame_leaves_it_untouched(tmp_path, prior_pair):
    """Nothing but the prior map places the second log (its odometry is 3.6 m and 30°
    off): its poses land within 3 cm RMS of the truth, the prior byte for byte as it was."""
    tmp, second = prior_pair
    before = _digests(tmp / "prior")
    m = run_replay(second, tmp_path / "loc", RunConfig(), prior=tmp / "prior", localize=True)
    assert _digests(tmp / "prior") == before
    dropped = m["slam_counts"][Count.NOT_PLACED]
    assert m["localized_scans"] + dropped == m["scans"] and dropped < 30  # 3 fits, 0.5 m
    assert m["closures_to_prior"] > 0 and m["keyframes"] > 0
    assert m["ate_unaligned_m"] < 0.03
    assert _truth_error(tmp_path / "loc", second) < 0.03
    assert (tmp_path / "loc" / "map.png").exists()


def test_continued_session_closes_loops_between_the_logs(tmp_path, prior_pair):
    tmp, second = prior_pair
    before = _digests(tmp / "prior")
    m = run_replay(second, tmp_path / "both", RunConfig(), prior=tmp / "prior")
    assert _digests(tmp / "prior") == before
    prior_keyframes = m["prior"]["keyframes"]
    between_logs = [c for c in m["closures"] if c["from"] < prior_keyframes <= c["to"]]
    assert between_logs, m["closures"]
    assert m["auc"] >= 0.99
    assert m["ate_unaligned_m"] < 0.03
    # the combined session: both logs' keyframes and scans, usable as a prior again
    session = read_session(tmp_path / "both" / "keyframes.npz")
    assert len(session.records) == m["keyframes"] > prior_keyframes
    assert [p["first_keyframe"] for p in session.parts] == [0, prior_keyframes]
    again = run_replay(second, tmp_path / "again", RunConfig(), prior=tmp_path / "both",
                       localize=True)
    assert again["ate_unaligned_m"] < 0.03


def _refused(capsys, argv: list[str], out: Path) -> str:
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "\n" not in err and "Traceback" not in err, err
    assert not out.exists()
    return err


def test_priors_of_the_wrong_kind_are_refused_and_nothing_is_written(tmp_path, prior_pair,
                                                                     capsys):
    tmp, second = prior_pair
    out = tmp_path / "out"
    args = ["replay", str(second), "--out", str(out), "--prior"]
    assert "--prior" in _refused(capsys, ["replay", str(second), "--out", str(out),
                                          "--localize"], out)
    # a 3D map in a finished run folder
    three_d = tmp_path / "three_d"
    three_d.mkdir()
    (three_d / "manifest.json").write_text(json.dumps({"status": "complete", "files": []}))
    cfg = RunConfig()
    cfg.features.radius = 1.0
    hmap = make_map(cfg)
    rng = np.random.default_rng(0)
    hmap.partial_fit(rng.uniform(0, 5, (200, 3)), rng.integers(0, 2, 200))
    hmap.save(three_d / "map.npz")
    assert "3D map" in _refused(capsys, [*args, str(three_d), "--localize"], out)
    # a damaged map, and a folder without a graph
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    for p in (tmp / "prior").iterdir():
        (damaged / p.name).write_bytes(p.read_bytes())
    (damaged / "map.npz").write_bytes((tmp / "prior" / "map.npz").read_bytes()[:5000])
    assert "map.npz" in _refused(capsys, [*args, str(damaged)], out)
    (damaged / "map.npz").write_bytes((tmp / "prior" / "map.npz").read_bytes())
    (damaged / "graph.g2o").unlink()
    assert "graph.g2o" in _refused(capsys, [*args, str(damaged), "--localize"], out)
    assert "run folder" in _refused(capsys, [*args, str(tmp_path / "nowhere")], out)
    assert "--poses given" in _refused(capsys, [*args, str(tmp / "prior"), "--poses",
                                                "given"], out)
    frames = tmp_path / "frames"  # a 3D log (a KITTI frame folder) with a 2D prior
    frames.mkdir()
    np.zeros((100, 4), np.float32).tofile(frames / "000000.bin")
    assert "3D logs" in _refused(capsys, ["replay", str(frames), "--out", str(out),
                                          "--prior", str(tmp / "prior")], out)
    with pytest.raises(InputError, match="another folder"):
        load_prior(tmp / "prior", tmp / "prior")


def test_a_log_of_another_place_is_not_placed(tmp_path, prior_pair, capsys):
    """A log of another world finds no place in the prior: one line, exit 1."""
    tmp, _ = prior_pair
    other = tmp_path / "campus.mcap"
    simulate(other, SimConfig(world="campus", seed=1, duration=8.0))
    rc = main(["replay", str(other), "--out", str(tmp_path / "o"), "--prior",
               str(tmp / "prior"), "--localize"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "no place in the prior map" in err and "\n" not in err


def test_odometry_origin_of_a_simulated_log(tmp_path):
    """``simulate --odom-origin X,Y,DEG``: the odometry is the truth seen from that frame."""
    from slam_hilbert.geometry.se2 import compose

    log = tmp_path / "moved.mcap"
    assert main(["simulate", "--out", str(log), "--duration", "2", "--odom-origin",
                 "3,-2,30"]) == 0
    idx = index_log(log)
    first = next(iter(read_log(log)))
    truth = interpolate_poses(np.array([first.scan.stamp]), idx.ground_truth_times,
                              idx.ground_truth_poses)[0]
    np.testing.assert_allclose(first.odom_pose, compose(np.array(MOVED), truth), atol=1e-6)
    with pytest.raises(SystemExit):
        main(["simulate", "--out", str(tmp_path / "x.mcap"), "--odom-origin", "3,-2"])


def test_a_run_from_a_prior_goes_on_with_the_prior_map_s_settings(prior_pair):
    """The map of a prior was made with its [features] and [map]: a run from it says so
    in its config.toml, whatever the run's own configuration asked for."""
    from slam_hilbert.pipeline.prior import with_prior_map_settings

    tmp, _ = prior_pair
    cfg = RunConfig()
    cfg.features.radius, cfg.map.seed, cfg.keyframes.distance = 0.3, 7, 0.4
    used = with_prior_map_settings(cfg, load_prior(tmp / "prior", tmp / "elsewhere"))
    assert used.features.radius == RunConfig().features.radius and used.map.seed == 0
    assert used.keyframes.distance == 0.4  # everything else as configured
