"""Log files message by message: streaming that survives damage, channel listing, read
stats. MCAP is read here record by record; ROS bags go through ``io.bags``.

A file cut short or damaged is read up to the damage (``ReadStats.truncated``); every
message a reader skips is counted by reason in ``ReadStats.skipped``
(``telemetry.Skip``).
"""

from __future__ import annotations

import heapq
import logging
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from ..errors import LogFormatError
from .bags import bag_channels, bag_message_count, is_bag, iter_bag_messages
from .files import MCAP_MAGIC, read_magic

log = logging.getLogger(__name__)


@dataclass
class ReadStats:
    """What a read yielded and skipped (by reason)."""

    scans: int = 0
    skipped: Counter = field(default_factory=Counter)
    repaired: Counter = field(default_factory=Counter)
    truncated: bool = False
    # whether this read logs the damage it meets: off for the side passes of a replay
    # (channel listing, attachments, estimates), whose main reading reports it once
    report_damage: bool = True

    def summary(self) -> str:
        parts = [f"{self.scans} scans"]
        parts += [f"{n} skipped ({why})" for why, n in sorted(self.skipped.items())]
        parts += [f"{n} repaired ({why})" for why, n in sorted(self.repaired.items())]
        if self.truncated:
            parts.append("file ends early")
        return ", ".join(parts)


def _damage(path: Path, fh, exc: BaseException) -> str:
    """Where and how a file stopped reading: byte offset, size, the error's name."""
    try:
        where, size = fh.tell(), path.stat().st_size
        at = f"near byte {where:,} of {size:,}"
    except (OSError, ValueError):
        at = "part-way"
    detail = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return f"{at} ({detail})"


def iter_records(path: Path, stats: ReadStats | None) -> Iterator:
    """All records of an MCAP file in file order; a damaged tail ends the stream (logged
    once per ``stats``, when it reports damage; an error without ``stats``)."""
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot open ({exc.strerror})") from exc
    with fh:
        try:
            yield from StreamReader(fh).records
        except Exception as exc:  # damaged bytes surface as many types (struct, zstd, …)
            if stats is None:
                raise LogFormatError(f"{path}: not a readable MCAP file "
                                     f"({_damage(path, fh, exc)})") from exc
            if not stats.truncated and stats.report_damage:
                log.warning("%s: the file ends early (truncated or damaged) %s; what comes "
                            "before is used", path, _damage(path, fh, exc))
            stats.truncated = True


def file_ends_early(path: str | Path) -> bool:
    """Whether an MCAP file stops at damage or a cut before its end (read record by
    record; bags answer False, their reader reports damage itself)."""
    path = Path(path)
    if is_bag(path):
        return False
    stats = ReadStats(report_damage=False)
    for _ in iter_records(path, stats):
        pass
    return stats.truncated


def iter_messages(path: Path, topics: set[str], stats: ReadStats | None,
                  use_index: bool = False, with_time: bool = False) -> Iterator[tuple]:
    """(topic, payload[, log time s]) of the messages on ``topics``, in file order; ROS
    bags (``io.bags``) give the same stream.

    Streams record by record (memory flat in log length) up to any damage; with
    ``use_index`` an intact file's index is used instead, decompressing only the chunks
    needed but holding the index (which grows with the log) in memory.
    """
    if is_bag(path):
        yield from iter_bag_messages(path, topics, stats, with_time)
        return
    try:
        if not use_index:
            raise LookupError
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            summary = reader.get_summary()
            if summary is not None and summary.chunk_indexes:
                for _schema, channel, message in reader.iter_messages(
                        topics=sorted(topics), log_time_order=False):
                    yield ((channel.topic, message.data, message.log_time * 1e-9)
                           if with_time else (channel.topic, message.data))
                return
    except Exception:  # streaming asked for, or a damaged index: stream below
        log.debug("%s: no usable index, streaming records", path)
    ch_topic: dict[int, str] = {}
    for rec in iter_records(path, stats):
        if isinstance(rec, Channel):
            ch_topic[rec.id] = rec.topic
        elif isinstance(rec, Message):
            topic = ch_topic.get(rec.channel_id)
            if topic in topics:
                yield (topic, rec.data, rec.log_time * 1e-9) if with_time else (topic, rec.data)


