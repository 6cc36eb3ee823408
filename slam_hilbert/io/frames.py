"""Single lidar frames as files: KITTI ``.bin`` (float32 x y z intensity), PCD (ascii,
binary, binary_compressed) and PLY, with each point's time when the file has one.

A frame's per-point time is read from the field drivers use for it — Ouster ``t``
(uint32 ns), Velodyne ``time`` (float32 s), Hesai ``timestamp`` (float64 s, absolute),
Livox ``offset_time`` (uint32 ns) — and returned in seconds relative to the frame's
earliest point (``point_times``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._jit import jit
from ..errors import LogFormatError
from .cloud_files import read_ply
from .pointcloud2 import POINT_TIME_FIELDS

FRAME_SUFFIXES = (".bin", ".pcd", ".ply")
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4",
              ("U", 8): "u8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8"}


@dataclass
class Frame:
    """Finite points ``(N, 3)`` of one frame and their times (s from the frame's first
    point, ``(N,)``) when the file carries them; ``absolute_start`` is the first point's
    own stamp when the field is absolute (Hesai's)."""

    points: np.ndarray
    point_times: np.ndarray | None = None
    absolute_start: float | None = None


def read_frame(path: str | Path) -> Frame:
    """One frame file, by its suffix."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".bin":
        return _finite(_read_kitti_bin(p), None)
    if suffix == ".pcd":
        return read_pcd(p)
    if suffix == ".ply":
        return _finite(read_ply(p), None)
    raise LogFormatError(f"{p}: not a frame file ({', '.join(FRAME_SUFFIXES)})")


def _read_kitti_bin(p: Path) -> np.ndarray:
    raw = p.read_bytes()
    if len(raw) % 16:
        raise LogFormatError(f"{p}: {len(raw)} bytes is not a whole number of KITTI points "
                             "(4 float32: x y z intensity)")
    return np.frombuffer(raw, "<f4").reshape(-1, 4)[:, :3].astype(np.float64)


def _finite(points: np.ndarray, times: np.ndarray | None,
            absolute: bool = False) -> Frame:
    keep = np.isfinite(points).all(axis=1)
    if times is not None:
        keep &= np.isfinite(times)
    points = points[keep]
    if times is None or not keep.any():
        return Frame(points)
    times = times[keep]
    start = float(times.min())
    return Frame(points, times - start, start if absolute else None)


def read_pcd(path: str | Path) -> Frame:
    """A PCD file's x y z (and point time, see the module text); ascii, binary and
    binary_compressed data."""
    p = Path(path)
    raw = p.read_bytes()
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise LogFormatError(f"{p}: PCD header without a DATA line")
        line = raw[pos:end].decode(errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    try:
        fields = header["FIELDS"]
        sizes = [int(v) for v in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(fields))]
        n = int(header.get("POINTS", [0])[0]) or (int(header["WIDTH"][0])
                                                  * int(header.get("HEIGHT", ["1"])[0]))
        dtypes = [_PCD_TYPES[(t.upper(), s)] for t, s in zip(types, sizes, strict=True)]
    except (KeyError, ValueError, IndexError) as exc:
        raise LogFormatError(f"{p}: malformed PCD header ({exc})") from exc
    if not {"x", "y", "z"} <= set(fields):
        raise LogFormatError(f"{p}: PCD fields {fields} lack x, y, z")
    kind = header["DATA"][0].lower() if header["DATA"] else ""
    columns = _pcd_columns(p, raw[pos:], kind, fields, dtypes, counts, n)
    xyz = np.column_stack([columns[f].astype(np.float64) for f in ("x", "y", "z")])
    name = next((f for f in POINT_TIME_FIELDS if f in columns), None)
    if name is None:
        return _finite(xyz, None)
    times = columns[name].astype(np.float64) * POINT_TIME_FIELDS[name]
    return _finite(xyz, times, absolute=name == "timestamp")


def _pcd_columns(p: Path, body: bytes, kind: str, fields: list[str], dtypes: list[str],
                 counts: list[int], n: int) -> dict[str, np.ndarray]:
    """Each field's first component ``(n,)``."""
    if kind == "ascii":
        try:
            table = np.loadtxt(body.decode().splitlines(), ndmin=2)
        except ValueError as exc:
            raise LogFormatError(f"{p}: PCD ascii data is not numbers ({exc})") from exc
        if table.shape != (n, sum(counts)) and not (n == 0 and table.size == 0):
            raise LogFormatError(f"{p}: {table.shape[0]} rows of {table.shape[1]} values, the "
                                 f"header says {n} of {sum(counts)}")
        starts = np.cumsum([0, *counts[:-1]])
        return {f: table[:, s] for f, s in zip(fields, starts, strict=True)}
    dt = np.dtype([(f"{f}_{i}" if c > 1 else f, "<" + d, (c,) if c > 1 else ())
                   for i, (f, d, c) in enumerate(zip(fields, dtypes, counts, strict=True))])
    if kind == "binary":
        if len(body) < n * dt.itemsize:
            raise LogFormatError(f"{p}: PCD binary data holds {len(body)} bytes, the header "
                                 f"says {n} points of {dt.itemsize}")
        rec = np.frombuffer(body[: n * dt.itemsize], dt)
        return {f: rec[name] if dt[name].shape == () else rec[name][:, 0]
                for f, name in zip(fields, dt.names, strict=True)}
    if kind == "binary_compressed":
        if len(body) < 8:
            raise LogFormatError(f"{p}: PCD compressed data is cut short")
        size, full = np.frombuffer(body[:8], "<u4")
        data = lzf_decompress(np.frombuffer(body[8 : 8 + int(size)], np.uint8), int(full))
        if data is None or len(data) != n * dt.itemsize:
            raise LogFormatError(f"{p}: PCD compressed data does not decompress to {n} points")
        out, off = {}, 0
        for f, d, c in zip(fields, dtypes, counts, strict=True):  # stored field by field
            width = np.dtype(d).itemsize * c
            col = np.frombuffer(data[off : off + n * width].tobytes(), "<" + d).reshape(n, c)
            out[f] = col[:, 0]
            off += n * width
        return out
    raise LogFormatError(f"{p}: PCD data {kind!r} (ascii, binary and binary_compressed read)")


@jit
def _lzf(src: np.ndarray, out: np.ndarray) -> int:
    """LZF decompression of ``src`` into ``out``; the bytes written, or -1 if damaged."""
    i = 0
    o = 0
    n = src.shape[0]
    m = out.shape[0]
    while i < n:
        ctrl = np.int64(src[i])
        i += 1
        if ctrl < 32:  # a literal run of ctrl + 1 bytes
            run = ctrl + 1
            if i + run > n or o + run > m:
                return -1
            for k in range(run):
                out[o + k] = src[i + k]
            i += run
            o += run
        else:  # a back reference
            length = ctrl >> 5
            if length == 7:
                if i >= n:
                    return -1
                length += np.int64(src[i])
                i += 1
            if i >= n:
                return -1
            ref = o - ((ctrl & 0x1F) << 8) - np.int64(src[i]) - 1
            i += 1
            length += 2
            if ref < 0 or o + length > m:
                return -1
            for k in range(length):
                out[o + k] = out[ref + k]
            o += length
    return o


def lzf_decompress(src: np.ndarray, size: int) -> np.ndarray | None:
    """The ``size`` bytes LZF-compressed in ``src`` (PCD's binary_compressed), or None."""
    out = np.empty(size, np.uint8)
    n = _lzf(np.ascontiguousarray(src, np.uint8), out)
    return out if n == size else None
