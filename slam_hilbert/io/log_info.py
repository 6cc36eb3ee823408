"""What a log holds, as ``mcap info`` prints it: format, size, time span, and per topic its
message type, count and rate; which topics a replay would use (``slam-hilbert info``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..errors import LogFormatError
from .bags import _Bag, is_bag
from .files import MCAP_MAGIC, read_magic
from .mcap_records import ReadStats, iter_records, not_a_log_message

SCAN_TYPES = {"sensor_msgs/msg/LaserScan": "2D scans", "sensor_msgs/LaserScan": "2D scans",
              "sensor_msgs/msg/PointCloud2": "3D clouds",
              "sensor_msgs/PointCloud2": "3D clouds"}


def log_info(path: str | Path) -> dict[str, Any]:
    """``{"format", "bytes", "start_s", "end_s", "duration_s", "topics": {topic: {"type",
    "messages"}}, "attachments", "truncated"}`` of an MCAP file or a ROS bag; counts from
    the file's summary or index when it has one, else from reading every record."""
    p = Path(path)
    if not p.exists():
        raise LogFormatError(f"{p}: no such file or folder")
    if is_bag(p):
        return _bag_info(p)
    if not p.is_file() or read_magic(p, 8) != MCAP_MAGIC:
        raise LogFormatError(not_a_log_message(p))
    info = _mcap_summary(p) or _mcap_scan(p)
    info["bytes"] = p.stat().st_size
    return info


def _span(start_ns: int | None, end_ns: int | None) -> dict[str, float | None]:
    if start_ns is None or end_ns is None:
        return {"start_s": None, "end_s": None, "duration_s": None}
    return {"start_s": start_ns * 1e-9, "end_s": end_ns * 1e-9,
            "duration_s": (end_ns - start_ns) * 1e-9}


def _mcap_summary(p: Path) -> dict[str, Any] | None:
    from mcap.reader import make_reader

    try:
        with open(p, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception:  # no usable summary (cut short, damaged): read the records instead
        return None
    if summary is None or summary.statistics is None:
        return None
    st = summary.statistics
    topics: dict[str, dict[str, Any]] = {}
    for cid, ch in summary.channels.items():
        row = topics.setdefault(ch.topic, {"type": summary.schemas[ch.schema_id].name
                                           if ch.schema_id in summary.schemas else "",
                                           "messages": 0})
        row["messages"] += int(st.channel_message_counts.get(cid, 0))
    return {"format": "MCAP", **_span(st.message_start_time, st.message_end_time),
            "topics": topics, "attachments": int(st.attachment_count), "truncated": False}


def _mcap_scan(p: Path) -> dict[str, Any]:
    from mcap.records import Attachment, Channel, Message, Schema

    stats = ReadStats(report_damage=False)
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    topics: dict[str, dict[str, Any]] = {}
    start = end = None
    attachments = 0
    for rec in iter_records(p, stats):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec.name
        elif isinstance(rec, Channel):
            channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
            topics.setdefault(rec.topic, {"type": channels[rec.id][1], "messages": 0})
        elif isinstance(rec, Message) and rec.channel_id in channels:
            topics[channels[rec.channel_id][0]]["messages"] += 1
            start = rec.log_time if start is None else min(start, rec.log_time)
            end = rec.log_time if end is None else max(end, rec.log_time)
        elif isinstance(rec, Attachment):
            attachments += 1
    return {"format": "MCAP (no summary: every record read)", **_span(start, end),
            "topics": topics, "attachments": attachments, "truncated": bool(stats.truncated)}


def _bag_info(p: Path) -> dict[str, Any]:
    with _Bag(p) as bag:
        r = bag.reader
        topics: dict[str, dict[str, Any]] = {}
        for c in r.connections:
            row = topics.setdefault(c.topic, {"type": c.msgtype, "messages": 0})
            row["messages"] += int(c.msgcount)
        span = _span(r.start_time, r.end_time) if r.message_count else _span(None, None)
        size = (sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir()
                else p.stat().st_size)
        return {"format": "ROS 2 bag" if bag.ros2 else "ROS 1 bag", **span, "topics": topics,
                "attachments": 0, "truncated": False, "bytes": size}


def format_info(path: str | Path, info: dict[str, Any]) -> str:
    """The table ``slam-hilbert info`` prints."""
    rows = [("file", str(path)), ("format", info["format"]),
            ("size", f"{info['bytes']:,} bytes")]
    if info["duration_s"] is not None:
        rows += [("duration", f"{info['duration_s']:.3f} s"),
                 ("start", f"{info['start_s']:.3f} s"), ("end", f"{info['end_s']:.3f} s")]
    total = sum(t["messages"] for t in info["topics"].values())
    rows.append(("messages", f"{total:,}"))
    sensors = [f"{t} ({SCAN_TYPES[v['type']]}, {v['messages']:,})"
               for t, v in sorted(info["topics"].items()) if v["type"] in SCAN_TYPES]
    rows.append(("sensor", "; ".join(sensors) or "none: no LaserScan or PointCloud2 topic"))
    if info["attachments"]:
        rows.append(("attachments", str(info["attachments"])))
    if info["truncated"]:
        rows.append(("warning", "the file ends early (truncated or damaged)"))
    width = max(len(k) for k, _ in rows)
    out = [f"{k:<{width}}  {v}" for k, v in rows]
    if info["topics"]:
        tw = max(len(t) for t in info["topics"])
        yw = max(len(v["type"]) for v in info["topics"].values())
        out.append("topics:")
        dur = info["duration_s"]
        for topic, v in sorted(info["topics"].items()):
            rate = (f"{v['messages'] / dur:8.2f} Hz" if dur and v["messages"] > 1 else "")
            out.append(f"  {topic:<{tw}}  {v['type']:<{yw}}  {v['messages']:>9,} msgs  {rate}")
    return "\n".join(out)
