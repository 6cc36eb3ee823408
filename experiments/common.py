"""Helpers shared by the experiment and benchmark scripts: data paths, models, results."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from concurrent.futures import Executor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam_hilbert import HilbertMap, OccupancyGrid, features
from slam_hilbert.evaluation.metrics import roc_auc
from slam_hilbert.evaluation.protocols import Split, data_root
from slam_hilbert.geometry.se2 import transform_points

RESULTS = Path(__file__).resolve().parent / "results"


def require(rel: str) -> Path:
    """A public log under the data root, or exit with a clear message."""
    p = data_root() / rel
    if not p.exists():
        sys.exit(f"{p} not found: set SLAM_HILBERT_DATA to the folder with the public logs")
    return p


def make_features(kind: str, X: np.ndarray | None = None, **kw):
    """Default-parameter features of each kind (the package's factory); Nyström is fitted
    on ``X`` when given."""
    f = features.make_features(kind, **kw)
    return f.fit(X) if kind == "nystroem" and X is not None else f


@dataclass(frozen=True)
class ResultPaths:
    """Where an experiment's results go: ``NAME`` (``NAME_quick`` for ``--quick``)."""

    name: str

    @property
    def json(self) -> Path:
        return RESULTS / f"{self.name}.json"

    @property
    def png(self) -> Path:
        return RESULTS / f"{self.name}.png"

    def figure(self, suffix: str) -> Path:
        return RESULTS / f"{self.name}_{suffix}.png"


def result_paths(name: str, quick: bool = False) -> ResultPaths:
    return ResultPaths(name + ("_quick" if quick else ""))


def train_online(hmap: HilbertMap, split: Split) -> float:
    """One pass, one scan's samples per call; returns seconds."""
    t = time.perf_counter()
    for X, y in split.train:
        hmap.partial_fit(X, y)
    return time.perf_counter() - t


def grid_counts(split: Split, resolution: float, raycast: bool) -> tuple[OccupancyGrid, float]:
    """The count grid baseline, by ray casting the training scans or counting samples."""
    g = OccupancyGrid(resolution)
    t = time.perf_counter()
    if raycast:
        for p in split.train_scans:
            s = p.scan
            beams = np.arange(len(s.ranges)) if p.beams is None else p.beams
            valid = s.valid()[beams]
            r = np.where(valid, s.ranges[beams], 2.0)
            a = s.angles[beams]
            ends = transform_points(p.sensor_pose, np.column_stack([r * np.cos(a),
                                                                    r * np.sin(a)]))
            g.integrate_scan(p.sensor_pose[:2], ends, valid)
    else:
        for X, y in split.train:
            g.add_points(X, y)
    return g, time.perf_counter() - t


def timed_auc(occupancy, split: Split) -> tuple[float, float]:
    t = time.perf_counter()
    s = occupancy(split.test_X)
    return roc_auc(split.test_y, s), time.perf_counter() - t


def machine() -> dict:
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        commit = ""
    return {"python": platform.python_version(), "cpus": os.cpu_count(),
            "machine": platform.machine(), "commit": commit}


def save_result(name: str, payload: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    payload = {"experiment": name, "machine": machine(), **payload}
    path.write_text(json.dumps(payload, indent=2, default=float))
    return path


def table(rows: list[dict], cols: list[str]) -> str:
    """An aligned Markdown table of ``rows`` restricted to ``cols`` (the batch summary's)."""
    from slam_hilbert.pipeline.batch import markdown_table

    return markdown_table(rows, cols)


def add_pool_args(ap) -> None:
    """``--workers``, ``--scheduler`` and ``--quick``, shared by every experiment."""
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                    help="processes for independent configurations (1: run in this process)")
    ap.add_argument("--scheduler", default=None,
                    help="run the configurations on the Dask cluster at this address")
    ap.add_argument("--quick", action="store_true", help="a small, fast version (for CI)")


def executor(workers: int, scheduler: str | None = None) -> Executor:
    """A ``concurrent.futures.Executor``: a Dask cluster's when ``scheduler`` is given, else
    a local process pool of ``workers``."""
    if scheduler:
        from distributed import Client

        return Client(scheduler).get_executor()
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=workers)


