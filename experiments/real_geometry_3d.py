"""3D SLAM on real geometry: a 64-beam lidar carried through a real building (the
occupied cells of OctoMap's Freiburg building 079, ``../shared/data/octomap/geb079.bt``),
frames 0.5 s apart with turns of up to 43° between them — the case where a track without
odometry is lost — beside KISS-ICP and GenZ-ICP on the same clouds.

The building's occupied cells are the world (``sim.voxel_world``), so the truth is exact:
the trajectory, and the map's AUC on test rays cast from the true poses. The route walks
the corridor (2.5 m wide, 35 m long: degenerate along its axis but for door frames and
clutter), swaying ±8° in heading and ±2° in roll and pitch, stands, turns about in five
frames, walks back and turns to the wall and away again. Variants of one log:

* ``none``: no odometry (the front end's own motion model);
* ``drift``: odometry with a random walk of 5 cm and 1° a frame on the body side;
* ``east``: no odometry, the same walk from the corridor's middle to its east end;
* ``sharp``: no odometry, the same turns in steps of up to 60° between frames.

    python experiments/real_geometry_3d.py [--quick] [--cache DIR] [--variants none drift]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_slam3d import anchor_odometry, replay
from common import require

from slam_hilbert.evaluation.metrics import aligned_position_rms
from slam_hilbert.geometry.se3 import apply, invert
from slam_hilbert.io.cloud_log import ground_truth_transform, index_cloud_log, read_clouds
from slam_hilbert.sim.posed_log import drifting, walked_poses, write_posed_log
from slam_hilbert.sim.voxel_world import VoxelWorld
from slam_hilbert.sim.world3d import LidarSimConfig

FRAME_DT = 0.5  # s between frames
LIDAR = LidarSimConfig(rings=64, azimuths=1024, fov_up=np.radians(45.0),
                       fov_down=np.radians(-45.0), max_range=40.0, range_noise=0.01,
                       dropout=0.02)
FLOOR_Z = -0.12  # the corridor's floor in geb079 (m)
SENSOR_HEIGHT = 0.9  # m above the floor


def route(start_x: float, sharp: bool = False, seed: int = 0) -> np.ndarray:
    """True base_link poses ``(F, 4, 4)`` of the walk (module docstring) from
    ``start_x`` along the corridor; ``sharp``: the same turns in fewer, sharper steps."""
    def turns(*degrees: float) -> list[tuple[float, float]]:
        return [(0.0, np.radians(d)) for d in degrees]

    steps: list[tuple[float, float]] = [(0.0, 0.0)] * 8  # standing
    steps += [(0.36, 0.0)] * 38  # down the corridor
    steps += turns(60, 60, 60) if sharp else turns(43, 40, 35, 32, 30)  # turn about
    steps += [(0.36, 0.0)] * 30  # back
    steps += (turns(60, 30, -60, -30) if sharp  # to the wall and away
              else turns(43, 30, 17) + turns(-40, -35, -15))
    steps += [(0.36, 0.0)] * 6
    return walked_poses(steps, (start_x, -0.05, 0.0), FLOOR_Z + SENSOR_HEIGHT, seed=seed)


# variant: (route start x, sharp turns, odometry, seed)
VARIANTS = {"none": (-5.0, False, False, 0), "drift": (-5.0, False, True, 0),
            "east": (12.0, False, False, 1), "sharp": (-5.0, True, False, 2)}


def write_log(path: Path, world: VoxelWorld, variant: str) -> int:
    """The log of one variant (module docstring)."""
    start_x, sharp, odometry, seed = VARIANTS[variant]
    truth = route(start_x, sharp, seed)
    odom = drifting(truth, 0.05, np.radians(1.0), seed + 1) if odometry else None
    return write_posed_log(path, world, truth, LIDAR, FRAME_DT, odom, seed + 2)


def anchor(name: str, log: Path) -> dict | None:
    """KISS-ICP or GenZ-ICP with its own constant-velocity model; ATE after alignment."""
    odo = anchor_odometry(name, max_range=30.0)
    if odo is None:
        return None
    idx = index_cloud_log(log)
    est, gt = [], []
    t = time.perf_counter()
    for rec in read_clouds(log, idx):
        odo.register_frame(apply(rec.mount, rec.points), np.zeros(len(rec.points)))
        est.append(odo.last_pose[:3, 3].copy())
        gt.append(ground_truth_transform(idx, rec.stamp)[:3, 3])
    wall = time.perf_counter() - t
    return {"ate_aligned_m": aligned_position_rms(np.array(est), np.array(gt)),
            "clouds_per_s": round(len(est) / wall, 2)}


def same_points_aucs(log: Path, world: VoxelWorld, run: Path,
                     resolutions: tuple[float, ...] = (0.1, 0.2, 0.4)) -> dict:
    """The run's map and OctoMap (each resolution, built from the clouds at their true
    poses) scored on one set of test points along the true rays of every fifth cloud."""
    from slam_hilbert.config import load_config as load_run_config
    from slam_hilbert.evaluation.metrics import roc_auc
    from slam_hilbert.geometry.se3 import make_transform
    from slam_hilbert.io.octomap_tree import have_octomap
    from slam_hilbert.maps.cloud_mapping import sampling_of
    from slam_hilbert.maps.hilbert_map import load_map
    from slam_hilbert.pipeline.cloud_truth import WorldTests
    from slam_hilbert.viz.octomap_export import OctoMapBaseline

    sampling = sampling_of(load_run_config(run / "config.toml"))
    idx = index_cloud_log(log)
    tests = WorldTests(world, idx, sampling)
    trees = {r: OctoMapBaseline(r, sampling.max_range) for r in resolutions} \
        if have_octomap() else {}
    for rec in read_clouds(log, idx):
        tests.offer(rec)
        sensor = ground_truth_transform(idx, rec.stamp) @ rec.mount
        pts = apply(sensor, rec.points[np.isfinite(rec.points).all(1)])
        for tree in trees.values():
            tree.insert(pts, sensor[:3, 3])
    P, y = tests.points()
    first = np.loadtxt(run / "trajectory.tum", max_rows=1)
    g0 = np.loadtxt(run / "ground_truth.tum", max_rows=1)
    world_from_map = make_transform(g0[1:4], g0[4:8]) @ invert(make_transform(first[1:4],
                                                                              first[4:8]))
    out = {"test_points": len(y),
           "hilbert": roc_auc(y, load_map(run / "map.npz").occupancy(
               apply(invert(world_from_map), P)))}
    out.update({f"octomap_{r:g}m_true_poses": roc_auc(y, t.occupancy(P))
                for r, t in trees.items()})
    return out


def write_pcd_folder(log: Path, folder: Path) -> None:
    """The log's clouds as a folder of binary PCD frames (x y z float32) with
    ``times.txt``: the frame-folder input, without odometry."""
    folder.mkdir(parents=True, exist_ok=True)
    idx = index_cloud_log(log)
    stamps = []
    for k, rec in enumerate(read_clouds(log, idx)):
        pts = rec.points[np.isfinite(rec.points).all(1)].astype("<f4")
        head = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
                f"COUNT 1 1 1\nWIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
                f"POINTS {len(pts)}\nDATA binary\n")
        (folder / f"{k:06d}.pcd").write_bytes(head.encode() + pts.tobytes())
        stamps.append(rec.stamp)
    np.savetxt(folder / "times.txt", np.asarray(stamps) - stamps[0], fmt="%.6f")


def folder_ate(log: Path, run: Path) -> float:
    """ATE (aligned) of a frame-folder replay against the log's truth, frame by frame."""
    idx = index_cloud_log(log)
    truth = [ground_truth_transform(idx, rec.stamp)[:3, 3] for rec in read_clouds(log, idx)]
    est = np.loadtxt(run / "trajectory.tum")[:, 1:4]
    return aligned_position_rms(est, np.array(truth[: len(est)]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", type=Path, default=Path("/tmp/real_geometry_cache"))
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--no-anchors", action="store_true")
    ap.add_argument("--quick", action="store_true",
                    help="the no-odometry log alone, without the anchors")
    ap.add_argument("--config", type=Path, default=None, help="TOML for the SLAM replays")
    ap.add_argument("--out", type=Path,
                    default=Path(__file__).parent / "results" / "real_geometry_3d.json")
    args = ap.parse_args()
    if args.quick:
        args.variants, args.no_anchors = ["none"], True
        args.out = args.out.with_name(args.out.stem + "_quick.json")
    bt = require("octomap/geb079.bt")
    args.cache.mkdir(parents=True, exist_ok=True)
    world = VoxelWorld.from_octomap(bt)
    rows = {}
    for variant in args.variants:
        log = args.cache / f"geb079_{variant}.mcap"
        if not log.exists():
            write_log(log, world, variant)
        extra = ["--config", str(args.config)] if args.config else []
        slam = replay(log, args.cache / f"{variant}_slam", *extra)
        row = {k: slam.get(k) for k in ("frontend_doubtful_fits",
            "scans", "keyframes", "loop_closures", "false_closures", "ate_rms_m", "auc",
            "clouds_per_s", "peak_rss_mib", "frontend_failures",
            "frontend_heading_searches", "warnings")}
        row["same_points_auc"] = same_points_aucs(log, world, args.cache / f"{variant}_slam")
        if not VARIANTS[variant][2] and not args.no_anchors:
            row.update({k: anchor(k, log) for k in ("kiss_icp", "genz_icp")})
        if variant == "none":  # the same clouds as a PCD frame folder
            folder = args.cache / "geb079_pcd"
            if not folder.exists():
                write_pcd_folder(log, folder)
            pcd = replay(folder, args.cache / "pcd_slam", *extra)
            row["pcd_folder"] = {"ate_rms_m": folder_ate(log, args.cache / "pcd_slam"),
                                 "scans": pcd["scans"], "clouds_per_s": pcd["clouds_per_s"],
                                 "peak_rss_mib": pcd["peak_rss_mib"]}
        rows[variant] = row
        print(variant, json.dumps(row), flush=True)
        args.out.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
