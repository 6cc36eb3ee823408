"""ROS 1 bags and ROS 2 bags (sqlite3 and MCAP storage), written with rosbags' own writers
from a simulated log: they replay to the MCAP's trajectory; damage gives the usual errors."""

from __future__ import annotations

import numpy as np
import pytest

from slam_hilbert.cli.main import main
from slam_hilbert.config import RunConfig
from slam_hilbert.errors import LogFormatError, TopicError
from slam_hilbert.io import index_log, read_log
from slam_hilbert.io.bags import is_bag
from slam_hilbert.io.convert import mcap_to_bag
from slam_hilbert.io.tum import read_tum
from slam_hilbert.pipeline.run import run_replay
from slam_hilbert.sim.world2d import SimConfig, simulate

FORMATS = {"ros1": "log.bag", "ros2": "log_db3", "ros2-mcap": "log_mcap"}


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("bags")
    simulate(d / "log.mcap", SimConfig(seed=4, duration=30.0))
    run_replay(d / "log.mcap", d / "run_mcap", RunConfig())
    return d


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_bags_replay_to_the_mcap_trajectory(sim, tmp_path, fmt):
    bag = tmp_path / FORMATS[fmt]
    n = mcap_to_bag(sim / "log.mcap", bag, fmt)
    assert is_bag(bag) and n > 300
    idx = index_log(bag)
    assert idx.scan_topic == "/scan" and idx.mount[0] == pytest.approx(0.1)
    m = run_replay(bag, tmp_path / "run", RunConfig())
    t_ref, p_ref = read_tum(sim / "run_mcap" / "trajectory.tum")
    t, p = read_tum(tmp_path / "run" / "trajectory.tum")
    assert m["scans"] == len(t_ref) and np.array_equal(t, t_ref)
    assert np.abs(p[:, :2] - p_ref[:, :2]).max() <= 1e-3
    # convert writes the project's MCAP from the bag, which replays the same again
    assert main(["convert", str(bag), "--out", str(tmp_path / "c.mcap")]) == 0
    scans = [r.scan for r in read_log(tmp_path / "c.mcap")]
    ref = [r.scan for r in read_log(sim / "log.mcap")]
    assert len(scans) == len(ref)
    assert all(np.array_equal(a.ranges, b.ranges, equal_nan=True) and a.stamp == b.stamp
               for a, b in zip(scans, ref, strict=True))


def test_bag_topics_and_damage_give_one_line_errors(sim, tmp_path, capsys):
    other = tmp_path / "other.bag"
    mcap_to_bag(sim / "log.mcap", other, "ros1", rename={"/scan": "/base_scan"})
    assert index_log(other).scan_topic == "/base_scan"  # the one LaserScan topic
    assert main(["replay", str(other), "--out", str(tmp_path / "o1"), "--scan-topic",
                 "/scan"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "/scan not found" in err and "/base_scan" in err
    no_odom = tmp_path / "no_odom"
    mcap_to_bag(sim / "log.mcap", no_odom, "ros2", drop=("/odom",))
    with pytest.raises(TopicError, match="no nav_msgs/msg/Odometry"):
        index_log(no_odom)
    cut = tmp_path / "cut.bag"
    cut.write_bytes(other.read_bytes()[:4000])
    assert main(["replay", str(cut), "--out", str(tmp_path / "o2")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "cut.bag" in err and "Traceback" not in err
    with pytest.raises(LogFormatError, match="not a readable ROS bag"):
        index_log(cut)


@pytest.mark.parametrize("fmt", ["ros1", "ros2"])
def test_a_bag_cut_part_way_is_a_named_error(sim, tmp_path, fmt):
    """rosbags needs a ROS 1 bag's index (at its end) and an intact sqlite file."""
    bag = tmp_path / ("long.bag" if fmt == "ros1" else "long")
    mcap_to_bag(sim / "log.mcap", bag, fmt)
    victim = bag if fmt == "ros1" else next(bag.glob("*.db3"))
    victim.write_bytes(victim.read_bytes()[: int(0.7 * victim.stat().st_size)])
    with pytest.raises(LogFormatError, match=r"long.*not a readable ROS bag"):
        run_replay(bag, tmp_path / "run", RunConfig())


@pytest.mark.parametrize("fmt", ["ros2", "ros1"])
def test_a_3d_bag_maps_like_its_mcap_with_nothing_skipped(tmp_path, fmt):
    """PointCloud2 passes through the bag reader's topic filter: the 3D bag gives the
    MCAP's clouds and samples, and no message is counted undecodable."""
    from slam_hilbert.sim.world3d import LidarSimConfig, simulate_3d

    log = tmp_path / "w.mcap"
    simulate_3d(log, LidarSimConfig(duration=6.0, azimuths=90))
    bag = tmp_path / FORMATS[fmt]
    mcap_to_bag(log, bag, fmt)
    ref = run_replay(log, tmp_path / "run_mcap", RunConfig())
    m = run_replay(bag, tmp_path / "run_bag", RunConfig())
    assert m["dimension"] == 3 and m["scans"] == ref["scans"] >= 10
    assert m["samples"] == ref["samples"]
    assert "undecodable_scan" not in m["skipped"]
    assert m["skipped"] == ref["skipped"]
