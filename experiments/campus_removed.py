"""Outdoor, 75% of every scan removed (paper Table 2): Freiburg campus corrected log.

Sparse Hilbert maps (defaults, and a wider kernel with the paper's campus setting
λ₂ = 0.6) vs count grids from 0.1 to 1 m; AUC on the removed beams' samples, runtime.

    python experiments/campus_removed.py [--removed 0.75] [--seed 0] [--quick]
"""

from __future__ import annotations

import argparse
import time

from common import (
    bar_chart,
    grid_counts,
    require,
    result_paths,
    save_result,
    table,
    timed_auc,
    train_online,
)

from slam_hilbert import HilbertMap, SparseFeatures
from slam_hilbert.evaluation import load_carmen_posed, paper_split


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
    rows = []
    # defaults, and the wider kernel with the paper's campus setting (λ₂ = L1 ratio 0.6)
    for label, radius, l1 in (("sparse Hilbert map (defaults)", 0.5, 0.15),
                              ("sparse Hilbert map, radius 1.4 m, L1 ratio 0.6", 1.4, 0.6)):
        m = HilbertMap(SparseFeatures(radius=radius), l1_ratio=l1)
        t_train = train_online(m, split)
        auc, t_q = timed_auc(m.occupancy, split)
        rows.append({"method": label, "auc": auc, "train_s": t_train, "query_s": t_q,
                     "paper_auc": 0.84, "paper_s": 850})
    for res in (0.1, 0.2, 0.3, 0.5, 0.7, 1.0):
        for raycast in (False, True):
            g, t_g = grid_counts(split, res, raycast)
            auc, t_q = timed_auc(g.occupancy, split)
            rows.append({"method": f"count grid {res} m ({'rays' if raycast else 'samples'})",
                         "auc": auc, "train_s": t_g, "query_s": t_q, "paper_auc": 0.66,
                         "paper_s": 88})
    print(f"{len(posed)} scans, {split.n_train} training samples, {len(split.test_y)} "
          f"test samples ({args.removed:.0%} of every scan removed); load {t_load:.1f} s")
    print(table(rows, ["method", "auc", "train_s", "query_s", "paper_auc", "paper_s"]))
    paths = result_paths("campus_removed", args.quick)
    save_result(paths.name, {"removed": args.removed, "seed": args.seed, "rows": rows})
    bar_chart(rows, "method", paths.png,
              f"Freiburg campus, {args.removed:.0%} of every scan removed")


if __name__ == "__main__":
    main()
