"""Faults of real 3D logs' odometry and transform trees: each is counted, warned about,
or read past, and never turns into silently wrong numbers (a whole log refused for one
bad message, odometry of another frame taken for base_link's, a sensor chain that does
not reach the robot mapped with an identity mounting, truth scored in the wrong frame)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from slam_hilbert.cli.main import main
from slam_hilbert.io.mcap_writer import LogWriter
from slam_hilbert.io.ros2_msgs import (
    decode_odometry3d,
    decode_tf3d,
    encode_odometry,
    encode_tf3d,
)
from slam_hilbert.sim.world3d import LidarSimConfig, simulate_3d

Edit = Callable[[str, bytes, int], bytes | None]


@pytest.fixture(scope="module")
def log3d(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("faults") / "w.mcap"
    simulate_3d(path, LidarSimConfig(duration=4.0, azimuths=120, scan_rate=5.0))
    return path


def rewritten(src: Path, dst: Path, edit: Edit) -> Path:
    """``src`` with each message's data replaced by ``edit(topic, data, k)`` (``k``: its
    number on that topic), dropped where that is None."""
    counts: dict[str, int] = {}
    with open(src, "rb") as fh, LogWriter(dst) as w:
        reader = make_reader(fh)
        for att in reader.iter_attachments():
            w.write_attachment(att.name, att.data, att.media_type)
        for schema, channel, msg in reader.iter_messages(log_time_order=True):
            k = counts[channel.topic] = counts.get(channel.topic, -1) + 1
            data = edit(channel.topic, msg.data, k)
            if data is not None:
                w.write_raw(channel.topic, schema.name, msg.log_time * 1e-9, data)
    return dst


def _without_tf_odometry(topic: str, data: bytes) -> bytes | None:
    """Drop TF odom → base_link, so /odom places base_link."""
    if topic != "/tf":
        return data
    kept = [t for t in decode_tf3d(data) if (t[1], t[2]) != ("odom", "base_link")]
    return encode_tf3d(kept) if kept else None


def _odom(data: bytes, pose=None, child=None) -> bytes:
    stamp, frame, old_child, old_pose, vx = decode_odometry3d(data)
    return encode_odometry(stamp, frame, child or old_child,
                           np.array(old_pose if pose is None else pose, float), (vx, 0.0))


def _replay(log: Path, out: Path, *extra: str) -> dict:
    assert main(["replay", str(log), "--out", str(out), *extra]) == 0
    return json.loads((out / "metrics.json").read_text())


def test_bad_odometry_messages_are_counted_and_the_rest_of_the_log_used(log3d, tmp_path):
    bad = {5: [np.nan] * 7, 9: [1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0]}  # NaN; no rotation

    def edit(topic: str, data: bytes, k: int) -> bytes | None:
        if topic == "/odom" and k in bad:
            return _odom(data, pose=bad[k])
        return _without_tf_odometry(topic, data)

    clean = _replay(rewritten(log3d, tmp_path / "clean.mcap",
                              lambda t, d, k: _without_tf_odometry(t, d)), tmp_path / "c")
    m = _replay(rewritten(log3d, tmp_path / "bad.mcap", edit), tmp_path / "b")
    assert m["pose_source"] == "odometry /odom" and clean["pose_source"] == m["pose_source"]
    assert m["skipped"]["nonfinite_odometry"] == 2
    assert m["scans"] == clean["scans"] and m["ate_rms_m"] <= clean["ate_rms_m"] + 0.01


def test_odometry_of_another_frame_is_reported_and_not_taken_for_base_link(log3d,
                                                                         tmp_path):
    def edit(topic: str, data: bytes, k: int) -> bytes | None:
        if topic == "/odom":
            return _odom(data, child="base_footprint")
        return _without_tf_odometry(topic, data)

    m = _replay(rewritten(log3d, tmp_path / "fp.mcap", edit), tmp_path / "r")
    assert m["pose_source"] == "tf"
    assert any("'base_footprint', not 'base_link'" in w for w in m["warnings"])


def test_a_sensor_that_does_not_reach_base_link_is_warned_about(log3d, tmp_path):
    def edit(topic: str, data: bytes, k: int) -> bytes | None:
        if topic != "/tf_static":
            return data
        return encode_tf3d([(s, "rig" if c == "lidar" else p, c, tr, q)
                            for s, p, c, tr, q in decode_tf3d(data)])

    m = _replay(rewritten(log3d, tmp_path / "rig.mcap", edit), tmp_path / "r",
                "--poses", "given")
    assert any("do not reach 'base_link'" in w for w in m["warnings"])


def test_a_lidar_only_run_is_scored_in_the_frame_its_first_cloud_gives(log3d, tmp_path):
    """No odometry at all (TF without odom → base_link, no /odom): the map frame is the
    first cloud's base_link, not the world's; the truth is carried into it, so a correct
    run scores as one with odometry does."""
    def edit(topic: str, data: bytes, k: int) -> bytes | None:
        return None if topic == "/odom" else _without_tf_odometry(topic, data)

    alone = _replay(rewritten(log3d, tmp_path / "alone.mcap", edit), tmp_path / "alone")
    assert alone["ate_rms_m"] < 0.05 and alone["auc"] > 0.98
    assert alone["ate_unaligned_m"] < 0.1
