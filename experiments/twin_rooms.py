"""False loop-closure opportunities: identical rooms vs distinct rooms (issue: SLAM, item 5).

The simulator's ``twin_rooms`` world repeats one room layout, so scans from different
rooms match; ``distinct_rooms`` is the same floor plan with different furniture (the
clean run). Same seeds, same trajectories and sensor noise; 200 s each; default replay.
Reports ATE after SE(2) alignment per seed, the ratio of the means, and the closures
whose measured relative pose is off the simulator's truth (> 0.2 m or > 3°).

    python experiments/twin_rooms.py [--seeds 8] [--workers N] [--quick]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from common import add_pool_args, result_paths, run_pool, save_result, table

from slam_hilbert.config import RunConfig
from slam_hilbert.evaluation.protocols import false_closures
from slam_hilbert.pipeline.run import run_replay
from slam_hilbert.sim.world2d import SimConfig, simulate


def job(world: str, seed: int, duration: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "log.mcap"
        simulate(log, SimConfig(world=world, seed=seed, duration=duration))
        cfg = RunConfig()
        cfg.adaptation.mode = "none"  # the trajectory does not depend on the map
        m = run_replay(log, Path(tmp) / "run", cfg)
        return {"world": world, "seed": seed, "ate_rms_m": m["ate_rms_m"],
                "loop_closures": m["loop_closures"],
                "false_closures": false_closures(Path(tmp) / "run", log)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    add_pool_args(ap)
    ap.add_argument("--seeds", type=int, default=8)
    args = ap.parse_args()
    seeds, duration = (range(2), 120.0) if args.quick else (range(args.seeds), 200.0)
    jobs = [(w, s, duration) for w in ("distinct_rooms", "twin_rooms") for s in seeds]
    rows = run_pool(job, jobs, args.workers, args.scheduler)
    print(table(rows, ["world", "seed", "ate_rms_m", "loop_closures", "false_closures"]))
    ate = {w: np.array([r["ate_rms_m"] for r in rows if r["world"] == w])
           for w in ("distinct_rooms", "twin_rooms")}
    summary = {"mean_ate_distinct_m": float(ate["distinct_rooms"].mean()),
               "mean_ate_twin_m": float(ate["twin_rooms"].mean()),
               "ratio_of_means": float(ate["twin_rooms"].mean() / ate["distinct_rooms"].mean()),
               "median_ratio": float(np.median(ate["twin_rooms"] / ate["distinct_rooms"])),
               "false_closures": int(sum(r["false_closures"] for r in rows))}
    print(summary)
    save_result(result_paths("twin_rooms", args.quick).name,
                {"seeds": list(seeds), "duration_s": duration, "rows": rows,
                 "summary": summary})


if __name__ == "__main__":
    main()
