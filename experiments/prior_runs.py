"""Maps that outlive a run: localization in a saved map, a session continued, and the
scan-to-map matcher against the scan-to-keyframe ICP (``replay --prior``).

Simulated pairs: two logs of one world (seeds 3 and 4), the second's odometry in a frame
of its own (``--odom-origin 3,-2,30``: 3.6 m and 30° off, so nothing but the prior map
places it). The first is mapped by SLAM; the second is localized in it (``--localize``:
error against its truth in the first's map frame, no alignment), continued from it (the
extended map's AUC against the true world, the error of the second log's poses) and, for
the speed ratio, mapped alone by SLAM. The prior's files are hashed before and after.

Real Intel, two halves in time (the raw log's first 1,345 s, then the rest): the first
half mapped by SLAM, the second localized in it and continued from it, each scored by
the relations (Kümmerle 2009) that fall inside it; the combined session by all of them,
beside the whole log replayed by SLAM.

The matchers, on the second simulated log's scans (every 10th) from a guess 7.8 cm / 1.7°
off the truth: ICP against the prior keyframes' returns (the project's matcher), Gauss–
Newton on the prior's Hilbert map (``maps.registration``), and the map then ICP; error
against the truth and milliseconds per scan.

    python experiments/prior_runs.py [--quick] [--out DIR]

``--quick``: the office pair only (about a minute). Results: ``results/prior_runs.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from common import require, save_result, table

from slam_hilbert.evaluation.protocols import evaluate_run
from slam_hilbert.geometry.se2 import between, compose, interpolate_poses, transform_points
from slam_hilbert.io.convert import carmen_to_mcap
from slam_hilbert.io.mcap_index import index_log
from slam_hilbert.io.mcap_reader import read_log
from slam_hilbert.maps.registration import register_scan
from slam_hilbert.pipeline.prior import load_prior
from slam_hilbert.slam.scan_matching import PointMap, icp

INTEL_SPLIT = 1345.0  # s from the first scan: the raw Intel log cut in two halves
OFFSET = np.array([0.06, -0.05, 0.03])  # the matchers' start, off the true pose


def cli(*args: str) -> float:
    """Run ``slam-hilbert ARGS`` (exit status checked); the wall seconds."""
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "slam_hilbert", *args], capture_output=True,
                       text=True)
    if r.returncode:
        sys.exit(f"slam-hilbert {' '.join(args)} failed: {r.stderr.strip()}")
    return time.perf_counter() - t


def metrics(run: Path) -> dict:
    return json.loads((run / "metrics.json").read_text())


def digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.iterdir()):
        h.update(p.name.encode() + p.read_bytes())
    return h.hexdigest()


def simulated_pair(world: str, duration: float, out: Path) -> dict:
    """The pair of ``world`` logs: localized, continued and alone (module docstring)."""
    first, second = out / f"{world}_3.mcap", out / f"{world}_4.mcap"
    for seed, log, extra in ((3, first, []), (4, second, ["--odom-origin", "3,-2,30"])):
        if not log.exists():
            cli("simulate", "--out", str(log), "--world", world, "--seed", str(seed),
                "--duration", str(duration), *extra)
    prior, loc, both, alone = (out / f"{world}_{n}" for n in ("prior", "loc", "both", "alone"))
    cli("replay", str(first), "--out", str(prior), "--overwrite")
    before = digest(prior)
    t_loc = cli("replay", str(second), "--out", str(loc), "--prior", str(prior),
                "--localize", "--overwrite")
    cli("replay", str(second), "--out", str(both), "--prior", str(prior), "--overwrite")
    t_alone = cli("replay", str(second), "--out", str(alone), "--overwrite")
    m_loc, m_both, m_alone = metrics(loc), metrics(both), metrics(alone)
    return {"world": world, "duration_s": duration,
            "prior_untouched": digest(prior) == before,
            "localized_error_m": m_loc["ate_unaligned_m"],
            "localized_closures_to_prior": m_loc["closures_to_prior"],
            "continued_auc": m_both["auc"], "continued_error_m": m_both["ate_unaligned_m"],
            "continued_closures_to_prior": m_both["closures_to_prior"],
            "alone_auc": m_alone["auc"],
            "localize_wall_s": m_loc["wall_time_s"], "slam_wall_s": m_alone["wall_time_s"],
            "localize_over_slam": m_loc["wall_time_s"] / m_alone["wall_time_s"],
            "process_s": {"localize": round(t_loc, 2), "slam": round(t_alone, 2)},
            "matchers": matchers(prior, second)}


def matchers(prior_dir: Path, log: Path, every: int = 10) -> list[dict]:
    """ICP on the prior's returns, the Hilbert-map registration and both, per scan."""
    prior = load_prior(prior_dir, prior_dir.parent / "elsewhere")
    session = prior.session  # the prior keyframes' returns at their poses, map frame
    target = PointMap(np.vstack([transform_points(compose(pose, r.mount), r.scan.endpoints())
                                 for r, pose in zip(session.saved.records, session.poses,
                                                    strict=True)]))
    idx = index_log(log)
    rows = {name: {"matcher": name, "errors": [], "seconds": 0.0}
            for name in ("keyframe ICP", "Hilbert map", "map, then ICP")}
    for i, rec in enumerate(read_log(log)):
        if i % every:
            continue
        truth = interpolate_poses(np.array([rec.scan.stamp]), idx.ground_truth_times,
                                  idx.ground_truth_poses)[0]
        truth_map = truth  # the world frame is the prior's map frame (first log's odometry)
        guess = truth_map + OFFSET
        pts = transform_points(rec.mount, rec.scan.endpoints())
        t = time.perf_counter()
        res = icp(pts, target, guess, max_distance=0.3)
        t1 = time.perf_counter()
        fit = register_scan(prior.hmap, rec.scan.endpoints(), rec.mount, guess)
        t2 = time.perf_counter()
        both = icp(pts, target, fit.pose, max_distance=0.3)
        t3 = time.perf_counter()
        for name, pose, dt in (("keyframe ICP", res.pose, t1 - t),
                               ("Hilbert map", fit.pose, t2 - t1),
                               ("map, then ICP", both.pose, t3 - t1)):
            rows[name]["errors"].append(between(truth_map, pose))
            rows[name]["seconds"] += dt
    out = []
    for r in rows.values():
        e = np.array(r["errors"])
        d = np.hypot(e[:, 0], e[:, 1])
        out.append({"matcher": r["matcher"], "scans": len(e),
                    "error_m": float(np.sqrt(np.mean(d ** 2))),
                    "median_m": float(np.median(d)), "p90_m": float(np.quantile(d, 0.9)),
                    "error_deg": float(np.degrees(np.sqrt(np.mean(e[:, 2] ** 2)))),
                    "ms_per_scan": 1e3 * r["seconds"] / max(len(e), 1)})
    return out


