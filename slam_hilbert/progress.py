"""Progress of long work for a person watching: a tqdm bar on a terminal; elsewhere (a
log file, CI) one line every ``every`` seconds with the count, the rate and the time
left. First-run kernel compilation is announced as its own step (``CompileWatch``)."""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from typing import IO, Any


def _duration(seconds: float) -> str:
    seconds = max(0.0, seconds)
    if seconds < 60:
        return f"{seconds:.0f} s"
    if seconds < 3600:
        return f"{seconds // 60:.0f} min {seconds % 60:02.0f} s"
    return f"{seconds // 3600:.0f} h {seconds % 3600 // 60:02.0f} min"


class Progress:
    """``progress(i, n)``: ``i`` items done of ``n`` (0 or None: unknown). On a terminal a
    tqdm bar; otherwise a line at most every ``every`` seconds, and one at ``close``."""

    def __init__(self, desc: str, unit: str = "scan", total: int | None = None,
                 every: float = 10.0, stream: IO[str] | None = None,
                 terminal: bool | None = None) -> None:
        self.desc, self.unit, self.total, self.every = desc, unit, total or None, every
        self.stream = stream if stream is not None else sys.stderr
        self.done = 0
        self._t0 = self._last = time.perf_counter()
        self._done_last = 0
        self._bar: Any = None
        self._closed = False
        self._lock = threading.Lock()
        if terminal if terminal is not None else self.stream.isatty():
            from tqdm import tqdm

            self._bar = tqdm(desc=desc, unit=unit, total=self.total, file=self.stream)

    def __call__(self, i: int, n: int | None = None) -> None:
        with self._lock:
            if n and n != self.total and n >= i:
                self.total = n
                if self._bar is not None:
                    self._bar.total = n
            step, self.done = i - self.done, i
            if self._bar is not None:
                self._bar.update(step)
                return
            now = time.perf_counter()
            if now - self._last >= self.every:
                self._line(now)
                self._last, self._done_last = now, self.done

    def _line(self, now: float, final: bool = False) -> None:
        elapsed = now - self._t0
        if final or self._done_last == 0:
            rate = self.done / elapsed if elapsed > 0 else 0.0
        else:  # since the previous line: a slow start (compilation) does not linger
            rate = (self.done - self._done_last) / max(now - self._last, 1e-9)
        text = f"{self.desc}: {self.done:,}"
        if self.total and not final:
            text += f" / {self.total:,} {self.unit}s ({100 * self.done / self.total:.0f} %)"
        else:
            text += f" {self.unit}s"
        text += f", {rate:,.0f} {self.unit}s/s" if rate >= 10 else f", {rate:.2g} {self.unit}s/s"
        if final:
            text += f", {_duration(elapsed)} in all"
        elif self.total and rate > 0 and self.done >= 10:
            text += f", about {_duration((self.total - self.done) / rate)} left"
        print(text, file=self.stream, flush=True)

    def note(self, text: str) -> None:
        """A line of its own (a step such as compilation), not breaking the bar."""
        if self._bar is not None:
            self._bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def close(self, summary: bool = True) -> None:
        """End the bar, or print the closing line (not with ``summary`` False: a failed
        run's one-line error stands alone); once (later calls do nothing)."""
        if self._closed:
            return
        self._closed = True
        if self._bar is not None:
            self._bar.close()
        elif self.done and summary:
            self._line(time.perf_counter(), final=True)


class CompileWatch:
    """Seconds numba spends compiling kernels while active (outermost compilations only;
    a kernel compiles the kernels it calls), on any thread. ``notify`` gets one line when
    the first compilation starts: on a first run this is a step of its own, ~20 s, and
    the kernels are cached for every later run."""

    def __init__(self, notify: Callable[[str], None] | None = None) -> None:
        self.notify = notify
        self.seconds = 0.0
        self.kernels = 0
        self._depth = 0
        self._start = 0.0
        self._lock = threading.Lock()
        self._listener: Any = None

    def __enter__(self) -> CompileWatch:
        try:
            from numba.core import event
        except ImportError:  # interpreted fallback: nothing compiles
            return self
        watch = self

        class Listener(event.Listener):
            def on_start(self, ev) -> None:
                watch._started()

            def on_end(self, ev) -> None:
                watch._ended()

        self._listener = Listener()
        event.register("numba:compile", self._listener)
        return self

    def _started(self) -> None:
        with self._lock:
            if self._depth == 0:
                self._start = time.perf_counter()
                if self.kernels == 0 and self.notify:
                    self.notify("compiling kernels (first run only; cached for later runs) …")
                self.kernels += 1
            self._depth += 1

    def _ended(self) -> None:
        with self._lock:
            self._depth = max(0, self._depth - 1)
            if self._depth == 0:
                self.seconds += time.perf_counter() - self._start

    def __exit__(self, *exc: object) -> None:
        if self._listener is not None:
            from numba.core import event

            event.unregister("numba:compile", self._listener)
            self._listener = None
        if self.kernels and self.notify:
            self.notify(f"kernels compiled in {self.seconds:.1f} s ({self.kernels} "
                        "compilations), cached for later runs")
