"""CARMEN logs: parsing, line-numbered errors, conversion to MCAP, the public logs."""

from __future__ import annotations

import bz2

import numpy as np
import pytest

from slam_hilbert.errors import LogFormatError
from slam_hilbert.io import read_log
from slam_hilbert.io.carmen import read_carmen, read_relations
from slam_hilbert.io.convert import carmen_to_mcap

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
