"""Items of an iterator made ahead on a background thread: a log's clouds read,
decompressed and decoded while the previous cloud is registered (both cores are worth
using only when the reader does not wait for the tracker)."""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

_ITEM, _ERROR, _END = range(3)


def prefetched(items: Iterable[T], depth: int = 4) -> Iterator[T]:
    """The items of ``items`` in order, produced on their own thread up to ``depth``
    ahead; an exception of the producer is raised here where it happened, after the
    items before it. Closing this iterator early (a ``break``) stops the producer at its
    next item. Whatever the producer updates (counters, statistics) is touched by its
    thread alone until this iterator is exhausted or closed."""
    slots: queue.Queue = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()

    def produce() -> None:
        try:
            for item in items:
                if stop.is_set():
                    break
                slots.put((_ITEM, item))
        except BaseException as exc:  # handed to the consumer, raised there
            slots.put((_ERROR, exc))
            return
        finally:
            close = getattr(items, "close", None)
            if close is not None and stop.is_set():
                close()
        slots.put((_END, None))

    worker = threading.Thread(target=produce, name="prefetch", daemon=True)
    worker.start()
    try:
        while True:
            kind, value = slots.get()
            if kind == _END:
                return
            if kind == _ERROR:
                raise value
            yield value
    finally:
        stop.set()
        while worker.is_alive():  # unblock a producer waiting for a free slot
            try:
                slots.get(timeout=0.05)
            except queue.Empty:
                pass
        worker.join()
