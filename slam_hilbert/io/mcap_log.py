"""Robot logs in MCAP: the project's input layout (ROS 2 CDR) in and out.

Input layout (see CONTRACT.md): ``sensor_msgs/msg/LaserScan`` scans, ``nav_msgs/msg/Odometry``
(or ``/tf`` odom→base_link) odometry, ``/tf_static`` base_link→laser mounting, optional
``/ground_truth`` Odometry. ``read_log`` streams scans in stamp order through a bounded
reorder window, interpolating odometry (SE(2)) at each scan's stamp. Files cut short are
read up to the damage with a warning; every skipped message is counted by reason.
"""

from __future__ import annotations

import heapq
import json
import logging
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from ..errors import LogFormatError, TopicError
from ..geometry import wrap_angle
from ..scan import LaserScan
from .files import McapFile, read_magic
from .odometry import resign_reversing
from .ros2_msgs import (
    LASER_SCAN,
    MSGDEFS,
    ODOMETRY,
    TF_MESSAGE,
    decode_laser_scan,
    decode_odometry,
    decode_tf,
    encode_laser_scan,
    encode_odometry,
    encode_tf,
)

log = logging.getLogger(__name__)

GROUND_TRUTH_TOPIC = "/ground_truth"
WORLD_ATTACHMENT = "world.json"


# ---------------------------------------------------------------------------------------
# writing
class LogWriter(McapFile):
    """Writes an MCAP log in the input layout; use as a context manager."""

    def __init__(self, path: str | Path, chunk_size: int = 1 << 18) -> None:
        # 256 KiB chunks: a log cut short loses at most one chunk of messages
        super().__init__(path, "ros2", chunk_size)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: Counter = Counter()

    def _channel(self, topic: str, datatype: str) -> int:
        if topic not in self._channels:
            if datatype not in self._schemas:
                self._schemas[datatype] = self._w.register_schema(
                    datatype, "ros2msg", MSGDEFS[datatype].encode()
                )
            self._channels[topic] = self._w.register_channel(topic, "cdr",
                                                             self._schemas[datatype])
        return self._channels[topic]

    def _add(self, topic: str, datatype: str, stamp: float, data: bytes) -> None:
        ch = self._channel(topic, datatype)
        t = round(stamp * 1e9)
        self._w.add_message(ch, log_time=t, data=data, publish_time=t, sequence=self._seq[topic])
        self._seq[topic] += 1

    def write_scan(self, stamp: float, ranges: np.ndarray, angle_min: float,
                   angle_increment: float, range_min: float, range_max: float,
                   frame_id: str = "laser", topic: str = "/scan") -> None:
        self._add(topic, LASER_SCAN, stamp, encode_laser_scan(
            stamp, frame_id, angle_min, angle_increment, range_min, range_max, ranges))

    def write_odometry(self, stamp: float, pose: np.ndarray, topic: str = "/odom",
                       frame_id: str = "odom", child_frame_id: str = "base_link",
                       velocity: tuple[float, float] = (0.0, 0.0)) -> None:
        self._add(topic, ODOMETRY, stamp,
                  encode_odometry(stamp, frame_id, child_frame_id, pose, velocity))

    def write_tf(self, stamp: float, parent: str, child: str, pose: np.ndarray,
                 topic: str = "/tf") -> None:
        self._add(topic, TF_MESSAGE, stamp, encode_tf([(stamp, parent, child, pose)]))

    def write_mount(self, stamp: float, mount: np.ndarray, laser_frame: str = "laser") -> None:
        """Static base_link → laser transform on ``/tf_static``."""
        self.write_tf(stamp, "base_link", laser_frame, mount, topic="/tf_static")

    def write_attachment(self, name: str, data: bytes, media_type: str = "application/json",
                         stamp: float = 0.0) -> None:
        t = round(stamp * 1e9)
        self._w.add_attachment(t, t, name, media_type, data)

    def write_metadata(self, name: str, data: dict[str, str]) -> None:
        self._w.add_metadata(name, data)


