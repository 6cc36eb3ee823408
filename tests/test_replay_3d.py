"""3D replay with SLAM (the default) against the simulator's truth: the trajectory, the
loop closures and the map, beside the same log replayed with its true poses."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from slam_hilbert.cli.main import main
from slam_hilbert.sim.world3d import LidarSimConfig, simulate_3d

# one lap of the warehouse (56 m) and some more, with the simulator's drifting odometry;
# a small lidar at 5 Hz keeps the test short (the benchmark runs the 16 × 360 at 10 Hz)
LOOP = LidarSimConfig(duration=42.0, speed=1.5, azimuths=180, scan_rate=5.0)
# odometry far worse than wheels': a random walk of 10 cm and 2° per cloud on each axis
WALK = LidarSimConfig(duration=20.0, speed=1.5, azimuths=180, scan_rate=5.0,
                      odom_walk_trans=0.10, odom_walk_rot=np.radians(2.0), seed=1)


def _replay(log: Path, out: Path, *extra: str) -> dict:
    assert main(["replay", str(log), "--out", str(out), *extra]) == 0
    return json.loads((out / "metrics.json").read_text())


@pytest.fixture(scope="module")
def loop_runs(tmp_path_factory) -> tuple[dict, dict]:
    tmp = tmp_path_factory.mktemp("loop3d")
    simulate_3d(tmp / "loop.mcap", LOOP)
    return (_replay(tmp / "loop.mcap", tmp / "slam"),
            _replay(tmp / "loop.mcap", tmp / "given", "--poses", "given"))


@pytest.mark.long  # ~35 s with the next; verify and the Pose3 graph are in tests/slam
def test_3d_slam_closes_the_loop_without_false_closures_and_tracks_the_truth(loop_runs):
    slam, _given = loop_runs
    assert slam["poses"] == "slam" and slam["dimension"] == 3
    assert slam["loop_closures"] >= 1 and slam["false_closures"] == 0
    assert slam["ate_rms_m"] <= 0.05
    assert slam["frontend_failures"] == 0


@pytest.mark.long
def test_3d_slam_map_is_within_a_hair_of_the_true_poses_map(loop_runs):
    slam, given = loop_runs
    assert given["ate_rms_m"] < 1e-6  # the log's TF is the truth
    assert slam["auc"] >= 0.98
    assert slam["auc"] >= given["auc"] - 0.005


def test_3d_scan_matching_recovers_odometry_perturbed_by_a_random_walk(tmp_path):
    simulate_3d(tmp_path / "walk.mcap", WALK)
    m = _replay(tmp_path / "walk.mcap", tmp_path / "run")
    assert m["ate_rms_m"] <= 0.03
    assert m["auc"] >= 0.98


@pytest.mark.long
def test_3d_map_thread_gives_the_serial_map_bit_for_bit(tmp_path):
    """Map work queued on the map thread with its inputs fixed when queued: the same
    online map (no final rebuild) and trajectory as all on one thread."""
    from slam_hilbert import load_map

    simulate_3d(tmp_path / "short.mcap", LidarSimConfig(duration=4.0, speed=1.5, azimuths=90,
                                                        scan_rate=5.0))
    online = '[adaptation]\nfinal_map = "online"\n'
    (tmp_path / "threaded.toml").write_text(online)
    (tmp_path / "serial.toml").write_text(online + "\n[map]\nbackground = false\n")
    for poses in ("slam", "given"):  # given poses: gathered clouds, shuffled chunks
        a = _replay(tmp_path / "short.mcap", tmp_path / f"threaded_{poses}", "--config",
                    str(tmp_path / "threaded.toml"), "--poses", poses)
        b = _replay(tmp_path / "short.mcap", tmp_path / f"serial_{poses}", "--config",
                    str(tmp_path / "serial.toml"), "--poses", poses)
        assert a["keyframes"] == b["keyframes"] > 3 and a["samples"] == b["samples"]
        ma = load_map(tmp_path / f"threaded_{poses}" / "map.npz")
        mb = load_map(tmp_path / f"serial_{poses}" / "map.npz")
        assert np.array_equal(ma.coef_, mb.coef_)
        assert ((tmp_path / f"threaded_{poses}" / "trajectory.tum").read_bytes()
                == (tmp_path / f"serial_{poses}" / "trajectory.tum").read_bytes())


def _repeat_clouds(src: Path, dst: Path, repeated: set[int]) -> None:
    """``src`` with the clouds numbered in ``repeated`` replaced by the one before them
    (a driver re-sending stale data under new stamps)."""
    from mcap.reader import make_reader

    from slam_hilbert.io.mcap_writer import LogWriter
    from slam_hilbert.io.pointcloud2 import decode_point_cloud2, encode_point_cloud2

    previous, k = None, 0
    with open(src, "rb") as fh, LogWriter(dst) as w:
        reader = make_reader(fh)
        for att in reader.iter_attachments():
            w.write_attachment(att.name, att.data, att.media_type)
        for schema, channel, msg in reader.iter_messages(log_time_order=True):
            data = msg.data
            if channel.topic == "/points":
                cloud = decode_point_cloud2(data)
                if k in repeated and previous is not None:
                    data = encode_point_cloud2(cloud.stamp, cloud.frame_id, previous)
                else:
                    previous = cloud.points
                k += 1
            w.write_raw(channel.topic, schema.name, msg.log_time * 1e-9, data)


def test_clouds_a_driver_repeats_are_dropped_and_counted_not_tracked(tmp_path):
    """Five stale clouds while the robot drives 1.5 m/s: registered, each would hold
    the robot still against its odometry; dropped, the track is the clean log's."""
    simulate_3d(tmp_path / "a.mcap", LidarSimConfig(duration=4.0, speed=1.5, azimuths=120,
                                                    scan_rate=5.0))
    _repeat_clouds(tmp_path / "a.mcap", tmp_path / "stale.mcap", {8, 9, 10, 11, 12})
    clean = _replay(tmp_path / "a.mcap", tmp_path / "clean")
    stale = _replay(tmp_path / "stale.mcap", tmp_path / "stale")
    assert stale["skipped"]["cloud_repeating_the_previous_one"] == 5
    assert stale["scans"] == clean["scans"] - 5
    assert stale["ate_rms_m"] <= max(0.02, 2 * clean["ate_rms_m"])


