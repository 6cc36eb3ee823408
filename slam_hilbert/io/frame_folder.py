"""A folder of lidar frames (KITTI ``.bin``, ``.pcd``, ``.ply``; one format per folder) as
an MCAP log in the project's input layout, which ``replay DIR`` and ``convert DIR`` use.

Frames are taken in natural name order. Their stamps come from ``times.txt`` (one number
a line, seconds, as KITTI ships), else from the names when they are numbers (seconds,
or micro- / nanoseconds when that large), else from an absolute per-point time field,
else 10 Hz (said in a warning). An optional ``poses.txt`` (KITTI layout: a 3 × 4 pose
matrix a line, row-major, of the sensor in the first frame's coordinates) becomes
``/ground_truth``, so a replay is scored against it, and with ``as_tf`` also the
transform tree that ``--poses given`` maps with. Frames carry no odometry: SLAM runs on the clouds
alone (constant-velocity motion prior)."""

from __future__ import annotations

import logging
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..errors import InputError, LogFormatError
from ..geometry.se3 import matrix_to_quaternion
from .frames import FRAME_SUFFIXES, read_frame
from .mcap_writer import LogWriter
from .window import ScanWindow, WindowCursor

log = logging.getLogger(__name__)

DEFAULT_RATE = 10.0  # Hz of frames without any stamp (a common lidar's rate)


def is_frame_folder(path: str | Path) -> bool:
    """Whether ``path`` is a folder of frame files (and not a ROS 2 bag)."""
    p = Path(path)
    if not p.is_dir() or (p / "metadata.yaml").exists():
        return False
    return any(f.suffix.lower() in FRAME_SUFFIXES for f in p.iterdir())


def _natural(name: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def frame_files(folder: str | Path) -> list[Path]:
    """The frame files of ``folder`` in natural order; an error for an empty folder or
    one mixing formats."""
    p = Path(folder)
    if not p.is_dir():
        raise InputError(f"{p}: not a folder")
    files = [f for f in p.iterdir() if f.is_file() and f.suffix.lower() in FRAME_SUFFIXES]
    if not files:
        raise InputError(f"{p}: no frame files ({', '.join(FRAME_SUFFIXES)}) in the folder")
    kinds = sorted({f.suffix.lower() for f in files})
    if len(kinds) > 1:
        counts = ", ".join(f"{sum(f.suffix.lower() == k for f in files)} {k}" for k in kinds)
        raise InputError(f"{p}: frames of several formats ({counts}); keep one per folder")
    return sorted(files, key=lambda f: _natural(f.name))


def _stamps_from_names(files: list[Path]) -> np.ndarray | None:
    try:
        v = np.array([float(f.stem) for f in files])
    except ValueError:
        return None
    if len(v) > 1 and not (np.diff(v) > 0).all():
        return None
    scale = 1e-9 if v.max() > 1e15 else 1e-6 if v.max() > 1e12 else 1.0
    return v * scale


def _numbers(path: Path, what: str, ndmin: int) -> np.ndarray | None:
    """The numbers of a text file beside the frames, or None when there is none."""
    if not path.exists():
        return None
    try:
        return np.loadtxt(path, ndmin=ndmin, dtype=np.float64)
    except ValueError as exc:
        raise LogFormatError(f"{path}: not {what} ({exc})") from exc


def read_times(folder: Path, n: int) -> np.ndarray | None:
    """``times.txt``'s stamps (s) for ``n`` frames, or None without the file."""
    t = _numbers(folder / "times.txt", "one number a line", 1)
    if t is not None and len(t) != n:
        raise LogFormatError(f"{folder / 'times.txt'}: {len(t)} stamps for {n} frames")
    if t is not None and not (np.isfinite(t).all() and (np.diff(t) > 0).all()):
        raise LogFormatError(f"{folder / 'times.txt'}: stamps that are not finite and "
                             "increasing")
    return t


def read_poses(folder: Path, n: int) -> np.ndarray | None:
    """``poses.txt``'s 4×4 poses ``(n, 4, 4)``, or None without the file."""
    rows = _numbers(folder / "poses.txt", "12 numbers a line", 2)
    if rows is None:
        return None
    if rows.shape != (n, 12) or not np.isfinite(rows).all():
        raise LogFormatError(f"{folder / 'poses.txt'}: {rows.shape[0]} lines of "
                             f"{rows.shape[1]} numbers; expected {n} lines of 12 finite "
                             "numbers (a 3 x 4 pose each)")
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :] = rows.reshape(n, 3, 4)
    return T


def frame_folder_to_mcap(folder: str | Path, out: str | Path, as_tf: bool = False,
                         window: ScanWindow | None = None,
                         progress: Callable[[int], None] | None = None) -> dict:
    """Write the folder's frames as ``/points`` (PointCloud2, x y z and a float32 ``time``
    field of seconds from the frame's first point when the frames carry point times),
    ``/tf_static`` base_link → lidar (identity: the frames are the sensor's own), and
    ``poses.txt`` as ``/ground_truth`` (and, ``as_tf``, as TF map → base_link); returns
    counts. ``progress(n)`` after each frame."""
    folder = Path(folder)
    files = frame_files(folder)
    stamps, source = read_times(folder, len(files)), "times.txt"
    if stamps is None:
        stamps, source = _stamps_from_names(files), "file names"
    poses = read_poses(folder, len(files))
    cursor = WindowCursor(window or ScanWindow())
    written, points = 0, 0
    with LogWriter(out) as w:
        w.write_tf3d(0.0, "base_link", "lidar", np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]),
                     topic="/tf_static")
        for k, f in enumerate(files):
            frame = read_frame(f)
            if stamps is None and k == 0:  # absolute point times, else a fixed rate
                source = ("point times" if frame.absolute_start is not None
                          else f"none: {DEFAULT_RATE:g} Hz assumed")
            if stamps is not None:
                t = float(stamps[k])
            elif source == "point times" and frame.absolute_start is not None:
                t = frame.absolute_start
            else:
                t = k / DEFAULT_RATE
            if not cursor.keep(t, True):
                if cursor.done:
                    break
                continue
            extra = ({"time": frame.point_times.astype(np.float32)}
                     if frame.point_times is not None else None)
            w.write_cloud(t, frame.points, extra=extra)
            if poses is not None:
                q = matrix_to_quaternion(poses[k][:3, :3])
                if as_tf:
                    w.write_tf3d(t, "map", "base_link", poses[k][:3, 3], q)
                w.write_odometry(t, np.concatenate([poses[k][:3, 3], q]),
                                 topic="/ground_truth", frame_id="map")
            written += 1
            points += len(frame.points)
            if progress:
                progress(1)
    if source.startswith("none"):
        log.warning("%s: no times.txt, numeric names or absolute point times; frames taken "
                    "%g s apart", folder, 1.0 / DEFAULT_RATE)
    if written == 0:
        Path(out).unlink(missing_ok=True)
        raise InputError(f"{folder}: no frame inside the window ({cursor.window.describe()})")
    return {"scans": written, "points": points, "stamps": source,
            "poses": ("tf" if as_tf else "ground truth") if poses is not None else None,
            "format": files[0].suffix.lower()}
