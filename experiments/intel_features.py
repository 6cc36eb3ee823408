"""The paper's protocol on the Intel GMapping-corrected log, poses as given.

Hold out 10% of the scans in blocks of 40 consecutive scans, train every map with one
pass over the rest (one scan per call), score AUC on the held-out beams' samples.
Defaults throughout; the count grids are the baselines to match.

    python experiments/intel_features.py [--seeds 0 1 2] [--quick]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from common import (
    grid_counts,
    make_features,
    require,
    result_paths,
    save_result,
    table,
    timed_auc,
    train_online,
)

from slam_hilbert import HilbertMap
from slam_hilbert.evaluation.protocols import Split, load_carmen_posed, paper_split


def run(split: Split, kinds: list[str]) -> list[dict]:
    rows = []
    X = np.vstack([x for x, _ in split.train])
    for kind in kinds:
        t = time.perf_counter()
        feats = make_features(kind, X)
        t_fit = time.perf_counter() - t
        m = HilbertMap(feats)
        t_train = train_online(m, split) + t_fit
        auc, t_q = timed_auc(m.occupancy, split)
        rows.append({"method": kind, "auc": auc, "train_s": t_train, "query_s": t_q,
                     "samples_per_s": split.n_train / t_train})
    for res in (0.1, 0.2):
        for raycast in (False, True):
            g, t_g = grid_counts(split, res, raycast)
            auc, t_q = timed_auc(g.occupancy, split)
            rows.append({"method": f"count grid {res} m ({'rays' if raycast else 'samples'})",
                         "auc": auc, "train_s": t_g, "query_s": t_q,
                         "samples_per_s": split.n_train / t_g})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--quick", action="store_true", help="sparse and grids only, one seed")
    args = ap.parse_args()
    posed = load_carmen_posed(require("intel/intel.gfs.log"))
    kinds = ["sparse"] if args.quick else ["sparse", "nystroem_tiled", "fourier", "nystroem"]
    seeds = args.seeds[:1] if args.quick else args.seeds
    all_rows = []
    for seed in seeds:
        split = paper_split(posed, seed=seed)
        rows = run(split, kinds)
        for r in rows:
            r["seed"] = seed
        all_rows += rows
        print(f"\nseed {seed}: {split.n_train} training samples, {len(split.test_y)} held out")
        print(table(rows, ["method", "auc", "train_s", "query_s", "samples_per_s"]))
    methods = list(dict.fromkeys(r["method"] for r in all_rows))
    summary = []
    for m in methods:
        a = np.array([r["auc"] for r in all_rows if r["method"] == m])
        summary.append({"method": m, "auc_mean": float(a.mean()), "auc_min": float(a.min()),
                        "auc_max": float(a.max())})
    print("\nover seeds", seeds)
    print(table(summary, ["method", "auc_mean", "auc_min", "auc_max"]))
    save_result(result_paths("intel_features", args.quick).name,
                {"seeds": seeds, "rows": all_rows, "summary": summary})


if __name__ == "__main__":
    main()
