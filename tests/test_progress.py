"""Progress for a person: lines with count, rate and time left off a terminal; first-run
kernel compilation announced and timed."""

from __future__ import annotations

import io
import re
import time

import numpy as np
import pytest

from slam_hilbert.progress import CompileWatch, Progress


def test_progress_lines_off_a_terminal_say_count_rate_and_time_left():
    out = io.StringIO()
    p = Progress("replay", total=None, every=0.05, stream=out, terminal=False)
    p(1, 1000)  # the total becomes known with the first call
    time.sleep(0.06)
    p(2, 1000)  # a slow start (compilation): a line, but no estimate from two scans
    for i in range(1, 5):
        time.sleep(0.06)
        p(100 * i, 1000)
    p.close()
    p.close()  # once only
    lines = out.getvalue().strip().splitlines()
    assert lines[0].startswith("replay: 2 / 1,000 scans (0 %)") and "left" not in lines[0]
    m = re.match(r"replay: (\d+) / 1,000 scans \((\d+) %\), ([\d,.]+) scans/s, about "
                 r"(\d+) s left", lines[1])
    assert m, lines[1]
    done, rate = int(m.group(1)), float(m.group(3).replace(",", ""))
    assert int(m.group(2)) == done // 10
    assert 300 < rate < 2500  # ~100 scans per 0.06 s since the previous line
    assert int(m.group(4)) == pytest.approx((1000 - done) / rate, abs=1.5)
    assert lines[-1].startswith("replay: 400 scans") and "in all" in lines[-1]


def test_a_first_compilation_is_announced_and_timed():
    numba = pytest.importorskip("numba")
    notes: list[str] = []

    def fresh(x):  # a new function: numba has not compiled it in this process
        return np.sum(x * x) + 1.0

    with CompileWatch(notes.append) as watch:
        assert numba.njit(fresh)(np.arange(3.0)) == 6.0
    assert watch.kernels >= 1 and watch.seconds > 0
    assert notes[0].startswith("compiling kernels") and "compiled in" in notes[-1]
    with CompileWatch(notes.append) as again:  # nothing new to compile: nothing said
        np.sum(np.arange(3.0))
    assert again.kernels == 0 and len(notes) == 2
