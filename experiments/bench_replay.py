"""Replay benchmark: a full raw log (Intel, or FR079) through SLAM + online mapping, per stage.

    python experiments/bench_replay.py [--log intel|fr079]

Converts the raw CARMEN log to MCAP, replays it with the default configuration, and
prints wall time against the recording's length, the per-stage breakdown (disjoint:
I/O, tracking of non-keyframe scans, keyframe matching, loop verification, graph
updates, mapping, adaptation, offset estimate) and the relations error. Then times one
adaptation pass over all keyframes at their final poses: point inputs (the baseline)
and Gaussian inputs from the marginal covariances (the loop-closure adaptation).
"""

from __future__ import annotations

import argparse
import copy
import resource
import tempfile
import time
from pathlib import Path

from common import require, save_result

from slam_hilbert.config import RunConfig
from slam_hilbert.io.carmen import read_relations
from slam_hilbert.io.convert import carmen_to_mcap
from slam_hilbert.io.tum import read_tum
from slam_hilbert.metrics import relations_error
from slam_hilbert.pipeline import run_replay
from slam_hilbert.slam.system import SlamSystem

LOGS = {"intel": ("intel/intel.clf.bz2", "intel/intel.relations"),
        "fr079": ("fr079/fr079.clf.bz2", "fr079/fr079.relations")}


def adaptation_pass(backend: SlamSystem) -> dict:
    """Seconds for one SGD pass over every keyframe (points, then Gaussian inputs), each
    on a copy of the final map; the marginals are computed once beforehand. A negative
    ``min_shift`` makes ``adapt`` take every keyframe, moved or not."""
    t = time.perf_counter()
    backend.keyframe_covariances()
    out = {"marginals_s": time.perf_counter() - t, "keyframes": len(backend.keyframes)}
    final = backend.hmap
    for name, distribution in (("points_s", False), ("gaussian_s", True)):
        backend.hmap = copy.deepcopy(final)
        t = time.perf_counter()
        backend.mapper.adapt(passes=1, min_shift=-1.0, distribution=distribution)
        out[name] = time.perf_counter() - t
    backend.hmap = final
    return out


def _offset(text: str) -> float | str:
    return text if text == "auto" else float(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--log", choices=sorted(LOGS), default="intel")
    ap.add_argument("--odom-time-offset", type=_offset, default="auto",
                    help="input.odom_time_offset: seconds, or 'auto' (estimated from the "
                         "scans; see odom_lag.py)")
    args = ap.parse_args()
    cfg = RunConfig()
    cfg.input.odom_time_offset = args.odom_time_offset
    clf, rel = (require(p) for p in LOGS[args.log])
    with tempfile.TemporaryDirectory() as tmp:
        mcap = Path(tmp) / "log.mcap"
        t = time.perf_counter()
        carmen_to_mcap(clf, mcap)
        t_convert = time.perf_counter() - t
        out = Path(tmp) / "run"
        adapt: dict = {}
        peak = {}

        def after_replay(system: SlamSystem) -> None:
            # the process's peak so far: conversion and the replay, before the pass copies
            peak["rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            adapt.update(adaptation_pass(system))

        m = run_replay(mcap, out, cfg, on_finish=after_replay)
        wall = m["wall_time_s"]  # the replay alone, outputs included
        times, poses = read_tum(out / "trajectory.tum")
        r = relations_error(times, poses, read_relations(rel))
        duration = float(times[-1] - times[0])  # the scans' span: the recording
    print(f"{args.log}: {m['scans']} scans, {m['keyframes']} keyframes, "
          f"{m['loop_closures']} loop closures; conversion {t_convert:.1f} s")
    print(f"odometry time offset {m['odom_time_offset_s']:+.3f} s "
          f"({args.odom_time_offset}); odometry repairs {m['repaired'] or 'none'}")
    print(f"replay {wall:.1f} s for a {duration:.0f} s recording: {duration / wall:.1f}x real time"
          f"; peak RSS {peak['rss_mib']:.0f} MiB (conversion included)")
    for stage, sec in sorted(m["stage_s"].items(), key=lambda kv: -kv[1]):
        print(f"  {stage:<22s} {sec:7.1f} s")
    print(f"relations ({r['count']}): {r['trans_mean_m']:.4f} ± {r['trans_std_m']:.4f} m, "
          f"{r['rot_mean_deg']:.3f} ± {r['rot_std_deg']:.3f} deg")
    print(f"one adaptation pass over all {adapt['keyframes']} keyframes: "
          f"Gaussian inputs {adapt['gaussian_s']:.1f} s, point inputs {adapt['points_s']:.1f} s "
          f"(ratio {adapt['gaussian_s'] / adapt['points_s']:.1f}); marginals "
          f"{adapt['marginals_s']:.1f} s")
    suffix = ("" if args.odom_time_offset == "auto"
              else f"_offset{float(args.odom_time_offset):+.2f}")
    save_result(f"bench_replay_{args.log}{suffix}",
                {"odom_time_offset": args.odom_time_offset, "wall_s": wall,
                 "recording_s": duration, "peak_rss_mib": peak["rss_mib"], "metrics": m,
                 "relations": r,
                 "adaptation_pass": adapt})


if __name__ == "__main__":
    main()
