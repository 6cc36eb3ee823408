"""Row ranges of a compiled feature kernel on every core (the kernels release the GIL).

A kernel that makes CSR rows returns (indptr, per-row-item arrays…); ``rows_on_cores``
runs it over contiguous row ranges in threads and joins the parts as if it had run once,
so results do not depend on the number of cores. ``map_chunks`` does the same for a
kernel that writes one value per row into an output slice.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache

import numpy as np

CORES = os.cpu_count() or 1
_this_thread = threading.local()


def cores() -> int:
    """Cores the calling thread's kernels may spread over: all, unless it keeps to one."""
    return getattr(_this_thread, "cores", CORES)


def keep_to_one_core() -> None:
    """The calling thread's kernels run on it alone: a thread beside another busy one (the
    map thread beside the front end) leaves that one its core instead of taking both."""
    _this_thread.cores = 1


@lru_cache(maxsize=1)
def thread_pool() -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=CORES)


def rows_on_cores(kernel: Callable[[int, int], tuple[np.ndarray, ...]], n_rows: int,
                  rows_per_thread: int) -> tuple[np.ndarray, ...]:
    """``kernel(a, b)`` → (indptr ``(b − a + 1,)``, arrays…) for rows a … b − 1, run on up
    to ``cores()`` threads of at least ``rows_per_thread`` rows each, joined in row order:
    each part's indptr is shifted by the totals (last entries) of the parts before it, the
    other arrays are concatenated."""
    parts = min(cores(), n_rows // rows_per_thread)
    if parts <= 1:
        return kernel(0, n_rows)
    bounds = np.linspace(0, n_rows, parts + 1).astype(int)
    done = list(thread_pool().map(kernel, bounds[:-1], bounds[1:]))
    ends = np.cumsum([0] + [p[0][-1] for p in done])
    indptr = np.concatenate([p[0][:-1] + e for p, e in zip(done, ends[:-1], strict=True)]
                            + [ends[-1:]])
    return (indptr, *(np.concatenate([p[i] for p in done]) for i in range(1, len(done[0]))))


def map_chunks(run: Callable[[int], None], n: int, chunk: int) -> None:
    """``run(start)`` for starts 0, chunk, 2 chunk … < n, on every core (of ``cores()``)
    when n > chunk."""
    starts = range(0, n, chunk)
    if n > chunk and cores() > 1:
        list(thread_pool().map(run, starts))
    else:
        for s in starts:
            run(s)
