"""Replay benchmark: whole raw logs through SLAM + online mapping, per stage.

    python experiments/bench_replay.py [--log intel fr079 campus | PATH ...] [--repeat 3]
                                       [--serial] [--adaptation-pass]

Each log (a public one by name, or any CARMEN / MCAP / ROS bag by path) is converted to
MCAP once, then replayed ``--repeat`` times with the default configuration, each in a new
``slam-hilbert replay`` process (so start-up and peak memory are the run's own). Printed
per log: the best wall time and the spread, ms per scan, × real time, peak RSS, the
relations error where the log has relations, and the stages of the best run with their
share of the wall time (stages on the tracking and map threads run beside the main
thread's; the 40 % / 25 % limits of the performance targets are flagged). ``--serial``
turns the threads off (the single-core baseline); ``--adaptation-pass`` also times one
adaptation pass over every keyframe at the final poses, point against Gaussian inputs.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import require, save_result

from slam_hilbert.config import RunConfig, to_toml
from slam_hilbert.evaluation.metrics import relations_error
from slam_hilbert.io.carmen import read_relations
from slam_hilbert.io.convert import carmen_to_mcap
from slam_hilbert.io.tum import read_tum
from slam_hilbert.pipeline.run import run_replay
from slam_hilbert.slam.system import SlamSystem
from slam_hilbert.telemetry import MAP_THREAD

LOGS = {"intel": ("intel/intel.clf.bz2", "intel/intel.relations"),
        "fr079": ("fr079/fr079.clf.bz2", "fr079/fr079.relations"),
        "campus": ("fr-campus/freiburg-campus-corrected.log.gz", None)}
STAGE_LIMIT, ADAPTATION_LIMIT = 0.40, 0.25  # shares of the wall time (the targets)


def adaptation_pass(system: SlamSystem) -> dict:
    """Seconds for one SGD pass over every keyframe (points, then Gaussian inputs), each
    on a copy of the final map; the marginals are computed once beforehand. A negative
    ``min_shift`` and no budget make ``adapt`` take every keyframe, moved or not."""
    t = time.perf_counter()
    system.keyframe_covariances()
    out = {"marginals_s": time.perf_counter() - t, "keyframes": len(system.keyframes)}
    final = system.hmap
    for name, distribution in (("points_s", False), ("gaussian_s", True)):
        system.hmap = copy.deepcopy(final)
        t = time.perf_counter()
        system.mapper.adapt(passes=1, min_shift=-1.0, distribution=distribution, budget=0)
        system.mapper.sync()
        out[name] = time.perf_counter() - t
    system.hmap = final
    return out


def replay_with_adaptation_pass(log: Path, cfg: RunConfig, out: Path) -> dict:
    """An in-process replay of ``log``, then ``adaptation_pass`` on its final state."""
    passes: dict = {}
    run_replay(log, out, cfg, on_finish=lambda system: passes.update(adaptation_pass(system)),
               overwrite=True)
    return passes


def replay_process(log: Path, out: Path, config: Path) -> dict:
    """One ``slam-hilbert replay`` in a new process: its metrics, process wall time and
    peak RSS (MiB)."""
    t = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "slam_hilbert", "replay", str(log),
                             "--out", str(out), "--config", str(config), "--overwrite"],
                            stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    if status:
        sys.exit(f"replay of {log} failed (status {status})")
    metrics = json.loads((out / "metrics.json").read_text())
    return {"metrics": metrics, "process_s": time.perf_counter() - t,
            "peak_rss_mib": usage.ru_maxrss / 1024}


def bench_log(name: str, source: Path, relations: Path | None, cfg: RunConfig,
              repeat: int, tmp: Path) -> dict:
    mcap, t_convert = source, 0.0
    if not (source.is_dir() or source.suffix in (".mcap", ".bag", ".db3")):  # CARMEN
        mcap = tmp / f"{name}.mcap"
        t = time.perf_counter()
        carmen_to_mcap(source, mcap)
        t_convert = time.perf_counter() - t
    config = tmp / "config.toml"
    config.write_text(to_toml(cfg.to_dict()))
    runs = [replay_process(mcap, tmp / f"{name}_run{i}", config) for i in range(repeat)]
    walls = [r["metrics"]["wall_time_s"] for r in runs]
    best = min(range(repeat), key=walls.__getitem__)
    out = tmp / f"{name}_run{best}"
    times, poses = read_tum(out / "trajectory.tum")
    m = runs[best]["metrics"]
    duration = float(times[-1] - times[0])
    row = {"log": name, "scans": m["scans"], "keyframes": m["keyframes"],
           "loop_closures": m["loop_closures"], "convert_s": t_convert,
           "wall_s": walls, "best_s": walls[best], "process_s": runs[best]["process_s"],
           "ms_per_scan": 1e3 * walls[best] / max(m["scans"], 1),
           "recording_s": duration, "x_real_time": duration / walls[best],
           "peak_rss_mib": max(r["peak_rss_mib"] for r in runs),
           "stage_s": m["stage_s"], "map_thread": m.get("map_thread", False)}
    if relations is not None:
        row["relations"] = relations_error(times, poses, read_relations(relations))
    return row


def report(row: dict) -> None:
    w = row["wall_s"]
    print(f"\n{row['log']}: {row['scans']} scans, {row['keyframes']} keyframes, "
          f"{row['loop_closures']} loop closures")
    print(f"  replay best {row['best_s']:.1f} s of {len(w)} (spread {min(w):.1f}–{max(w):.1f} s;"
          f" process {row['process_s']:.1f} s with start-up); {row['ms_per_scan']:.2f} ms/scan;"
          f" {row['x_real_time']:.1f}x real time; peak RSS {row['peak_rss_mib']:.0f} MiB")
    if "relations" in row:
        r = row["relations"]
        print(f"  relations ({r['count']}): {r['trans_mean_m']:.4f} ± {r['trans_std_m']:.4f} m,"
              f" {r['rot_mean_deg']:.3f} ± {r['rot_std_deg']:.3f} deg")
    threaded = {"tracking", *MAP_THREAD} if row["map_thread"] else set()
    for stage, sec in sorted(row["stage_s"].items(), key=lambda kv: -kv[1]):
        share = sec / row["best_s"]
        limit = ADAPTATION_LIMIT if stage == "adaptation" else STAGE_LIMIT
        if stage in threaded:  # busy time on its own thread, shared cores: no limit
            flag = "  (own thread; limits apply to --serial)"
        else:
            flag = f"  > {limit:.0%}" if share > limit else ""
        print(f"    {stage:<26s} {sec:7.2f} s {share:6.1%}{flag}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--log", nargs="+", default=["intel", "fr079"],
                    help=f"public logs ({', '.join(LOGS)}) or paths to logs")
    ap.add_argument("--repeat", type=int, default=3, help="replays per log (best reported)")
    ap.add_argument("--serial", action="store_true",
                    help="no tracking or map thread (the one-core baseline)")
    ap.add_argument("--adaptation-pass", action="store_true",
                    help="also time one adaptation pass over all keyframes (in process)")
    args = ap.parse_args()
    cfg = RunConfig()
    if args.serial:
        cfg.frontend.background = cfg.map.background = False
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.log:
            if name in LOGS:
                src, rel = LOGS[name]
                source, relations = require(src), (require(rel) if rel else None)
            else:
                source, relations, name = Path(name), None, Path(name).stem
            rows.append(bench_log(name, source, relations, cfg, args.repeat, Path(tmp)))
            report(rows[-1])
            if args.adaptation_pass:
                mcap = Path(tmp) / f"{name}.mcap"
                passes = replay_with_adaptation_pass(mcap if mcap.exists() else source, cfg,
                                                     Path(tmp) / "pass")
                print(f"  one adaptation pass over all {passes['keyframes']} keyframes: "
                      f"Gaussian inputs {passes['gaussian_s']:.1f} s, points "
                      f"{passes['points_s']:.1f} s (ratio "
                      f"{passes['gaussian_s'] / passes['points_s']:.1f})")
                rows[-1]["adaptation_pass"] = passes
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    suffix = "_serial" if args.serial else ""
    save_result(f"bench_replay{suffix}", {"repeat": args.repeat, "serial": args.serial,
                                          "logs": rows, "bench_rss_mib": rss})


if __name__ == "__main__":
    main()
