"""``keyframes.npz`` of a run folder: what a later run needs to go on from this one — the
keyframes' scans (ranges with their beam model, sensor frame), odometry poses and laser
mountings, and every scan's place on them (keyframe index and increment), so a run can
be localized against, continued, and its trajectory re-posed after new loops close.

The poses themselves live in ``graph.g2o`` (the optimised graph with its factors) and the
map in ``map.npz``; ranges are stored as float32 (the laser's noise is millimetres).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..sensors.scan import LaserScan, ScanRecord
from .files import atomic_open

SESSION_FORMAT = "slam_hilbert.session"
SESSION_VERSION = 1
SENSOR_2D = "laser_scan"


@dataclass
class Session:
    """A run's keyframes and scan track (see the module docstring); ``parts`` lists the
    logs the session was made of, in order (``{"log", "scans", "keyframes"}``)."""

    records: list[ScanRecord]
    track_stamps: np.ndarray  # (S,) every scan's stamp, s
    track_keyframes: np.ndarray  # (S,) the keyframe each scan is placed on
    track_deltas: np.ndarray  # (S, 3) its pose in that keyframe's frame
    parts: list[dict[str, Any]] = field(default_factory=list)


def write_session(path: str | Path, session: Session) -> None:
    """Write ``session`` (2D scans) atomically."""
    recs = session.records
    ranges = [np.asarray(r.scan.ranges, np.float32) for r in recs]
    arrays = {
        "format": np.array(SESSION_FORMAT), "version": np.array(SESSION_VERSION),
        "sensor": np.array(SENSOR_2D),
        "stamps": np.array([r.scan.stamp for r in recs], np.float64),
        "odom_poses": np.array([r.odom_pose for r in recs], np.float64).reshape(-1, 3),
        "mounts": np.array([r.mount for r in recs], np.float64).reshape(-1, 3),
        "beams": np.array([len(x) for x in ranges], np.int64),
        "ranges": np.concatenate(ranges) if ranges else np.zeros(0, np.float32),
        "beam_model": np.array([[r.scan.angle_min, r.scan.angle_increment,
                                 r.scan.range_min, r.scan.range_max] for r in recs],
                               np.float64).reshape(-1, 4),
        "frame_ids": np.array([r.scan.frame_id for r in recs], dtype=str),
        "track_stamps": np.asarray(session.track_stamps, np.float64),
        "track_keyframes": np.asarray(session.track_keyframes, np.int64),
        "track_deltas": np.asarray(session.track_deltas, np.float64).reshape(-1, 3),
        "parts": np.array(json.dumps(session.parts)),
    }
    with atomic_open(path, "wb") as fh:
        np.savez_compressed(fh, **arrays)


def read_session(path: str | Path) -> Session:
    """Read ``keyframes.npz``; a file of another format, version or sensor, or a damaged
    one, is an ``InputError`` naming it."""
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(f"{path}: not a readable session file ({exc})") from exc
    if str(data.get("format", "")) != SESSION_FORMAT:
        raise InputError(f"{path}: not a slam_hilbert session file")
    if int(data["version"]) != SESSION_VERSION:
        raise InputError(f"{path}: session format version {int(data['version'])}; this "
                         f"slam_hilbert reads version {SESSION_VERSION}")
    if str(data["sensor"]) != SENSOR_2D:
        raise InputError(f"{path}: a session of sensor {str(data['sensor'])!r}, not 2D "
                         "laser scans")
    try:
        cuts = np.cumsum(data["beams"])[:-1]
        records = [ScanRecord(LaserScan(float(t), r.astype(np.float64), *map(float, bm),
                                        frame_id=str(fid)), odo.copy(), mount.copy())
                   for t, r, bm, fid, odo, mount in zip(
                       data["stamps"], np.split(data["ranges"], cuts), data["beam_model"],
                       data["frame_ids"], data["odom_poses"], data["mounts"], strict=True)]
        session = Session(records, data["track_stamps"], data["track_keyframes"],
                          data["track_deltas"], json.loads(str(data["parts"])))
    except (KeyError, ValueError) as exc:
        raise InputError(f"{path}: damaged session file ({exc})") from exc
    if len(session.track_keyframes) and (session.track_keyframes.max() >= len(records)
                                         or session.track_keyframes.min() < 0):
        raise InputError(f"{path}: damaged session file (scan track beyond the keyframes)")
    return session
