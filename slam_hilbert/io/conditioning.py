"""Input conditioning: what is done to a log's odometry before scans are placed on it.

Defects of real logs, each reported in ``metrics.json`` (``skipped`` / ``repaired``):

* odometry messages with NaN or inf values (dropped when the log is indexed);
* odometry that implies an impossible motion, a single wild message or a reset of the
  driver's origin (``reject_implausible_steps``);
* odometry that integrates |v| while the robot reverses (``resign_reversing``, applied
  when the log is indexed; ``repaired`` counts the steps);
* a clock offset between laser and odometry (``slam.odom_lag.resolve_odom_time_offset``:
  the configured seconds, or estimated from the scans with ``"auto"``).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..errors import TopicError
from ..geometry.se2 import between, compose, inverse, wrap_angle
from ..telemetry import Skip

log = logging.getLogger(__name__)


def resign_reversing(poses: np.ndarray, forward_velocity: np.ndarray,
                     min_speed: float = 0.02, consistency: float = 0.9
                     ) -> tuple[np.ndarray, int]:
    """Undo odometry that integrates the speed instead of the velocity.

    Some drivers (the Freiburg 079 log's among them) advance the pose along the heading by
    |v| dt even while the robot reverses, so backing up 0.5 m reads as 0.5 m forward. A
    step ``i-1 → i`` that moves forward (along the mean heading) while message ``i``
    reports a forward velocity below ``-min_speed`` m/s has its translation negated, and
    the track is re-integrated; headings are left as they are. Velocities of zero (logs
    that do not fill the twist) never trigger it, and neither does a log in which the
    negative-velocity steps do not move forward almost always (at least ``consistency``
    of them): a driver that integrates correctly moves backward then, and one that fills
    the twist in the odometry frame instead of the robot's gives a mix.

    ``poses`` (N, 3) odometry-frame (x, y, θ); ``forward_velocity`` (N,) m/s. Returns the
    repaired poses and the number of steps re-signed.
    """
    poses = np.asarray(poses, dtype=np.float64)
    v = np.asarray(forward_velocity, dtype=np.float64)
    if len(poses) < 2:
        return poses.copy(), 0
    step = np.diff(poses[:, :2], axis=0)
    heading = poses[:-1, 2] + 0.5 * wrap_angle(np.diff(poses[:, 2]))
    along = step[:, 0] * np.cos(heading) + step[:, 1] * np.sin(heading)
    reversing = v[1:] < -min_speed
    flip = reversing & (along > 0)
    backward = reversing & (along < 0)
    if not flip.any() or flip.sum() < consistency * (flip.sum() + backward.sum()):
        return poses.copy(), 0
    step[flip] *= -1.0
    out = poses.copy()
    out[1:, :2] = poses[0, :2] + np.cumsum(step, axis=0)
    return out, int(flip.sum())


def _plausible(a: np.ndarray, b: np.ndarray, dt: float, max_speed: float,
               max_turn_rate: float, min_dt: float) -> bool:
    d = between(a, b)
    dt = max(dt, min_dt)
    return bool(np.hypot(d[0], d[1]) <= max_speed * dt and abs(d[2]) <= max_turn_rate * dt)


def reject_implausible_steps(times: np.ndarray, poses: np.ndarray, max_speed: float = 10.0,
                             max_turn_rate: float = 10.0, min_dt: float = 0.1
                             ) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Odometry messages that imply an impossible motion (faster than ``max_speed`` m/s or
    ``max_turn_rate`` rad/s since the last accepted message, time steps counted as at
    least ``min_dt`` s, since real logs bunch messages within milliseconds with
    centimetres of jitter) are dropped. When the track itself jumps and carries on from the
    new place (a driver reset), the jump is bridged instead: the rest of the track is
    moved back onto the last accepted pose (no motion over the jump; scan matching
    supplies the actual one).

    Returns the indices of the kept messages, their poses, the number of messages
    dropped and of jumps bridged. A track without implausible steps is returned unchanged
    (bit for bit).
    """
    d = between(poses[:-1], poses[1:])
    dt = np.maximum(np.diff(times), min_dt)
    bad = (np.hypot(d[:, 0], d[:, 1]) > max_speed * dt) | (np.abs(d[:, 2]) > max_turn_rate * dt)
    if not bad.any():
        return np.arange(len(times)), poses, 0, 0
    args = (max_speed, max_turn_rate, min_dt)
    keep = [0]
    segments: list[tuple[int, np.ndarray]] = []  # (first index, correction) per bridged jump
    corrected_last = poses[0]  # the last accepted pose after corrections
    correction = np.zeros(3)
    dropped = 0
    for i in range(1, len(times)):
        a = keep[-1]
        if _plausible(poses[a], poses[i], times[i] - times[a], *args):
            keep.append(i)
        elif (i + 1 < len(times)
              and _plausible(poses[i], poses[i + 1], times[i + 1] - times[i], *args)
              and not _plausible(poses[a], poses[i + 1], times[i + 1] - times[a], *args)):
            if len(keep) == 1:  # the track starts with a lone wild message: drop it
                keep, dropped = [i], dropped + 1
                corrected_last = poses[i]
                continue
            correction = compose(corrected_last, inverse(poses[i]))
            segments.append((i, correction))
            keep.append(i)
        else:
            dropped += 1
            continue
        corrected_last = compose(correction, poses[i])
    keep_idx = np.asarray(keep)
    out = poses[keep_idx].copy()
    for start, corr in segments:
        tail = keep_idx >= start
        out[tail] = compose(corr, poses[keep_idx[tail]])
    return keep_idx, out, dropped, len(segments)


def condition_odometry(track: np.ndarray, stats, path: Path, repair_reversing: bool = True,
                       max_speed: float = 10.0, max_turn_rate: float = 10.0
                       ) -> tuple[np.ndarray, np.ndarray]:
    """An odometry track ready for interpolation from raw message rows ``(N, 5)`` (t, x,
    y, θ, forward velocity): non-finite rows dropped, sorted by stamp (repeated stamps
    dropped), implausible messages dropped or jumps bridged, reversing steps re-signed;
    each counted in ``stats`` (``ReadStats``). Returns stamps ``(M,)`` and poses ``(M, 3)``."""
    finite = np.isfinite(track[:, :4]).all(axis=1)
    if not finite.all():
        stats.skipped[Skip.NONFINITE_ODOMETRY] += int((~finite).sum())
        log.warning("%s: %d odometry messages with NaN or inf values skipped", path,
                    int((~finite).sum()))
        track = track[finite]
    if len(track) == 0:
        raise TopicError(f"{path}: no usable odometry message (all {int((~finite).sum())} "
                         "have NaN or inf values)")
    times, columns = sorted_track(track, stats, Skip.DUPLICATE_ODOMETRY_STAMPS)
    poses = columns[:, :3]
    speed = np.nan_to_num(columns[:, 3])
    keep, poses, dropped, bridged = reject_implausible_steps(times, poses, max_speed,
                                                             max_turn_rate)
    if dropped or bridged:
        times, speed = times[keep], speed[keep]
        if dropped:
            stats.skipped[Skip.IMPLAUSIBLE_ODOMETRY] += dropped
        if bridged:
            stats.repaired[Skip.ODOMETRY_JUMPS_BRIDGED] += bridged
        log.warning("%s: odometry faster than %g m/s or %g rad/s: %d messages dropped, "
                    "%d jumps bridged", path, max_speed, max_turn_rate, dropped, bridged)
    if repair_reversing:
        poses, n = resign_reversing(poses, speed)
        if n:
            stats.repaired[Skip.REVERSING_ODOMETRY] += n
            log.warning("%s: %d odometry steps advance while the velocity is negative "
                        "(a driver integrating |v|); re-signed them", path, n)
    return times, poses


def sorted_track(track: np.ndarray, stats, reason: str) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``track`` (stamp first) sorted by stamp; repeated stamps dropped and counted
    under ``reason``. Returns (stamps, the other columns)."""
    order = np.argsort(track[:, 0], kind="stable")
    track = track[order]
    keep = np.ones(len(track), bool)
    keep[1:] = np.diff(track[:, 0]) > 0
    if (~keep).any():
        stats.skipped[reason] += int((~keep).sum())
    return track[keep, 0], track[keep, 1:]
