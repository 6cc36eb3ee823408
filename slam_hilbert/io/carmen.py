"""CARMEN logs (``.clf``, ``.log``, ``.gfs.log``, optionally ``.gz`` / ``.bz2``) and relations.

Understood lines: ``FLASER``, ``RLASER``, ``ROBOTLASER1``, ``ODOM``, ``PARAM`` and ``#``
comments; other message types are counted and skipped. FLASER/RLASER beams span 180°
starting at −90° in n equal steps; readings at or above the laser's maximum range
(``PARAM robot_front_laser_max``, else 80 m) are no-returns.
"""

from __future__ import annotations

import bz2
import gzip
import io
import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import LogFormatError
from ..geometry.se2 import between, compose
from .files import read_magic

log = logging.getLogger(__name__)

DEFAULT_MAX_RANGE = 80.0


@dataclass
class CarmenScan:
    """One laser message: ranges plus the logger's laser and robot (odometry) poses."""

    stamp: float
    ranges: np.ndarray
    angle_min: float
    angle_increment: float
    max_range: float
    laser_pose: np.ndarray
    robot_pose: np.ndarray
    line: int
    kind: str = "FLASER"


@dataclass
class CarmenLog:
    """A parsed CARMEN log: scans in file order, the odometry track, parameters."""

    path: str
    scans: list[CarmenScan] = field(default_factory=list)
    odom_times: np.ndarray = field(default_factory=lambda: np.empty(0))
    odom_poses: np.ndarray = field(default_factory=lambda: np.empty((0, 3)))
    odom_velocities: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))  # tv, rv
    params: dict[str, str] = field(default_factory=dict)
    param_lines: dict[str, int] = field(default_factory=dict)
    skipped: Counter = field(default_factory=Counter)

    def param_float(self, name: str, default: float) -> float:
        """A numeric PARAM (``default`` when absent); a non-number names its line."""
        if name not in self.params:
            return default
        try:
            return float(self.params[name])
        except ValueError:
            raise LogFormatError(f"{self.path}:{self.param_lines[name]}: PARAM {name} = "
                                 f"{self.params[name]!r} is not a number") from None

    @property
    def laser_offset(self) -> np.ndarray:
        """base_link → laser mounting pose (x forward offset from the PARAM, if any)."""
        return np.array([self.param_float("robot_frontlaser_offset", 0.0), 0.0, 0.0])

    def corrected_poses_differ(self, tol: float = 0.01) -> bool:
        """True if the scans' laser poses are not odometry ⊕ mount (a corrected log)."""
        if not self.scans:
            return False
        lp = np.array([s.laser_pose for s in self.scans])
        rp = np.array([s.robot_pose for s in self.scans])
        d = between(compose(rp, self.laser_offset), lp)
        return bool(np.abs(d[:, :2]).max() > tol or np.abs(d[:, 2]).max() > tol)


def open_text(path: str | Path) -> io.TextIOBase:
    """Open a possibly gzip/bzip2-compressed text file (by its magic bytes)."""
    p = Path(path)
    magic = read_magic(p, 3)
    if magic[:2] == b"\x1f\x8b":
        return gzip.open(p, "rt", encoding="latin-1")
    if magic == b"BZh":
        return bz2.open(p, "rt", encoding="latin-1")
    return open(p, encoding="latin-1")


def _floats(tok: list[str], path: str, lineno: int, what: str) -> list[float]:
    try:
        return [float(t) for t in tok]
    except ValueError as exc:
        raise LogFormatError(f"{path}:{lineno}: {what}: {exc}") from exc


