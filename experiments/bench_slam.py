"""SLAM accuracy table: every real log with relations and every stress log, beside the
committed figures.

    python experiments/bench_slam.py [--log intel fr079 ring_bias ...] [--config C.toml]
                                     [--update]

Real logs (``$SLAM_HILBERT_DATA``: Intel, Freiburg 079) are converted to MCAP once and
replayed with the default configuration; their relations error (Kümmerle et al. 2009)
is printed. Stress logs (``slam_hilbert.sim.stress_logs``: biased odometry on a 300 m ring,
a late return, sensors of 180–1,080 beams and 30–80 m, a hall where scans see little)
are simulated from their seeds and scored against their truth: ATE, AUC against the true
world, loop closures and false closures (measured relative pose off the ground truth by
more than 0.2 m / 3°). Every figure is printed beside the committed one
(``tests/slam_baselines.json``) with its change; a change to SLAM or matching code shows
this table; ``--config`` replays with a candidate configuration instead of the defaults
(the table a change of default must show). ``--update`` writes the figures of this run as
the new committed ones; ``tests/test_replay.py`` asserts each real-log figure ≤ committed
+ 3 %.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import tomllib
from pathlib import Path

from common import require, save_result

from slam_hilbert.config import RunConfig, load_config
from slam_hilbert.evaluation.metrics import relations_error
from slam_hilbert.evaluation.protocols import false_closures
from slam_hilbert.io.carmen import read_relations
from slam_hilbert.io.convert import carmen_to_mcap
from slam_hilbert.io.tum import read_tum
from slam_hilbert.pipeline.run import run_replay
from slam_hilbert.sim.stress_logs import STRESS_LOGS, stress_log

REAL = {"intel": ("intel/intel.clf.bz2", "intel/intel.relations"),
        "fr079": ("fr079/fr079.clf.bz2", "fr079/fr079.relations")}
BASELINES = Path(__file__).resolve().parent.parent / "tests" / "slam_baselines.json"
TOLERANCE = 0.03  # a figure more than 3 % worse than committed is flagged


def score(name: str, cache: Path, out: Path, cfg: RunConfig) -> dict:
    """Replay one log with ``cfg``; its figures (lower is better except AUC)."""
    if name in REAL:
        log = cache / f"{name}.mcap"
        if not log.exists():
            carmen_to_mcap(require(REAL[name][0]), log)
    else:
        log = stress_log(name, cache)
    t = time.perf_counter()
    m = run_replay(log, out, cfg, overwrite=True)
    row = {"log": name, "scans": m["scans"], "closures": m["loop_closures"],
           "wall_s": round(time.perf_counter() - t, 2)}
    if name in REAL:
        times, poses = read_tum(out / "trajectory.tum")
        r = relations_error(times, poses, read_relations(require(REAL[name][1])))
        row["relations_m"] = r["trans_mean_m"]
        row["relations_deg"] = r["rot_mean_deg"]
    else:
        row["ate_m"] = m["ate_rms_m"]
        row["auc"] = m["auc"]
        row["false_closures"] = false_closures(out, log)
    return row


def compare(row: dict, committed: dict | None) -> list[str]:
    """Lines ``metric now committed change`` for a log, flagged when worse by > 3 %."""
    lines = []
    for key in ("relations_m", "relations_deg", "ate_m", "auc", "closures", "false_closures"):
        if key not in row:
            continue
        now, then = row[key], (committed or {}).get(key)
        if then is None:
            lines.append(f"    {key:<15s} {now:10.4f}")
            continue
        worse = (then - now) if key == "auc" else (now - then)
        rel = worse / abs(then) if then else (0.0 if worse == 0 else float("inf"))
        flag = "  WORSE" if key not in ("closures",) and rel > TOLERANCE and worse > 1e-9 \
            else ""
        lines.append(f"    {key:<15s} {now:10.4f}  committed {then:10.4f}  "
                     f"{'+' if worse >= 0 else ''}{100 * rel:6.1f} %{flag}")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--log", nargs="+", default=[*REAL, *STRESS_LOGS],
                    help=f"logs: {', '.join([*REAL, *STRESS_LOGS])}")
    ap.add_argument("--cache", default=None,
                    help="folder for converted and simulated logs (default: a temporary one)")
    ap.add_argument("--config", default=None, metavar="FILE.toml",
                    help="replay with this configuration (default: the built-in defaults)")
    ap.add_argument("--update", action="store_true",
                    help="write this run's figures as the committed ones")
    args = ap.parse_args()
    if args.update and args.config:
        ap.error("--update commits the defaults' figures; drop --config")
    cfg = load_config(args.config)
    committed = json.loads(BASELINES.read_text()) if BASELINES.exists() else {}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(args.cache) if args.cache else Path(tmp)
        for name in args.log:
            row = score(name, cache, Path(tmp) / "runs" / name, cfg)
            rows.append(row)
            print(f"{name}: {row['scans']} scans, {row['closures']} closures, "
                  f"{row['wall_s']:.1f} s")
            print("\n".join(compare(row, committed.get(name))), flush=True)
    name = "bench_slam" if not args.config else f"bench_slam_{Path(args.config).stem}"
    save_result(name, {"config": tomllib.loads(Path(args.config).read_text())
                       if args.config else {}, "logs": rows})
    if args.update:
        for row in rows:
            committed[row["log"]] = {k: v for k, v in row.items() if k not in ("log", "wall_s")}
        BASELINES.write_text(json.dumps(committed, indent=2, sort_keys=True) + "\n")
        print(f"committed figures written to {BASELINES}")


if __name__ == "__main__":
    main()
