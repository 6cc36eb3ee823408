"""Features vs data removed (paper Fig. 2–3) on the Intel GMapping-corrected log.

Remove 10–90% of the beams of every scan and score AUC on the removed beams' samples
(0%: 10% of the scans held out in 40-scan blocks instead). Methods: sparse, tiled
Nyström, Fourier and Nyström Hilbert maps (defaults, one pass), count grids at
0.1 / 0.2 m (counting samples, and ray casting the kept beams), and a GP occupancy map on
a 2,000-sample subsample (scikit-learn, ``gpom`` extra; skipped when absent). Also draws
the maps after 10, 30, 60 and 100% of the scans (0% removed), as the paper's Fig. 2.

    python experiments/removed_beams.py [--quick] [--workers N] [--seed 0]
"""

from __future__ import annotations

import argparse
import time
from functools import lru_cache
from pathlib import Path

import numpy as np
from common import (
    GaussianProcessMap,
    add_pool_args,
    figure,
    grid_counts,
    make_features,
    require,
    result_paths,
    run_pool,
    save_result,
    table,
    timed_auc,
)

from slam_hilbert import HilbertMap
from slam_hilbert.evaluation.protocols import load_carmen_posed, paper_split
from slam_hilbert.viz.render2d import rasterize

LEVELS = (0.0, 0.1, 0.3, 0.5, 0.7, 0.9)
QUICK_LEVELS = (0.0, 0.5, 0.9)
FEATURES = ("sparse", "nystroem_tiled", "nystroem", "fourier")
SNAPSHOTS = (0.1, 0.3, 0.6, 1.0)
# anchors measured with the public code and plain count grids (issue #6), and the paper's
# qualitative reading of its Fig. 3
ANCHORS = {0.0: {"grid 0.1": "0.980–0.987", "grid 0.2": "0.975–0.981"},
           0.5: {"grid 0.1": "0.984", "grid 0.2": "0.981"},
           0.9: {"grid 0.1": "0.944", "grid 0.2": "0.966"}}


@lru_cache(maxsize=1)
def _posed(quick: bool):
    posed = load_carmen_posed(require("intel/intel.gfs.log"))
    return posed[::4] if quick else posed


@lru_cache(maxsize=2)
def _split(level: float, seed: int, quick: bool):
    return paper_split(_posed(quick), seed=seed, removed_beams=level)


def _bounds(split) -> tuple[float, float, float, float]:
    X = np.vstack([x for x, _ in split.train])
    lo, hi = np.percentile(X, 0.5, axis=0) - 1.0, np.percentile(X, 99.5, axis=0) + 1.0
    return (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))


