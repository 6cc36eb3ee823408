"""A part of a log in time: ``--start S``, ``--duration S`` and ``--max-scans N`` of
``replay`` and ``convert``, counted from the first scan (or cloud) of the log."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace
from typing import Any

from ..errors import InputError


@dataclass(frozen=True)
class ScanWindow:
    """Scans from ``start`` s after the log's first scan, for ``duration`` s (None: to the
    end) and at most ``max_scans`` of them (None: all). Other messages (odometry, TF) are
    kept ``margin`` s either side of the window, so the kept scans can still be placed."""

    start: float = 0.0
    duration: float | None = None
    max_scans: int | None = None
    margin: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.start < float("inf"):
            raise InputError(f"--start {self.start:g}: a finite number of seconds >= 0")
        if self.duration is not None and not 0.0 < self.duration < float("inf"):
            raise InputError(f"--duration {self.duration:g}: a finite number of seconds > 0")
        if self.max_scans is not None and self.max_scans < 1:
            raise InputError(f"--max-scans {self.max_scans}: at least 1")

    @property
    def whole_log(self) -> bool:
        return self.start == 0.0 and self.duration is None and self.max_scans is None

    def describe(self) -> str:
        parts = [f"from {self.start:g} s"] if self.start else []
        if self.duration is not None:
            parts.append(f"for {self.duration:g} s")
        if self.max_scans is not None:
            parts.append(f"at most {self.max_scans:,} scans")
        return ", ".join(parts) or "the whole log"


class WindowCursor:
    """Walks a log in time order and says of each message whether it is kept; ``done``
    once nothing after it can be (the reader may stop)."""

    def __init__(self, window: ScanWindow) -> None:
        self.window = window
        self.t0: float | None = None
        self.kept = 0
        self.last_kept: float | None = None
        self.done = False

    def _end(self) -> float:
        w = self.window
        end = float("inf") if w.duration is None else self.t0 + w.start + w.duration
        if w.max_scans is not None and self.kept >= w.max_scans:
            end = min(end, self.last_kept)
        return end

    def keep(self, t: float, is_scan: bool) -> bool:
        w = self.window
        if self.done:
            return False
        if self.t0 is None:
            if not is_scan:
                return True  # before the first scan: the odometry it will need
            self.t0 = t
        begin, end = self.t0 + w.start, self._end()
        if t > end + w.margin:
            self.done = True
            return False
        if not is_scan:
            return t >= begin - w.margin
        if t < begin or t > end or (w.max_scans is not None and self.kept >= w.max_scans):
            return False
        self.kept += 1
        self.last_kept = t
        return True


def clip_records(records: Iterable[Any], window: ScanWindow, stats: Any = None,
                 stamp: Callable[[Any], float] = lambda rec: rec.stamp) -> Iterator[Any]:
    """The records of a replay (``stamp(rec)``: its time, s) inside ``window``; stops
    reading the log at the first scan past it. Records read but outside the window are
    taken off ``stats.scans`` (the scans replayed)."""
    if window.whole_log:
        yield from records
        return
    cursor = WindowCursor(replace(window, margin=0.0))
    for rec in records:
        if cursor.keep(float(stamp(rec)), True):
            yield rec
            continue
        if stats is not None:
            stats.scans -= 1
        if cursor.done:
            return
