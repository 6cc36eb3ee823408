"""First pass over an MCAP log: which topics carry scans and odometry, and the small
tracks (odometry, ground truth), laser mounting and attachments, loaded whole."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from ..errors import LogFormatError, TopicError
from ..telemetry import Skip
from .bags import is_bag
from .conditioning import condition_odometry, sorted_track
from .mcap_records import (
    ReadStats,
    file_ends_early,
    iter_messages,
    iter_records,
    list_channels,
)
from .ros2_msgs import LASER_SCAN, ODOMETRY, decode_odometry, decode_tf

log = logging.getLogger(__name__)

GROUND_TRUTH_TOPIC = "/ground_truth"
WORLD_ATTACHMENT = "world.json"
MAX_MOUNT_OFFSET = 100.0  # m between base_link and the laser: beyond it the mount is garbage


def pick_topic(channels: dict[str, str], schema: str, preferred: str, override: str | None,
               path: Path, exclude: tuple[str, ...] = ()) -> str | None:
    """The contract's topic choice: override, else ``preferred`` if present, else the only
    channel with ``schema``; several candidates is an error listing them."""
    if override:
        if override not in channels:
            raise TopicError(f"{path}: topic {override} not found; topics: {_listing(channels)}")
        return override
    if preferred in channels and channels[preferred] == schema:
        return preferred
    cands = sorted(t for t, s in channels.items() if s == schema and t not in exclude)
    if len(cands) > 1:
        raise TopicError(f"{path}: several {schema} topics {cands}; choose one with an override")
    return cands[0] if cands else None


def _listing(channels: dict[str, str]) -> str:
    return ", ".join(f"{t} [{s}]" for t, s in sorted(channels.items())) or "(none)"


@dataclass
class LogIndex:
    """Topics chosen for a log, its odometry track, mounting and optional ground truth."""

    path: Path
    scan_topic: str
    odom_source: str
    odom_times: np.ndarray
    odom_poses: np.ndarray
    mount: np.ndarray
    laser_frame: str
    ground_truth_times: np.ndarray
    ground_truth_poses: np.ndarray
    attachments: dict[str, bytes]


def index_log(path: str | Path, scan_topic: str | None = None,
              odom_topic: str | None = None, stats: ReadStats | None = None,
              repair_reversing: bool = True, max_odom_speed: float = 10.0,
              max_odom_turn_rate: float = 10.0) -> LogIndex:
    """First pass: choose topics and load the (small) odometry, TF and ground-truth tracks.

    The odometry is conditioned (``conditioning.condition_odometry``: non-finite and
    implausible messages, and with ``repair_reversing`` steps that move forward while the
    message reports a negative forward velocity), each repair and skip counted in
    ``stats``. A ``/tf_static`` channel none of whose messages can be read is an error:
    the laser mounting would silently be lost."""
    path = Path(path)
    stats = stats if stats is not None else ReadStats()
    channels = list_channels(path)
    if LASER_SCAN not in channels.values():  # a damaged summary: ask the records too
        channels = {**channels, **list_channels(path, use_summary=False)}
    scan_t = pick_topic(channels, LASER_SCAN, "/scan", scan_topic, path)
    if scan_t is None:
        if file_ends_early(path):
            raise LogFormatError(f"{path}: the file ends early (truncated or damaged) before "
                                 f"any {LASER_SCAN} channel; topics read: {_listing(channels)}")
        raise TopicError(f"{path}: no {LASER_SCAN} channel; topics: {_listing(channels)}")
    odom_t = pick_topic(channels, ODOMETRY, "/odom", odom_topic, path,
                        exclude=(GROUND_TRUTH_TOPIC,))
    if odom_t is None and "/tf" not in channels:
        raise TopicError(f"{path}: no {ODOMETRY} channel and no /tf; topics: "
                         f"{_listing(channels)}")
    odom, gt, tf = [], [], []
    mount = np.zeros(3)
    laser_frame = "laser"
    static_seen, static_read = 0, 0
    wanted = {t for t in (odom_t, GROUND_TRUTH_TOPIC, "/tf_static") if t}
    if odom_t is None:
        wanted.add("/tf")
    for topic, data in iter_messages(path, wanted, stats):
        try:
            if topic in (odom_t, GROUND_TRUTH_TOPIC):
                t, _, _, pose, speed = decode_odometry(data, f"{path} {topic}")
                if topic == odom_t:
                    odom.append((t, *pose, speed))
                if topic == GROUND_TRUTH_TOPIC:
                    gt.append((t, *pose))
            elif topic == "/tf_static":
                static_seen += 1
                transforms = decode_tf(data, f"{path} {topic}")
                static_read += 1
                for _t, parent, child, pose in transforms:
                    if parent == "base_link":
                        mount, laser_frame = pose, child
            elif topic == "/tf":
                for t, parent, child, pose in decode_tf(data, f"{path} {topic}"):
                    if parent == "odom" and child == "base_link":
                        tf.append((t, *pose, 0.0))
        except LogFormatError as exc:
            stats.skipped[Skip.UNDECODABLE_ODOMETRY] += 1
            log.debug("%s", exc)
    if "/tf_static" in channels and static_read == 0:
        raise LogFormatError(f"{path}: /tf_static has {static_seen} messages and none can be "
                             "read, so the laser mounting is unknown")
    mount = np.asarray(mount, float)
    if not (np.isfinite(mount).all() and np.hypot(mount[0], mount[1]) <= MAX_MOUNT_OFFSET):
        raise LogFormatError(f"{path}: /tf_static puts the laser at {mount[:2]} m from "
                             f"base_link (at most {MAX_MOUNT_OFFSET:g} m is plausible)")
    attachments = _attachments(path)
    track = np.asarray(odom if odom_t else tf, dtype=np.float64).reshape(-1, 5)
    if len(track) == 0:
        raise TopicError(f"{path}: no odometry messages on {odom_t or '/tf odom→base_link'}")
    times, poses = condition_odometry(track, stats, path, repair_reversing, max_odom_speed,
                                      max_odom_turn_rate)
    gtrack = np.asarray(gt, dtype=np.float64).reshape(-1, 4)
    gtrack = gtrack[np.isfinite(gtrack).all(axis=1)]
    gtimes, gposes = sorted_track(gtrack, stats, Skip.DUPLICATE_GROUND_TRUTH_STAMPS)
    return LogIndex(path, scan_t, odom_t or "/tf", times, poses, np.asarray(mount, float),
                    laser_frame, gtimes, gposes, attachments)


def _attachments(path: Path) -> dict[str, bytes]:
    """Attachments by name (the simulator stores its world here); empty if unreadable
    (and for ROS bags, which have none)."""
    if is_bag(path):
        return {}
    try:
        with open(path, "rb") as fh:
            return {a.name: bytes(a.data) for a in make_reader(fh).iter_attachments()}
    except Exception:
        out: dict[str, bytes] = {}
        for rec in iter_records(path, ReadStats(report_damage=False)):
            if type(rec).__name__ == "Attachment":
                out[rec.name] = bytes(rec.data)
        return out


def read_world(index: LogIndex) -> dict | None:
    """The simulator's world description, if the log carries a readable one (a damaged
    attachment is reported and treated as absent)."""
    data = index.attachments.get(WORLD_ATTACHMENT)
    if data is None:
        return None
    try:
        world = json.loads(data.decode())
    except (UnicodeDecodeError, ValueError) as exc:
        log.warning("%s: the %s attachment is unreadable (%s); no ground-truth scores",
                    index.path, WORLD_ATTACHMENT, exc)
        return None
    return world if isinstance(world, dict) else None
