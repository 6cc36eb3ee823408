"""MCAP and CARMEN readers/writers: round trips, independent decoders, damaged input."""

from __future__ import annotations

import base64
import bz2
import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2._dynamic import generate_dynamic

from slam_hilbert.errors import LogFormatError, TopicError
from slam_hilbert.io.carmen import read_carmen, read_relations
from slam_hilbert.io.convert import carmen_to_mcap
from slam_hilbert.io.mcap_log import LogWriter, ReadStats, index_log, read_log
from slam_hilbert.io.odometry import resign_reversing
from slam_hilbert.io.ros2_msgs import (
    LASER_SCAN,
    MSGDEFS,
    ODOMETRY,
    TF_MESSAGE,
    decode_odometry,
    encode_laser_scan,
    encode_odometry,
    encode_tf,
)


def test_codec_matches_the_mcap_ros2_dynamic_decoder():
    scan = generate_dynamic(LASER_SCAN, MSGDEFS[LASER_SCAN])[LASER_SCAN](
        encode_laser_scan(12.000123, "laser_x", -1.5, 0.01, 0.1, 30.0, np.arange(7.0)))
    assert (scan.header.stamp.sec, scan.header.stamp.nanosec) == (12, 123000)
    assert scan.header.frame_id == "laser_x" and list(scan.ranges) == list(range(7))
    data = encode_odometry(3.5, "odom", "base_link", np.array([1.0, -2.0, 0.5]), (-0.25, 0.1))
    odo = generate_dynamic(ODOMETRY, MSGDEFS[ODOMETRY])[ODOMETRY](data)
    assert odo.pose.pose.position.x == 1.0 and odo.pose.pose.position.y == -2.0
    assert odo.twist.twist.linear.x == -0.25 and odo.twist.twist.angular.z == 0.1
    assert decode_odometry(data)[4] == -0.25
    assert np.isclose(2 * np.arctan2(odo.pose.pose.orientation.z, odo.pose.pose.orientation.w),
                      0.5)
    tf = generate_dynamic(TF_MESSAGE, MSGDEFS[TF_MESSAGE])[TF_MESSAGE](
        encode_tf([(1.0, "base_link", "laser", np.array([0.1, 0.0, 0.0]))]))
    assert tf.transforms[0].child_frame_id == "laser"
    assert tf.transforms[0].transform.translation.x == 0.1


def _write_log(path: Path, stamps, n_beams=10, odom_span=(0.0, 10.0), extra=None,
               chunk_size=1 << 20):
    with LogWriter(path, chunk_size=chunk_size) as w:
        w.write_mount(0.0, np.array([0.2, 0.0, 0.0]))
        for t in np.arange(odom_span[0], odom_span[1] + 1e-9, 0.05):
            w.write_odometry(t, np.array([t, 0.0, 0.0]))
        for t in stamps:
            w.write_scan(t, np.linspace(1, 2, n_beams), -0.5, 0.1, 0.1, 10.0)
        if extra:
            extra(w)


def test_round_trip_sorted_interpolated_and_mounted(tmp_path):
    p = tmp_path / "a.mcap"
    stamps = [1.0, 3.0, 2.0, 2.5, 4.123456]  # out of order in the file
    _write_log(p, stamps)
    recs = list(read_log(p))
    assert [r.scan.stamp for r in recs] == pytest.approx(sorted(stamps), abs=1e-9)
    np.testing.assert_allclose(recs[-1].odom_pose, [4.123456, 0, 0], atol=1e-9)
    np.testing.assert_allclose(recs[0].mount, [0.2, 0, 0])
    np.testing.assert_array_equal(recs[0].scan.ranges,
                                  np.linspace(1, 2, 10).astype(np.float32))


def test_odometry_time_offset_shifts_the_lookup_not_the_scan(tmp_path):
    p = tmp_path / "lag.mcap"
    _write_log(p, [2.0, 3.0, 9.95])  # odometry x = t
    recs = list(read_log(p, odom_time_offset=-0.12))
    assert [r.scan.stamp for r in recs] == pytest.approx([2.0, 3.0, 9.95])
    np.testing.assert_allclose([r.odom_pose[0] for r in recs], [1.88, 2.88, 9.83], atol=1e-9)
    stats = ReadStats()  # looking up past the odometry's end is a counted skip
    assert len(list(read_log(p, odom_time_offset=0.1, stats=stats))) == 2
    assert stats.skipped["outside the odometry time span"] == 1


