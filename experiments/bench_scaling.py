"""Scaling benchmark: does a replay's cost grow with the log, or with its square?

    python experiments/bench_scaling.py [--durations 720 2880 5760] [--world campus]
                                        [--seed 0] [--cache DIR] [--config C.toml]

Simulates one world for each duration (seconds of driving, 10 scans/s; the route is
driven lap after lap, so a long log is mostly revisits), replays each with the default
configuration in a new ``slam-hilbert replay`` process, and prints per log: scans,
keyframes, closures, wall time, ms per scan, peak RSS and every stage in ms per scan.
Then the log-log slope of each stage's total seconds against the scan count (1.0 is
linear, 2.0 quadratic) and the ratio of ms/scan at the longest log to the shortest, and
the same ratio inside the longest run (its scan loop's own clock: all its scans against
its first as many as the shortest log has), which the box's speed between runs cannot
move.
Results go to ``results/bench_scaling.json`` and ``results/bench_scaling.png``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from bench_replay import replay_process
from common import result_paths, save_result

from slam_hilbert.config import RunConfig, load_config, to_toml
from slam_hilbert.sim.world2d import SimConfig, simulate


def log_for(world: str, duration: float, seed: int, cache: Path) -> Path:
    """The simulated log of ``duration`` s (written once into ``cache``)."""
    path = cache / f"{world}_{int(duration)}s_seed{seed}.mcap"
    if not path.exists():
        tmp = path.with_suffix(".partial")
        simulate(tmp, SimConfig(world=world, duration=duration, seed=seed))
        tmp.rename(path)
    return path


def slope(x: list[float], y: list[float]) -> float:
    """Least-squares slope of log y against log x (NaN with fewer than two points)."""
    ok = [(a, b) for a, b in zip(x, y, strict=True) if a > 0 and b > 0]
    if len(ok) < 2:
        return float("nan")
    lx, ly = np.log([a for a, _ in ok]), np.log([b for _, b in ok])
    return float(np.polyfit(lx, ly, 1)[0])


def row_of(duration: float, run: dict) -> dict:
    m = run["metrics"]
    n = max(m["scans"], 1)
    return {"duration_s": duration, "scans": m["scans"], "keyframes": m["keyframes"],
            "loop_closures": m["loop_closures"], "wall_s": m["wall_time_s"],
            "ms_per_scan": 1e3 * m["wall_time_s"] / n, "peak_rss_mib": run["peak_rss_mib"],
            "ate_rms_m": m.get("ate_rms_m"), "auc": m.get("auc"),
            "stage_ms_per_scan": {s: 1e3 * v / n for s, v in m["stage_s"].items()},
            "stage_s": m["stage_s"], "scan_clock_s": m.get("scan_clock_s")}


def in_run_ratio(clock: dict | None, first: int) -> float | None:
    """ms/scan of a whole replay's scan loop over that of its first ``first`` scans, from
    its own wall clock (``scan_clock_s`` of metrics.json): the growth of the cost per scan
    measured in one process, so that the box's speed, which drifts between runs, cancels.
    None without the clock or when the log is not longer than ``first``."""
    if not clock or not clock["seconds"]:
        return None
    every, seconds = clock["every"], clock["seconds"]
    j = first // every - 1
    if j < 0 or j >= len(seconds) - 1:
        return None
    return (seconds[-1] / (len(seconds) * every)) / (seconds[j] / ((j + 1) * every))


def summarise(rows: list[dict]) -> dict:
    scans = [r["scans"] for r in rows]
    stages = sorted({s for r in rows for s in r["stage_s"]})
    slopes = {s: slope(scans, [r["stage_s"].get(s, 0.0) for r in rows]) for s in stages}
    slopes["wall"] = slope(scans, [r["wall_s"] for r in rows])
    return {"stage_slopes": slopes,
            "ms_per_scan_ratio": rows[-1]["ms_per_scan"] / rows[0]["ms_per_scan"],
            "in_run_ratio": in_run_ratio(rows[-1].get("scan_clock_s"), scans[0])}


def report(rows: list[dict], summary: dict) -> None:
    print(f"\n{'duration':>9} {'scans':>7} {'kf':>6} {'closures':>8} {'wall s':>8} "
          f"{'ms/scan':>8} {'RSS MiB':>8} {'ATE m':>7}")
    for r in rows:
        print(f"{r['duration_s']:9.0f} {r['scans']:7d} {r['keyframes']:6d} "
              f"{r['loop_closures']:8d} {r['wall_s']:8.1f} {r['ms_per_scan']:8.2f} "
              f"{r['peak_rss_mib']:8.0f} {r['ate_rms_m'] or float('nan'):7.4f}")
    print("\nstage ms/scan per log, and the log-log slope of the stage's seconds:")
    for s, sl in sorted(summary["stage_slopes"].items(), key=lambda kv: -kv[1]):
        if s == "wall":
            continue
        per = " ".join(f"{r['stage_ms_per_scan'].get(s, 0.0):7.2f}" for r in rows)
        flag = "  > 1.15" if sl > 1.15 else ""
        print(f"  {s:<26s} {per}   slope {sl:5.2f}{flag}")
    print(f"  {'wall':<26s} {'':{8 * len(rows)}s}  slope {summary['stage_slopes']['wall']:5.2f}")
    print(f"\nms/scan, longest log / shortest: {summary['ms_per_scan_ratio']:.2f}")
    if summary["in_run_ratio"] is not None:
        print(f"the same inside the longest run (its scan loop over all its scans / over its "
              f"first {rows[0]['scans']}): {summary['in_run_ratio']:.2f}")


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scans = np.array([r["scans"] for r in rows])
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    stages = sorted({s for r in rows for s in r["stage_s"]})
    for s in stages:
        a.loglog(scans, [max(r["stage_s"].get(s, 0.0), 1e-3) for r in rows], "o-", label=s)
    a.loglog(scans, [r["wall_s"] for r in rows], "k^-", lw=2, label="wall")
    ref = rows[0]["wall_s"] * scans / scans[0]
    a.loglog(scans, ref, "k:", label="linear from the first log")
    a.set(xlabel="scans", ylabel="seconds", title="stage time against log length")
    a.legend(fontsize=7)
    b.plot(scans, [r["peak_rss_mib"] for r in rows], "o-")
    b.set(xlabel="scans", ylabel="peak RSS (MiB)", title="memory")
    b.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--durations", type=float, nargs="+", default=[720, 2880, 5760])
    ap.add_argument("--world", default="campus")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", type=Path, default=None,
                    help="folder keeping the simulated logs between runs")
    ap.add_argument("--config", type=Path, default=None, help="a run configuration (TOML)")
    ap.add_argument("--name", default="bench_scaling", help="results file name")
    args = ap.parse_args()
    cfg = load_config(args.config) if args.config else RunConfig()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cache = args.cache or Path(tmp)
        cache.mkdir(parents=True, exist_ok=True)
        config = Path(tmp) / "config.toml"
        config.write_text(to_toml(cfg.to_dict()))
        for d in sorted(args.durations):
            log = log_for(args.world, d, args.seed, cache)
            rows.append(row_of(d, replay_process(log, Path(tmp) / f"run_{int(d)}", config)))
            print(f"{d:.0f} s: {rows[-1]['scans']} scans in {rows[-1]['wall_s']:.1f} s, "
                  f"peak RSS {rows[-1]['peak_rss_mib']:.0f} MiB", flush=True)
    summary = summarise(rows)
    report(rows, summary)
    paths = result_paths(args.name)
    plot(rows, paths.png)
    save_result(args.name, {"world": args.world, "seed": args.seed,
                            "config": str(args.config) if args.config else "defaults",
                            "logs": rows, **summary})


if __name__ == "__main__":
    main()
