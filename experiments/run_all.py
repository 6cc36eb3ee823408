"""Run every experiment and benchmark in turn and report each one's wall time and the total.

    python experiments/run_all.py [--quick] [--only NAME ...] [--scheduler tcp://HOST:8786]

Each script writes its own ``results/*.json``; this runner adds ``results/run_all.json``
with the times and exit codes. A failing script is reported and the others still run.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from common import result_paths, save_result, table

HERE = Path(__file__).resolve().parent
POOLED = {"removed_beams.py", "sgd_convergence.py", "gpom_synthetic.py", "sensitivity.py",
          "noisy_inputs.py", "twin_rooms.py", "uncertainty.py"}  # take --workers / --scheduler
# (script, takes --quick); the order puts the benchmarks first, then the paper's sections
SCRIPTS = [
    ("bench_core.py", False), ("bench_io.py", False), ("bench_replay.py", False),
    ("bench_startup.py", False),
    ("intel_features.py", True), ("removed_beams.py", True), ("campus_removed.py", True),
    ("sgd_convergence.py", True), ("gpom_synthetic.py", True), ("sensitivity.py", True),
    ("noisy_inputs.py", True), ("table4_adaptation.py", True), ("online_map.py", False),
    ("compression.py", True),
    ("twin_rooms.py", True), ("odom_lag.py", False), ("bag_formats.py", False),
    ("table5_3d.py", True), ("uncertainty.py", True), ("compact_3d.py", True),
    ("bench_map3d.py", True), ("bench_slam3d.py", True), ("budget_front.py", False),
    ("real_geometry_3d.py", True),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="the quick form where one exists")
    ap.add_argument("--only", nargs="+", help="script names (without .py) to run")
    ap.add_argument("--scheduler", default=None,
                    help="Dask scheduler address for the experiments that run a pool")
    args = ap.parse_args()
    rows, total = [], time.perf_counter()
    for script, has_quick in SCRIPTS:
        if args.only and script.removesuffix(".py") not in args.only:
            continue
        cmd = [sys.executable, str(HERE / script)] + (["--quick"] if args.quick and has_quick
                                                        else [])
        if args.scheduler and script in POOLED:
            cmd += ["--scheduler", args.scheduler]
        print(f"== {' '.join(cmd[1:])}", flush=True)
        t = time.perf_counter()
        rc = subprocess.call(cmd, cwd=HERE.parent)
        rows.append({"script": script, "seconds": time.perf_counter() - t, "exit_code": rc})
    total = time.perf_counter() - total
    print(table(rows, ["script", "seconds", "exit_code"]))
    print(f"total {total / 60:.1f} min")
    save_result(result_paths("run_all", args.quick).name, {"rows": rows, "total_s": total})
    sys.exit(max((r["exit_code"] for r in rows), default=0))


if __name__ == "__main__":
    main()
