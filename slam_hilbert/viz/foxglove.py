"""``map.mcap`` for Foxglove: the map as ``foxglove.Grid`` (2D) or ``foxglove.PointCloud``
of occupied cells (3D), the trajectory as ``foxglove.PosesInFrame``, scans as
``foxglove.LaserScan`` placed by ``foxglove.FrameTransform``.

JSON-encoded channels with JSON-schema schemas named exactly as Foxglove's.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np

from ..geometry.se2 import yaw_to_quaternion
from ..geometry.se3 import matrix_to_quaternion
from ..io.files import McapFile
from .render2d import Raster

FLOAT32 = 7  # foxglove.NumericType

_TIME = {"type": "object", "properties": {"sec": {"type": "integer"},
                                          "nsec": {"type": "integer"}}}
_VEC = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_POSE = {"type": "object", "properties": {"position": _VEC, "orientation": _QUAT}}

SCHEMAS = {
    "foxglove.Grid": {
        "title": "foxglove.Grid", "type": "object",
        "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE,
            "column_count": {"type": "integer"},
            "cell_size": {"type": "object", "properties": {"x": {"type": "number"},
                                                           "y": {"type": "number"}}},
            "row_stride": {"type": "integer"}, "cell_stride": {"type": "integer"},
            "fields": {"type": "array", "items": {"type": "object", "properties": {
                "name": {"type": "string"}, "offset": {"type": "integer"},
                "type": {"type": "integer"}}}},
            "data": {"type": "string", "contentEncoding": "base64"},
        },
    },
    "foxglove.PosesInFrame": {
        "title": "foxglove.PosesInFrame", "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                       "poses": {"type": "array", "items": _POSE}},
    },
    "foxglove.FrameTransform": {
        "title": "foxglove.FrameTransform", "type": "object",
        "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                       "child_frame_id": {"type": "string"}, "translation": _VEC,
                       "rotation": _QUAT},
    },
    "foxglove.PointCloud": {
        "title": "foxglove.PointCloud", "type": "object",
        "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE,
            "point_stride": {"type": "integer"},
            "fields": {"type": "array", "items": {"type": "object", "properties": {
                "name": {"type": "string"}, "offset": {"type": "integer"},
                "type": {"type": "integer"}}}},
            "data": {"type": "string", "contentEncoding": "base64"},
        },
    },
    "foxglove.LaserScan": {
        "title": "foxglove.LaserScan", "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE,
                       "start_angle": {"type": "number"}, "end_angle": {"type": "number"},
                       "ranges": {"type": "array", "items": {"type": "number"}},
                       "intensities": {"type": "array", "items": {"type": "number"}}},
    },
}


def _time(t: float) -> dict:
    ns = round(t * 1e9)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _pose3d(T: np.ndarray) -> dict:
    q = matrix_to_quaternion(T[:3, :3])
    return {"position": dict(zip("xyz", (float(v) for v in T[:3, 3]), strict=True)),
            "orientation": dict(zip("xyzw", (float(v) for v in q), strict=True))}


def _pose(p: np.ndarray) -> dict:
    q = yaw_to_quaternion(np.array([p[2]]))[0]
    return {"position": {"x": float(p[0]), "y": float(p[1]), "z": 0.0},
            "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]),
                            "w": float(q[3])}}


class FoxgloveWriter(McapFile):
    """Writes JSON Foxglove messages; one channel per topic."""

    def __init__(self, path: str | Path) -> None:
        super().__init__(path, "", 1 << 20)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}

    def write(self, topic: str, schema: str, t: float, msg: dict) -> None:
        if topic not in self._channels:
            if schema not in self._schemas:
                self._schemas[schema] = self._w.register_schema(
                    schema, "jsonschema", json.dumps(SCHEMAS[schema]).encode())
            self._channels[topic] = self._w.register_channel(topic, "json", self._schemas[schema])
        ns = round(t * 1e9)
        self._w.add_message(self._channels[topic], log_time=ns, publish_time=ns,
                            data=json.dumps(msg).encode())

    def grid(self, t: float, raster: Raster, topic: str = "/map", frame: str = "map") -> None:
        """Occupancy as float32 cells, row-major from the bottom-left cell."""
        _h, w = raster.prob.shape
        data = np.ascontiguousarray(raster.prob, dtype="<f4").tobytes()
        self.write(topic, "foxglove.Grid", t, {
            "timestamp": _time(t), "frame_id": frame,
            "pose": _pose(np.array([raster.origin[0], raster.origin[1], 0.0])),
            "column_count": w, "cell_size": {"x": raster.resolution, "y": raster.resolution},
            "row_stride": 4 * w, "cell_stride": 4,
            "fields": [{"name": "occupancy", "offset": 0, "type": FLOAT32}],
            "data": base64.b64encode(data).decode(),
        })

    def point_cloud(self, t: float, points: np.ndarray, values: np.ndarray,
                    value_name: str = "occupancy", topic: str = "/map",
                    frame: str = "map") -> None:
        """Points ``(N, 3)`` with one float32 field ``value_name`` per point (x, y, z and
        the value packed as four float32)."""
        packed = np.column_stack([points, values]).astype("<f4")
        self.write(topic, "foxglove.PointCloud", t, {
            "timestamp": _time(t), "frame_id": frame, "pose": _pose(np.zeros(3)),
            "point_stride": 16,
            "fields": [{"name": n, "offset": 4 * i, "type": FLOAT32}
                       for i, n in enumerate(("x", "y", "z", value_name))],
            "data": base64.b64encode(packed.tobytes()).decode()})

    def poses(self, t: float, poses: np.ndarray, topic: str = "/trajectory",
              frame: str = "map") -> None:
        """Planar poses ``(N, 3)`` or 3D transforms ``(N, 4, 4)``."""
        as_dict = _pose3d if np.ndim(poses) == 3 else _pose
        self.write(topic, "foxglove.PosesInFrame", t, {
            "timestamp": _time(t), "frame_id": frame, "poses": [as_dict(p) for p in poses]})

    def transform(self, t: float, parent: str, child: str, pose: np.ndarray) -> None:
        q = yaw_to_quaternion(np.array([pose[2]]))[0]
        self.write("/tf", "foxglove.FrameTransform", t, {
            "timestamp": _time(t), "parent_frame_id": parent, "child_frame_id": child,
            "translation": {"x": float(pose[0]), "y": float(pose[1]), "z": 0.0},
            "rotation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]),
                         "w": float(q[3])}})

    def scan(self, t: float, ranges: np.ndarray, angle_min: float, angle_increment: float,
             frame: str = "laser", topic: str = "/scan") -> None:
        r = np.where(np.isfinite(ranges), ranges, 0.0)
        self.write(topic, "foxglove.LaserScan", t, {
            "timestamp": _time(t), "frame_id": frame, "pose": _pose(np.zeros(3)),
            "start_angle": float(angle_min),
            "end_angle": float(angle_min + angle_increment * (len(r) - 1)),
            "ranges": r.tolist(), "intensities": []})
