"""PointCloud2 codec against mcap_ros2's dynamic encoder and decoder: layouts, byte order,
padding, organised clouds, NaN points, damaged messages."""

from __future__ import annotations

import numpy as np
import pytest
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

from slam_hilbert.errors import LogFormatError
from slam_hilbert.io.pointcloud2 import decode_point_cloud2, encode_point_cloud2
from slam_hilbert.io.ros2_msgs import MSGDEFS, POINT_CLOUD2

DECODE = generate_dynamic(POINT_CLOUD2, MSGDEFS[POINT_CLOUD2])[POINT_CLOUD2]
ENCODE = serialize_dynamic(POINT_CLOUD2, MSGDEFS[POINT_CLOUD2])[POINT_CLOUD2]


def _points(n: int, seed: int = 0) -> np.ndarray:
    p = np.random.default_rng(seed).normal(0, 5, (n, 3))
    p[[2, 7]] = np.nan  # beams without a return
    p[5, 1] = np.inf
    return p


@pytest.mark.parametrize("kw", [
    {}, {"dtype": "f8"}, {"big_endian": True}, {"padding": 5, "height": 4},
    {"extra": {"intensity": np.arange(12, dtype=np.float32),
               "ring": np.arange(12, dtype=np.uint16)}, "height": 3},
], ids=["f4", "f8", "big_endian", "padded_organised", "extra_fields"])
def test_our_clouds_read_by_mcap_ros2_as_we_read_them(kw):
    pts = _points(12)
    data = encode_point_cloud2(7.25, "lidar", pts, **kw)
    ref = DECODE(data)
    order = ">" if ref.is_bigendian else "<"
    types = {7: "f4", 8: "f8"}
    fields = {f.name: f for f in ref.fields}
    raw = bytes(ref.data)
    xyz = np.array([[np.frombuffer(raw, order + types[fields[a].datatype], 1,
                                   i * ref.point_step + fields[a].offset)[0] for a in "xyz"]
                    for i in range(ref.width * ref.height)])
    ok = np.isfinite(xyz).all(axis=1)
    ours = decode_point_cloud2(data)
    assert ref.header.frame_id == ours.frame_id == "lidar"
    assert ref.height == ours.height and ref.width == ours.width
    assert ours.non_finite == 3 and not ref.is_dense
    np.testing.assert_array_equal(ours.points, xyz[ok])
    tol = 1e-6 * 20 if kw.get("dtype", "f4") == "f4" else 0
    np.testing.assert_allclose(ours.points, pts[np.isfinite(pts).all(axis=1)], atol=tol)


def test_odd_layouts_written_by_mcap_ros2_are_decoded():
    """Fields out of order (z first, intensity between), float64 x beside float32 y/z,
    big-endian data, rows padded beyond width × point_step, an organised cloud."""
    height, width, step, row_step = 2, 3, 24, 80
    pts = np.arange(18, dtype=float).reshape(6, 3) * 0.5 - 2
    pts[4] = np.nan
    buf = bytearray(height * row_step)
    for i, (x, y, z) in enumerate(pts):
        r, c = divmod(i, width)
        base = r * row_step + c * step
        buf[base : base + 4] = np.array(z, ">f4").tobytes()
        buf[base + 4 : base + 8] = np.array(i, ">f4").tobytes()  # intensity
        buf[base + 8 : base + 16] = np.array(x, ">f8").tobytes()
        buf[base + 16 : base + 20] = np.array(y, ">f4").tobytes()

    class Obj(dict):
        __getattr__ = dict.__getitem__

    msg = Obj(header=Obj(stamp=Obj(sec=3, nanosec=500), frame_id="os_sensor"), height=height,
              width=width, is_bigendian=True, point_step=step, row_step=row_step,
              fields=[Obj(name=n, offset=o, datatype=d, count=1) for n, o, d in
                      (("z", 0, 7), ("intensity", 4, 7), ("x", 8, 8), ("y", 16, 7))],
              data=bytes(buf), is_dense=False)
    ours = decode_point_cloud2(ENCODE(msg))
    assert ours.stamp == pytest.approx(3.0000005) and ours.frame_id == "os_sensor"
    assert ours.non_finite == 1
    np.testing.assert_array_equal(ours.points, pts[np.isfinite(pts).all(axis=1)])


def test_damaged_and_unusable_clouds_are_clear_errors():
    data = encode_point_cloud2(1.0, "lidar", np.ones((10, 3)))
    with pytest.raises(LogFormatError, match=r"truncated|past the message end"):
        decode_point_cloud2(data[:-30])
    no_z = encode_point_cloud2(1.0, "lidar", np.ones((4, 3)))
    ref = DECODE(no_z)
    ref.fields[2].name = "intensity"
    with pytest.raises(LogFormatError, match="no z field"):
        decode_point_cloud2(ENCODE(ref))
    empty = decode_point_cloud2(encode_point_cloud2(1.0, "lidar", np.zeros((0, 3))))
    assert empty.points.shape == (0, 3)