def intel_halves(out: Path) -> dict:
    """The raw Intel log in two halves (module docstring)."""
    relations = require("intel/intel.relations")
    log = out / "intel.mcap"
    if not log.exists():
        carmen_to_mcap(require("intel/intel.clf.bz2"), log)
    runs = {"whole": [], "first": ["--duration", str(INTEL_SPLIT)],
            "second alone": ["--start", str(INTEL_SPLIT)],
            "second localized": ["--start", str(INTEL_SPLIT), "--prior",
                                 str(out / "intel_first"), "--localize"],
            "combined": ["--start", str(INTEL_SPLIT), "--prior", str(out / "intel_first")]}
    rows = []
    for name, args in runs.items():
        run = out / f"intel_{name.split()[0]}" if name in ("whole", "first") else \
            out / f"intel_{name.replace(' ', '_')}"
        cli("replay", str(log), "--out", str(run), "--overwrite", *args)
        rel = evaluate_run(run, relations)
        m = metrics(run)
        rows.append({"run": name, "scans": m["scans"], "closures": m["loop_closures"],
                     "closures_to_prior": m.get("closures_to_prior", ""),
                     "relations_m": rel["trans_mean_m"], "relations_deg": rel["rot_mean_deg"],
                     "relations": rel["count"], "wall_s": m["wall_time_s"]})
    return {"rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="the office pair only")
    ap.add_argument("--out", type=Path, default=Path("/tmp/slam_hilbert_prior_runs"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    pairs = [simulated_pair("office", 120.0, args.out)]
    if not args.quick:
        pairs.append(simulated_pair("campus", 240.0, args.out))
    cols = ["world", "prior_untouched", "localized_error_m", "continued_auc",
            "continued_error_m", "continued_closures_to_prior", "localize_over_slam"]
    print(table([{k: (round(v, 4) if isinstance(v, float) else v) for k, v in p.items()}
                 for p in pairs], cols))
    for p in pairs:
        print(f"\n{p['world']}: matchers from 7.8 cm / 1.7° off")
        print(table([{k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}
                     for r in p["matchers"]],
                    ["matcher", "scans", "error_m", "median_m", "p90_m", "error_deg",
                     "ms_per_scan"]))
    payload = {"pairs": pairs}
    if not args.quick:
        payload["intel"] = intel_halves(args.out)
        print("\nIntel in two halves")
        print(table([{k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}
                     for r in payload["intel"]["rows"]],
                    ["run", "scans", "closures", "closures_to_prior", "relations_m",
                     "relations_deg", "relations", "wall_s"]))
    print(f"\nwrote {save_result('prior_runs_quick' if args.quick else 'prior_runs', payload)}")


if __name__ == "__main__":
    main()
