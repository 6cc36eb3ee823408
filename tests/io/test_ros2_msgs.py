"""ROS 2 message codec: against mcap_ros2's decoder and an independent CDR reader."""

from __future__ import annotations

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2._dynamic import generate_dynamic
from worlds import write_small_log

from slam_hilbert.io import read_log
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


def test_an_independent_cdr_decoder_reads_the_same_scans(tmp_path):
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    p = tmp_path / "b.mcap"
    write_small_log(p, [1.0, 2.0])
    with open(p, "rb") as fh:
        got = [store.deserialize_cdr(m.data, s.name) for s, c, m in
               make_reader(fh).iter_messages(topics=["/scan"])]
    ours = list(read_log(p))
    assert len(got) == len(ours) == 2
    for g, o in zip(got, ours, strict=True):
        np.testing.assert_array_equal(g.ranges, o.scan.ranges.astype(np.float32))
        assert g.header.stamp.sec + g.header.stamp.nanosec * 1e-9 == pytest.approx(o.scan.stamp)