# ---------------------------------------------------------------------------------------
# reading
@dataclass
class ScanRecord:
    """One scan with the odometry pose of base_link at its stamp and the laser mounting."""

    scan: LaserScan
    odom_pose: np.ndarray
    mount: np.ndarray


@dataclass
class ReadStats:
    """What a read yielded and skipped (by reason)."""

    scans: int = 0
    skipped: Counter = field(default_factory=Counter)
    repaired: Counter = field(default_factory=Counter)
    truncated: bool = False

    def summary(self) -> str:
        parts = [f"{self.scans} scans"]
        parts += [f"{n} skipped ({why})" for why, n in sorted(self.skipped.items())]
        parts += [f"{n} repaired ({why})" for why, n in sorted(self.repaired.items())]
        if self.truncated:
            parts.append("file ends early")
        return ", ".join(parts)


def _records(path: Path, stats: ReadStats | None) -> Iterator:
    """All records of an MCAP file in file order; a damaged tail ends the stream."""
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot open ({exc.strerror})") from exc
    with fh:
        try:
            yield from StreamReader(fh).records
        except Exception as exc:  # damaged bytes surface as many types (struct, zstd, …)
            if stats is not None:
                if not stats.truncated:
                    log.warning("%s: stopped reading at a damaged or truncated record (%s)",
                                path, exc)
                stats.truncated = True
            else:
                raise LogFormatError(f"{path}: not a readable MCAP file ({exc})") from exc


def _messages(path: Path, topics: set[str], stats: ReadStats,
              use_index: bool = False) -> Iterator[tuple[str, bytes]]:
    """(topic, payload) of the messages on ``topics``, in file order.

    Streams record by record (memory flat in log length) up to any damage; with
    ``use_index`` an intact file's index is used instead, decompressing only the chunks
    needed but holding the index (which grows with the log) in memory.
    """
    try:
        if not use_index:
            raise LookupError
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            summary = reader.get_summary()
            if summary is not None and summary.chunk_indexes:
                for _schema, channel, message in reader.iter_messages(
                        topics=sorted(topics), log_time_order=False):
                    yield channel.topic, message.data
                return
    except Exception:  # streaming asked for, or a damaged index: stream below
        log.debug("%s: no usable index, streaming records", path)
    ch_topic: dict[int, str] = {}
    for rec in _records(path, stats):
        if isinstance(rec, Channel):
            ch_topic[rec.id] = rec.topic
        elif isinstance(rec, Message):
            topic = ch_topic.get(rec.channel_id)
            if topic in topics:
                yield topic, rec.data