def test_an_independent_cdr_decoder_reads_the_same_scans(tmp_path):
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    p = tmp_path / "b.mcap"
    _write_log(p, [1.0, 2.0])
    with open(p, "rb") as fh:
        got = [store.deserialize_cdr(m.data, s.name) for s, c, m in
               make_reader(fh).iter_messages(topics=["/scan"])]
    ours = list(read_log(p))
    assert len(got) == len(ours) == 2
    for g, o in zip(got, ours, strict=True):
        np.testing.assert_array_equal(g.ranges, o.scan.ranges.astype(np.float32))
        assert g.header.stamp.sec + g.header.stamp.nanosec * 1e-9 == pytest.approx(o.scan.stamp)


def test_skips_are_counted_by_reason(tmp_path):
    p = tmp_path / "c.mcap"

    def bad(w):
        w.write_scan(5.0, np.full(10, np.nan), -0.5, 0.1, 0.1, 10.0)  # no valid range
        w.write_scan(5.5, np.zeros(0), -0.5, 0.1, 0.1, 10.0)  # zero beams
        w.write_scan(20.0, np.ones(10), -0.5, 0.1, 0.1, 10.0)  # after the odometry ends
        w._add("/scan", LASER_SCAN, 6.0, encode_laser_scan(6.0, "l", -0.5, 0.1, 0.1, 10.0,
                                                           np.ones(10))[:-30])  # truncated

    _write_log(p, [1.0, 2.0], extra=bad)
    st = ReadStats()
    recs = list(read_log(p, stats=st))
    assert len(recs) == 2 and st.scans == 2
    assert st.skipped["no valid range"] == 1
    assert st.skipped["empty scan"] == 1
    assert st.skipped["outside the odometry time span"] == 1
    assert st.skipped["undecodable scan"] == 1


def test_mismatched_angle_count_is_skipped(tmp_path):
    from slam_hilbert.io import ros2_msgs

    data = bytearray(encode_laser_scan(1.0, "l", -0.5, 0.1, 0.1, 10.0, np.ones(10)))
    # angle_max sits after the header (stamp 8 bytes + string 4 + 2 bytes, aligned)
    off = 4 + 8 + 4 + 2 + 2 + 4
    data[off : off + 4] = np.float32(3.0).tobytes()
    msg = ros2_msgs.decode_laser_scan(bytes(data))
    assert msg.angle_max == 3.0
    p = tmp_path / "m.mcap"
    _write_log(p, [1.0], extra=lambda w: w._add("/scan", LASER_SCAN, 2.0, bytes(data)))
    st = ReadStats()
    assert len(list(read_log(p, stats=st))) == 1
    assert st.skipped["beam count does not match the angles"] == 1


def test_truncated_corrupt_empty_and_scanless_files(tmp_path):
    p = tmp_path / "full.mcap"
    _write_log(p, np.arange(1.0, 9.0, 0.1), chunk_size=2048)
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    st = ReadStats()
    try:
        got = list(read_log(cut, stats=st))
    except (TopicError, LogFormatError) as exc:  # cut before the scans or odometry
        assert "cut.mcap" in str(exc)
    else:
        assert st.truncated and len(got) < 80
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"hello, not an mcap file")
    with pytest.raises(LogFormatError, match=r"garbage\.mcap"):
        list(read_log(garbage))
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(LogFormatError, match=r"empty\.mcap"):
        list(read_log(empty))
    noscan = tmp_path / "noscan.mcap"
    with LogWriter(noscan) as w:
        w.write_odometry(0.0, np.zeros(3))
    with pytest.raises(TopicError, match=r"no sensor_msgs/msg/LaserScan.*/odom"):
        index_log(noscan)


def test_several_scan_topics_need_a_choice(tmp_path):
    p = tmp_path / "two.mcap"
    _write_log(p, [1.0], extra=lambda w: w.write_scan(1.0, np.ones(10), -0.5, 0.1, 0.1, 10,
                                                       topic="/scan_rear"))
    assert index_log(p).scan_topic == "/scan"  # /scan wins by name
    q = tmp_path / "two_b.mcap"
    with LogWriter(q) as w:
        w.write_odometry(0.0, np.zeros(3))
        w.write_scan(0.0, np.ones(3), 0, 0.1, 0.1, 10, topic="/front")
        w.write_scan(0.0, np.ones(3), 0, 0.1, 0.1, 10, topic="/rear")
    with pytest.raises(TopicError, match="/front"):
        index_log(q)
    assert index_log(q, scan_topic="/rear").scan_topic == "/rear"


