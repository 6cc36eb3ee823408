"""Map work in order on one background thread (``[map] background``), or at once.

Both replays (2D keyframes, 3D clouds) queue their SGD work here while they go on
reading and tracking: jobs run in the order they are queued, each with inputs fixed when
queued, so the map is the one a single thread would give. While more than
``MAX_QUEUED_INPUTS`` samples wait, the caller waits too (charged to ``map_wait``), so
memory stays bounded when training falls behind. An error on the map thread is raised
by the next call that waits for it.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

from ..features.parallel import keep_to_one_core
from ..telemetry import Stage, StageTimer

MAX_QUEUED_INPUTS = 1 << 20  # samples waiting for the map thread at most (~100 MB)


class MapThread:
    """Ordered, bounded queue of map jobs; without ``background`` each runs at once."""

    def __init__(self, timer: StageTimer, background: bool) -> None:
        self.timer = timer
        # on its own core: the front end (or tracking) keeps the other
        self._thread = (ThreadPoolExecutor(max_workers=1, thread_name_prefix="map",
                                           initializer=keep_to_one_core)
                        if background else None)
        self._queued: deque[tuple[Future, int]] = deque()  # job, its samples
        self._queued_inputs = 0  # samples in the queue

    def run(self, stage: str, samples: int, work: Callable[..., None], *args) -> None:
        """``work(*args)`` on ``samples`` samples, timed as ``stage``: queued, or now."""
        if self._thread is None:
            with self.timer.stage(stage):
                work(*args)
            return
        while self._queued and (self._queued[0][0].done()
                                or self._queued_inputs > MAX_QUEUED_INPUTS):
            with self.timer.stage(Stage.MAP_WAIT):
                self._pop().result()  # raises the map thread's error here
        self._queued.append((self._thread.submit(self.timer.timed, stage, work, *args),
                             samples))
        self._queued_inputs += samples

    def sync(self) -> None:
        """Wait for every queued job (time charged to ``map_wait``), then raise the first
        error one met, if any."""
        if not self._queued:
            return
        error: BaseException | None = None
        with self.timer.stage(Stage.MAP_WAIT):
            while self._queued:
                error = error or self._pop().exception()
        if error is not None:
            raise error

    def close(self) -> None:
        """Finish the queued work and stop the thread (jobs then run at once)."""
        try:
            self.sync()
        finally:
            if self._thread is not None:
                self._thread.shutdown()
                self._thread = None

    def _pop(self) -> Future:
        future, samples = self._queued.popleft()
        self._queued_inputs -= samples
        return future
