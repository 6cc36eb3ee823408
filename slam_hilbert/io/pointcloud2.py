"""``sensor_msgs/msg/PointCloud2`` in CDR: any layout of x/y/z fields, both byte orders.

Decoding reads the three coordinate fields through a NumPy structured dtype built from the
message's own ``fields`` / ``point_step`` / ``row_step`` (so padding, extra fields such as
intensity or ring, float64 coordinates and big-endian data all work), for organised
(height > 1) and unorganised clouds alike. Points with a non-finite coordinate are dropped
and counted (``is_dense`` false clouds carry them for beams without a return).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import LogFormatError
from .ros2_msgs import _Reader, _Writer

#: PointField datatype codes → NumPy type letters (sensor_msgs/PointField constants)
DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_CODES = {v: k for k, v in DATATYPES.items()}


@dataclass
class CloudMsg:
    """A decoded cloud: finite points ``(N, 3)`` float64 in ``frame_id``, and how many of
    the message's points had a non-finite coordinate (dropped)."""

    stamp: float
    frame_id: str
    points: np.ndarray
    non_finite: int
    height: int
    width: int
    times: np.ndarray | None = None  # s of each point after the cloud's first, if given


# per-point time fields of common drivers, in the order tried, and seconds per unit:
# Ouster ``t`` (ns), Velodyne ``time`` (s), Hesai ``timestamp`` (s), Livox ``offset_time`` (ns)
POINT_TIME_FIELDS = {"t": 1e-9, "time": 1.0, "timestamp": 1.0, "offset_time": 1e-9}


def encode_point_cloud2(stamp: float, frame_id: str, points: np.ndarray,
                        extra: dict[str, np.ndarray] | None = None, dtype: str = "f4",
                        height: int = 1, big_endian: bool = False, padding: int = 0,
                        is_dense: bool | None = None) -> bytes:
    """A PointCloud2 of ``points`` ``(N, 3)`` as fields x, y, z of ``dtype`` (``"f4"`` or
    ``"f8"``), then ``extra`` fields (name → ``(N,)`` array, its own dtype), then
    ``padding`` bytes per point; ``height`` > 1 makes an organised cloud (N divisible by
    it). ``is_dense`` defaults to whether every point is finite."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(pts)
    if height < 1 or n % height:
        raise ValueError("points must fill height rows")
    order = ">" if big_endian else "<"
    names, formats, fields = [], [], []
    offset = 0
    for name, arr_dtype in [("x", dtype), ("y", dtype), ("z", dtype),
                            *((k, np.asarray(v).dtype.str[1:]) for k, v in (extra or {}).items())]:
        names.append(name)
        formats.append(order + arr_dtype)
        fields.append((name, offset, _CODES[arr_dtype], 1))
        offset += np.dtype(arr_dtype).itemsize
    step = offset + padding
    rec = np.zeros(n, dtype=np.dtype({"names": names, "formats": formats,
                                      "offsets": [f[1] for f in fields], "itemsize": step}))
    for i, axis in enumerate("xyz"):
        rec[axis] = pts[:, i]
    for k, v in (extra or {}).items():
        rec[k] = v
    w = _Writer()
    w.header(stamp, frame_id)
    w.pack("II", height, n // height)
    w.pack("I", len(fields))
    for name, off, code, count in fields:
        w.string(name)
        w.pack("I", off)
        w.pack("B", code, align=1)
        w.pack("I", count)
    dense = bool(np.isfinite(pts).all()) if is_dense is None else is_dense
    w.pack("B", int(big_endian), align=1)
    w.pack("II", step, step * (n // height))
    w.pack("I", n * step)
    w.buf += rec.tobytes()
    w.pack("B", int(dense), align=1)
    return w.bytes()


def decode_point_cloud2(data: bytes, what: str = "PointCloud2") -> CloudMsg:
    """The x/y/z points of a PointCloud2 (any field order, types, padding, byte order)."""
    r = _Reader(data, what)
    stamp, frame = r.header()
    height, width = r.unpack("II")
    (n_fields,) = r.unpack("I")
    if n_fields > 1000:
        raise LogFormatError(f"{what}: implausible field count {n_fields}")
    fields = {}
    for _ in range(n_fields):
        name = r.string()
        (offset,) = r.unpack("I")
        (code,) = r.unpack("B", align=1)
        (count,) = r.unpack("I")
        fields[name] = (offset, code, count)
    (big,) = r.unpack("B", align=1)
    point_step, row_step = r.unpack("II")
    (n_bytes,) = r.unpack("I")
    if r.pos + n_bytes > len(r.mv):
        raise LogFormatError(f"{what}: data runs past the message end")
    payload = r.mv[r.pos : r.pos + n_bytes]
    missing = [a for a in "xyz" if a not in fields]
    if missing:
        raise LogFormatError(f"{what}: no {'/'.join(missing)} field (fields: "
                             f"{', '.join(fields) or 'none'})")
    order = ">" if big else "<"
    formats = []
    for a in "xyz":
        offset, code, _count = fields[a]
        if code not in DATATYPES:
            raise LogFormatError(f"{what}: field {a} has unknown datatype {code}")
        if offset + np.dtype(DATATYPES[code]).itemsize > point_step:
            raise LogFormatError(f"{what}: field {a} lies outside point_step {point_step}")
        formats.append(order + DATATYPES[code])
    n_points = height * width
    needed = (height - 1) * row_step + width * point_step if n_points else 0
    if n_points and (point_step == 0 or row_step < width * point_step or needed > n_bytes):
        raise LogFormatError(f"{what}: {height}x{width} points of {point_step} bytes do not "
                             f"fit {n_bytes} data bytes (row_step {row_step})")
    names, offsets = list("xyz"), [fields[a][0] for a in "xyz"]
    time_field = next((f for f in POINT_TIME_FIELDS if f in fields
                       and fields[f][1] in DATATYPES
                       and fields[f][0] + np.dtype(DATATYPES[fields[f][1]]).itemsize
                       <= point_step), None)
    if time_field is not None:
        names.append("time_")
        formats.append(order + DATATYPES[fields[time_field][1]])
        offsets.append(fields[time_field][0])
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets,
                   "itemsize": point_step})
    if not n_points:
        return CloudMsg(stamp, frame, np.zeros((0, 3)), 0, int(height), int(width))
    if row_step == width * point_step:
        rec = np.frombuffer(payload, dtype=dt, count=n_points)
    else:  # rows padded: read row by row
        rec = np.concatenate([np.frombuffer(payload, dtype=dt, count=width,
                                            offset=i * row_step) for i in range(height)])
    pts = np.column_stack([rec[a].astype(np.float64) for a in "xyz"])
    ok = np.isfinite(pts).all(axis=1)
    times = None
    if time_field is not None:
        raw = rec["time_"].astype(np.float64) * POINT_TIME_FIELDS[time_field]
        ok &= np.isfinite(raw)
        if ok.any():
            times = raw[ok] - raw[ok].min()
    return CloudMsg(stamp, frame, pts[ok], int((~ok).sum()), int(height), int(width),
                    times)

