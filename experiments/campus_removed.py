"""Outdoor, 75% of every scan removed (paper Table 2): Freiburg campus corrected log.

Hilbert maps (sparse defaults; the paper's campus setting, radius 1.4 m and L1 ratio 0.6;
the same maps with a learnt intercept, i.e. a prior occupancy; tiled Nyström) vs count
grids from 0.1 to 1 m, counting samples or ray casting, and count grids with a Beta prior
(the same prior occupancy, so that the comparison is fair); AUC on the removed beams'
samples, runtime, and the maps side by side.

    python experiments/campus_removed.py [--removed 0.75] [--seed 0] [--quick]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from common import (
    bar_chart,
    figure,
    grid_counts,
    require,
    result_paths,
    save_result,
    table,
    timed_auc,
    train_online,
)

from slam_hilbert import HilbertMap, SparseFeatures, TiledNystroemFeatures
from slam_hilbert.evaluation.protocols import load_carmen_posed, paper_split
from slam_hilbert.viz.render2d import rasterize

# (label, features, HilbertMap keywords); "old" and "new" are drawn side by side
HILBERT_MAPS = (
    ("sparse (defaults)", lambda: SparseFeatures(), {}),
    ("sparse, radius 1.4 m, L1 ratio 0.6", lambda: SparseFeatures(radius=1.4),
     {"l1_ratio": 0.6}),
    ("sparse + intercept", lambda: SparseFeatures(), {"fit_intercept": True}),
    ("sparse radius 0.7 m + intercept", lambda: SparseFeatures(radius=0.7),
     {"fit_intercept": True}),
    ("tiled Nyström γ 12.5 + intercept", lambda: TiledNystroemFeatures(gamma=12.5),
     {"fit_intercept": True}),
)
OLD, NEW = "sparse (defaults)", "sparse + intercept"


def beta_prior_occupancy(grid, prior: float, strength: float = 1.0):
    """Count-grid occupancy (h + s·p) / (h + m + s) with prior occupancy p: unseen cells
    answer p and cells with few observations lean towards it (ties among h = 0 broken)."""
    def occupancy(X: np.ndarray) -> np.ndarray:
        h, m = grid.counts_at(X)
        return (h + strength * prior) / (h + m + strength)
    return occupancy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--removed", type=float, default=0.75)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="every fourth scan")
    args = ap.parse_args()
    t = time.perf_counter()
    posed = load_carmen_posed(require("fr-campus/freiburg-campus-corrected.log.gz"))
    posed = posed[::4] if args.quick else posed
    split = paper_split(posed, seed=args.seed, removed_beams=args.removed)
    t_load = time.perf_counter() - t
    prior = float(np.concatenate([y for _, y in split.train]).mean())
    rows, maps = [], {}
    for label, make, kw in HILBERT_MAPS:
        m = HilbertMap(make(), **kw)
        t_train = train_online(m, split)
        auc, t_q = timed_auc(m.occupancy, split)
        rows.append({"method": label, "auc": auc, "train_s": t_train, "query_s": t_q,
                     "paper_auc": 0.84, "paper_s": 850})
        maps[label] = m.occupancy
    for res in (0.1, 0.2, 0.3, 0.5, 0.7, 1.0):
        for raycast in (False, True):
            g, t_g = grid_counts(split, res, raycast)
            auc, t_q = timed_auc(g.occupancy, split)
            label = f"count grid {res} m ({'rays' if raycast else 'samples'})"
            rows.append({"method": label, "auc": auc, "train_s": t_g, "query_s": t_q,
                         "paper_auc": 0.66, "paper_s": 88})
            maps[label] = g.occupancy
            if not raycast and res >= 0.3:
                auc, t_q = timed_auc(beta_prior_occupancy(g, prior), split)
                rows.append({"method": f"count grid {res} m (samples, Beta prior)",
                             "auc": auc, "train_s": t_g, "query_s": t_q})
    print(f"{len(posed)} scans, {split.n_train} training samples, {len(split.test_y)} "
          f"test samples ({args.removed:.0%} of every scan removed, prior occupancy "
          f"{prior:.3f}); load {t_load:.1f} s")
    print(table(rows, ["method", "auc", "train_s", "query_s", "paper_auc", "paper_s"]))
    grids = [r for r in rows if r["method"].startswith("count grid") and "Beta" not in
             r["method"]]
    best_grid = max(grids, key=lambda r: r["auc"])
    best = max(rows[: len(HILBERT_MAPS)], key=lambda r: r["auc"])
    old = rows[0]
    summary = {"best_hilbert": best["method"], "best_hilbert_auc": best["auc"],
               "best_count_grid": best_grid["method"], "best_count_grid_auc": best_grid["auc"],
               "margin": best["auc"] - best_grid["auc"],
               "train_time_vs_sparse_defaults": best["train_s"] / old["train_s"]}
    print("best Hilbert map {best_hilbert} {best_hilbert_auc:.4f} vs best count grid "
          "{best_count_grid} {best_count_grid_auc:.4f}: margin {margin:+.4f}, training "
          "time {train_time_vs_sparse_defaults:.2f}x the sparse defaults'".format(**summary))
    paths = result_paths("campus_removed", args.quick)
    save_result(paths.name, {"removed": args.removed, "seed": args.seed, "prior": prior,
                             "summary": summary, "rows": rows})
    bar_chart(rows, "method", paths.png,
              f"Freiburg campus, {args.removed:.0%} of every scan removed")
    _plot_maps(split, {k: maps[k] for k in (best_grid["method"], OLD, NEW)},
               {r["method"]: r["auc"] for r in rows}, paths.figure("maps"))


def _plot_maps(split, maps: dict, aucs: dict, path) -> None:
    """The maps side by side over an 80 m x 50 m window around the median training hit."""
    X = np.vstack([x for x, _ in split.train])
    y = np.concatenate([y for _, y in split.train])
    cx, cy = np.median(X[y == 1], axis=0)
    bounds = (cx - 40.0, cx + 40.0, cy - 25.0, cy + 25.0)
    with figure(path, 1, len(maps), figsize=(5.2 * len(maps), 4.0), dpi=100) as (_f, axes):
        for ax, (label, occupancy) in zip(axes, maps.items(), strict=True):
            prob = rasterize(occupancy, bounds, 0.1).prob
            ax.imshow(prob, origin="lower", extent=bounds, cmap="RdBu_r", vmin=0, vmax=1,
                      interpolation="nearest")
            ax.set_title(f"{label}: AUC {aucs[label]:.4f}", fontsize=9)
            ax.set_xticks([])
            ax.set_yticks([])


if __name__ == "__main__":
    main()