def list_channels(path: str | Path) -> dict[str, str]:
    """Topic → schema name for every channel in the file."""
    path = Path(path)
    if read_magic(path, 8) != b"\x89MCAP0\r\n":
        raise LogFormatError(f"{path}: not an MCAP file (bad magic)")
    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
        if summary is not None and summary.channels:
            return {c.topic: summary.schemas[c.schema_id].name if c.schema_id else ""
                    for c in summary.channels.values()}
    except Exception:  # no usable summary (e.g. cut short): scan the records instead
        pass
    schemas: dict[int, str] = {}
    topics: dict[str, str] = {}
    for rec in _records(path, ReadStats()):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec.name
        elif isinstance(rec, Channel):
            topics[rec.topic] = schemas.get(rec.schema_id, "")
    return topics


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
              repair_reversing: bool = True) -> LogIndex:
    """First pass: choose topics and load the (small) odometry, TF and ground-truth tracks.

    With ``repair_reversing``, odometry steps that move forward while the message reports
    a negative forward velocity are re-signed (``odometry.resign_reversing``), counted in
    ``stats.repaired``."""
    path = Path(path)
    stats = stats if stats is not None else ReadStats()
    channels = list_channels(path)
    scan_t = pick_topic(channels, LASER_SCAN, "/scan", scan_topic, path)
    if scan_t is None:
        raise TopicError(f"{path}: no {LASER_SCAN} channel; topics: {_listing(channels)}")
    odom_t = pick_topic(channels, ODOMETRY, "/odom", odom_topic, path,
                        exclude=(GROUND_TRUTH_TOPIC,))
    if odom_t is None and "/tf" not in channels:
        raise TopicError(f"{path}: no {ODOMETRY} channel and no /tf; topics: "
                         f"{_listing(channels)}")
    odom, gt, tf = [], [], []
    mount = np.zeros(3)
    laser_frame = "laser"
    wanted = {t for t in (odom_t, GROUND_TRUTH_TOPIC, "/tf_static") if t}
    if odom_t is None:
        wanted.add("/tf")
    for topic, data in _messages(path, wanted, stats):
        try:
            if topic in (odom_t, GROUND_TRUTH_TOPIC):
                t, _, _, pose, speed = decode_odometry(data, f"{path} {topic}")
                if topic == odom_t:
                    odom.append((t, *pose, speed))
                if topic == GROUND_TRUTH_TOPIC:
                    gt.append((t, *pose))
            elif topic == "/tf_static":
                for _t, parent, child, pose in decode_tf(data, f"{path} {topic}"):
                    if parent == "base_link":
                        mount, laser_frame = pose, child
            elif topic == "/tf":
                for t, parent, child, pose in decode_tf(data, f"{path} {topic}"):
                    if parent == "odom" and child == "base_link":
                        tf.append((t, *pose, 0.0))
        except LogFormatError as exc:
            stats.skipped["undecodable odometry/tf"] += 1
            log.debug("%s", exc)
    attachments = _attachments(path)
    track = np.asarray(odom if odom_t else tf, dtype=np.float64).reshape(-1, 5)
    if len(track) == 0:
        raise TopicError(f"{path}: no odometry messages on {odom_t or '/tf odom→base_link'}")
    times, columns = _sorted_track(track, stats, "odometry")
    poses = columns[:, :3]
    if repair_reversing:
        poses, n = resign_reversing(poses, columns[:, 3])
        if n:
            stats.repaired["odometry steps moving forward while reversing"] += n
            log.warning("%s: %d odometry steps advance while the velocity is negative "
                        "(a driver integrating |v|); re-signed them", path, n)
    gtrack = np.asarray(gt, dtype=np.float64).reshape(-1, 4)
    gtimes, gposes = _sorted_track(gtrack, stats, "ground truth")
    return LogIndex(path, scan_t, odom_t or "/tf", times, poses, np.asarray(mount, float),
                    laser_frame, gtimes, gposes, attachments)


def _attachments(path: Path) -> dict[str, bytes]:
    """Attachments by name (the simulator stores its world here); empty if unreadable."""
    try:
        with open(path, "rb") as fh:
            return {a.name: bytes(a.data) for a in make_reader(fh).iter_attachments()}
    except Exception:
        out: dict[str, bytes] = {}
        for rec in _records(path, ReadStats()):
            if type(rec).__name__ == "Attachment":
                out[rec.name] = bytes(rec.data)
        return out


def _sorted_track(track: np.ndarray, stats: ReadStats, what: str):
    order = np.argsort(track[:, 0], kind="stable")
    track = track[order]
    keep = np.ones(len(track), bool)
    keep[1:] = np.diff(track[:, 0]) > 0
    if (~keep).any():
        stats.skipped[f"duplicate {what} stamps"] += int((~keep).sum())
    return track[keep, 0], track[keep, 1:]


