"""ROS 2 message definitions and a fast CDR codec for the messages the project exchanges.

``sensor_msgs/msg/LaserScan``, ``nav_msgs/msg/Odometry``, ``tf2_msgs/msg/TFMessage`` (and
``sensor_msgs/msg/PointCloud2``, whose codec is ``io.pointcloud2``) in
little-endian CDR (XCDR1), the encoding ROS 2 bags use. Decoding a scan is a handful of
``struct``/``np.frombuffer`` calls, so reading stays far faster than a generic dynamic
decoder; the tests check every message against an independent decoder.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from ..errors import LogFormatError

_SEP = "=" * 80
_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_VEC3 = "float64 x\nfloat64 y\nfloat64 z\n"
_QUAT = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"


def _defs(main: str, deps: list[tuple[str, str]]) -> str:
    out = main
    for name, text in deps:
        out += f"{_SEP}\nMSG: {name}\n{text}"
    return out


LASER_SCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"

MSGDEFS = {
    LASER_SCAN: _defs(
        "std_msgs/Header header\nfloat32 angle_min\nfloat32 angle_max\nfloat32 angle_increment\n"
        "float32 time_increment\nfloat32 scan_time\nfloat32 range_min\nfloat32 range_max\n"
        "float32[] ranges\nfloat32[] intensities\n",
        [("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME)],
    ),
    ODOMETRY: _defs(
        "std_msgs/Header header\nstring child_frame_id\n"
        "geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n",
        [
            ("std_msgs/Header", _HEADER),
            ("builtin_interfaces/Time", _TIME),
            ("geometry_msgs/PoseWithCovariance", "Pose pose\nfloat64[36] covariance\n"),
            ("geometry_msgs/Pose", "Point position\nQuaternion orientation\n"),
            ("geometry_msgs/Point", _VEC3),
            ("geometry_msgs/Quaternion", _QUAT),
            ("geometry_msgs/TwistWithCovariance", "Twist twist\nfloat64[36] covariance\n"),
            ("geometry_msgs/Twist", "Vector3 linear\nVector3 angular\n"),
            ("geometry_msgs/Vector3", _VEC3),
        ],
    ),
    TF_MESSAGE: _defs(
        "geometry_msgs/TransformStamped[] transforms\n",
        [
            ("geometry_msgs/TransformStamped",
             "std_msgs/Header header\nstring child_frame_id\nTransform transform\n"),
            ("std_msgs/Header", _HEADER),
            ("builtin_interfaces/Time", _TIME),
            ("geometry_msgs/Transform", "Vector3 translation\nQuaternion rotation\n"),
            ("geometry_msgs/Vector3", _VEC3),
            ("geometry_msgs/Quaternion", _QUAT),
        ],
    ),
    POINT_CLOUD2: _defs(
        "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\n"
        "bool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n",
        [("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME),
         ("sensor_msgs/PointField",
          "uint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\n"
          "uint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\n"
          "string name\nuint32 offset\nuint8 datatype\nuint32 count\n")],
    ),
}

_ENCAP = b"\x00\x01\x00\x00"  # CDR, little endian


def stamp_to_sec_nsec(t: float) -> tuple[int, int]:
    """Seconds (float) to ROS (sec, nanosec), rounded to the nearest nanosecond."""
    ns = round(t * 1e9)
    return ns // 1_000_000_000, ns % 1_000_000_000


class _Writer:
    def __init__(self) -> None:
        self.buf = bytearray()

    def align(self, n: int) -> None:
        self.buf += b"\x00" * ((-len(self.buf)) % n)

    def pack(self, fmt: str, *vals, align: int = 4) -> None:
        self.align(align)
        self.buf += struct.pack("<" + fmt, *vals)

    def string(self, s: str) -> None:
        b = s.encode() + b"\x00"
        self.pack("I", len(b))
        self.buf += b

    def header(self, stamp: float, frame_id: str) -> None:
        self.pack("iI", *stamp_to_sec_nsec(stamp))
        self.string(frame_id)

    def bytes(self) -> bytes:
        return _ENCAP + bytes(self.buf)


class _Reader:
    def __init__(self, data: bytes, what: str) -> None:
        if len(data) < 4 or data[1] != 1:
            raise LogFormatError(f"{what}: not little-endian CDR")
        self.mv = memoryview(data)[4:]
        self.pos = 0
        self.what = what

    def align(self, n: int) -> None:
        self.pos += (-self.pos) % n

    def unpack(self, fmt: str, align: int = 4):
        self.align(align)
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.mv):
            raise LogFormatError(f"{self.what}: message is truncated")
        vals = struct.unpack_from("<" + fmt, self.mv, self.pos)
        self.pos += size
        return vals

    def string(self) -> str:
        (n,) = self.unpack("I")
        if self.pos + n > len(self.mv):
            raise LogFormatError(f"{self.what}: string runs past the message end")
        s = bytes(self.mv[self.pos : self.pos + max(n - 1, 0)]).decode(errors="replace")
        self.pos += n
        return s

    def floats32(self) -> np.ndarray:
        (n,) = self.unpack("I")
        if self.pos + 4 * n > len(self.mv):
            raise LogFormatError(f"{self.what}: float array runs past the message end")
        arr = np.frombuffer(self.mv, dtype="<f4", count=n, offset=self.pos)
        self.pos += 4 * n
        return arr

    def header(self) -> tuple[float, str]:
        sec, nsec = self.unpack("iI")
        return sec + nsec * 1e-9, self.string()


@dataclass
class ScanMsg:
    """A decoded LaserScan (ranges float32 as stored)."""

    stamp: float
    frame_id: str
    angle_min: float
    angle_max: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray
    intensities: np.ndarray


def encode_laser_scan(stamp: float, frame_id: str, angle_min: float, angle_increment: float,
                      range_min: float, range_max: float, ranges: np.ndarray,
                      intensities: np.ndarray | None = None, scan_time: float = 0.0,
                      angle_max: float | None = None, time_increment: float = 0.0) -> bytes:
    """A LaserScan; ``angle_max`` defaults to the last beam's angle."""
    w = _Writer()
    w.header(stamp, frame_id)
    n = len(ranges)
    if angle_max is None:
        angle_max = angle_min + angle_increment * max(n - 1, 0)
    w.pack("7f", angle_min, angle_max, angle_increment, time_increment, scan_time, range_min,
           range_max)
    r = np.asarray(ranges, dtype="<f4")
    w.pack("I", n)
    w.buf += r.tobytes()
    inten = np.zeros(0, "<f4") if intensities is None else np.asarray(intensities, "<f4")
    w.pack("I", len(inten))
    w.buf += inten.tobytes()
    return w.bytes()


