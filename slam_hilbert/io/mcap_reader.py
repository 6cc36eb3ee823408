"""Streaming the scans of an MCAP log in stamp order, each with its odometry pose.

Scans pass a bounded reorder window (messages may be out of order in the file) and get the
odometry pose interpolated in SE(2) at their stamp; malformed scans and scans the
odometry does not cover are skipped and counted by reason (``telemetry.Skip``).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import LogFormatError
from ..geometry.se2 import interpolate_pose
from ..sensors.scan import LaserScan, ScanRecord
from ..telemetry import Skip
from .mcap_index import LogIndex, index_log
from .mcap_records import ReadStats, in_stamp_order, iter_messages
from .ros2_msgs import ScanMsg, decode_laser_scan


class ScanCache:
    """The decoded scans of one read of a log, kept for a second pass over it (the replay
    after the odometry offset estimate) so that it neither reads nor decodes the file
    again. Kept up to ``max_bytes`` of ranges, and only from a read that met no damage
    and no undecodable scan (whose counts and warning the second pass must give itself);
    otherwise the second pass reads the file as usual."""

    def __init__(self, max_bytes: float = 128 * 2**20) -> None:
        self.max_bytes = max_bytes
        self._messages: list[ScanMsg] | None = []
        self._bytes = 0
        self._complete = False

    def fill(self, messages: Iterator[ScanMsg], stats: ReadStats) -> Iterator[ScanMsg]:
        """Pass ``messages`` (the first read's) through, keeping a compact copy of each."""
        for msg in messages:
            if self._messages is not None:
                self._bytes += msg.ranges.nbytes
                if self._bytes > self.max_bytes:
                    self._messages = None
                else:
                    self._messages.append(replace(msg, ranges=msg.ranges.copy(),
                                                  intensities=_NO_INTENSITIES))
            yield msg
        self._complete = (self._messages is not None and not stats.truncated
                          and not stats.skipped[Skip.UNDECODABLE_SCAN])

    def take(self) -> list[ScanMsg] | None:
        """The kept scans of a whole, clean read (handed over once), else None."""
        if not self._complete:
            return None
        messages, self._messages, self._complete = self._messages, None, False
        return messages


_NO_INTENSITIES = np.zeros(0, dtype=np.float32)


def _drain(messages: list[ScanMsg]) -> Iterator[ScanMsg]:
    """The messages in order, each let go as it is handed on (the records hold their
    own ranges)."""
    messages.reverse()
    while messages:
        yield messages.pop()


def read_log(path: str | Path, scan_topic: str | None = None, odom_topic: str | None = None,
             reorder_window: int = 256, max_odom_gap: float = 5.0,
             stats: ReadStats | None = None, index: LogIndex | None = None,
             odom_time_offset: float = 0.0, max_range: float = 100.0,
             max_beams: int = 20000, cache: ScanCache | None = None,
             scans: list[ScanMsg] | None = None) -> Iterator[ScanRecord]:
    """Stream the scans of an MCAP log in stamp order with their odometry poses.

    Odometry is interpolated at scan stamp + ``odom_time_offset`` seconds (for logs whose
    odometry and laser clocks disagree; ``slam.odom_lag`` estimates it from the scans).

    Scans outside the odometry track, inside an odometry gap longer than ``max_odom_gap``
    seconds, older than the reorder window allows, repeating an earlier scan's stamp,
    with more than ``max_beams`` beams, or malformed are skipped and counted in
    ``stats.skipped``. Returns beyond ``max_range`` m (or the scan's own range_max) are
    no-returns, which bounds the free space any beam can add to the map.

    This read keeps its decoded scans in ``cache`` for a second pass, which reads them
    instead of the file as ``scans`` (``ScanCache.take()``; None: read the file). The
    records are the same either way.
    """
    path = Path(path)
    stats = stats if stats is not None else ReadStats()
    idx = index or index_log(path, scan_topic, odom_topic, stats)
    last = -np.inf
    last_used = np.nan

    def emit(msg) -> Iterator[ScanRecord]:
        nonlocal last, last_used
        if msg.stamp < last:
            stats.skipped[Skip.OUT_OF_ORDER] += 1
            return
        last = msg.stamp
        if msg.stamp == last_used:
            stats.skipped[Skip.DUPLICATE_SCAN] += 1
            return
        if len(msg.ranges) > max_beams:
            stats.skipped[Skip.TOO_MANY_BEAMS] += 1
            return
        rec = _to_record(msg, idx, stats, max_odom_gap, odom_time_offset, max_range)
        if rec is not None:
            last_used = msg.stamp
            stats.scans += 1
            yield rec

    def decoded() -> Iterator:
        for _topic, data in iter_messages(path, {idx.scan_topic}, stats):
            try:
                yield decode_laser_scan(data, f"{path} {idx.scan_topic}")
            except LogFormatError:
                stats.skipped[Skip.UNDECODABLE_SCAN] += 1

    if scans is not None:
        source: Iterator[ScanMsg] = _drain(scans)
    elif cache is not None:
        source = cache.fill(decoded(), stats)
    else:
        source = decoded()
    for msg in in_stamp_order(source, reorder_window):
        yield from emit(msg)


def _to_record(msg, idx: LogIndex, stats: ReadStats, max_gap: float,
               offset: float = 0.0, max_range: float = 100.0) -> ScanRecord | None:
    n = len(msg.ranges)
    if n == 0:
        stats.skipped[Skip.EMPTY_SCAN] += 1
        return None
    if not (np.isfinite(msg.angle_increment) and msg.angle_increment != 0
            and np.isfinite(msg.angle_min)):
        stats.skipped[Skip.BAD_ANGLE_INCREMENT] += 1
        return None
    expected_max = msg.angle_min + msg.angle_increment * (n - 1)
    if abs(expected_max - msg.angle_max) > abs(msg.angle_increment) * 0.5 + 1e-5:
        stats.skipped[Skip.BEAM_COUNT_MISMATCH] += 1
        return None
    ranges = msg.ranges.astype(np.float64)
    rm = float(msg.range_max)
    range_max = max_range if math.isnan(rm) else min(rm, max_range)  # a NaN range_max: the cap
    # (comparisons with NaN are False and raise no warning)
    if not (np.isfinite(ranges) & (ranges >= msg.range_min) & (ranges <= range_max)).any():
        stats.skipped[Skip.NO_VALID_RANGE] += 1
        return None
    t = msg.stamp + offset
    ot = idx.odom_times
    if t < ot[0] or t > ot[-1]:
        stats.skipped[Skip.OUTSIDE_ODOMETRY] += 1
        return None
    i = np.searchsorted(ot, t)
    if 0 < i < len(ot) and ot[i] - ot[i - 1] > max_gap:
        stats.skipped[Skip.ODOMETRY_GAP] += 1
        return None
    pose = interpolate_pose(t, ot, idx.odom_poses)
    scan = LaserScan(msg.stamp, ranges, float(msg.angle_min), float(msg.angle_increment),
                     float(msg.range_min), range_max, msg.frame_id)
    return ScanRecord(scan, pose, idx.mount)
