"""Conversions into and out of the project's MCAP input layout: CARMEN → MCAP, ROS bag →
MCAP, and MCAP → ROS 1 / ROS 2 bag (for tests, benchmarks and users who need a bag)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry.se2 import compose, inverse
from .bags import SUPPORTED, bag_channels, convert_message, iter_bag_messages
from .carmen import read_carmen
from .mcap_index import GROUND_TRUTH_TOPIC
from .mcap_records import iter_messages, list_channels
from .mcap_writer import LogWriter
from .ros2_msgs import LASER_SCAN, POINT_CLOUD2, TF_MESSAGE
from .window import ScanWindow, WindowCursor

log = logging.getLogger(__name__)

RANGE_MIN = 0.01  # CARMEN has no minimum range; zero readings are not returns


def carmen_to_mcap(src: str | Path, out: str | Path, pose_source: str = "auto",
                   scan_period: float = 1.0, window: ScanWindow | None = None) -> dict:
    """Convert a CARMEN log. ``pose_source``: ``scan`` (the raw odometry pose each laser
    message carries, taken at the laser's own time), ``odom`` (the separate ODOM track,
    interpolated at the scan stamps), ``laser`` (the laser messages' own, possibly
    corrected, poses minus the mounting) or ``auto`` (``laser`` for a corrected log, whose
    laser poses differ from odometry, else ``odom``; on Intel the interpolated ODOM track
    maps far better than the per-scan poses). Logs without usable stamps (all
    zero) get evenly spaced ones, ``scan_period`` apart (1 s: such logs are usually
    subsampled by distance, ~1 m per scan for Freiburg campus, and a walking pace keeps
    the odometry plausible for the input conditioning). ``window``: only that part of
    the log (its odometry kept a margin either side)."""
    lg = read_carmen(src)
    if not lg.scans:
        raise InputError(f"{src}: no laser messages (FLASER / RLASER / ROBOTLASER1)")
    if pose_source == "auto":
        pose_source = "laser" if lg.corrected_poses_differ() else "odom"
    if pose_source not in ("scan", "odom", "laser"):
        raise InputError("pose_source must be auto, scan, odom or laser")
    order = np.argsort([s.stamp for s in lg.scans], kind="stable")
    if pose_source == "scan":  # one odometry message per scan: keep them in stamp order
        lg.scans = [lg.scans[i] for i in order]
    stamps = np.array([s.stamp for s in lg.scans])
    synthetic = len(stamps) > 1 and bool(np.all(stamps == stamps[0]))
    if synthetic:
        log.warning("%s: scans carry no timestamps; using %.3f s spacing", src, scan_period)
        stamps = np.arange(len(stamps)) * scan_period
        pose_source = "laser"
    if pose_source == "odom" and len(lg.odom_times) == 0:
        pose_source = "laser"
    if window is not None and not window.whole_log:
        cursor = WindowCursor(window)
        kept = np.array([cursor.keep(float(t), True) for t in stamps], dtype=bool)
        if not kept.any():
            raise InputError(f"{src}: no scan inside the window ({window.describe()}; the "
                             f"log's scans span {stamps.max() - stamps.min():.1f} s)")
        lo, hi = stamps[kept].min() - window.margin, stamps[kept].max() + window.margin
        lg.scans = [sc for sc, k in zip(lg.scans, kept, strict=True) if k]
        stamps = stamps[kept]
        near = (lg.odom_times >= lo) & (lg.odom_times <= hi)
        lg.odom_times, lg.odom_poses = lg.odom_times[near], lg.odom_poses[near]
        lg.odom_velocities = lg.odom_velocities[near]
    mount = lg.laser_offset
    unmount = inverse(mount)
    with LogWriter(out) as w:
        w.write_mount(float(stamps.min()), mount)
        w.write_metadata("slam_hilbert.carmen", {"source": str(src), "pose_source": pose_source})
        if pose_source == "odom":
            for t, p, v in zip(lg.odom_times, lg.odom_poses, lg.odom_velocities,
                               strict=True):
                w.write_odometry(float(t), p, velocity=(float(v[0]), float(v[1])))
        for s, t in zip(lg.scans, stamps, strict=True):
            if pose_source == "laser":
                w.write_odometry(float(t), compose(s.laser_pose, unmount))
            elif pose_source == "scan":
                w.write_odometry(float(t), s.robot_pose)
            w.write_scan(float(t), s.ranges, s.angle_min, s.angle_increment, RANGE_MIN,
                         s.max_range)
    return {"scans": len(lg.scans), "odometry": pose_source, "synthetic_stamps": synthetic,
            "skipped_lines": dict(lg.skipped)}


def bag_to_mcap(src: str | Path, out: str | Path, progress=None,
                window: ScanWindow | None = None) -> dict:
    """Copy a bag's scans, odometry (``nav_msgs/Odometry``, ``/ground_truth`` too) and TF
    into an MCAP log in the project's input layout; ``progress(n)`` after each message.
    ``window``: only that part of the log (other messages a margin either side)."""
    channels = {t: m for t, m in bag_channels(src).items() if m in SUPPORTED}
    if not {LASER_SCAN, POINT_CLOUD2} & set(channels.values()):
        raise InputError(f"{src}: no {LASER_SCAN} or {POINT_CLOUD2} topic; topics: "
                         + (", ".join(f"{t} [{m}]" for t, m in sorted(bag_channels(src).items()))
                            or "(none)"))
    counts: dict[str, int] = {}
    cursor = WindowCursor(window or ScanWindow())
    with LogWriter(out) as w:
        for topic, data, t in iter_bag_messages(src, set(channels), None, with_time=True):
            if not cursor.keep(t, channels[topic] in (LASER_SCAN, POINT_CLOUD2)):
                if cursor.done:
                    break
                continue
            w.write_raw(topic, channels[topic], t, data)
            counts[topic] = counts.get(topic, 0) + 1
            if progress:
                progress(1)
    return {"messages": counts, "scans": sum(n for t, n in counts.items()
                                             if channels[t] in (LASER_SCAN, POINT_CLOUD2))}


def cut_mcap(src: str | Path, out: str | Path, window: ScanWindow, progress=None) -> dict:
    """A part of an MCAP log as a new MCAP file: the scans (or clouds) inside ``window``,
    every other message a margin either side, ``/tf_static``, the schemas, channels,
    attachments (a simulated world) and metadata as they are."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    from .files import atomic_path

    cursor = WindowCursor(window)
    counts: dict[str, int] = {}
    with open(src, "rb") as fh, atomic_path(out) as tmp, open(tmp, "wb") as dst:
        reader = make_reader(fh)
        w = Writer(dst, chunk_size=1 << 18, compression=CompressionType.ZSTD)
        header = reader.get_header()
        w.start(profile=header.profile, library="slam_hilbert")
        schemas: dict[int, int] = {}
        chans: dict[int, int] = {}
        try:
            for schema, channel, msg in reader.iter_messages(log_time_order=True):
                static = channel.topic == "/tf_static"
                scan = schema is not None and schema.name in (LASER_SCAN, POINT_CLOUD2)
                if not static and not cursor.keep(msg.log_time * 1e-9, scan):
                    if cursor.done:
                        break
                    continue
                if schema is not None and schema.id not in schemas:
                    schemas[schema.id] = w.register_schema(schema.name, schema.encoding,
                                                           schema.data)
                if channel.id not in chans:
                    chans[channel.id] = w.register_channel(
                        channel.topic, channel.message_encoding,
                        schemas.get(channel.schema_id, 0), channel.metadata)
                w.add_message(chans[channel.id], msg.log_time, msg.data, msg.publish_time,
                              msg.sequence)
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                if progress:
                    progress(1)
            for att in reader.iter_attachments():
                w.add_attachment(att.create_time, att.log_time, att.name, att.media_type,
                                 att.data)
            for meta in reader.iter_metadata():
                w.add_metadata(meta.name, meta.metadata)
        except Exception as exc:  # a damaged file: the part read so far is not a log
            raise InputError(f"{src}: cannot be cut ({type(exc).__name__}: {exc})") from exc
        w.finish()
    if cursor.kept == 0:
        Path(out).unlink(missing_ok=True)
        raise InputError(f"{src}: no scan inside the window ({window.describe()})")
    return {"messages": counts, "scans": cursor.kept}


