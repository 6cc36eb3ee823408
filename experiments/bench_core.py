"""Core benchmark on the Intel GMapping-corrected log (poses as given).

Prints, in one run on the same data: one-pass training throughput per feature, query
throughput, the sparse map's build time against the ray-cast count grid's (a ratio
measured in this process), and peak memory of the full sparse training.

    python experiments/bench_core.py [--dense-scans 120]
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np
from common import grid_counts, make_features, require, save_result, table, train_online

from slam_hilbert import HilbertMap
from slam_hilbert.evaluation import Split, load_carmen_posed, paper_split


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dense-scans", type=int, default=120,
                    help="scans used for the (slow) dense-feature throughput figures")
    args = ap.parse_args()
    posed = load_carmen_posed(require("intel/intel.gfs.log"))
    split = paper_split(posed, seed=0)
    n = split.n_train
    print(f"Intel corrected log: {len(posed)} scans, {n} training samples")

    # warm the compiled kernels so timings measure steady state
    HilbertMap(make_features("sparse")).fit(*split.train[0], epochs=1)

    rows = []
    hm = HilbertMap(make_features("sparse"))
    t_sparse = train_online(hm, split)
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    xs = np.vstack([x for x, _ in split.train])
    lo, hi = xs.min(0), xs.max(0)
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 1000), np.linspace(lo[1], hi[1], 1000))
    grid_pts = np.column_stack([gx.ravel(), gy.ravel()])
    t = time.perf_counter()
    hm.occupancy(grid_pts)
    t_query = time.perf_counter() - t
    rows.append({"feature": "sparse", "samples": n, "train_s": t_sparse,
                 "train_samples_per_s": n / t_sparse, "query_1000x1000_s": t_query,
                 "features": hm.features.n_features_})

    _, t_grid = grid_counts(split, 0.1, raycast=True)
    _, t_grid_pts = grid_counts(split, 0.1, raycast=False)

    sub = Split(split.train[: args.dense_scans], split.train_scans[: args.dense_scans],
                split.test_X, split.test_y)
    for kind in ("fourier", "nystroem"):
        m = HilbertMap(make_features(kind, xs))
        t_train = train_online(m, sub)
        q = grid_pts[:: 10]
        t = time.perf_counter()
        m.occupancy(q)
        t_q = time.perf_counter() - t
        rows.append({"feature": kind, "samples": sub.n_train, "train_s": t_train,
                     "train_samples_per_s": sub.n_train / t_train,
                     "query_1000x1000_s": t_q * len(grid_pts) / len(q),
                     "features": m.features.n_features_})

    print(table(rows, ["feature", "samples", "train_s", "train_samples_per_s",
                       "query_1000x1000_s", "features"]))
    ratio = t_sparse / t_grid
    print(f"\nsparse build {t_sparse:.2f} s vs ray-cast count grid (0.1 m) {t_grid:.2f} s: "
          f"ratio {ratio:.2f} (target <= 2); sample-count grid {t_grid_pts:.2f} s")
    print(f"sparse training {n / t_sparse:,.0f} samples/s (target >= 1,000,000); "
          f"1000x1000 query {t_query:.2f} s (target <= 1 s)")
    print(f"peak RSS after the full sparse training: {rss_mb:.0f} MiB (target < 1024)")
    save_result("bench_core", {"rows": rows, "grid_raycast_s": t_grid,
                               "grid_samples_s": t_grid_pts, "sparse_over_grid": ratio,
                               "peak_rss_mib": rss_mb})


if __name__ == "__main__":
    main()
