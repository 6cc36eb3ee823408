"""ROS 1 bags and ROS 2 bag folders (sqlite3 ``.db3`` or MCAP storage), read and written
through the ``rosbags`` library (pure Python, the ``bags`` extra).

A bag is a message source like an MCAP file: ``bag_channels`` lists topic → message type
and ``iter_bag_messages`` yields (topic, payload) with the payload in the project's ROS 2
CDR layout, so indexing, conditioning and replay are the same for every format. ROS 2
payloads are CDR already and pass through untouched; ROS 1 messages (definitions from the
bag itself) are decoded by rosbags and serialised as ROS 2 CDR of the same type.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, LogFormatError
from .files import read_magic
from .ros2_msgs import LASER_SCAN, ODOMETRY, POINT_CLOUD2, TF_MESSAGE

log = logging.getLogger(__name__)

ROS1_MAGIC = b"#ROSBAG V2.0"
SUPPORTED = (LASER_SCAN, POINT_CLOUD2, ODOMETRY, TF_MESSAGE)


def is_bag(path: str | Path) -> bool:
    """A ROS 2 bag folder (``metadata.yaml`` inside) or a ROS 1 ``.bag`` file."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    if p.suffix == ".bag":
        return True
    try:
        return read_magic(p, len(ROS1_MAGIC)) == ROS1_MAGIC
    except LogFormatError:  # unreadable: the MCAP reader names the problem
        return False


def _rosbags():
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise InputError("reading ROS bags needs the rosbags library: "
                         "pip install 'slam_hilbert[bags]'") from None
    return AnyReader, get_typestore(Stores.ROS2_HUMBLE)


class _Bag:
    """An open bag; errors of rosbags (many types) become one ``LogFormatError``."""

    def __init__(self, path: str | Path) -> None:
        AnyReader, typestore = _rosbags()
        self.path = Path(path)
        try:
            self.reader = AnyReader([self.path], default_typestore=typestore)
            self.reader.open()
        except Exception as exc:  # AnyReaderError, ReaderError1/2, sqlite, yaml, …
            raise LogFormatError(f"{self.path}: not a readable ROS bag ({exc})") from exc
        self.ros2 = bool(self.reader.is2)
        self.ros2_store = typestore

    def __enter__(self) -> _Bag:
        return self

    def __exit__(self, *exc: object) -> None:
        self.reader.close()


def bag_channels(path: str | Path) -> dict[str, str]:
    """Topic → message type (``sensor_msgs/msg/LaserScan`` style) of every connection."""
    with _Bag(path) as bag:
        return {c.topic: c.msgtype for c in bag.reader.connections}


def bag_message_count(path: str | Path, topic: str) -> int:
    """Messages on ``topic``, from the bag's own index."""
    with _Bag(path) as bag:
        return sum(c.msgcount for c in bag.reader.connections if c.topic == topic)


def iter_bag_messages(path: str | Path, topics: set[str], stats: Any | None = None,
                      with_time: bool = False) -> Iterator[tuple]:
    """(topic, CDR payload[, log time s]) of the messages on ``topics`` in file order; a
    bag damaged part-way ends the stream (``stats.truncated``, with a warning)."""
    with _Bag(path) as bag:
        conns = [c for c in bag.reader.connections if c.topic in topics
                 and c.msgtype in SUPPORTED]
        if not conns:  # rosbags reads every connection when given none
            return
        try:
            for conn, t_ns, raw in bag.reader.messages(connections=conns):
                data = bytes(raw) if bag.ros2 else _ros1_to_cdr(bag, conn.msgtype, raw)
                yield (conn.topic, data, t_ns * 1e-9) if with_time else (conn.topic, data)
        except LogFormatError:
            raise
        except Exception as exc:  # a truncated or corrupt bag surfaces as many types
            if stats is None:
                raise LogFormatError(f"{path}: damaged ROS bag ({exc})") from exc
            if not stats.truncated:
                log.warning("%s: stopped reading at damage in the bag (%s)", path, exc)
            stats.truncated = True


def _ros1_to_cdr(bag: _Bag, msgtype: str, raw: bytes) -> bytes:
    """A ROS 1 message as ROS 2 CDR of the same type, field for field (headers lose
    ``seq``), so stamps, quaternions and ranges arrive bit for bit."""
    try:
        msg = bag.reader.deserialize(raw, msgtype)
        return bytes(bag.ros2_store.serialize_cdr(convert_message(msg, bag.ros2_store), msgtype))
    except Exception:  # undecodable: an empty payload, counted by the decoder downstream
        return b""


def convert_message(obj: Any, store) -> Any:
    """A message object as the type of the same name in ``store`` (ROS 1 ↔ ROS 2): fields
    copied recursively; a ROS 1 header's ``seq`` is dropped, or set to 0 when needed."""
    if isinstance(obj, list):
        return [convert_message(v, store) for v in obj]
    if isinstance(obj, np.ndarray) or not hasattr(obj, "__msgtype__"):
        return obj
    cls = store.types[obj.__msgtype__]
    return cls(**{name: convert_message(getattr(obj, name), store) if hasattr(obj, name) else 0
                  for name in cls.__dataclass_fields__})
