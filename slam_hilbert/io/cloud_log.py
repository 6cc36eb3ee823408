"""3D logs: ``sensor_msgs/PointCloud2`` clouds placed by the log's own transforms.

The sensor pose at a cloud's stamp comes from the transform tree of ``/tf`` and
``/tf_static`` (full 3D: e.g. map → odom → base_link → lidar), with a
``nav_msgs/Odometry`` track added as its frame → child edge when ``/tf`` does not carry
that edge. The fixed frame is the root of the sensor frame's tree (``map`` if the log
has one above ``odom``). Clouds the tree cannot place at their stamp are skipped and
counted; so are undecodable clouds and clouds without a finite point.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import LogFormatError, SlamHilbertError, TopicError
from ..geometry.se3 import interpolate_transform, invert
from ..sensors.cloud import CloudRecord
from ..telemetry import Skip
from .mcap_index import GROUND_TRUTH_TOPIC, _attachments, _listing, pick_topic
from .mcap_records import ReadStats, in_stamp_order, iter_messages, list_channels
from .pointcloud2 import decode_point_cloud2
from .ros2_msgs import (
    LASER_SCAN,
    ODOMETRY,
    POINT_CLOUD2,
    TF_MESSAGE,
    decode_odometry3d,
    decode_tf3d,
)

log = logging.getLogger(__name__)

WORLD3D_ATTACHMENT = "world3d.json"
VOXEL_WORLD_ATTACHMENT = "world3d_voxels.npz"  # a sim.voxel_world.VoxelWorld
BASE_FRAME = "base_link"
REORDER_BYTES = 64 << 20  # decoded clouds held to restore stamp order, at most (~30 of a
# 64-beam lidar: 3 s at 10 Hz; 256 of them held 0.5 GB)


@dataclass
class _Track:
    parent: str
    times: list = field(default_factory=list)
    translations: list = field(default_factory=list)
    quaternions: list = field(default_factory=list)


class TransformTree:
    """Frames joined by timed transforms (each child has one parent, as in tf2).

    ``add`` records ``T_parent_child`` at a stamp (static transforms hold at all times);
    ``lookup(target, source, t)`` is ``T_target_source`` at ``t``, dynamic edges
    interpolated (linear translation, slerp rotation), None where an edge does not cover
    ``t`` or the frames are not connected."""

    def __init__(self) -> None:
        self._tracks: dict[str, _Track] = {}
        self._static: set[str] = set()
        self._arrays: dict[str, tuple[np.ndarray, ...]] = {}

    def add(self, stamp: float, parent: str, child: str, translation: np.ndarray,
            quaternion: np.ndarray, static: bool = False) -> None:
        if not (np.isfinite(translation).all() and np.isfinite(quaternion).all()
                and np.linalg.norm(quaternion) > 1e-9):
            raise LogFormatError(f"transform {parent} -> {child} is not finite")
        track = self._tracks.get(child)
        if track is None or (static and child not in self._static):
            track = self._tracks[child] = _Track(parent)
        elif track.parent != parent:
            raise LogFormatError(f"frame {child} has two parents ({track.parent}, {parent})")
        if static:
            self._static.add(child)
            track.times, track.translations, track.quaternions = [0.0], [translation], [
                quaternion]
        elif child not in self._static:
            track.times.append(stamp)
            track.translations.append(translation)
            track.quaternions.append(quaternion)
        self._arrays.pop(child, None)

    def has_edge(self, parent: str, child: str) -> bool:
        return child in self._tracks and self._tracks[child].parent == parent

    def parent(self, frame: str) -> str | None:
        track = self._tracks.get(frame)
        return track.parent if track else None

    def chain(self, frame: str) -> list[str]:
        """``frame`` and its ancestors up to the root; a cycle (frames that are each
        other's ancestors, which tf2 forbids) is a ``LogFormatError`` naming it."""
        chain = [frame]
        while (p := self.parent(chain[-1])) is not None:
            if p in chain:
                loop = " -> ".join([*chain[chain.index(p):], p])
                raise LogFormatError(f"the transform tree has a cycle ({loop})")
            chain.append(p)
        return chain

    def root(self, frame: str) -> str:
        return self.chain(frame)[-1]

    def _edge(self, child: str, t: float) -> np.ndarray | None:
        if child not in self._arrays:
            tr = self._tracks[child]
            order = np.argsort(np.asarray(tr.times, float), kind="stable")
            times = np.asarray(tr.times, float)[order]
            keep = np.concatenate([[True], np.diff(times) > 0])  # repeated stamps: first
            self._arrays[child] = (times[keep], np.asarray(tr.translations, float)[order][keep],
                                   np.asarray(tr.quaternions, float)[order][keep])
        return interpolate_transform(t, *self._arrays[child])

    def _to_root(self, frame: str, t: float) -> tuple[str, np.ndarray] | None:
        """(root, T_root_frame) at ``t``; None where an edge does not cover ``t`` or the
        chain runs into a cycle."""
        try:
            chain = self.chain(frame)
        except LogFormatError:
            return None
        T = np.eye(4)
        for child in chain[:-1]:
            edge = self._edge(child, t)
            if edge is None:
                return None
            T = edge @ T
        return chain[-1], T

    def lookup(self, target: str, source: str, t: float) -> np.ndarray | None:
        """``T_target_source`` at ``t``; None when not connected, not covered at ``t``,
        or when either chain runs into a cycle."""
        a, b = self._to_root(source, t), self._to_root(target, t)
        if a is None or b is None or a[0] != b[0]:
            return None
        return invert(b[1]) @ a[1]


@dataclass
class CloudLogIndex:
    """Topics of a 3D log, its transform tree and fixed frame, and ground truth."""

    path: Path
    cloud_topic: str
    pose_source: str
    tree: TransformTree
    ground_truth_times: np.ndarray
    ground_truth_poses: np.ndarray  # (K, 7): x y z qx qy qz qw of base_link
    attachments: dict[str, bytes]
    warnings: list[str] = field(default_factory=list)  # what the reading found amiss


def is_cloud_log(path: str | Path) -> bool:
    """Whether a log carries PointCloud2 and no LaserScan (so it is mapped in 3D)."""
    try:
        schemas = set(list_channels(Path(path)).values())
    except (SlamHilbertError, OSError):  # unreadable: the 2D reader reports it
        return False
    return POINT_CLOUD2 in schemas and LASER_SCAN not in schemas


def index_cloud_log(path: str | Path, cloud_topic: str | None = None,
                    odom_topic: str | None = None, stats: ReadStats | None = None
                    ) -> CloudLogIndex:
    """First pass: choose the cloud topic, build the transform tree, load ground truth."""
    path = Path(path)
    stats = stats if stats is not None else ReadStats()
    channels = list_channels(path)
    topic = pick_topic(channels, POINT_CLOUD2, "/points", cloud_topic, path)
    if topic is None:
        raise TopicError(f"{path}: no {POINT_CLOUD2} channel; topics: {_listing(channels)}")
    odom_t = pick_topic(channels, ODOMETRY, "/odom", odom_topic, path,
                        exclude=(GROUND_TRUTH_TOPIC,))
    tf_topics = {t for t in ("/tf", "/tf_static") if channels.get(t) == TF_MESSAGE}
    tree = TransformTree()
    odom, gt = [], []
    for t_name, data in iter_messages(path, tf_topics | {t for t in (odom_t, GROUND_TRUTH_TOPIC)
                                                          if t}, stats):
        try:
            if t_name in tf_topics:
                for stamp, parent, child, trans, quat in decode_tf3d(data, f"{path} {t_name}"):
                    tree.add(stamp, parent, child, trans, quat, static=t_name == "/tf_static")
            else:
                stamp, frame, child, pose, _v = decode_odometry3d(data, f"{path} {t_name}")
                (odom if t_name == odom_t else gt).append((stamp, frame, child, pose))
        except LogFormatError as exc:
            stats.skipped[Skip.UNDECODABLE_ODOMETRY] += 1
            log.debug("%s", exc)
    source = "tf"
    warnings: list[str] = []
    if odom and not tree.has_edge(odom[0][1], odom[0][2]):
        if odom[0][2] != BASE_FRAME:
            warnings.append(f"{odom_t} is the odometry of frame {odom[0][2]!r}, not "
                            f"{BASE_FRAME!r}: not used (publish it for {BASE_FRAME}, or TF "
                            f"{odom[0][2]} -> {BASE_FRAME})")
        else:
            for stamp, frame, child, pose in odom:
                q = np.asarray(pose[3:], float)
                if not (np.isfinite(pose).all() and np.linalg.norm(q) > 1e-6):
                    stats.skipped[Skip.NONFINITE_ODOMETRY] += 1  # NaN, or no rotation at all
                    continue
                tree.add(stamp, frame, child, np.array(pose[:3]), q / np.linalg.norm(q))
            source = f"odometry {odom_t}"
    gtrack = np.array([(s, *p) for s, _f, _c, p in gt], float).reshape(-1, 8)
    gtrack = gtrack[np.isfinite(gtrack).all(axis=1)]
    gtrack = gtrack[np.argsort(gtrack[:, 0], kind="stable")]
    return CloudLogIndex(path, topic, source, tree, gtrack[:, 0], gtrack[:, 1:],
                         _attachments(path), warnings)


def read_clouds(path: str | Path, index: CloudLogIndex, stats: ReadStats | None = None,
                reorder_window: int = 64, max_points: int = 2_000_000
                ) -> Iterator[CloudRecord]:
    """The clouds of a 3D log in stamp order, each placed in the fixed frame; skips
    counted in ``stats.skipped`` (reasons ``telemetry.Skip``)."""
    path = Path(path)
    stats = stats if stats is not None else ReadStats()
    last = -np.inf
    tree = index.tree
    cycles: set[str] = set()
    unmounted: set[str] = set()

    def emit(msg) -> Iterator[CloudRecord]:
        nonlocal last
        if msg.stamp <= last:
            stats.skipped[Skip.OUT_OF_ORDER if msg.stamp < last else Skip.DUPLICATE_SCAN] += 1
            return
        last = msg.stamp
        if msg.non_finite:
            stats.skipped[Skip.NONFINITE_POINTS] += msg.non_finite
        if len(msg.points) == 0:
            stats.skipped[Skip.EMPTY_SCAN] += 1
            return
        frame = msg.frame_id or "lidar"
        try:
            fixed = tree.root(frame)
        except LogFormatError as exc:
            stats.skipped[Skip.TRANSFORM_CYCLE] += 1
            if frame not in cycles:
                cycles.add(frame)
                log.warning("%s: clouds in frame %s cannot be placed: %s", path, frame, exc)
            return
        sensor = tree.lookup(fixed, frame, msg.stamp)
        if sensor is None or fixed == frame:
            stats.skipped[Skip.NO_TRANSFORM] += 1
            return
        base = tree.lookup(fixed, BASE_FRAME, msg.stamp)
        mount = tree.lookup(BASE_FRAME, frame, msg.stamp)
        if mount is None and tree.parent(BASE_FRAME) is not None and frame not in unmounted:
            unmounted.add(frame)  # a robot frame the sensor's chain does not reach
            index.warnings.append(
                f"clouds in frame {frame!r} do not reach {BASE_FRAME!r} through TF: they are "
                f"mapped from the sensor's own pose and the trajectory is the sensor's, not "
                f"{BASE_FRAME}'s (publish {BASE_FRAME} -> {frame} on /tf_static)")
            log.warning("%s: %s", path, index.warnings[-1])
        odom_frame = tree.parent(BASE_FRAME)
        odom = (tree.lookup(odom_frame, BASE_FRAME, msg.stamp)
                if odom_frame is not None and mount is not None else None)
        stats.scans += 1
        yield CloudRecord(msg.stamp, msg.points, frame, sensor,
                          base if base is not None else sensor,
                          mount if mount is not None else np.eye(4), odom, msg.times)

    def decoded() -> Iterator:
        for _topic, data in iter_messages(path, {index.cloud_topic}, stats):
            try:
                msg = decode_point_cloud2(data, f"{path} {index.cloud_topic}")
            except LogFormatError as exc:
                stats.skipped[Skip.UNDECODABLE_SCAN] += 1
                log.debug("%s", exc)
                continue
            if len(msg.points) > max_points:
                stats.skipped[Skip.TOO_MANY_BEAMS] += 1
                continue
            yield msg

    for msg in in_stamp_order(decoded(), reorder_window, REORDER_BYTES, _cloud_bytes):
        yield from emit(msg)


def _cloud_bytes(msg) -> int:
    return msg.points.nbytes + (msg.times.nbytes if msg.times is not None else 0)


def ground_truth_transform(index: CloudLogIndex, t: float) -> np.ndarray | None:
    """base_link's true pose (4×4) at ``t`` from ``/ground_truth``, if the log has it."""
    if not len(index.ground_truth_times):
        return None
    p = index.ground_truth_poses
    return interpolate_transform(t, index.ground_truth_times, p[:, :3], p[:, 3:])
