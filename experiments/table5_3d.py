"""Table 5 in 3D: Hilbert maps vs OctoMap vs count grids on a real stationary laser scan
(the paper's section 5.7) and on the simulated 3D world with its true occupancy.

1. OctoMap's own scan (``octomap/scan.dat.bz2``, sensor at the origin): 5 % of the beams
   held out; their hit and free samples (the 2D sampling rule) are the test set, as in
   the paper. Sparse / Fourier / Nyström Hilbert maps (one online pass in batches of
   2,000 samples; the sparse map also with 3 passes), OctoMap (octomap-python, the same
   training returns inserted as one cloud) and count grids of the training samples at
   0.05 / 0.1 / 0.2 / 0.3 m. AUC, training / insert time, query time, and size: non-zero
   weights, the map file, the query-only file (``export --compact``, 8 bits a weight),
   ``.bt`` files.
2. The simulated warehouse (``slam-hilbert simulate --3d``), mapped by ``slam-hilbert
   replay`` with the log's poses; OctoMap and grids fed the same clouds; AUC against the
   world's true occupancy on test points along the true rays of every fifth cloud.

    python table5_3d.py [--quick]
"""

from __future__ import annotations

import argparse
import bz2
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from common import figure, require, result_paths, save_result, table

from slam_hilbert import HilbertMap
from slam_hilbert.config import RunConfig
from slam_hilbert.evaluation.metrics import roc_auc
from slam_hilbert.features import make_features
from slam_hilbert.io.octomap_tree import have_octomap
from slam_hilbert.maps.compact import write_compact_map
from slam_hilbert.sensors.cloud import ray_samples
from slam_hilbert.viz.octomap_export import OctoMapBaseline, export_octree

RESOLUTIONS = (0.05, 0.1, 0.2, 0.3)
BATCH = 2000


def count_grid(X: np.ndarray, y: np.ndarray, resolution: float):
    """Hits / samples per voxel of the training samples; 0.5 where none fell."""
    keys = np.floor(X / resolution).astype(np.int64)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    p = np.bincount(inverse, weights=y) / np.bincount(inverse)
    lookup = {tuple(k): v for k, v in zip(uniq.tolist(), p, strict=True)}

    def occupancy(Q: np.ndarray) -> np.ndarray:
        qk = np.floor(Q / resolution).astype(np.int64).tolist()
        return np.array([lookup.get(tuple(k), 0.5) for k in qk])

    return occupancy


def train_hilbert(kind: str, Xtr, ytr, passes: int = 1, map_params: dict | None = None,
                  **params) -> tuple[HilbertMap, float]:
    feats = make_features(kind, **params)
    if kind == "nystroem":
        feats.fit(Xtr[ytr == 1][::5] if (ytr == 1).sum() > 5000 else Xtr)
    hm = HilbertMap(feats, **(map_params or {}))
    t = time.perf_counter()
    for _ in range(passes):
        for s in range(0, len(Xtr), BATCH):
            hm.partial_fit(Xtr[s : s + BATCH], ytr[s : s + BATCH])
    return hm, time.perf_counter() - t


def map_row(name: str, occupancy, Xte, yte, train_s: float, **extra) -> dict:
    t = time.perf_counter()
    p = occupancy(Xte)
    q = time.perf_counter() - t
    return {"map": name, "auc": round(roc_auc(yte, p), 4), "train_s": round(train_s, 2),
            "query_s": round(q, 3), **extra}


def hilbert_sizes(hm: HilbertMap, tmp: Path) -> dict:
    path = tmp / "m.npz"
    hm.save(path)
    return {"nonzero_weights": int(np.count_nonzero(hm.coef_)),
            "file_bytes": path.stat().st_size,
            "query_only_bytes": write_compact_map(hm, tmp / "m.hmap")["bytes"]}


