"""TUM trajectory files: ``t x y z qx qy qz qw`` per line (planar: z = 0, yaw-only)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import LogFormatError
from ..geometry.se2 import quaternion_to_yaw, yaw_to_quaternion
from ..geometry.se3 import matrix_to_quaternion
from .files import atomic_open


def write_tum(path: str | Path, times: np.ndarray, poses: np.ndarray) -> None:
    """Write stamps (s) and poses ``(N, 3)``; stamps with 6 decimals (microseconds)."""
    q = yaw_to_quaternion(poses[:, 2])
    with atomic_open(path, "w") as fh:
        for t, p, qq in zip(times, poses, q, strict=True):
            fh.write(f"{t:.6f} {p[0]:.6f} {p[1]:.6f} 0.000000 "
                     f"{qq[0]:.9f} {qq[1]:.9f} {qq[2]:.9f} {qq[3]:.9f}\n")


def write_tum3d(path: str | Path, times: np.ndarray, transforms: np.ndarray) -> None:
    """Write stamps (s) and 3D poses as 4×4 transforms ``(N, 4, 4)``."""
    with atomic_open(path, "w") as fh:
        for t, T in zip(times, transforms, strict=True):
            q = matrix_to_quaternion(T[:3, :3])
            fh.write(f"{t:.6f} {T[0, 3]:.6f} {T[1, 3]:.6f} {T[2, 3]:.6f} "
                     f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")


def _read_rows(path: str | Path) -> np.ndarray:
    """The ``(N, 8)`` numbers of a TUM file (comments and blank lines skipped)."""
    rows = []
    with open(path) as fh:
        for lineno, line in enumerate(fh, 1):
            tok = line.split()
            if not tok or tok[0].startswith("#"):
                continue
            if len(tok) != 8:
                raise LogFormatError(f"{path}:{lineno}: expected 8 fields, got {len(tok)}")
            try:
                v = [float(x) for x in tok]
            except ValueError as exc:
                raise LogFormatError(f"{path}:{lineno}: {exc}") from exc
            if not all(math.isfinite(x) for x in v):
                raise LogFormatError(f"{path}:{lineno}: a stamp or pose that is not a finite "
                                     f"number ({line.strip()})")
            rows.append(v)
    return np.asarray(rows, dtype=np.float64).reshape(-1, 8)


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Stamps ``(N,)`` and planar poses ``(N, 3)`` of a TUM file."""
    rows = _read_rows(path)
    yaw = np.array([quaternion_to_yaw(*q) for q in rows[:, 4:8]])
    return rows[:, 0], np.column_stack([rows[:, 1], rows[:, 2], yaw]).reshape(-1, 3)


def read_tum_positions(path: str | Path) -> np.ndarray:
    """Positions ``(N, 3)`` of a TUM file (2D or 3D)."""
    return _read_rows(path)[:, 1:4]
