"""Clock offset between a log's laser and its odometry, estimated from the scans alone.

When the two clocks disagree by δ seconds, the odometry rotation between two scans is
taken over the wrong interval, which shows in turns (most where the turn rate changes).
Consecutive scans taken while turning are matched to each other (point-to-line ICP); δ is
the offset at which the odometry's rotation between ``t1 + δ`` and ``t2 + δ`` agrees
best with the matched rotations (a robust mean of the absolute differences).
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import InputConfig
from ..geometry.se2 import between, interpolate_poses, transform_points, wrap_angle
from ..io.mcap_index import LogIndex
from ..io.mcap_reader import ScanCache, read_log
from ..io.mcap_records import ReadStats
from ..sensors.scan import ScanRecord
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
                              step: float = 0.01, min_gap: float = 0.15,
                              min_turn: float = np.radians(2.0), max_pairs: int = 400,
                              min_pairs: int = 30, clip_deg: float = 3.0) -> OffsetEstimate:
    """Estimate the odometry time offset from scan pairs taken in turns.

    ``records``: scans in stamp order with the odometry looked up at offset zero;
    ``odom_times`` / ``odom_poses``: the odometry track (s; x, y, θ). Each scan is paired
    with the first scan at least ``min_gap`` s later (so fast lasers give pairs as wide as
    slow ones); a pair counts when the odometry turns by at least ``min_turn`` rad between
    its scans at some candidate offset (±``max_offset`` s in ``step``). At most
    ``max_pairs`` of them, spread evenly over the log, are matched; memory stays bounded
    on long logs (the kept pairs are thinned by halves as the log goes on). The estimate
    is the best candidate: ``step`` is its resolution (on logs without an offset,
    sub-step refinement only adds noise). It is ``reliable`` with at least ``min_pairs``
    matched pairs and a clear minimum: a cost below 80 % of the median cost over the
    candidates.
    """
    offsets = np.round(np.arange(-max_offset, max_offset + 1e-9, step), 6)
    picker = _PairPicker(offsets, odom_times, odom_poses, min_turn, max_pairs)
    recent: deque[tuple[float, ScanRecord]] = deque()
    for rec in records:
        t = rec.scan.stamp
        while recent and recent[0][0] + min_gap <= t:
            t0, r0 = recent.popleft()
            picker.offer(t0, t, r0, rec)
        recent.append((t, rec))
    pairs = picker.pairs()
    measured, turns = [], []
    for t1, t2, r1, r2, turn in pairs:  # the clouds of the kept pairs only
        a, b = (transform_points(r.mount, r.scan.endpoints()) for r in (r1, r2))
        if len(a) < 30 or len(b) < 30:
            continue
        guess = between(*interpolate_poses(np.array([t1, t2]), odom_times, odom_poses))
        res = icp(b, PointMap(a), guess, max_distance=0.3)
        if res.converged and not res.degenerate and res.inlier_fraction >= 0.8 \
                and res.rms <= 0.03:
            measured.append(res.pose[2])
            turns.append(turn)
    if len(measured) < 2:
        return OffsetEstimate(0.0, offsets, np.zeros(len(offsets)), len(measured), False)
    diff = np.degrees(np.abs(wrap_angle(np.array(turns).T - np.asarray(measured)[None, :])))
    cost = np.minimum(diff, clip_deg).mean(1)
    best = int(np.argmin(cost))
    reliable = len(measured) >= min_pairs and cost[best] < 0.8 * float(np.median(cost))
    return OffsetEstimate(float(offsets[best]), offsets, cost, len(measured), bool(reliable))


class _PairPicker:
    """Keeps an evenly spread, bounded subset of the scan pairs taken in turns.

    Pairs are judged in batches (the odometry's heading change at every candidate
    offset, vectorised); every ``stride``-th turning pair is kept, and when more than
    twice ``max_pairs`` are held, every other one is dropped and the stride doubles."""

    def __init__(self, offsets: np.ndarray, times: np.ndarray, poses: np.ndarray,
                 min_turn: float, max_pairs: int, batch: int = 512) -> None:
        self.offsets, self.times, self.poses = offsets, times, poses
        self.min_turn, self.max_pairs, self.batch = min_turn, max_pairs, batch
        self.pending: list[tuple[float, float, ScanRecord, ScanRecord]] = []
        self.kept: list[tuple] = []
        self.stride, self.seen = 1, 0

    def offer(self, t1: float, t2: float, a: ScanRecord, b: ScanRecord) -> None:
        self.pending.append((t1, t2, a, b))
        if len(self.pending) >= self.batch:
            self._judge()

    def _judge(self) -> None:
        if not self.pending:
            return
        t1 = np.array([p[0] for p in self.pending])
        t2 = np.array([p[1] for p in self.pending])
        d = self.offsets[None, :]
        turn = _odometry_rotation((t1[:, None] + d).ravel(), (t2[:, None] + d).ravel(),
                                  self.times, self.poses).reshape(len(t1), -1)  # (pairs, offsets)
        for i in np.flatnonzero(np.abs(turn).max(1) >= self.min_turn):
            if self.seen % self.stride == 0:
                self.kept.append((*self.pending[i], turn[i]))
            self.seen += 1
            if len(self.kept) > 2 * self.max_pairs:
                self.kept = self.kept[::2]
                self.stride *= 2
        self.pending = []

    def pairs(self) -> list[tuple]:
        """The kept pairs ``(t1, t2, scan1, scan2, turn per offset)``, at most
        ``max_pairs``, evenly spread."""
        self._judge()
        if len(self.kept) > self.max_pairs:
            pick = np.linspace(0, len(self.kept) - 1, self.max_pairs).astype(int)
            return [self.kept[i] for i in pick]
        return self.kept


def _odometry_rotation(t1: np.ndarray, t2: np.ndarray, times: np.ndarray,
                       poses: np.ndarray) -> np.ndarray:
    """Heading change (rad) of the odometry between stamps ``t1`` and ``t2``."""
    return wrap_angle(interpolate_poses(t2, times, poses)[:, 2]
                      - interpolate_poses(t1, times, poses)[:, 2])


def resolve_odom_time_offset(log_path: str | Path, idx: LogIndex, cfg: InputConfig,
                             cache: ScanCache | None = None) -> float:
    """``odom_time_offset`` in seconds: the configured number, or with ``"auto"`` the
    estimate from the log's own scans, zero when it is not reliable. The estimate's read
    fills ``cache`` (for the replay's read that follows)."""
    value = cfg.odom_time_offset
    if not isinstance(value, str):
        return float(value)
    records = read_log(log_path, reorder_window=cfg.reorder_window,
                       max_odom_gap=cfg.max_odom_gap, index=idx, max_range=cfg.max_range,
                       max_beams=cfg.max_beams, stats=ReadStats(report_damage=False),
                       cache=cache)
    est = estimate_odom_time_offset(records, idx.odom_times, idx.odom_poses)
    if not est.reliable:
        log.info("odometry time offset: no clear estimate from %d scan pairs; using 0 s",
                 est.pairs)
        return 0.0
    log.info("odometry time offset: %+.3f s (from %d scan pairs in turns)", est.offset,
             est.pairs)
    return est.offset