CARMEN = """# a comment
PARAM robot_frontlaser_offset 0.1 host 0
ODOM 0.0 0.0 0.0 0 0 0 100.0 host 0
FLASER 4 1.0 2.0 81.83 3.0 0.6 0.0 0.0 0.5 0.0 0.0 100.5 host 0.5
ODOM 1.0 0.0 0.0 0 0 0 101.0 host 1
NEFF 12 host 1
"""


def test_carmen_parsing_geometry_and_line_numbered_errors(tmp_path):
    p = tmp_path / "a.clf"
    p.write_text(CARMEN)
    lg = read_carmen(p)
    s = lg.scans[0]
    assert s.angle_min == -np.pi / 2 and s.angle_increment == pytest.approx(np.pi / 4)
    assert s.max_range == 80.0 and lg.skipped["NEFF"] == 1
    np.testing.assert_allclose(lg.laser_offset, [0.1, 0, 0])
    garbled = tmp_path / "g.clf"
    garbled.write_text(CARMEN.replace("2.0 81.83", "2.0 x81"))
    with pytest.raises(LogFormatError, match=r"g\.clf:4"):
        read_carmen(garbled)
    truncated = tmp_path / "t.clf"
    truncated.write_text(CARMEN.split("0.0 0.0 100.5")[0])
    with pytest.raises(LogFormatError, match=r"t\.clf:4.*needs"):
        read_carmen(truncated)
    bz = tmp_path / "a.clf.bz2"
    bz.write_bytes(bz2.compress(CARMEN.encode())[:-20])  # cut compressed stream
    with pytest.raises(LogFormatError, match="truncated or corrupt"):
        read_carmen(bz)
    rel = tmp_path / "r.relations"
    rel.write_text("1 2 0.5 0 0 0 0 0.1\n1 2 0.5\n")
    with pytest.raises(LogFormatError, match=r"r\.relations:2"):
        read_relations(rel)


def test_carmen_to_mcap_round_trip(tmp_path):
    p = tmp_path / "a.clf"
    p.write_text(CARMEN)
    out = tmp_path / "a.mcap"
    info = carmen_to_mcap(p, out)
    assert info["odometry"] == "odom"
    (rec,) = list(read_log(out))
    assert rec.scan.stamp == pytest.approx(100.5, abs=1e-6)
    np.testing.assert_allclose(rec.odom_pose, [0.5, 0, 0], atol=1e-9)
    assert not np.isfinite(rec.scan.ranges[2]) or rec.scan.ranges[2] > rec.scan.range_max


def _arc_drive(speeds: np.ndarray, yaw_rate: float = 0.3, dt: float = 0.1):
    """Odometry of a drive on an arc, integrated with the signed speeds (truth) and with
    their magnitudes (a driver that ignores reversing)."""
    def integrate(v):
        p = np.zeros((len(v), 3))
        for i in range(1, len(v)):
            th = p[i - 1, 2]
            p[i] = p[i - 1] + [v[i] * dt * np.cos(th), v[i] * dt * np.sin(th), yaw_rate * dt]
        return p
    return integrate(speeds), integrate(np.abs(speeds))


def test_reversing_odometry_is_re_signed_back_onto_the_true_path():
    v = np.r_[np.full(20, 0.5), np.zeros(3), np.full(15, -0.4), np.full(10, 0.3)]
    truth, buggy = _arc_drive(v)
    fixed, n = resign_reversing(buggy, v)
    assert n == 15
    np.testing.assert_allclose(fixed, truth, atol=1e-12)
    same, n0 = resign_reversing(truth, v)  # a healthy track is left alone
    assert n0 == 0 and np.array_equal(same, truth)
    assert resign_reversing(buggy, np.zeros(len(v)))[1] == 0  # no velocities: no repair
    # a twist filled in the odometry frame: forward along +x, backing up along -x, then
    # forward along -x (heading π) — vx < 0 in the last two, a mix the |v| defect never gives
    heading = np.r_[np.zeros(41), np.full(20, np.pi)]
    v_world = np.r_[0.0, np.full(20, 0.5), np.full(40, -0.5)]
    track = np.column_stack([np.cumsum(v_world * 0.1), np.zeros(61), heading])
    assert resign_reversing(track, v_world)[1] == 0