def mcap_to_bag(src: str | Path, dst: str | Path, fmt: str = "ros2",
                rename: dict[str, str] | None = None, drop: tuple[str, ...] = ()) -> int:
    """Write the scans, odometry and TF of an MCAP log in the input layout as a ROS 1 bag
    (``fmt="ros1"``, ``dst`` a ``.bag`` file) or a ROS 2 bag folder (``"ros2"``: sqlite3,
    ``"ros2-mcap"``: MCAP storage); topics in ``rename`` are written under their new
    name, those in ``drop`` left out. Returns the number of messages written."""
    from rosbags.typesys import Stores, get_typestore

    channels = {t: s for t, s in list_channels(src).items() if s in SUPPORTED}
    topics = set(channels) - {GROUND_TRUTH_TOPIC} - set(drop)
    rename = rename or {}
    if fmt == "ros1":
        from rosbags.rosbag1 import Writer

        typestore = get_typestore(Stores.ROS1_NOETIC)
        if TF_MESSAGE not in typestore.types:  # not in rosbags' noetic store
            from rosbags.typesys import get_types_from_msg

            typestore.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                                  TF_MESSAGE))
        writer = Writer(dst)
    elif fmt in ("ros2", "ros2-mcap"):
        from rosbags.rosbag2 import StoragePlugin, Writer

        typestore = get_typestore(Stores.ROS2_HUMBLE)
        writer = Writer(dst, version=8, storage_plugin=StoragePlugin.MCAP
                        if fmt == "ros2-mcap" else StoragePlugin.SQLITE3)
    else:
        raise InputError(f"bag format must be ros1, ros2 or ros2-mcap, not {fmt!r}")
    ros2 = typestore if fmt != "ros1" else get_typestore(Stores.ROS2_HUMBLE)
    n = 0
    with writer:
        conns = {t: writer.add_connection(rename.get(t, t), channels[t], typestore=typestore)
                 for t in sorted(topics)}
        for topic, data, t in iter_messages(src, topics, None, with_time=True):
            if fmt != "ros1":
                writer.write(conns[topic], round(t * 1e9), data)
            else:
                msg = convert_message(ros2.deserialize_cdr(data, channels[topic]), typestore)
                writer.write(conns[topic], round(t * 1e9),
                             typestore.serialize_ros1(msg, channels[topic]))
            n += 1
    return n