def decode_laser_scan(data: bytes, what: str = "LaserScan") -> ScanMsg:
    r = _Reader(data, what)
    stamp, frame = r.header()
    amin, amax, ainc, _tinc, _st, rmin, rmax = r.unpack("7f")
    ranges = r.floats32()
    inten = r.floats32()
    return ScanMsg(stamp, frame, amin, amax, ainc, rmin, rmax, ranges, inten)


def encode_odometry(stamp: float, frame_id: str, child_frame_id: str, pose: np.ndarray,
                    velocity: tuple[float, float] = (0.0, 0.0)) -> bytes:
    """Odometry: ``pose`` planar (x, y, θ) or 3D (x, y, z, qx, qy, qz, qw); ``velocity``
    (forward m/s, yaw rate rad/s)."""
    w = _Writer()
    w.header(stamp, frame_id)
    w.string(child_frame_id)
    if len(pose) == 3:
        half = 0.5 * float(pose[2])
        pose = (pose[0], pose[1], 0.0, 0.0, 0.0, np.sin(half), np.cos(half))
    w.pack("7d", *(float(v) for v in pose), align=8)
    w.pack("36d", *([0.0] * 36), align=8)
    w.pack("6d", float(velocity[0]), 0.0, 0.0, 0.0, 0.0, float(velocity[1]), align=8)
    w.pack("36d", *([0.0] * 36), align=8)
    return w.bytes()