def read_carmen(path: str | Path, max_range: float | None = None) -> CarmenLog:
    """Parse a CARMEN log; malformed lines raise ``LogFormatError`` with the line number."""
    path = str(path)
    out = CarmenLog(path)
    odom_t: list[float] = []
    odom_p: list[tuple[float, float, float]] = []
    odom_v: list[tuple[float, float]] = []
    pending: list[tuple[int, list[str], str]] = []
    try:
        with open_text(path) as fh:
            for lineno, line in enumerate(fh, start=1):
                tok = line.split()
                if not tok or tok[0].startswith("#"):
                    continue
                kind = tok[0]
                if kind == "PARAM":
                    if len(tok) < 3:
                        raise LogFormatError(f"{path}:{lineno}: PARAM needs a name and a value")
                    out.params[tok[1]] = tok[2]
                    out.param_lines[tok[1]] = lineno
                elif kind == "ODOM":
                    if len(tok) not in (8, 10):
                        raise LogFormatError(
                            f"{path}:{lineno}: ODOM needs x y theta tv rv accel ipc_timestamp "
                            f"[ipc_hostname logger_timestamp], has {len(tok) - 1} fields")
                    v = _floats(tok[1:6] + tok[7:8], path, lineno, "ODOM")
                    odom_p.append((v[0], v[1], v[2]))
                    odom_v.append((v[3], v[4]))
                    odom_t.append(v[5])
                elif kind in ("FLASER", "RLASER", "ROBOTLASER1"):
                    pending.append((lineno, tok, kind))
                else:
                    out.skipped[kind] += 1
    except (EOFError, OSError, UnicodeDecodeError) as exc:
        raise LogFormatError(f"{path}: truncated or corrupt compressed file ({exc})") from exc
    mr = max_range
    if mr is None:
        mr = out.param_float("robot_front_laser_max", DEFAULT_MAX_RANGE)
    out.param_float("robot_frontlaser_offset", 0.0)  # a malformed mounting fails here
    for lineno, tok, kind in pending:
        out.scans.append(_parse_laser(tok, kind, path, lineno, mr))
    out.odom_times = np.asarray(odom_t, dtype=np.float64)
    out.odom_poses = np.asarray(odom_p, dtype=np.float64).reshape(-1, 3)
    out.odom_velocities = np.asarray(odom_v, dtype=np.float64).reshape(-1, 2)
    if out.skipped:
        log.info("%s: skipped message types %s", path, dict(out.skipped))
    return out


def _parse_laser(tok: list[str], kind: str, path: str, lineno: int, max_range: float):
    if kind == "ROBOTLASER1":
        return _parse_robotlaser(tok, path, lineno)
    try:
        n = int(tok[1])
    except (IndexError, ValueError) as exc:
        raise LogFormatError(f"{path}:{lineno}: {kind} needs a beam count") from exc
    # count, n ranges, laser and robot poses, ipc_timestamp [, ipc_hostname, logger stamp]
    if n < 0 or len(tok) - 2 - n not in (7, 9):
        raise LogFormatError(
            f"{path}:{lineno}: {kind} declares {n} beams, so the line needs {2 + n + 9} "
            f"fields ({2 + n + 7} without host and logger stamp), but has {len(tok)}"
        )
    v = _floats(tok[2 : 2 + n + 7], path, lineno, kind)
    ranges = np.asarray(v[:n], dtype=np.float64)
    laser = np.array(v[n : n + 3])
    robot = np.array(v[n + 3 : n + 6])
    stamp = v[n + 6]
    inc = np.pi / n if n else 0.0
    return CarmenScan(stamp, ranges, -0.5 * np.pi, inc, max_range, laser, robot, lineno, kind)


def _parse_robotlaser(tok: list[str], path: str, lineno: int) -> CarmenScan:
    try:
        n = int(tok[8])
        m = int(tok[9 + n])
    except (IndexError, ValueError) as exc:
        raise LogFormatError(f"{path}:{lineno}: ROBOTLASER1 beam counts unreadable") from exc
    base = 10 + n + m
    if len(tok) < base + 12:
        raise LogFormatError(f"{path}:{lineno}: ROBOTLASER1 is truncated")
    head = _floats(tok[2:8], path, lineno, "ROBOTLASER1")
    ranges = np.asarray(_floats(tok[9 : 9 + n], path, lineno, "ROBOTLASER1"))
    tail = _floats(tok[base : base + 12], path, lineno, "ROBOTLASER1")
    start, _fov, res, max_range = head[0], head[1], head[2], head[3]
    return CarmenScan(
        tail[11],
        ranges,
        start,
        res,
        max_range,
        np.array(tail[0:3]),
        np.array(tail[3:6]),
        lineno,
        "ROBOTLASER1",
    )


def read_relations(path: str | Path) -> np.ndarray:
    """Relations ``(K, 5)``: t1, t2, dx, dy, dθ (pose of t2 in the frame of t1)."""
    rows = []
    try:
        with open_text(path) as fh:
            for lineno, line in enumerate(fh, start=1):
                tok = line.split()
                if not tok or tok[0].startswith("#"):
                    continue
                if len(tok) < 8:
                    raise LogFormatError(
                        f"{path}:{lineno}: relation needs t1 t2 x y z roll pitch yaw"
                    )
                v = _floats(tok[:8], str(path), lineno, "relation")
                if not np.isfinite(v).all():
                    raise LogFormatError(f"{path}:{lineno}: relation has a NaN or inf value")
                rows.append((v[0], v[1], v[2], v[3], v[7]))
    except (EOFError, OSError, UnicodeDecodeError) as exc:
        raise LogFormatError(f"{path}: unreadable relations file ({exc})") from exc
    if not rows:
        raise LogFormatError(f"{path}: no relations found")
    return np.asarray(rows, dtype=np.float64)
