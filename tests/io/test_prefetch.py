"""The reader thread's prefetch: same items in the same order, the producer's errors where
they happened, and a consumer that stops early stops the producer."""

from __future__ import annotations

import threading

import pytest

from slam_hilbert.io.prefetch import prefetched


def test_items_come_in_order_and_errors_after_the_items_before_them():
    assert list(prefetched(iter(range(1000)), depth=3)) == list(range(1000))

    def failing():
        yield from range(5)
        raise ValueError("truncated at item 5")

    got = []
    with pytest.raises(ValueError, match="item 5"):
        for x in prefetched(failing()):
            got.append(x)
    assert got == list(range(5))


def test_a_consumer_that_stops_early_stops_the_producer():
    made = []
    closed = threading.Event()

    def endless():
        try:
            i = 0
            while True:
                made.append(i)
                yield i
                i += 1
        finally:
            closed.set()

    items = prefetched(endless(), depth=4)
    for x in items:
        if x == 10:
            break
    items.close()
    assert closed.wait(5.0)  # the producer's generator was closed on its thread
    assert len(made) <= 10 + 1 + 4 + 2  # no more than the queue's depth ahead
    assert not any(t.name == "prefetch" and t.is_alive() for t in threading.enumerate())