def scan_split(quick: bool) -> tuple[np.ndarray, ...]:
    """OctoMap's scan with 5 % of its beams held out: all points, the held-out mask,
    shuffled training samples and labels, test samples and labels, training returns."""
    with bz2.open(require("octomap/scan.dat.bz2"), "rt") as fh:
        points = np.loadtxt(fh)
    rng = np.random.default_rng(0)
    held = rng.random(len(points)) < 0.05
    origin = np.eye(4)
    Xtr, ytr, _ = ray_samples(points[~held], origin, rng=np.random.default_rng(1))
    Xte, yte, _ = ray_samples(points[held], origin, rng=np.random.default_rng(2))
    order = np.random.default_rng(3).permutation(len(Xtr))
    Xtr, ytr = Xtr[order], ytr[order]
    train_pts = points[~held]
    if quick:
        Xtr, ytr = Xtr[: len(Xtr) // 4], ytr[: len(ytr) // 4]
        train_pts = train_pts[::4]
    return points, held, Xtr, ytr, Xte, yte, train_pts


def scan_table(quick: bool, tmp: Path) -> tuple[list[dict], dict]:
    points, _, Xtr, ytr, Xte, yte, train_pts = scan_split(quick)
    print(f"OctoMap scan: {len(points)} beams, {len(Xtr)} training and {len(Xte)} test "
          "samples", flush=True)
    rows, maps = [], {}
    bounds = tuple(float(v) for pair in zip(points.min(0) - 0.5, points.max(0) + 0.5,
                                             strict=True) for v in pair)
    configs = [("sparse", "sparse", 1, {}, {}), ("sparse, 3 passes", "sparse", 3, {}, {}),
               ("nystroem 1000", "nystroem", 1, {}, {}),
               ("fourier 10000", "fourier", 1, {}, {})]
    # the size / AUC front: wider kernels and a stronger L1 share (fewer non-zero weights)
    configs += [(f"sparse r {r} m, l1 0.9", "sparse", 1, {"radius": r}, {"l1_ratio": 0.9})
                for r in (0.5, 1.0, 2.0, 3.0)]
    for name, kind, passes, params, map_params in configs:
        if quick and kind == "fourier":
            params = {"n_components": 2000}
            name = "fourier 2000"
        hm, dt = train_hilbert(kind, Xtr, ytr, passes, map_params, **params)
        row = map_row(f"Hilbert {name}", hm.occupancy, Xte, yte, dt,
                      rate_Msamples_s=round(passes * len(Xtr) / dt / 1e6, 3),
                      **hilbert_sizes(hm, tmp))
        if kind == "sparse" and not params:
            hm.map_metadata_ = {"bounds": bounds}
            for res in (0.1, 0.2):
                info = export_octree(hm, tmp / "h.bt", res, bounds)
                row[f"bt_bytes_{res}"] = info["bytes"]
            maps.setdefault("hilbert", hm)
        rows.append(row)
        print(row, flush=True)
    for res in RESOLUTIONS:
        if have_octomap():
            om = OctoMapBaseline(res)
            t = time.perf_counter()
            om.insert(train_pts, np.zeros(3))
            dt = time.perf_counter() - t
            row = map_row(f"OctoMap {res} m", om.occupancy, Xte, yte, dt,
                          bt_bytes=om.write_bt(tmp / "o.bt"), nodes=int(om.tree.size()))
            rows.append(row)
            print(row, flush=True)
            if res == 0.2:
                maps["octomap"] = om
        t = time.perf_counter()
        occ = count_grid(Xtr, ytr, res)
        rows.append(map_row(f"count grid {res} m", occ, Xte, yte, time.perf_counter() - t))
        print(rows[-1], flush=True)
    return rows, maps


def sim_table(quick: bool, tmp: Path) -> list[dict]:
    from slam_hilbert.io.cloud_log import WORLD3D_ATTACHMENT, index_cloud_log, read_clouds
    from slam_hilbert.maps.cloud_mapping import sampling_of
    from slam_hilbert.pipeline.cloud_truth import world_test_points
    from slam_hilbert.pipeline.run import run_replay
    from slam_hilbert.sim.world3d import LidarSimConfig, World3D, simulate_3d

    log_path = tmp / "warehouse.mcap"
    simulate_3d(log_path, LidarSimConfig(duration=30.0 if quick else 60.0))
    cfg = RunConfig()
    cfg.poses = "given"
    t = time.perf_counter()
    metrics = run_replay(log_path, tmp / "run", cfg)
    replay_s = time.perf_counter() - t
    rows = [{"map": "Hilbert sparse (slam-hilbert replay)", "auc": round(metrics["auc"], 4),
             "train_s": metrics["map_train_s"], "replay_s": round(replay_s, 2),
             "samples": metrics["samples"]}]
    print(rows[-1], flush=True)
    idx = index_cloud_log(log_path)
    world = World3D.from_json(idx.attachments[WORLD3D_ATTACHMENT].decode())
    clouds = list(read_clouds(log_path, idx))
    P, y = world_test_points(world, clouds[::5], idx, sampling_of(cfg))
    rng = np.random.default_rng(cfg.map.seed)
    samples = [ray_samples(c.points, c.sensor_pose, sampling_of(cfg), rng)[:2] for c in clouds]
    X = np.vstack([s[0] for s in samples])
    lab = np.concatenate([s[1] for s in samples])
    for res in RESOLUTIONS:
        if have_octomap():
            om = OctoMapBaseline(res)
            t0 = time.perf_counter()
            for c in clouds:
                om.insert(c.points @ c.sensor_pose[:3, :3].T + c.sensor_pose[:3, 3],
                          c.sensor_pose[:3, 3])
            rows.append(map_row(f"OctoMap {res} m", om.occupancy, P, y,
                                time.perf_counter() - t0, bt_bytes=om.write_bt(tmp / "s.bt")))
            print(rows[-1], flush=True)
        t0 = time.perf_counter()
        occ = count_grid(X, lab, res)
        rows.append(map_row(f"count grid {res} m", occ, P, y, time.perf_counter() - t0))
        print(rows[-1], flush=True)
    return rows


def slices_figure(maps: dict, path: Path) -> None:
    """Slices of the sparse Hilbert map and the best OctoMap at two heights."""
    if "octomap" not in maps:
        return
    heights = (0.0, 1.0)
    ext = (-12, 12, -12, 12)
    xs = np.linspace(ext[0], ext[1], 480)
    gx, gy = np.meshgrid(xs, xs)
    with figure(path, 2, 2, figsize=(9, 8.5)) as (fig, axes):
        for i, h in enumerate(heights):
            Q = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, h)])
            for j, (name, m) in enumerate((("Hilbert map (sparse)", maps["hilbert"]),
                                           ("OctoMap 0.2 m", maps["octomap"]))):
                ax = axes[i, j]
                im = ax.imshow(m.occupancy(Q).reshape(gx.shape), origin="lower", extent=ext,
                               cmap="RdBu_r", vmin=0, vmax=1, interpolation="nearest")
                ax.set_title(f"{name}, z = {h:.1f} m", fontsize=9)
                ax.set_xlabel("x [m]")
                ax.set_ylabel("y [m]")
        fig.colorbar(im, ax=axes, label="p(occupied)", fraction=0.03)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="a quarter of the scan, shorter log")
    args = ap.parse_args(argv)
    paths = result_paths("table5_3d", args.quick)
    if not have_octomap():
        print("octomap-python is not installed: OctoMap rows left out "
              "(pip install 'slam_hilbert[octomap]')", file=sys.stderr)
    with tempfile.TemporaryDirectory() as tmp:
        scan_rows, maps = scan_table(args.quick, Path(tmp))
        slices_figure(maps, paths.png)
        sim_rows = sim_table(args.quick, Path(tmp))
    cols = ["map", "auc", "train_s", "query_s", "rate_Msamples_s", "nonzero_weights",
            "file_bytes", "query_only_bytes", "bt_bytes", "bt_bytes_0.1", "bt_bytes_0.2"]
    print("\nOctoMap scan, 5 % of beams held out\n" + table(scan_rows, cols))
    print("\nsimulated warehouse, AUC vs the true world\n" + table(
        sim_rows, ["map", "auc", "train_s", "query_s", "replay_s", "bt_bytes"]))
    save_result(paths.name, {"quick": args.quick, "octomap_scan": scan_rows,
                             "simulated_warehouse": sim_rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
