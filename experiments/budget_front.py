"""The per-cloud sample budget of the 3D map (``[sampling] cloud_budget``) on its AUC /
cost front: a real-size lidar (the simulated 64 × 1,024 ``os1-64``, sweeping, ~65 k
returns a cloud) replayed with SLAM at each budget, in two worlds; for each the samples
trained, the map's AUC against the true world, the map thread's training seconds, the
wall time, clouds a second and peak RSS. The tracking is the same at every budget (the
budget thins only the map's samples), so ATE is a check, not a result.

    python experiments/budget_front.py [--cache DIR] [--budgets 50000 100000 ...]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from bench_slam3d import replay
from common import RESULTS, figure, save_result, table

from slam_hilbert.sim.world3d import LidarSimConfig, lidar_model, simulate_3d

LOGS = {
    "warehouse": LidarSimConfig(duration=20.0, **lidar_model("os1-64")),
    "aisles": LidarSimConfig(world="aisles", duration=15.0, speed=1.5,
                             **lidar_model("os1-64")),
}
BUDGETS = (25_000, 50_000, 100_000, 150_000, 200_000, 400_000, 4_000_000)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", type=Path, default=Path("/tmp/slam3d_cache"))
    ap.add_argument("--budgets", type=int, nargs="+", default=list(BUDGETS))
    ap.add_argument("--logs", nargs="+", default=list(LOGS), choices=list(LOGS))
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in args.logs:
        log = args.cache / f"{name}_os1.mcap"
        if not log.exists():
            print(f"simulating {log} ...", file=sys.stderr)
            simulate_3d(log, LOGS[name])
        for budget in args.budgets:
            with tempfile.TemporaryDirectory() as tmp:
                cfg = Path(tmp) / "budget.toml"
                cfg.write_text(f"[sampling]\ncloud_budget = {budget}\n")
                m = replay(log, Path(tmp) / "run", "--config", str(cfg))
            row = {"log": name, "budget": budget, "samples": m["samples"],
                   "auc": round(m["auc"], 4), "ate_m": round(m["ate_rms_m"], 4),
                   "map_train_s": round(m["map_train_s"], 1),
                   "tracking_s": round(m["stage_s"]["tracking"], 1),
                   "wall_s": round(m["process_wall_s"], 1),
                   "clouds_per_s": m["clouds_per_s"],
                   "peak_rss_mib": m["peak_rss_mib"]}
            print(row, file=sys.stderr)
            rows.append(row)
    print(table(rows, list(rows[0])))
    save_result("budget_front", {"rows": rows})
    with figure(RESULTS / "budget_front.png", figsize=(6, 4)) as (_fig, ax):
        for name in args.logs:
            pts = [r for r in rows if r["log"] == name]
            ax.plot([r["map_train_s"] for r in pts], [r["auc"] for r in pts], "o-", label=name)
            for r in pts:
                ax.annotate(f"{r['budget'] // 1000}k", (r["map_train_s"], r["auc"]),
                            fontsize=7)
        ax.set_xlabel("map training (s, map thread)")
        ax.set_ylabel("AUC against the true world")
        ax.set_title("3D map: per-cloud sample budget, os1-64 with SLAM")
        ax.legend()


if __name__ == "__main__":
    main()
