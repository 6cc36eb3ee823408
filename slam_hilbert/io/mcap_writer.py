"""Writing MCAP logs in the project's input layout (ROS 2 CDR; see CONTRACT.md)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from .files import McapFile
from .ros2_msgs import (
    LASER_SCAN,
    MSGDEFS,
    ODOMETRY,
    POINT_CLOUD2,
    TF_MESSAGE,
    encode_laser_scan,
    encode_odometry,
    encode_tf,
    encode_tf3d,
)


class LogWriter(McapFile):
    """Writes an MCAP log in the input layout; use as a context manager."""

    def __init__(self, path: str | Path, chunk_size: int = 1 << 18, compress: bool = True
                 ) -> None:
        # 256 KiB chunks: a log cut short loses at most one chunk of messages
        super().__init__(path, "ros2", chunk_size, compress)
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

    def write_raw(self, topic: str, datatype: str, stamp: float, data: bytes) -> None:
        """A message already in CDR (``datatype`` one of ``ros2_msgs.MSGDEFS``)."""
        self._add(topic, datatype, stamp, data)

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

    def write_tf3d(self, stamp: float, parent: str, child: str, translation: np.ndarray,
                   quaternion: np.ndarray, topic: str = "/tf") -> None:
        """A 3D transform (translation (3,), quaternion x y z w) on ``topic``."""
        self._add(topic, TF_MESSAGE, stamp,
                  encode_tf3d([(stamp, parent, child, translation, quaternion)]))

    def write_cloud(self, stamp: float, points: np.ndarray, frame_id: str = "lidar",
                    topic: str = "/points", height: int = 1,
                    extra: dict[str, np.ndarray] | None = None) -> None:
        """A PointCloud2 of float32 x y z (NaN rows kept: ``is_dense`` false) and the
        ``extra`` fields (name → ``(N,)`` array of its own dtype, e.g. a point time)."""
        from .pointcloud2 import encode_point_cloud2

        self._add(topic, POINT_CLOUD2, stamp,
                  encode_point_cloud2(stamp, frame_id, points, extra=extra, height=height))

    def write_mount(self, stamp: float, mount: np.ndarray, laser_frame: str = "laser") -> None:
        """Static base_link → laser transform on ``/tf_static``."""
        self.write_tf(stamp, "base_link", laser_frame, mount, topic="/tf_static")

    def write_attachment(self, name: str, data: bytes, media_type: str = "application/json",
                         stamp: float = 0.0) -> None:
        t = round(stamp * 1e9)
        self._w.add_attachment(t, t, name, media_type, data)

    def write_metadata(self, name: str, data: dict[str, str]) -> None:
        self._w.add_metadata(name, data)