def in_stamp_order(messages: Iterable, window: int, max_bytes: float = float("inf"),
                   size=None) -> Iterator:
    """Decoded messages (with ``.stamp``) through a reorder buffer of ``window`` messages
    (and, with ``size(msg)`` their bytes, of at most ``max_bytes``: a real lidar's clouds
    are megabytes each): out of file order by up to that many, they come out in stamp
    order (ties in file order); older stragglers come out late, for the caller to count
    and skip."""
    heap: list = []
    held = 0.0
    for counter, msg in enumerate(messages):
        weight = size(msg) if size is not None else 0
        heapq.heappush(heap, (msg.stamp, counter, msg, weight))
        held += weight
        while len(heap) > window or (held > max_bytes and len(heap) > 1):
            out = heapq.heappop(heap)
            held -= out[3]
            yield out[2]
    while heap:
        yield heapq.heappop(heap)[2]


def message_count(path: str | Path, topic: str) -> int | None:
    """How many messages ``topic`` holds, from the MCAP summary's statistics or the bag's
    index (for progress and time estimates); None when the file does not say."""
    path = Path(path)
    try:
        if is_bag(path):
            return bag_message_count(path, topic)
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
        if summary is None or summary.statistics is None:
            return None
        counts = summary.statistics.channel_message_counts
        return sum(counts.get(cid, 0) for cid, c in summary.channels.items()
                   if c.topic == topic) or None
    except Exception:  # no usable summary: the count is unknown, nothing more
        return None


def not_a_log_message(path: Path) -> str:
    """What to say of an input that is neither MCAP nor a bag: a CARMEN log (plain or
    compressed) or a folder of frames is converted first, anything else is named."""
    head = read_magic(path, 512) if path.is_file() else b""
    compressed = head[:2] == b"\x1f\x8b" or head[:3] == b"BZh"
    carmen = any(head.startswith(w) for w in (b"FLASER", b"ODOM", b"PARAM", b"ROBOTLASER",
                                                b"RAWLASER", b"#"))
    if compressed or carmen or path.suffix.lower() in (".clf", ".log", ".gz", ".bz2"):
        kind = "a compressed file (CARMEN log?)" if compressed else "a CARMEN log"
        return (f"{path}: not an MCAP file but {kind}; convert it first: slam-hilbert "
                f"convert {path} --out {path.stem.split('.')[0]}.mcap")
    return (f"{path}: not an MCAP file, ROS 1 bag or ROS 2 bag folder (bad magic); "
            "CARMEN logs are converted first: slam-hilbert convert LOG --out LOG.mcap")


def list_channels(path: str | Path, use_summary: bool = True) -> dict[str, str]:
    """Topic → schema name for every channel in the file, from the summary section when
    it is readable (and ``use_summary``), else from the channel records themselves."""
    path = Path(path)
    if is_bag(path):
        return bag_channels(path)
    if read_magic(path, 8) != MCAP_MAGIC:
        raise LogFormatError(not_a_log_message(path))
    try:
        if not use_summary:
            raise LookupError
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
        if summary is not None and summary.channels:
            return {c.topic: summary.schemas[c.schema_id].name if c.schema_id else ""
                    for c in summary.channels.values()}
    except Exception:  # no usable summary (e.g. cut short): scan the records instead
        pass
    schemas: dict[int, str] = {}
    topics: dict[str, str] = {}
    for rec in iter_records(path, ReadStats(report_damage=False)):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec.name
        elif isinstance(rec, Channel):
            topics[rec.topic] = schemas.get(rec.schema_id, "")
    return topics
