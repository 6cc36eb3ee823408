"""Core benchmark on the Intel GMapping-corrected log (poses as given).

Prints, in one run on the same data: one-pass training throughput per feature (tiled
Nyström over the whole log, beside the sparse map; dense kinds on a subset), query
throughput, the sparse map's build time against the ray-cast count grid's (a ratio
measured in this process), peak memory of the full sparse training, the online training
rate of the SLAM path (keyframe-sized batches into a warm map, beside one call), the
sparse query rate, and the 3D training rate on the OctoMap scan beside a voxel count grid.

    python experiments/bench_core.py [--dense-scans 120] [--no-octomap]
"""

from __future__ import annotations

import argparse
import bz2
import copy
import os
import resource
import time

import numpy as np
from common import grid_counts, make_features, require, save_result, table, train_online

from slam_hilbert import HilbertMap
from slam_hilbert.evaluation.protocols import Split, load_carmen_posed, paper_split
from slam_hilbert.sensors.cloud import ray_samples


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dense-scans", type=int, default=120,
                    help="scans used for the (slow) dense-feature throughput figures")
    ap.add_argument("--no-octomap", dest="octomap", action="store_false",
                    help="skip the 3D training rate on the OctoMap scan")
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
    hm.occupancy(grid_pts[:10])  # the query kernel loaded, as training's were above
    t = time.perf_counter()
    hm.occupancy(grid_pts)
    t_query = time.perf_counter() - t
    rows.append({"feature": "sparse", "samples": n, "train_s": t_sparse,
                 "train_samples_per_s": n / t_sparse, "query_1000x1000_s": t_query,
                 "features": hm.features.n_features_})

    # tiled Nyström: the whole log, one pass, as the sparse map (its rows are local too)
    tiled = HilbertMap(make_features("nystroem_tiled"))
    t_tiled = train_online(tiled, split)
    t = time.perf_counter()
    tiled.occupancy(grid_pts[::10])
    t_q = time.perf_counter() - t
    rows.append({"feature": "nystroem_tiled", "samples": n, "train_s": t_tiled,
                 "train_samples_per_s": n / t_tiled, "query_1000x1000_s": t_q * 10,
                 "features": tiled.features.n_features_})
    # the smallest batches of removed_beams.py (90% of every scan removed): per-call cost
    split90 = paper_split(posed, seed=0, removed_beams=0.9)
    t_tiled90 = train_online(HilbertMap(make_features("nystroem_tiled")), split90)
    t_sparse90 = train_online(HilbertMap(make_features("sparse")), split90)
    rows.append({"feature": "nystroem_tiled, 90% removed", "samples": split90.n_train,
                 "train_s": t_tiled90, "train_samples_per_s": split90.n_train / t_tiled90})
    rows.append({"feature": "sparse, 90% removed", "samples": split90.n_train,
                 "train_s": t_sparse90, "train_samples_per_s": split90.n_train / t_sparse90})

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
    tiled_rates = per_scan_rates(split, {"sparse": hm, "nystroem_tiled": tiled}, grid_pts)
    slam_path = keyframe_batches(split, hm)
    print(f"\nonline training, the SLAM path (one keyframe's {slam_path['batch']} samples per "
          f"partial_fit, warm map): {slam_path['samples_per_s']:,.0f} samples/s (target >= "
          f"2,000,000); one pass of the same samples in one call: "
          f"{slam_path['one_call_samples_per_s']:,.0f} samples/s")
    query_rate = len(grid_pts) / t_query
    print(f"sparse query {query_rate:,.0f} points/s (target >= 5,000,000)")
    three_d = octomap_scan_training() if args.octomap else None
    ratio = t_sparse / t_grid
    print(f"\nsparse build {t_sparse:.2f} s vs ray-cast count grid (0.1 m) {t_grid:.2f} s: "
          f"ratio {ratio:.2f} (target <= 2); sample-count grid {t_grid_pts:.2f} s")
    print(f"sparse training {n / t_sparse:,.0f} samples/s (target >= 1,000,000); "
          f"1000x1000 query {t_query:.2f} s (target <= 1 s)")
    print(f"peak RSS after the full sparse training: {rss_mb:.0f} MiB (target < 1024)")
    print(f"tiled Nyström training {n / t_tiled:,.0f} samples/s (target >= 100,000), "
          f"{t_tiled / t_sparse:.1f}x the sparse map's time; 90% of the beams removed "
          f"({split90.n_train / len(split90.train):.0f} samples per call): "
          f"{split90.n_train / t_tiled90:,.0f} samples/s")
    save_result("bench_core", {"rows": rows, "grid_raycast_s": t_grid,
                               "grid_samples_s": t_grid_pts, "sparse_over_grid": ratio,
                               "peak_rss_mib": rss_mb, "slam_path": slam_path,
                               "query_points_per_s": query_rate, "octomap_3d": three_d,
                               "per_scan": tiled_rates})


