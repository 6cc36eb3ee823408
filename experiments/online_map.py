"""The online map of a raw Intel replay, scored against the GMapping-corrected scans: what
loop-closure adaptation repairs, beside no adaptation and the default final rebuild.

The raw log (``intel.clf``, every scan: the replay trains on all of them) is replayed by
SLAM with ``[adaptation] final_map = "online"`` (the map as trained during the run is
saved) with adaptation off and on, and with the defaults (the final rebuild). The test
data are the corrected log's (``intel.gfs.log``, 910 scans at GMapping's poses): 10 % of
them, in blocks of 40 consecutive scans (the paper's protocol, ``paper_split``, seed 0),
as occupied / free samples, so the score says how well the map the run holds agrees with
GMapping's map where the run saw the same walls. (Dropping the raw scans of those blocks
from the replay instead leaves SLAM 23 gaps to bridge on odometry: 1.8 m relations error,
AUC 0.53.) Each run's
trajectory is aligned to the corrected poses by least squares (SE(2), at the corrected
scans' stamps), the test samples are carried into the run's map frame and the map is
scored by ROC AUC there. The relations error of each run is printed beside it.

    python experiments/online_map.py [--tree DIR] [--out DIR] [--runs online none rebuild]
                                     [--set KEY=VALUE ...]

``--tree`` replays with another checkout's code (``PYTHONPATH``), so that a commit can be
measured with this protocol (``git worktree add /tmp/old COMMIT``); the scoring is this
checkout's.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from common import require, save_result, table

from slam_hilbert.evaluation.metrics import roc_auc
from slam_hilbert.evaluation.protocols import (
    evaluate_run,
    load_carmen_posed,
    paper_split,
)
from slam_hilbert.geometry.se2 import interpolate_poses
from slam_hilbert.io.convert import carmen_to_mcap
from slam_hilbert.io.tum import read_tum
from slam_hilbert.maps.hilbert_map import load_map

GFS_TO_IPC = 976052857.337284  # s: the corrected log's stamps are logger time
RUNS = {  # name: [adaptation] settings of the replay
    "none": 'mode = "none"\nfinal_map = "online"\n',
    "online": 'final_map = "online"\n',
    "rebuild": "",
}


def replay(log: Path, out: Path, settings: str, tree: Path | None) -> float:
    """Replay ``log`` into ``out`` with ``[adaptation]`` ``settings``; the wall seconds."""
    cfg = out.with_suffix(".toml")
    cfg.write_text(f"[adaptation]\n{settings}")
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree)
    t = time.perf_counter()
    # run from the tree: ``python -m`` puts the working folder first on the path
    subprocess.run([sys.executable, "-m", "slam_hilbert", "replay", str(log.resolve()),
                    "--out", str(out.resolve()), "--config", str(cfg.resolve()),
                    "--overwrite"], check=True, env=env, stdout=subprocess.DEVNULL,
                   cwd=tree)
    return time.perf_counter() - t


def to_run_frame(run_times: np.ndarray, run_poses: np.ndarray, ref_times: np.ndarray,
                 ref_poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) taking corrected-frame points into the run's map frame: the least-squares
    rigid fit of the corrected positions onto the run's at the corrected stamps."""
    inside = (ref_times >= run_times[0]) & (ref_times <= run_times[-1])
    est = interpolate_poses(ref_times[inside], run_times, run_poses)[:, :2]
    ref = ref_poses[inside, :2]
    me, mr = est.mean(0), ref.mean(0)
    u, _, vt = np.linalg.svd((ref - mr).T @ (est - me))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    R = vt.T @ np.diag([1.0, d]) @ u.T
    return R, me - R @ mr


def score(run: Path, posed, split) -> dict:
    """AUC of ``run``'s map on the held-out corrected samples, and its relations error."""
    t, poses = read_tum(run / "trajectory.tum")
    ref_t = np.array([p.scan.stamp for p in posed]) + GFS_TO_IPC
    ref = np.array([p.sensor_pose for p in posed])
    R, shift = to_run_frame(t, poses, ref_t, ref)
    X = split.test_X @ R.T + shift
    auc = roc_auc(split.test_y, load_map(run / "map.npz").occupancy(X))
    rel = evaluate_run(run, require("intel/intel.relations"))
    m = json.loads((run / "metrics.json").read_text())
    return {"auc": round(float(auc), 4), "closures": m.get("loop_closures"),
            "relations_m": round(rel["trans_mean_m"], 4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tree", type=Path, default=None, help="checkout whose code replays")
    ap.add_argument("--out", type=Path, default=Path("/tmp/online_map"))
    ap.add_argument("--runs", nargs="+", default=list(RUNS), choices=list(RUNS))
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="more [adaptation] settings for every run, e.g. passes=2")
    ap.add_argument("--no-save", action="store_true", help="print only (bisecting)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    posed = load_carmen_posed(require("intel/intel.gfs.log"))
    split = paper_split(posed, seed=0)
    log = args.out / "intel.mcap"
    if not log.exists():
        carmen_to_mcap(require("intel/intel.clf.bz2"), log)
    rows = []
    for name in args.runs:
        run = args.out / name
        extra = "".join(f"{kv.replace('=', ' = ', 1)}\n" for kv in args.set)
        wall = replay(log, run, RUNS[name] + extra, args.tree)
        row = {"map": name, **score(run, posed, split), "wall_s": round(wall, 1)}
        rows.append(row)
        print(row, flush=True)
    print(table(rows, ["map", "auc", "closures", "relations_m", "wall_s"]))
    if not args.no_save:
        save_result("online_map", {"rows": rows, "test_samples": len(split.test_y)})


if __name__ == "__main__":
    main()