def job(level: float, method: str, seed: int, quick: bool, snapshots: bool) -> dict:
    """One (removal level, method) cell: AUC, times, and map snapshots if asked."""
    split = _split(level, seed, quick)
    row: dict = {"removed": level, "method": method, "n_train": split.n_train,
                 "n_test": len(split.test_y)}
    shots, bounds = [], None
    t = time.perf_counter()
    if method in FEATURES:
        X = np.vstack([x for x, _ in split.train]) if method == "nystroem" else None
        m = HilbertMap(make_features(method, X, **({"random_state": seed}
                                                     if method in ("nystroem", "fourier")
                                                     else {})))
        marks = {max(1, round(f * len(split.train))) for f in SNAPSHOTS} if snapshots else set()
        bounds = _bounds(split) if snapshots else None
        train_s = time.perf_counter() - t
        for i, (Xi, yi) in enumerate(split.train, 1):
            t1 = time.perf_counter()
            m.partial_fit(Xi, yi)
            train_s += time.perf_counter() - t1
            if i in marks:
                shots.append(rasterize(m.occupancy, bounds, 0.1).prob.astype(np.float32))
        occupancy = m.occupancy
        row["nonzero_weights"] = int(np.count_nonzero(m.coef_))
    elif method.startswith("grid"):
        _, res, how = method.split()
        g, train_s = grid_counts(split, float(res), how == "rays")
        occupancy = g.occupancy
    elif method == "gpom":
        X = np.vstack([x for x, _ in split.train])
        y = np.concatenate([y for _, y in split.train])
        gp = GaussianProcessMap(1000 if quick else 2000, seed).fit(X, y)
        train_s = time.perf_counter() - t
        occupancy = gp.occupancy
        row["gp_points"] = gp.n_points
        row["gp_kernel"] = str(gp.model_.kernel_)
    else:
        raise ValueError(method)
    auc, query_s = timed_auc(occupancy, split)
    row.update(auc=auc, train_s=train_s, query_s=query_s,
               samples_per_s=split.n_train / max(train_s, 1e-9))
    if shots:
        row["snapshots"] = shots
        row["bounds"] = bounds
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    add_pool_args(ap)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    levels = QUICK_LEVELS if args.quick else LEVELS
    methods = (["sparse"] if args.quick else list(FEATURES)) + [
        "grid 0.1 samples", "grid 0.2 samples", "grid 0.1 rays", "grid 0.2 rays"]
    if GaussianProcessMap.available():
        methods.append("gpom")
    else:
        print("scikit-learn not installed (pip install -e '.[gpom]'): GPOM skipped")
    # level by level, so that each worker builds a level's split once (it is cached)
    jobs = [(lv, m, args.seed, args.quick, lv == 0.0 and m in FEATURES)
            for lv in levels for m in methods]
    t = time.perf_counter()
    rows = run_pool(job, jobs, args.workers, args.scheduler)
    wall = time.perf_counter() - t
    shots = {r["method"]: (r.pop("snapshots"), r.pop("bounds")) for r in rows
             if "snapshots" in r}
    for r in rows:
        a = ANCHORS.get(r["removed"], {})
        r["anchor"] = next((v for k, v in a.items() if r["method"].startswith(k + " samp")), "")
    rows.sort(key=lambda r: (r["removed"], -r["auc"]))
    print(table(rows, ["removed", "method", "auc", "train_s", "samples_per_s", "query_s",
                       "anchor"]))
    print(f"total {wall:.0f} s with {args.workers} workers")
    paths = result_paths("removed_beams", args.quick)
    save_result(paths.name, {"seed": args.seed, "levels": list(levels), "workers": args.workers,
                             "wall_s": wall, "rows": rows})
    _plot_auc(rows, paths.png)
    if shots:
        _plot_snapshots(shots, paths.figure("snapshots"))


def _plot_auc(rows: list[dict], path: Path) -> None:
    with figure(path, figsize=(6.5, 4.2)) as (_fig, ax):
        for m in dict.fromkeys(r["method"] for r in rows):
            pts = sorted((r["removed"], r["auc"]) for r in rows if r["method"] == m)
            style = "-o" if m in FEATURES else ("--s" if m.startswith("grid") else ":^")
            ax.plot([100 * p[0] for p in pts], [p[1] for p in pts], style, ms=4, label=m)
        ax.set_xlabel("beams removed from every scan [%]")
        ax.set_ylabel("AUC on the removed beams")
        ax.set_title("Intel-Lab: map quality vs data removed")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)


def _plot_snapshots(shots: dict, path: Path) -> None:
    kinds = [k for k in FEATURES if k in shots]
    size = (3 * len(SNAPSHOTS), 3 * len(kinds))
    with figure(path, len(kinds), len(SNAPSHOTS), figsize=size, squeeze=False,
                dpi=90) as (_fig, axes):
        for i, kind in enumerate(kinds):
            rasters, (x0, x1, y0, y1) = shots[kind]
            for j, (prob, frac) in enumerate(zip(rasters, SNAPSHOTS, strict=False)):
                ax = axes[i, j]
                ax.imshow(prob, origin="lower", extent=(x0, x1, y0, y1), cmap="RdBu_r",
                          vmin=0, vmax=1, interpolation="nearest")
                ax.set_xticks([])
                ax.set_yticks([])
                if i == 0:
                    ax.set_title(f"{frac:.0%} of the scans")
                if j == 0:
                    ax.set_ylabel(kind)


if __name__ == "__main__":
    main()