def test_a_front_end_left_with_no_points_says_so(tmp_path):
    """Every return closer than [lidar] min_range: nothing to register, so the run is the
    odometry's; each cloud is a counted failure and the run warns, never a silent
    odometry-only trajectory."""
    simulate_3d(tmp_path / "a.mcap", LidarSimConfig(duration=4.0, azimuths=90,
                                                    scan_rate=5.0))
    (tmp_path / "far.toml").write_text("[lidar]\nmin_range = 500.0\n")
    m = _replay(tmp_path / "a.mcap", tmp_path / "run", "--config", str(tmp_path / "far.toml"))
    assert m["frontend_failures"] == m["frontend_empty_clouds"] == m["scans"]
    assert any("scan matching failed on" in w for w in m.get("warnings", []))


def test_deskewed_sweeps_map_and_track_as_instantaneous_clouds_do(tmp_path):
    """A spinning lidar's clouds taken while the robot drives 1.5 m/s and turns (each
    column at its own time, Ouster's ``t`` field): deskewed by the motion over the sweep
    they track and map close to clouds taken all at once; read as they come, the
    distortion (up to 15 cm, 6° of turn a sweep) costs both."""
    sweep = LidarSimConfig(duration=5.0, speed=1.5, rings=16, azimuths=128, sweep=True,
                           fov_up=np.radians(22.5), fov_down=np.radians(-22.5))
    simulate_3d(tmp_path / "sweep.mcap", sweep)
    (tmp_path / "raw.toml").write_text("[lidar]\ndeskew = false\n")
    on = _replay(tmp_path / "sweep.mcap", tmp_path / "on")
    off = _replay(tmp_path / "sweep.mcap", tmp_path / "off", "--config",
                  str(tmp_path / "raw.toml"))
    assert on["deskewed_clouds"] == on["scans"] and off["deskewed_clouds"] == 0
    assert on["ate_rms_m"] <= 0.02 and on["ate_rms_m"] < off["ate_rms_m"] / 2
    assert on["auc"] >= 0.98 and on["auc"] > off["auc"] + 0.02


def test_a_truncated_3d_log_keeps_every_cloud_read_before_the_cut(tmp_path):
    """A log cut at 60 % of its bytes: the clouds before the cut (read on the reader
    thread) are tracked and mapped, the cut is reported, and every output is written and
    true to the simulator's world."""
    simulate_3d(tmp_path / "a.mcap", LidarSimConfig(duration=4.0, speed=1.0, azimuths=120,
                                                    scan_rate=5.0))
    data = (tmp_path / "a.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: int(0.6 * len(data))])
    main(["replay", str(tmp_path / "cut.mcap"), "--out", str(tmp_path / "run")])
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["log_truncated"] and 5 < m["scans"] < 20
    rows = (tmp_path / "run" / "trajectory.tum").read_text().splitlines()
    assert len(rows) == m["scans"]
    assert m["ate_rms_m"] < 0.05 and m["auc"] > 0.95
    assert (tmp_path / "run" / "map.npz").exists() and (tmp_path / "run" / "map.png").exists()