def per_scan_rates(split: Split, warm: dict[str, HilbertMap], grid_pts: np.ndarray,
                   sigma: float = 0.05, repeats: int = 3) -> dict:
    """Per-scan rates of warm maps (trained once on the log), each the best of
    ``repeats`` alternating runs so a busy machine's pauses do not pick the winner: one
    scan per ``partial_fit`` as points and as Gaussian inputs N(x, σ² I), and a 1000 × 1000
    grid query on every core."""
    n = split.n_train
    covs = [np.broadcast_to(sigma**2 * np.eye(2), (len(X), 2, 2)) for X, _ in split.train]
    best: dict[str, dict[str, float]] = {k: {} for k in warm}

    def timed(kind: str, what: str, fn) -> None:
        t = time.perf_counter()
        fn()
        dt = time.perf_counter() - t
        best[kind][what] = min(best[kind].get(what, np.inf), dt)

    for _ in range(repeats):
        for kind, hmap in warm.items():
            m = copy.deepcopy(hmap)
            timed(kind, "points", lambda m=m: [m.partial_fit(X, y) for X, y in split.train])
            m = copy.deepcopy(hmap)
            timed(kind, "gaussian", lambda m=m: [m.partial_fit(X, y, covariances=c) for
                                                 (X, y), c in zip(split.train, covs,
                                                                  strict=True)])
            timed(kind, "query", lambda h=hmap: h.occupancy(grid_pts))
    out = {}
    for kind, t in best.items():
        out[kind] = {"points_samples_per_s": n / t["points"],
                     "gaussian_samples_per_s": n / t["gaussian"],
                     "gaussian_over_points": t["gaussian"] / t["points"],
                     "query_points_per_s": len(grid_pts) / t["query"]}
        print(f"{kind}, warm, one scan per partial_fit: points "
              f"{out[kind]['points_samples_per_s']:,.0f} samples/s, Gaussian inputs "
              f"(σ = {sigma} m) {out[kind]['gaussian_samples_per_s']:,.0f} samples/s "
              f"({out[kind]['gaussian_over_points']:.2f}× the time); query "
              f"{out[kind]['query_points_per_s']:,.0f} points/s on {os.cpu_count()} cores")
    ratio = out["nystroem_tiled"]["points_samples_per_s"] / out["sparse"]["points_samples_per_s"]
    print(f"tiled Nyström / sparse training rate, same process: {ratio:.2f} (targets: tiled "
          f">= 1,000,000 samples/s, queries >= 5,000,000 points/s, Gaussian <= 1.6× points)")
    out["tiled_over_sparse_training"] = ratio
    return out


def keyframe_batches(split: Split, warm: HilbertMap, batch: int = 660) -> dict:
    """Training rate of the SLAM path: a warm map (``warm``, trained on the whole log)
    given the log's samples again in keyframe-sized batches (Intel keyframes hold ~660
    samples), against the same samples in one call (the per-call overhead's baseline)."""
    X = np.vstack([x for x, _ in split.train])
    y = np.concatenate([v for _, v in split.train])
    hm = copy.deepcopy(warm)
    t = time.perf_counter()
    for s in range(0, len(X), batch):
        hm.partial_fit(X[s : s + batch], y[s : s + batch])
    t_batches = time.perf_counter() - t
    hm = copy.deepcopy(warm)
    t = time.perf_counter()
    hm.partial_fit(X, y)
    t_one = time.perf_counter() - t
    return {"batch": batch, "samples": len(X), "samples_per_s": len(X) / t_batches,
            "one_call_samples_per_s": len(X) / t_one}


def octomap_scan_training(batch: int = 2000) -> dict:
    """3D training rate on the OctoMap scan (sparse defaults, ``batch`` samples per call),
    beside a 0.1 m voxel count grid of the same samples built in the same run."""
    with bz2.open(require("octomap/scan.dat.bz2"), "rt") as fh:
        points = np.loadtxt(fh)
    X, y, _ = ray_samples(points, np.eye(4), rng=np.random.default_rng(0))
    order = np.random.default_rng(1).permutation(len(X))
    X, y = X[order], y[order]
    HilbertMap(make_features("sparse")).fit(X[:batch], y[:batch], epochs=1)  # compile
    hm = HilbertMap(make_features("sparse"))
    t = time.perf_counter()
    for s in range(0, len(X), batch):
        hm.partial_fit(X[s : s + batch], y[s : s + batch])
    t_train = time.perf_counter() - t
    t = time.perf_counter()
    cells = np.floor(X / 0.1).astype(np.int64)
    _, inverse = np.unique(cells, axis=0, return_inverse=True)
    hits = np.bincount(inverse.ravel(), weights=y)
    total = np.bincount(inverse.ravel())
    t_grid = time.perf_counter() - t
    out = {"points": len(points), "samples": len(X), "train_s": t_train,
           "samples_per_s": len(X) / t_train, "voxel_grid_s": t_grid,
           "voxels": len(total), "occupied_fraction": float((hits / total > 0.5).mean())}
    print(f"3D, OctoMap scan: {len(points):,} returns, {len(X):,} samples; sparse training "
          f"{out['samples_per_s']:,.0f} samples/s in batches of {batch} (target >= "
          f"1,000,000); 0.1 m voxel count grid of the same samples {t_grid:.2f} s "
          f"(ratio {t_train / t_grid:.1f})")
    return out


if __name__ == "__main__":
    main()
