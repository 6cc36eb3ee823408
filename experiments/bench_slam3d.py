"""3D SLAM on simulated lidar logs with drift and loops, beside the same log with its true
poses and beside KISS-ICP and GenZ-ICP (the anchors: ``pip install kiss-icp genz-icp``;
skipped when absent).

Logs (written once into ``--cache``), all with the simulator's drifting odometry:
* ``aisles``: the 16 × 360 lidar at 10 Hz, one 200 m lap of a 48 × 30 m hall with four
  aisles, returning to the start;
* ``warehouse``: the same lidar, 1.3 laps of the 24 × 16 m hall (56 m) at 0.8 m/s;
* ``walk``: the warehouse with a random walk of 10 cm and 2° per cloud on the odometry;
* ``offices``: the same lidar down a furnished office corridor (2.4 m wide, 27 m) and
  back, at 0.8 m/s: clutter, doors, a corridor degenerate along its axis.

Each replay runs in its own process (``python -m slam_hilbert replay``), so wall time and
peak RSS are the run's own. The anchors get the clouds in base_link's frame, each with its
own constant-velocity model, and KISS-ICP once more with the log's odometry increment as
its guess; their ATE is given as it stands (both start at the first odometry pose) and
after the best rigid alignment to the truth; the project's ``ate_rms_m`` is the aligned
figure (``ate_unaligned_m`` beside it).

    python experiments/bench_slam3d.py [--quick] [--cache DIR] [--logs aisles walk]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from slam_hilbert.evaluation.metrics import aligned_position_rms
from slam_hilbert.geometry.se3 import apply, invert
from slam_hilbert.io.cloud_log import ground_truth_transform, index_cloud_log, read_clouds
from slam_hilbert.sim.world3d import LidarSimConfig, simulate_3d

LOGS = {
    "aisles": LidarSimConfig(world="aisles", duration=150.0, speed=1.5),
    "warehouse": LidarSimConfig(duration=90.0),
    "walk": LidarSimConfig(duration=30.0, speed=1.5, odom_walk_trans=0.10,
                           odom_walk_rot=np.radians(2.0), seed=1),
    "offices": LidarSimConfig(world="offices", duration=80.0),
}
QUICK = {"aisles": 60.0, "warehouse": 75.0, "walk": 20.0, "offices": 70.0}


def replay(log: Path, out: Path, *extra: str) -> dict:
    """One replay in a child process: its metrics plus wall time and its own peak RSS
    (``wait4``'s, not the maximum over every child so far)."""
    t = time.perf_counter()
    with tempfile.TemporaryFile() as err:
        child = subprocess.Popen([sys.executable, "-m", "slam_hilbert", "replay", str(log),
                                  "--out", str(out), "--overwrite", *extra],
                                 stdout=subprocess.DEVNULL, stderr=err)
        _, status, usage = os.wait4(child.pid, 0)
        child.returncode = os.waitstatus_to_exitcode(status)
        if child.returncode:
            err.seek(0)
            sys.exit(f"replay of {log} failed:\n{err.read().decode()[-2000:]}")
    wall = time.perf_counter() - t
    m = json.loads((out / "metrics.json").read_text())
    m["process_wall_s"] = round(wall, 2)
    m["peak_rss_mib"] = round(usage.ru_maxrss / 1024, 1)  # ru_maxrss: KiB on Linux
    m["clouds_per_s"] = round(m["scans"] / wall, 2)
    return m


def anchor_odometry(name: str, max_range: float = 40.0):
    """A KISS-ICP or GenZ-ICP odometry (None when not installed) at the project's voxel
    (0.3 m, close to max_range / 100), deskew off."""
    try:
        if name == "kiss_icp":
            from kiss_icp.config import load_config
            from kiss_icp.kiss_icp import KissICP as Odometry
        else:
            from genz_icp.config import load_config
            from genz_icp.genz_icp import GenZICP as Odometry
    except ImportError:
        return None
    cfg = load_config(None)
    cfg.data.max_range, cfg.data.min_range, cfg.data.deskew = max_range, 0.5, False
    cfg.mapping.voxel_size = 0.3
    return Odometry(cfg)


def anchor(name: str, log: Path, odometry_guess: bool) -> dict | None:
    """KISS-ICP or GenZ-ICP on the log's clouds in base_link's frame, with its own
    motion model or (KISS-ICP) the odometry increment as its guess; ATE as it stands
    (both start at the first odometry pose) and after the best rigid alignment."""
    odo = anchor_odometry(name)
    if odo is None:
        return None
    idx = index_cloud_log(log)
    est, gt, prev = [], [], None
    t = time.perf_counter()
    for rec in read_clouds(log, idx):
        if odometry_guess and prev is not None:
            odo.last_delta = invert(prev) @ rec.odom_pose
        prev = rec.odom_pose
        odo.register_frame(apply(rec.mount, rec.points), np.zeros(len(rec.points)))
        if not est:
            start = rec.odom_pose @ invert(odo.last_pose)
        est.append((start @ odo.last_pose)[:3, 3])
        gt.append(ground_truth_transform(idx, rec.stamp)[:3, 3])
    wall = time.perf_counter() - t
    est, gt = np.array(est), np.array(gt)
    return {"ate_rms_m": float(np.sqrt(np.mean(np.sum((est - gt) ** 2, axis=1)))),
            "ate_aligned_m": aligned_position_rms(est, gt),
            "clouds_per_s": round(len(est) / wall, 1)}


ANCHORS = {"kiss_icp_odometry": ("kiss_icp", True), "kiss_icp": ("kiss_icp", False),
           "genz_icp": ("genz_icp", False)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", type=Path, default=Path("/tmp/slam3d_cache"))
    ap.add_argument("--logs", nargs="+", default=list(LOGS), choices=list(LOGS))
    ap.add_argument("--quick", action="store_true", help="shorter logs")
    ap.add_argument("--config", type=Path, default=None, help="TOML for the SLAM replays")
    ap.add_argument("--out", type=Path,
                    default=Path(__file__).parent / "results" / "bench_slam3d.json")
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    rows = {}
    for name in args.logs:
        cfg = LOGS[name]
        if args.quick:
            cfg = LidarSimConfig(**{**cfg.__dict__, "duration": QUICK[name]})
        log = args.cache / f"{name}{'_quick' if args.quick else ''}.mcap"
        if not log.exists():
            simulate_3d(log, cfg)
        slam = replay(log, args.cache / f"{name}_slam",
                      *(["--config", str(args.config)] if args.config else []))
        given = replay(log, args.cache / f"{name}_given", "--poses", "given")
        row = {"clouds": slam["scans"], "keyframes": slam["keyframes"],
               "loop_closures": slam["loop_closures"],
               "false_closures": slam["false_closures"], "ate_rms_m": slam["ate_rms_m"],
               "auc": slam["auc"], "auc_given_poses": given["auc"],
               "clouds_per_s": slam["clouds_per_s"], "peak_rss_mib": slam["peak_rss_mib"],
               "frontend_failures": slam["frontend_failures"],
               "stage_s": slam["stage_s"],
               **{key: anchor(name, log, guess) for key, (name, guess) in ANCHORS.items()}}
        rows[name] = row
        anchors = "  ".join(f"{key} {(row[key] or {}).get('ate_aligned_m', float('nan')):.3f}"
                            for key in ANCHORS)
        print(f"{name:10s} clouds {row['clouds']:5d}  loops {row['loop_closures']:3d} "
              f"(false {row['false_closures']})  ATE {row['ate_rms_m']:.3f} m  "
              f"AUC {row['auc']:.4f} (given poses {row['auc_given_poses']:.4f})  "
              f"{row['clouds_per_s']:.1f} clouds/s  peak {row['peak_rss_mib']:.0f} MiB  | "
              f"aligned ATE: {anchors}", flush=True)
        args.out.write_text(json.dumps(rows, indent=2) + "\n")  # after each log: kept


if __name__ == "__main__":
    main()
