"""3D map training speed: samples a second inside ``replay --poses given`` and in the core
(the same samples straight into ``HilbertMap.partial_fit``), for a 64 × 1,024 lidar
(``os1-64``, ~65 k beams a cloud) beside the 16 × 360 one whose small clouds hide the
cost of large ones. The core figure is split into featurisation and SGD.

    python experiments/bench_map3d.py [--quick] [--cache DIR]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from common import machine, save_result, table

from slam_hilbert.config import RunConfig
from slam_hilbert.io.cloud_log import index_cloud_log, read_clouds
from slam_hilbert.maps.cloud_mapping import sampling_of
from slam_hilbert.maps.mapping import make_map
from slam_hilbert.pipeline.clouds import TRAIN_BATCH, thin_points
from slam_hilbert.sensors.cloud import ray_samples
from slam_hilbert.sim.world3d import LidarSimConfig, lidar_model, simulate_3d

LIDARS = {"os1-64": 5.0, "vlp16": 20.0}  # seconds of log (50 / 200 clouds)


def replay_rate(log: Path, out: Path) -> dict:
    """``replay --poses given`` in a child process: samples and training seconds."""
    subprocess.run([sys.executable, "-m", "slam_hilbert", "replay", str(log), "--out",
                    str(out), "--overwrite", "--poses", "given"], check=True,
                   capture_output=True)
    m = json.loads((out / "metrics.json").read_text())
    train = m["stage_s"]["mapping"]
    return {"samples": m["samples"], "replay_train_s": round(train, 2),
            "replay_samples_per_s": round(m["samples"] / train), "auc": m.get("auc"),
            "replay_wall_s": m["wall_time_s"]}


def core_rate(log: Path) -> dict:
    """The replay's samples (same sampling, same shuffled chunks of ``TRAIN_BATCH``)
    trained in this process; beside it the same batches handed whole to one
    ``partial_fit`` each (the replay before chunking), and the split of the chunked
    time into featurisation and SGD."""
    cfg = RunConfig()
    sampling = sampling_of(cfg)
    rng = np.random.default_rng(cfg.map.seed)
    index = index_cloud_log(log)
    batches, pending, n = [], [], 0
    for rec in read_clouds(log, index):
        pts = thin_points(rec.points, sampling, rng)
        X, y, _ = ray_samples(pts, rec.sensor_pose, sampling, rng)
        pending.append((X, y))
        n += len(y)
        if n >= TRAIN_BATCH:
            X, y = np.vstack([p[0] for p in pending]), np.concatenate([p[1] for p in pending])
            order = rng.permutation(len(y))
            batches.append((X[order], y[order]))
            pending, n = [], 0
    total = sum(len(b[1]) for b in batches[1:])
    rates = {}
    for name, step in (("whole", None), ("chunked", TRAIN_BATCH)):
        hmap = make_map(cfg)
        hmap.partial_fit(*batches[0])  # compiles the kernels and calibrates t0: not timed
        t = time.perf_counter()
        for X, y in batches[1:]:
            for s in range(0, len(y), step or len(y)):
                hmap.partial_fit(X[s : s + (step or len(y))], y[s : s + (step or len(y))])
        rates[name] = total / (time.perf_counter() - t)
    t, nnz = time.perf_counter(), 0
    for X, _ in batches[1:]:
        for s in range(0, len(X), TRAIN_BATCH):
            nnz += len(hmap.features.training_rows(X[s : s + TRAIN_BATCH]).indices)
    feat_s = time.perf_counter() - t
    nnz /= total
    return {"core_samples": total, "core_samples_per_s": round(rates["chunked"]),
            "whole_batch_samples_per_s": round(rates["whole"]),
            "featurise_share": round(feat_s * rates["chunked"] / total, 2),
            "nonzeros_per_row": round(nnz, 1), "weights": hmap.features.n_features_,
            "batch_samples": round(float(np.mean([len(b[1]) for b in batches])))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", type=Path, default=Path("/tmp/map3d_cache"))
    ap.add_argument("--quick", action="store_true", help="half the clouds")
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, duration in LIDARS.items():
        duration = duration / 2 if args.quick else duration
        log = args.cache / f"warehouse_{name}_{duration:g}s.mcap"
        if not log.exists():
            simulate_3d(log, LidarSimConfig(duration=duration, **lidar_model(name)))
        row = {"lidar": name, **replay_rate(log, args.cache / f"{name}_given"),
               **core_rate(log)}
        rows.append(row)
        print(table([row], list(row)), flush=True)
    save_result("bench_map3d" + ("_quick" if args.quick else ""),
                {"machine": machine(), "rows": rows})


if __name__ == "__main__":
    main()
