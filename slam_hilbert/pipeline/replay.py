"""Offline replay of a log into a Hilbert map: named stages, their timing, the run's files.

``ReplayPipeline.run()`` lists the stages in order; the SLAM system below it steps one scan
at a time and neither prints nor writes files. Results already computed are written even
when the log turns out damaged part-way.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from ..config import RunConfig, to_toml
from ..errors import InputError, SlamHilbertError
from ..evaluation.protocols import fit_warning
from ..io.files import write_json, write_text_atomic
from ..io.mcap_records import ReadStats
from ..io.window import ScanWindow
from ..progress import CompileWatch
from ..telemetry import Skip, Stage, StageTimer
from .run_folder import prepare_run_folder, write_manifest

log = logging.getLogger(__name__)

Progress = Callable[[int, int], None]

STOP_SIGNALS = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}
EXIT_STATUS = {"SIGINT": 130, "SIGTERM": 143}  # 128 + signal number, as shells report
STEP_NOTE_AFTER = 2.0  # s a step runs before it is announced


class ReplayFailed(SlamHilbertError):
    """An unexpected error inside the replay; the partial outputs were written first."""


class ReplayInterrupted(SlamHilbertError):
    """SIGINT / SIGTERM stopped the replay; ``metrics`` of the partial outputs written."""

    def __init__(self, signal_name: str, metrics: dict[str, Any]) -> None:
        super().__init__(f"stopped by {signal_name} after {metrics.get('scans', 0)} scans")
        self.signal_name = signal_name
        self.metrics = metrics


class ReplayPipeline:
    """One replay of ``log_path`` into ``out_dir`` with ``cfg``.

    ``progress(i, n)`` is called after each scan; after ``run()`` the ``system`` (poses,
    keyframes, map) and ``metrics`` stay available for benchmarks and experiments.
    SIGINT / SIGTERM (when run in the main thread) stop the replay at the next scan
    boundary; what was computed is written (``metrics["interrupted"]``), then
    ``ReplayInterrupted`` is raised.
    """

    def __init__(self, log_path: str | Path, out_dir: str | Path, cfg: RunConfig,
                 progress: Progress | None = None, overwrite: bool = False,
                 notify: Callable[[str], None] | None = None) -> None:
        self.log_path = Path(log_path)
        self.out = Path(out_dir)
        self.cfg = cfg.validate()
        self.progress = progress
        self.notify = notify  # one-line notes for a person (kernel compilation)
        self.expected_scans: int | None = None  # from the file's summary, when it says
        self.compile = CompileWatch(notify)  # kernel compilation seconds of this run
        self.overwrite = overwrite
        self.stopped_by: str | None = None  # the signal that stopped the replay
        self.failure: BaseException | None = None
        self.timer = StageTimer()
        self.stats = ReadStats()
        self.index: Any = None  # the sensor model's log index
        self.offset = 0.0
        self.system: Any = None  # the SLAM system (2D) or the map and its poses (3D)
        self.metrics: dict[str, Any] = {}

    def run(self) -> dict[str, Any]:
        """Every stage in order; returns the metrics written to ``metrics.json``. Raises
        ``ReplayInterrupted`` (stop signal), ``ReplayFailed`` or the input error after
        writing the partial outputs when the replay could not finish."""
        self._started = time.perf_counter()
        if not self.log_path.exists():  # before the run folder: nothing to leave behind
            raise InputError(f"{self.log_path}: no such file or folder")
        self.check_inputs()  # before the run folder: a refused run writes nothing
        with self._stop_on_signals(), self.compile:
            with self.timer.stage(Stage.IO):  # what no inner stage claims: reading, writing
                self.prepare_outputs()
                try:
                    self.index_log()
                    self.estimate_odometry_offset()
                except BaseException as exc:  # nothing was replayed: say so in the folder
                    write_manifest(self.out, "failed", {"error": " ".join(str(exc).split())})
                    raise
                self.replay_scans()
                self.write_outputs()
            self.write_metrics()
        if self.stopped_by:
            raise ReplayInterrupted(self.stopped_by, self.metrics)
        if isinstance(self.failure, SlamHilbertError):
            raise self.failure
        if self.failure is not None:
            raise ReplayFailed(f"replay failed after {self.stats.scans} scans "
                               f"({type(self.failure).__name__}: {self.failure}); what was "
                               f"computed is in {self.out}") from self.failure
        return self.metrics

    @contextmanager
    def _stop_on_signals(self) -> Iterator[None]:
        """First SIGINT / SIGTERM: finish the current scan, then stop and write; a second
        one acts as usual (abort). Only the main thread can take signals."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def stop(signum, _frame) -> None:
            self.stopped_by = STOP_SIGNALS[signum]
            log.warning("%s: stopping after the current scan and writing what was computed "
                        "(again to abort)", self.stopped_by)
            for sig, old in previous.items():
                signal.signal(sig, old)

        previous = {sig: signal.signal(sig, stop) for sig in STOP_SIGNALS}
        try:
            yield
        finally:
            for sig, old in previous.items():
                signal.signal(sig, old)

    # ---- stages --------------------------------------------------------------------------
    def prepare_outputs(self) -> None:
        """The run folder (see ``io.run_folder``) and the configuration used."""
        prepare_run_folder(self.out, self.overwrite)
        write_manifest(self.out, "running")
        write_text_atomic(self.out / "config.toml", to_toml(self.cfg.to_dict()))

    # ---- the sensor model's stages (ScanReplayPipeline: 2D, CloudReplayPipeline: 3D) ---
    def check_inputs(self) -> None:
        """What must hold before anything is written (a prior run); raises ``InputError``."""

    def index_log(self) -> None:
        """Topics and the small tracks of the log (``self.index``, ``expected_scans``)."""
        raise NotImplementedError

    def estimate_odometry_offset(self) -> None:
        """The clock offset between the scans and the odometry (``self.offset``)."""
        raise NotImplementedError

    def replay_scans(self) -> None:
        """Step through the log; errors are counted or kept in ``failure``."""
        raise NotImplementedError

    def write_outputs(self) -> None:
        """Trajectories, map files and ``self.metrics`` (before ``write_metrics``)."""
        raise NotImplementedError

    def _unusable_scans(self) -> InputError | None:
        """The error for a log that gave no usable scan, or only one stamp; else None."""
        st = self.stats
        counts = ", ".join(f"{n} {why}" for why, n in sorted(st.skipped.items())) or "none"
        if st.scans == 0:
            return InputError(f"{self.log_path}: no usable scan (skipped: {counts})")
        if st.scans == 1 and st.skipped.get(Skip.DUPLICATE_SCAN):
            return InputError(f"{self.log_path}: all {1 + st.skipped[Skip.DUPLICATE_SCAN]} "
                              f"scans share one stamp (skipped: {counts})")
        return None

    @contextmanager
    def step(self, what: str) -> Iterator[None]:
        """A step after the scans (map thread, rebuild, pictures) that may take long: said
        once it has run ``STEP_NOTE_AFTER`` seconds, and then again with its time when it
        ends, so a run is never silent for long and a short step says nothing."""
        if not self.notify:
            yield
            return
        t = time.perf_counter()
        said = threading.Event()

        def announce() -> None:
            said.set()
            self.notify(f"{what} …")

        timer = threading.Timer(STEP_NOTE_AFTER, announce)
        timer.daemon = True
        timer.start()
        try:
            yield
        finally:
            timer.cancel()
            if said.is_set():
                self.notify(f"{what}: {time.perf_counter() - t:.1f} s")

    def write_graph(self, graph: Any) -> None:
        """``graph.g2o``: the final pose graph (SLAM runs), for GTSAM, g2o and the like."""
        if graph is None or not graph.isam.getFactorsUnsafe().size():
            return
        from ..slam.graph_file import write_g2o

        self.metrics["graph"] = write_g2o(self.out / "graph.g2o", graph.isam)

    def window(self) -> ScanWindow:
        """The part of the log replayed (``[input] start / duration / max_scans``)."""
        inp = self.cfg.input
        return ScanWindow(inp.start, inp.duration, inp.max_scans)

    def expect(self, count: int | None) -> None:
        """The scans the progress bar counts to: the file's count, cut by the window."""
        limit = self.cfg.input.max_scans
        self.expected_scans = min(count, limit) if count and limit else count or limit

    def check_fit(self, occupancy, X: np.ndarray, y: np.ndarray) -> None:
        """The map's AUC on its own training samples (``training_auc``) and a warning in
        ``metrics["warnings"]`` and the log when it is near chance."""
        auc, warning = fit_warning(occupancy, X, y, n_trained=self.metrics.get("samples"))
        self.metrics["training_auc"] = auc
        if warning:
            self.metrics.setdefault("warnings", []).append(warning)
            log.warning("%s: %s", self.log_path, warning)

    def write_metrics(self) -> None:
        """``metrics.json`` with the stage times (disjoint within a thread; see
        ``telemetry.MAP_THREAD``) and the wall time, and the manifest with the run's
        status."""
        self.metrics["stage_s"] = self.timer.rounded()
        self.metrics["map_thread"] = self.cfg.map.background
        self.metrics["map_train_s"] = round(self.timer.totals[Stage.MAPPING], 3)
        self.metrics["wall_time_s"] = round(time.perf_counter() - self._started, 3)
        # inside the stages' times, on whichever thread first ran a kernel; 0 once cached
        self.metrics["kernel_compilation_s"] = round(self.compile.seconds, 3)
        status = "complete"
        if self.stopped_by:
            self.metrics.update(interrupted=True, stopped_by=self.stopped_by)
            status = "interrupted"
        if self.failure is not None:
            self.metrics["error"] = f"{type(self.failure).__name__}: {self.failure}"
            status = "failed"
        write_json(self.out / "metrics.json", self.metrics)
        write_manifest(self.out, status)
