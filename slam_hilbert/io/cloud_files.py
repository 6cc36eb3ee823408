"""Plain point-cloud files: ``x y z`` text (as OctoMap's ``scan.dat``; ``.gz`` / ``.bz2``
read too) and PLY (ascii, binary little or big endian; vertex x/y/z of any numeric
type). A file holds one cloud taken from a sensor pose the caller gives."""

from __future__ import annotations

import bz2
import gzip
import re
from pathlib import Path

import numpy as np

from ..errors import LogFormatError

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}


def read_point_file(path: str | Path) -> np.ndarray:
    """Points ``(N, 3)`` of a ``.ply`` or ``x y z`` text file; rows with a non-finite
    coordinate are dropped. Text lines starting with ``#`` and blank lines are skipped."""
    path = Path(path)
    if path.suffix.lower() == ".ply":
        pts = read_ply(path)
    else:
        pts = _read_xyz(path)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if not len(pts):
        raise LogFormatError(f"{path}: no finite points")
    return pts


def _read_xyz(path: Path) -> np.ndarray:
    opener = {".bz2": bz2.open, ".gz": gzip.open}.get(path.suffix.lower(), open)
    try:
        with opener(path, "rt") as fh:
            rows = [line.split()[:3] for line in fh
                    if line.strip() and not line.lstrip().startswith("#")]
    except (OSError, EOFError, UnicodeDecodeError) as exc:
        raise LogFormatError(f"{path}: unreadable ({exc})") from exc
    try:
        return np.asarray(rows, dtype=np.float64).reshape(-1, 3)
    except ValueError as exc:
        raise LogFormatError(f"{path}: expected lines of 'x y z' numbers ({exc})") from exc


def read_ply(path: str | Path) -> np.ndarray:
    """The x/y/z of a PLY file's vertex element (other properties and elements skipped;
    list properties of the vertex element are not supported)."""
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise LogFormatError(f"{path}: not a PLY file")
    body = data[data.index(b"\n", end) + 1 :]
    header = data[:end].decode(errors="replace").splitlines()
    fmt, elements = None, []
    for line in header:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property" and elements:
            if tok[1] == "list":
                if elements[-1][0] == "vertex":
                    raise LogFormatError(f"{path}: list properties of vertices unsupported")
                elements[-1][2].append(("list", tok[2], tok[3], tok[4]))
            else:
                elements[-1][2].append((tok[2], tok[1]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise LogFormatError(f"{path}: unknown PLY format {fmt!r}")
    if not elements or elements[0][0] != "vertex":
        raise LogFormatError(f"{path}: the first PLY element must be vertex")
    _, n, props = elements[0]
    names = [p[0] for p in props]
    if not {"x", "y", "z"} <= set(names):
        raise LogFormatError(f"{path}: vertices have no x/y/z ({', '.join(names)})")
    try:
        if fmt == "ascii":
            text = body.decode(errors="replace").split("\n")[:n]
            vals = np.asarray([re.split(r"\s+", t.strip())[: len(names)] for t in text],
                              dtype=np.float64)
            return vals[:, [names.index(a) for a in "xyz"]]
        order = "<" if fmt == "binary_little_endian" else ">"
        dt = np.dtype([(p[0], order + _PLY_TYPES[p[1]]) for p in props])
        rec = np.frombuffer(body, dtype=dt, count=n)
    except (ValueError, KeyError) as exc:
        raise LogFormatError(f"{path}: vertex data does not match the header ({exc})") from exc
    return np.column_stack([rec[a].astype(np.float64) for a in "xyz"])


def write_ply(path: str | Path, points: np.ndarray, binary: bool = True) -> None:
    """A PLY file of float32 vertices x y z (binary little endian, or ascii)."""
    pts = np.asarray(points, dtype="<f4").reshape(-1, 3)
    head = (f"ply\nformat {'binary_little_endian' if binary else 'ascii'} 1.0\n"
            f"element vertex {len(pts)}\nproperty float x\nproperty float y\n"
            "property float z\nend_header\n").encode()
    body = pts.tobytes() if binary else "".join(
        f"{x:.6g} {y:.6g} {z:.6g}\n" for x, y, z in pts).encode()
    Path(path).write_bytes(head + body)