def run_pool(fn, jobs: list[tuple], workers: int, scheduler: str | None = None) -> list:
    """``[fn(*job) for job in jobs]``, over a process pool when ``workers`` > 1 (or a Dask
    cluster with ``scheduler``); results in job order. ``fn`` must be a module-level
    function."""
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), unit="job", disable=not sys.stderr.isatty())
    try:
        if not scheduler and (workers <= 1 or len(jobs) <= 1):
            out = []
            for job in jobs:
                out.append(fn(*job))
                bar.update(1)
            return out
        with executor(min(workers, len(jobs)), scheduler) as pool:
            futures = [pool.submit(fn, *job) for job in jobs]
            for f in futures:
                f.add_done_callback(lambda _f: bar.update(1))
            return [f.result() for f in futures]
    finally:
        bar.close()


class GaussianProcessMap:
    """GP occupancy map baseline (GPOM): scikit-learn's GaussianProcessClassifier (Laplace
    approximation, RBF kernel with fitted amplitude and length scale) on a random subsample
    of ``n_points`` training samples, since the exact GP is O(n³). Needs the ``gpom``
    extra; ``available()`` says whether it is installed."""

    def __init__(self, n_points: int = 2000, seed: int = 0) -> None:
        self.n_points = n_points
        self.seed = seed

    @staticmethod
    def available() -> bool:
        try:
            import sklearn  # noqa: F401
        except ImportError:
            return False
        return True

    def fit(self, X: np.ndarray, y: np.ndarray) -> GaussianProcessMap:
        from sklearn.gaussian_process import GaussianProcessClassifier
        from sklearn.gaussian_process.kernels import RBF, ConstantKernel

        rng = np.random.default_rng(self.seed)
        idx = rng.choice(len(X), min(self.n_points, len(X)), replace=False)
        kernel = ConstantKernel(1.0, (1e-2, 1e3)) * RBF(0.5, (0.05, 5.0))
        self.model_ = GaussianProcessClassifier(kernel, random_state=self.seed).fit(
            X[idx], y[idx])
        return self

    def occupancy(self, P: np.ndarray) -> np.ndarray:
        return np.concatenate([self.model_.predict_proba(P[s : s + 20000])[:, 1]
                               for s in range(0, len(P), 20000)] or [np.empty(0)])


@contextmanager
def figure(path: Path, *grid: int, dpi: int = 110, **subplots_kw):
    """``plt.subplots(*grid, **subplots_kw)`` drawn off-screen and saved to ``path`` as PNG
    when the block ends: ``with figure(p, 1, 2, figsize=(10, 4)) as (fig, axes): ...``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(*grid, **subplots_kw)
    try:
        yield fig, axes
        fig.tight_layout()
        fig.savefig(path, dpi=dpi)
    finally:
        plt.close(fig)


def bar_chart(rows: list[dict], label: str, path: Path, title: str,
              time_key: str = "train_s") -> None:
    """AUC (left) and time (right, log scale) per method, as horizontal bars."""
    names = [str(r[label]) for r in rows]
    y = np.arange(len(rows))
    with figure(path, 1, 2, figsize=(11, 0.35 * len(rows) + 1.5), sharey=True) as (fig, axes):
        axes[0].barh(y, [r["auc"] for r in rows], color="C0")
        lo = min(r["auc"] for r in rows)
        axes[0].set_xlim(max(0.0, lo - 0.02), 1.0)
        axes[0].set_xlabel("AUC")
        axes[1].barh(y, [max(r[time_key], 1e-3) for r in rows], color="C1")
        axes[1].set_xscale("log")
        axes[1].set_xlabel(f"{time_key.replace('_s', '')} time [s]")
        axes[0].set_yticks(y, names, fontsize=8)
        axes[0].invert_yaxis()
        for ax in axes:
            ax.grid(alpha=0.3, axis="x")
        fig.suptitle(title)