def read_log(path: str | Path, scan_topic: str | None = None, odom_topic: str | None = None,
             reorder_window: int = 256, max_odom_gap: float = 5.0,
             stats: ReadStats | None = None, index: LogIndex | None = None,
             odom_time_offset: float = 0.0) -> Iterator[ScanRecord]:
    """Stream the scans of an MCAP log in stamp order with their odometry poses.

    Odometry is interpolated at scan stamp + ``odom_time_offset`` seconds (for logs whose
    odometry and laser clocks disagree; ``slam.odom_lag`` estimates it from the scans).

    Scans outside the odometry track, inside an odometry gap longer than ``max_odom_gap``
    seconds, older than the reorder window allows, or malformed are skipped and counted
    in ``stats.skipped``.
    """
    path = Path(path)
    stats = stats if stats is not None else ReadStats()
    idx = index or index_log(path, scan_topic, odom_topic, stats)
    heap: list[tuple[float, int, object]] = []
    last = -np.inf
    counter = 0

    def emit(msg) -> Iterator[ScanRecord]:
        nonlocal last
        if msg.stamp < last:
            stats.skipped["out of order beyond the reorder window"] += 1
            return
        last = msg.stamp
        rec = _to_record(msg, idx, stats, max_odom_gap, odom_time_offset)
        if rec is not None:
            stats.scans += 1
            yield rec

    for _topic, data in _messages(path, {idx.scan_topic}, stats):
        try:
            msg = decode_laser_scan(data, f"{path} {idx.scan_topic}")
        except LogFormatError:
            stats.skipped["undecodable scan"] += 1
            continue
        heapq.heappush(heap, (msg.stamp, counter, msg))
        counter += 1
        if len(heap) > reorder_window:
            yield from emit(heapq.heappop(heap)[2])
    while heap:
        yield from emit(heapq.heappop(heap)[2])


def _to_record(msg, idx: LogIndex, stats: ReadStats, max_gap: float,
               offset: float = 0.0) -> ScanRecord | None:
    n = len(msg.ranges)
    if n == 0:
        stats.skipped["empty scan"] += 1
        return None
    if not (np.isfinite(msg.angle_increment) and msg.angle_increment != 0
            and np.isfinite(msg.angle_min)):
        stats.skipped["bad angle increment"] += 1
        return None
    expected_max = msg.angle_min + msg.angle_increment * (n - 1)
    if abs(expected_max - msg.angle_max) > abs(msg.angle_increment) * 0.5 + 1e-5:
        stats.skipped["beam count does not match the angles"] += 1
        return None
    ranges = msg.ranges.astype(np.float64)
    with np.errstate(invalid="ignore"):
        if not (np.isfinite(ranges) & (ranges >= msg.range_min) & (ranges <= msg.range_max)).any():
            stats.skipped["no valid range"] += 1
            return None
    t = msg.stamp + offset
    ot = idx.odom_times
    if t < ot[0] or t > ot[-1]:
        stats.skipped["outside the odometry time span"] += 1
        return None
    i = np.searchsorted(ot, t)
    if 0 < i < len(ot) and ot[i] - ot[i - 1] > max_gap:
        stats.skipped["inside an odometry gap"] += 1
        return None
    pose = interpolate_pose(t, ot, idx.odom_poses, i)
    scan = LaserScan(msg.stamp, ranges, float(msg.angle_min), float(msg.angle_increment),
                     float(msg.range_min), float(msg.range_max), msg.frame_id)
    return ScanRecord(scan, pose, idx.mount)


def interpolate_pose(t: float, times: np.ndarray, poses: np.ndarray, i: int) -> np.ndarray:
    """SE(2) interpolation at one stamp, ``times[i-1] <= t <= times[i]`` (scalar fast path)."""
    if i <= 0:
        return poses[0].copy()
    if i >= len(times):
        return poses[-1].copy()
    t0, t1 = times[i - 1], times[i]
    u = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
    p0, p1 = poses[i - 1], poses[i]
    dth = wrap_angle(p1[2] - p0[2])
    return np.array([p0[0] + u * (p1[0] - p0[0]), p0[1] + u * (p1[1] - p0[1]),
                     wrap_angle(p0[2] + u * dth)])


def read_world(index: LogIndex) -> dict | None:
    """The simulator's world description, if the log carries one."""
    data = index.attachments.get(WORLD_ATTACHMENT)
    return None if data is None else json.loads(data.decode())