_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")
_POSE7 = struct.Struct("<7d")
_F64 = struct.Struct("<d")
_TWIST_OFFSET = 8 * (7 + 36)  # Pose (7 doubles), then its 6x6 covariance


def decode_odometry(data: bytes, what: str = "Odometry"
                    ) -> tuple[float, str, str, np.ndarray, float]:
    """(stamp, frame_id, child_frame_id, pose (x, y, yaw), forward velocity m/s);
    offsets computed directly."""
    stamp, frame, child, pose7, vx = decode_odometry3d(data, what)
    x, y, _z, qx, qy, qz, qw = pose7
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return stamp, frame, child, np.array([x, y, yaw]), vx


def decode_odometry3d(data: bytes, what: str = "Odometry"
                      ) -> tuple[float, str, str, tuple[float, ...], float]:
    """(stamp, frame_id, child_frame_id, pose (x, y, z, qx, qy, qz, qw), forward velocity
    m/s)."""
    try:
        if data[1] != 1:
            raise LogFormatError(f"{what}: not little-endian CDR")
        sec, nsec = _STAMP.unpack_from(data, 4)
        (n1,) = _U32.unpack_from(data, 12)
        frame = data[16 : 16 + max(n1 - 1, 0)].decode(errors="replace")
        off = 16 + n1
        off += (-(off - 4)) % 4
        (n2,) = _U32.unpack_from(data, off)
        child = data[off + 4 : off + 3 + n2].decode(errors="replace")
        off += 4 + n2
        off += (-(off - 4)) % 8
        x, y, z, qx, qy, qz, qw = _POSE7.unpack_from(data, off)
        (vx,) = _F64.unpack_from(data, off + _TWIST_OFFSET)  # after pose and its covariance
    except (struct.error, IndexError) as exc:
        raise LogFormatError(f"{what}: message is truncated") from exc
    return sec + nsec * 1e-9, frame, child, (x, y, z, qx, qy, qz, qw), vx


def encode_tf(transforms: list[tuple[float, str, str, np.ndarray]]) -> bytes:
    """TFMessage of planar transforms (stamp, parent, child, (x, y, θ))."""
    out = []
    for stamp, parent, child, pose in transforms:
        half = 0.5 * float(pose[2])
        out.append((stamp, parent, child, np.array([pose[0], pose[1], 0.0]),
                    np.array([0.0, 0.0, np.sin(half), np.cos(half)])))
    return encode_tf3d(out)


def encode_tf3d(transforms: list[tuple[float, str, str, np.ndarray, np.ndarray]]) -> bytes:
    """TFMessage of transforms (stamp, parent, child, translation (3,), quaternion
    (x, y, z, w))."""
    w = _Writer()
    w.pack("I", len(transforms))
    for stamp, parent, child, trans, quat in transforms:
        w.header(stamp, parent)
        w.string(child)
        w.pack("7d", *(float(v) for v in trans), *(float(v) for v in quat), align=8)
    return w.bytes()


def decode_tf3d(data: bytes, what: str = "TFMessage"
                ) -> list[tuple[float, str, str, np.ndarray, np.ndarray]]:
    """(stamp, parent, child, translation (3,), quaternion (x, y, z, w)) per transform."""
    r = _Reader(data, what)
    (n,) = r.unpack("I")
    out = []
    for _ in range(n):
        stamp, parent = r.header()
        child = r.string()
        vals = r.unpack("7d", align=8)
        out.append((stamp, parent, child, np.array(vals[:3]), np.array(vals[3:])))
    return out


def decode_tf(data: bytes, what: str = "TFMessage") -> list[tuple[float, str, str, np.ndarray]]:
    """Transforms as planar poses (stamp, parent, child, (x, y, yaw)); roll, pitch and z
    dropped."""
    out = []
    for stamp, parent, child, (x, y, _z), (qx, qy, qz, qw) in decode_tf3d(data, what):
        yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        out.append((stamp, parent, child, np.array([x, y, yaw])))
    return out