def test_carmen_velocities_reach_the_repair(tmp_path):
    v = np.r_[np.full(10, 0.5), np.full(10, -0.5)]
    _, buggy = _arc_drive(v, yaw_rate=0.0)
    lines = [f"ODOM {x:.6f} {y:.6f} {th:.6f} {s} 0 0 {100 + 0.1 * i:.3f} host 0"
             for i, ((x, y, th), s) in enumerate(zip(buggy, v, strict=True))]
    lines.append("FLASER 3 1.0 1.0 1.0 0 0 0 0 0 0 101.85 host 0")
    p = tmp_path / "rev.clf"
    p.write_text("\n".join(lines) + "\n")
    out = tmp_path / "rev.mcap"
    carmen_to_mcap(p, out)
    stats = ReadStats()
    (rec,) = list(read_log(out, stats=stats))  # 0.45 m out, then 0.475 m back by 1.85 s
    np.testing.assert_allclose(rec.odom_pose, [-0.025, 0, 0], atol=1e-6)
    assert stats.repaired["odometry steps moving forward while reversing"] == 10
    raw = index_log(out, repair_reversing=False)
    assert raw.odom_poses[-1, 0] == pytest.approx(0.95)


@pytest.mark.realdata
def test_fr079_reversing_repair_against_the_relations(shared_data, tmp_path):
    """FR079's odometry advances while the robot backs up: with the repair, no relation
    shorter than 3 s is off by more than 0.3 m under odometry alone (30 are without)."""
    from slam_hilbert.geometry import between, interpolate_poses

    out = tmp_path / "fr.mcap"
    carmen_to_mcap(shared_data / "fr079" / "fr079.clf.bz2", out)
    rel = read_relations(shared_data / "fr079" / "fr079.relations")
    rel = rel[rel[:, 1] - rel[:, 0] < 3.0]
    bad = []
    for repair in (False, True):
        idx = index_log(out, repair_reversing=repair)
        est = between(interpolate_poses(rel[:, 0], idx.odom_times, idx.odom_poses),
                      interpolate_poses(rel[:, 1], idx.odom_times, idx.odom_poses))
        e = between(rel[:, 2:5], est)
        bad.append(int((np.hypot(e[:, 0], e[:, 1]) > 0.3).sum()))
    assert bad[0] >= 20 and bad[1] == 0


@pytest.mark.realdata
@pytest.mark.parametrize("name", ["intel/intel.clf.bz2", "fr079/fr079.clf.bz2"])
def test_real_logs_survive_conversion(shared_data, tmp_path, name):
    src = shared_data / name
    lg = read_carmen(src)
    out = tmp_path / "x.mcap"
    carmen_to_mcap(src, out, "odom")
    recs = list(read_log(out, reorder_window=4096))
    by_stamp = sorted(lg.scans, key=lambda s: s.stamp)
    inside = [s for s in by_stamp if lg.odom_times.min() <= s.stamp <= lg.odom_times.max()]
    assert len(recs) == len(inside) > 1000
    for s, r in zip(inside[::97], recs[::97], strict=True):
        assert r.scan.stamp == pytest.approx(s.stamp, abs=1e-6)
        np.testing.assert_array_equal(r.scan.ranges, s.ranges.astype(np.float32))


def test_foxglove_map_mcap_validates(tmp_path):
    from slam_hilbert.cli import main

    assert main(["demo", "--out", str(tmp_path / "d")]) == 0
    schemas = json.loads((Path(__file__).parent / "data" / "foxglove_schemas.json").read_text())
    seen = set()
    with open(tmp_path / "d" / "map.mcap", "rb") as fh:
        for schema, _channel, msg in make_reader(fh).iter_messages():
            body = json.loads(msg.data)
            jsonschema.validate(body, schemas[schema.name])
            seen.add(schema.name)
            if schema.name == "foxglove.Grid":
                cells = np.frombuffer(base64.b64decode(body["data"]), "<f4")
                assert len(cells) % body["column_count"] == 0
                assert ((cells >= 0) & (cells <= 1)).all()
    assert seen == set(schemas)
