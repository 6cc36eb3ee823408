"""Clock offset between a log's laser and its odometry, estimated from the scans alone.

When the two clocks disagree by δ seconds, the odometry rotation between two scans is
taken over the wrong interval, which shows in turns (most where the turn rate changes).
Consecutive scans taken while turning are matched to each other (point-to-line ICP); δ is
the offset at which the odometry's rotation between ``t1 + δ`` and ``t2 + δ`` agrees
best with the matched rotations (a robust mean of the absolute differences).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from ..geometry import between, interpolate_poses, transform_points, wrap_angle
from ..io.mcap_log import ScanRecord
from .scan_matching import PointMap, icp

log = logging.getLogger(__name__)


@dataclass
class OffsetEstimate:
    """The estimated offset (s, added to scan stamps), its cost curve and evidence."""

    offset: float
    offsets: np.ndarray
    cost_deg: np.ndarray  # robust mean |rotation difference| per candidate offset
    pairs: int  # matched scan pairs the estimate rests on
    reliable: bool  # enough pairs and a clear minimum


def estimate_odom_time_offset(records: Iterable[ScanRecord], odom_times: np.ndarray,
                              odom_poses: np.ndarray, max_offset: float = 0.3,
                              step: float = 0.01, min_turn: float = np.radians(2.0),
                              max_pairs: int = 400, min_pairs: int = 30,
                              clip_deg: float = 3.0) -> OffsetEstimate:
    """Estimate the odometry time offset from consecutive scan pairs taken in turns.

    ``records``: scans in stamp order with the odometry looked up at offset zero;
    ``odom_times`` / ``odom_poses``: the odometry track (s; x, y, θ). Candidate offsets
    span ±``max_offset`` s in ``step``; a pair counts when the odometry turns by at least
    ``min_turn`` rad between its scans. The estimate is the best candidate: ``step`` is
    its resolution (on logs without an offset, sub-step refinement only adds noise). At
    most ``max_pairs`` pairs (evenly spread) are matched. It is ``reliable`` with at least
    ``min_pairs`` matched pairs and a clear minimum: a cost below 80 % of the median cost
    over the candidates.
    """
    offsets = np.round(np.arange(-max_offset, max_offset + 1e-9, step), 6)
    stamps, clouds = [], []
    for rec in records:
        stamps.append(rec.scan.stamp)
        clouds.append(transform_points(rec.mount, rec.scan.endpoints()))
    stamps_a = np.asarray(stamps)
    zero = OffsetEstimate(0.0, offsets, np.zeros(len(offsets)), 0, False)
    if len(stamps_a) < 2:
        return zero
    t1, t2 = stamps_a[:-1], stamps_a[1:]
    turn = np.stack([_odometry_rotation(t1 + d, t2 + d, odom_times, odom_poses)
                     for d in offsets])  # (offsets, pairs)
    turning = np.flatnonzero(np.abs(turn).max(0) >= min_turn)
    if len(turning) > max_pairs:
        turning = turning[np.linspace(0, len(turning) - 1, max_pairs).astype(int)]
    measured, used = [], []
    for i in turning:
        a, b = clouds[i], clouds[i + 1]
        if len(a) < 30 or len(b) < 30:
            continue
        guess = between(*interpolate_poses(np.array([t1[i], t2[i]]), odom_times, odom_poses))
        res = icp(b, PointMap(a), guess, max_distance=0.3)
        if res.converged and not res.degenerate and res.inlier_fraction >= 0.8 \
                and res.rms <= 0.03:
            measured.append(res.pose[2])
            used.append(i)
    if len(used) < 2:
        return zero
    diff = np.degrees(np.abs(wrap_angle(turn[:, used] - np.asarray(measured)[None, :])))
    cost = np.minimum(diff, clip_deg).mean(1)
    best = int(np.argmin(cost))
    offset = float(offsets[best])  # to the grid: finer steps are below what pairs resolve
    reliable = len(used) >= min_pairs and cost[best] < 0.8 * float(np.median(cost))
    return OffsetEstimate(offset, offsets, cost, len(used), bool(reliable))


def _odometry_rotation(t1: np.ndarray, t2: np.ndarray, times: np.ndarray,
                       poses: np.ndarray) -> np.ndarray:
    """Heading change (rad) of the odometry between stamps ``t1`` and ``t2``."""
    return wrap_angle(interpolate_poses(t2, times, poses)[:, 2]
                      - interpolate_poses(t1, times, poses)[:, 2])
