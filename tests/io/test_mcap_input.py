"""MCAP input: round trips, stamp order, interpolation, mounting, skips by reason, damage."""

from __future__ import annotations

import numpy as np
import pytest
from worlds import write_small_log

from slam_hilbert.errors import LogFormatError, TopicError
from slam_hilbert.io import LogWriter, ReadStats, index_log, read_log
from slam_hilbert.io.ros2_msgs import (
    LASER_SCAN,
    encode_laser_scan,
)


def test_round_trip_sorted_interpolated_and_mounted(tmp_path):
    p = tmp_path / "a.mcap"
    stamps = [1.0, 3.0, 2.0, 2.5, 4.123456]  # out of order in the file
    write_small_log(p, stamps)
    recs = list(read_log(p))
    assert [r.scan.stamp for r in recs] == pytest.approx(sorted(stamps), abs=1e-9)
    np.testing.assert_allclose(recs[-1].odom_pose, [4.123456, 0, 0], atol=1e-9)
    np.testing.assert_allclose(recs[0].mount, [0.2, 0, 0])
    np.testing.assert_array_equal(recs[0].scan.ranges,
                                  np.linspace(1, 2, 10).astype(np.float32))


def test_odometry_time_offset_shifts_the_lookup_not_the_scan(tmp_path):
    p = tmp_path / "lag.mcap"
    write_small_log(p, [2.0, 3.0, 9.95])  # odometry x = t
    recs = list(read_log(p, odom_time_offset=-0.12))
    assert [r.scan.stamp for r in recs] == pytest.approx([2.0, 3.0, 9.95])
    np.testing.assert_allclose([r.odom_pose[0] for r in recs], [1.88, 2.88, 9.83], atol=1e-9)
    stats = ReadStats()  # looking up past the odometry's end is a counted skip
    assert len(list(read_log(p, odom_time_offset=0.1, stats=stats))) == 2
    assert stats.skipped["outside_odometry_time_span"] == 1


def test_skips_are_counted_by_reason(tmp_path):
    p = tmp_path / "c.mcap"

    def bad(w):
        w.write_scan(5.0, np.full(10, np.nan), -0.5, 0.1, 0.1, 10.0)  # no valid range
        w.write_scan(5.5, np.zeros(0), -0.5, 0.1, 0.1, 10.0)  # zero beams
        w.write_scan(20.0, np.ones(10), -0.5, 0.1, 0.1, 10.0)  # after the odometry ends
        w.write_raw("/scan", LASER_SCAN, 6.0, encode_laser_scan(6.0, "l", -0.5, 0.1, 0.1, 10.0,
                                                           np.ones(10))[:-30])  # truncated

    write_small_log(p, [1.0, 2.0], extra=bad)
    st = ReadStats()
    recs = list(read_log(p, stats=st))
    assert len(recs) == 2 and st.scans == 2
    assert st.skipped["no_valid_range"] == 1
    assert st.skipped["empty_scan"] == 1
    assert st.skipped["outside_odometry_time_span"] == 1
    assert st.skipped["undecodable_scan"] == 1


def test_mismatched_angle_count_is_skipped(tmp_path):
    from slam_hilbert.io import ros2_msgs

    data = bytearray(encode_laser_scan(2.0, "l", -0.5, 0.1, 0.1, 10.0, np.ones(10)))
    # angle_max sits after the header (stamp 8 bytes + string 4 + 2 bytes, aligned)
    off = 4 + 8 + 4 + 2 + 2 + 4
    data[off : off + 4] = np.float32(3.0).tobytes()
    msg = ros2_msgs.decode_laser_scan(bytes(data))
    assert msg.angle_max == 3.0
    p = tmp_path / "m.mcap"
    write_small_log(p, [1.0], extra=lambda w: w.write_raw("/scan", LASER_SCAN, 2.0, bytes(data)))
    st = ReadStats()
    assert len(list(read_log(p, stats=st))) == 1
    assert st.skipped["beam_count_does_not_match_angles"] == 1


def test_truncated_corrupt_empty_and_scanless_files(tmp_path):
    p = tmp_path / "full.mcap"
    write_small_log(p, np.arange(1.0, 9.0, 0.1), chunk_size=2048)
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
    write_small_log(p, [1.0], extra=lambda w: w.write_scan(1.0, np.ones(10), -0.5, 0.1, 0.1, 10,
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


def test_the_reorder_buffer_is_bounded_by_bytes_as_well_as_by_messages():
    """A message two places early comes out in order through a buffer of three messages;
    with each message 1 MB and a 1.5 MB budget only one is held, so it comes out late
    (for the reader to count and skip) however many messages the window allows."""
    from types import SimpleNamespace

    from slam_hilbert.io.mcap_records import in_stamp_order

    msgs = [SimpleNamespace(stamp=t) for t in (1.0, 2.0, 0.0, 3.0, 4.0)]
    assert [m.stamp for m in in_stamp_order(msgs, 3)] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert [m.stamp for m in in_stamp_order(msgs, 256, 3.5e6, lambda m: 1e6)] == [
        0.0, 1.0, 2.0, 3.0, 4.0]
    assert [m.stamp for m in in_stamp_order(msgs, 256, 1.5e6, lambda m: 1e6)] == [
        1.0, 0.0, 2.0, 3.0, 4.0]


def _records(recs):
    return [(r.scan.stamp, r.scan.ranges.tolist(), r.odom_pose.tolist()) for r in recs]


def test_a_scan_cache_gives_the_second_read_the_same_records_without_the_file(tmp_path):
    from slam_hilbert.io.mcap_reader import ScanCache

    p = tmp_path / "a.mcap"
    write_small_log(p, [1.0, 3.0, 2.0, 2.5, 4.0])  # out of order in the file
    idx = index_log(p)
    direct = list(read_log(p, odom_time_offset=-0.1, index=idx))
    cache = ScanCache()
    first = list(read_log(p, cache=cache, index=idx))  # fills the cache
    p.unlink()  # the second read cannot touch the file: it must come from the cache
    second = list(read_log(p, odom_time_offset=-0.1, scans=cache.take(), index=idx))
    assert _records(second) == _records(direct)
    assert len(first) == 5
    assert cache.take() is None  # handed over once


def test_a_scan_cache_keeps_nothing_from_a_damaged_read_or_past_its_budget(tmp_path):
    from slam_hilbert.io.mcap_reader import ScanCache

    p = tmp_path / "c.mcap"

    def bad(w):
        w.write_raw("/scan", LASER_SCAN, 6.0, encode_laser_scan(6.0, "l", -0.5, 0.1, 0.1, 10.0,
                                                           np.ones(10))[:-30])  # truncated

    write_small_log(p, [1.0, 2.0], extra=bad)
    cache = ScanCache()
    list(read_log(p, cache=cache, stats=ReadStats(report_damage=False)))
    assert cache.take() is None  # the replay's read must count the undecodable scan itself
    st = ReadStats()
    assert len(list(read_log(p, scans=cache.take(), stats=st))) == 2
    assert st.skipped["undecodable_scan"] == 1
    small = ScanCache(max_bytes=50)  # two scans of ten float32 ranges: 80 bytes
    write_small_log(tmp_path / "b.mcap", [1.0, 2.0])
    list(read_log(tmp_path / "b.mcap", cache=small))
    assert small.take() is None
