"""``slam-hilbert`` command line: demo, simulate, convert, replay, batch, evaluate, render,
export.

One small function per sub-command; the work is done by library functions. Errors of the
project (bad file, topic, config) and of the operating system are caught in ``main`` and
printed as one line with exit status 1 (the traceback with ``-v``).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from .errors import SlamHilbertError

log = logging.getLogger("slam_hilbert.cli")


def _progress(desc: str, unit: str = "scan", total: int | None = None
              ) -> tuple[Callable[[int, int], None], Any]:
    """A progress callback: a tqdm bar on a terminal, silent otherwise (CI, pipes)."""
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        return (lambda i, n: None), None
    bar = tqdm(desc=desc, unit=unit, total=total, disable=not sys.stderr.isatty())

    def update(i: int, _n: int) -> None:
        if not bar.disable:
            bar.update(1)

    return update, bar


def summary(metrics: dict, out: str | Path) -> str:
    """The aligned table printed after a replay."""
    if metrics.get("dimension") == 3:
        rows = [("clouds", metrics["scans"]), ("samples", metrics["samples"]),
                ("poses", f"given ({metrics.get('pose_source')})")]
    else:
        rows = [("scans", metrics["scans"]), ("keyframes", metrics["keyframes"]),
                ("loop closures", metrics["loop_closures"]), ("poses", metrics["poses"])]
    if metrics.get("auc") is not None:
        rows.append(("AUC", f"{metrics['auc']:.4f} against the true world"))
        if metrics.get("ate_rms_m") is not None:
            rows.append(("trajectory error", f"{metrics['ate_rms_m']:.4f} m RMS"))
    else:
        rows.append(("AUC / trajectory error", "no ground-truth world in the log"))
    rows.append(("wall time", f"{metrics['wall_time_s']:.2f} s (map training "
                              f"{metrics['map_train_s']:.2f} s)"))
    if metrics.get("odom_time_offset_s"):
        rows.append(("odometry offset", f"{metrics['odom_time_offset_s']:+.3f} s from the "
                                        "scan stamps ([input] odom_time_offset)"))
    for what in ("skipped", "repaired"):
        if metrics.get(what):
            rows.append((what, ", ".join(f"{n} {why}" for why, n in
                                         sorted(metrics[what].items()))))
    rows.append(("outputs", f"{out}/"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def _replay(log_path: Path, args: argparse.Namespace) -> int:
    from .config import load_config
    from .pipeline import run_replay

    cfg = load_config(args.config)
    if getattr(args, "poses", None):
        cfg.poses = args.poses
    if getattr(args, "scan_topic", None):
        cfg.input.scan_topic = args.scan_topic
    if getattr(args, "odom_topic", None):
        cfg.input.odom_topic = args.odom_topic
    from .pipeline import EXIT_STATUS, ReplayInterrupted

    update, bar = _progress("replay")
    try:
        metrics = run_replay(log_path, args.out, cfg, update, overwrite=args.overwrite)
    except ReplayInterrupted as stop:
        print(summary(stop.metrics, args.out))
        print(f"slam-hilbert: {stop}; partial outputs in {args.out}/", file=sys.stderr)
        return EXIT_STATUS[stop.signal_name]
    finally:
        if bar is not None:
            bar.close()
    print(summary(metrics, args.out))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .demo import demo_log

    return _replay(demo_log(), args)


def cmd_replay(args: argparse.Namespace) -> int:
    return _replay(Path(args.log), args)


def cmd_simulate(args: argparse.Namespace) -> int:
    from .io.files import check_output_file
    from .sim import SimConfig, simulate

    check_output_file(args.out)
    if args.three_d:
        from .sim3d import LidarSimConfig, simulate_3d

        info = simulate_3d(args.out, LidarSimConfig(
            world=args.world or "warehouse", seed=args.seed,
            duration=args.duration if args.duration is not None else 60.0))
        print(f"wrote {args.out}: {info['scans']} clouds of {info['rays_per_cloud']} beams "
              f"in 3D world {info['world']}")
        return 0
    info = simulate(args.out, SimConfig(world=args.world or "office", seed=args.seed,
                                        duration=args.duration if args.duration is not None
                                        else 180.0))
    print(f"wrote {args.out}: {info['scans']} scans in world {info['world']}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from .hilbert_map import load_map
    from .io.files import check_output_file
    from .octomap_bridge import export_bt

    check_output_file(args.bt)
    info = export_bt(load_map(args.map), args.bt, args.resolution)
    print(f"wrote {args.bt}: {info['occupied_cells']:,} occupied and {info['free_cells']:,} "
          f"free cells at {info['resolution']} m, {info['bytes']:,} bytes")
    return 0


def cmd_convert(args: argparse.Namespace) -> int:
    from .io.bags import bag_to_mcap, is_bag
    from .io.convert import carmen_to_mcap
    from .io.files import check_output_file

    check_output_file(args.out)
    if is_bag(args.log):
        update, bar = _progress("convert", unit="message")
        try:
            info = bag_to_mcap(args.log, args.out, lambda n: update(n, 0))
        finally:
            if bar is not None:
                bar.close()
        listed = ", ".join(f"{n} on {t}" for t, n in sorted(info["messages"].items()))
        print(f"wrote {args.out}: {info['scans']} scans ({listed})")
        return 0
    info = carmen_to_mcap(args.log, args.out, args.pose_source)
    print(f"wrote {args.out}: {info['scans']} scans, odometry from {info['odometry']}")
    if info["skipped_lines"]:
        listed = ", ".join(f"{n} {kind}" for kind, n in sorted(info["skipped_lines"].items()))
        print(f"lines of other message types skipped: {listed}")
    return 0


def cmd_batch(args: argparse.Namespace) -> int:
    from .batch import markdown_table, run_batch
    from .config import load_config

    cfg = load_config(args.config)
    update, bar = _progress("batch", unit="log", total=len(args.logs))
    try:
        rows = run_batch(args.logs, args.out, cfg, args.scheduler, args.workers,
                         args.overwrite, lambda row: update(1, len(args.logs)))
    finally:
        if bar is not None:
            bar.close()
    print(markdown_table(rows, ("log", "status", "scans", "loop_closures", "relations_m",
                                "ate_rms_m", "wall_time_s", "reason")))
    failed = sum(r["status"] != "ok" for r in rows)
    print(f"{len(rows) - failed} of {len(rows)} logs replayed; summary in {args.out}/summary.md")
    return 1 if failed else 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from .evaluation import evaluate_run

    res = evaluate_run(args.dir, args.relations)
    print(f"relations ({res['count']}): translation {res['trans_mean_m']:.4f} ± "
          f"{res['trans_std_m']:.4f} m, rotation {res['rot_mean_deg']:.3f} ± "
          f"{res['rot_std_deg']:.3f} deg")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from .io.files import check_output_file
    from .render import render_map_file

    check_output_file(args.out)
    render_map_file(args.map, args.out, args.resolution, args.position_sigma)
    print(f"wrote {args.out}")
    return 0


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None


def _positive_float(text: str) -> float:
    value = _number(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text} must be > 0")
    return value


def _non_negative_float(text: str) -> float:
    value = _number(text)
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"{text} must be a finite number >= 0")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slam-hilbert", description="SLAM-integrated Hilbert maps: continuous occupancy "
        "maps learned online on a GTSAM pose graph, from MCAP, ROS bag and CARMEN logs.")
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="log progress details; full tracebacks on errors")
    sub = parser.add_subparsers(dest="cmd", required=True)

    overwrite = {"action": "store_true",
                 "help": "write into a non-empty folder that is not a previous run"}
    p = sub.add_parser("demo", help="replay the bundled demo log end to end")
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--config", default=None)
    p.add_argument("--overwrite", **overwrite)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("simulate", help="write a simulated MCAP log")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--world", default=None,
                   help="office, campus, twin_rooms, distinct_rooms; with --3d: warehouse")
    p.add_argument("--duration", type=_positive_float, default=None,
                   help="seconds driven (default 180; 60 with --3d)")
    p.add_argument("--3d", dest="three_d", action="store_true",
                   help="a 3D world and a 16-ring lidar: PointCloud2 + TF + odometry")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("convert", help="convert a CARMEN log or a ROS bag to MCAP")
    p.add_argument("log")
    p.add_argument("--out", required=True)
    p.add_argument("--pose-source", choices=["auto", "scan", "odom", "laser"], default="auto")
    p.set_defaults(func=cmd_convert)

    p = sub.add_parser("replay", help="SLAM and mapping of a log (MCAP, ROS 1 bag, ROS 2 bag)")
    p.add_argument("log")
    p.add_argument("--out", required=True)
    p.add_argument("--config", default=None)
    p.add_argument("--poses", choices=["slam", "given"], default=None,
                   help="slam (default) or the log's own poses")
    p.add_argument("--scan-topic", default=None)
    p.add_argument("--odom-topic", default=None)
    p.add_argument("--overwrite", **overwrite)
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("batch", help="replay many logs as jobs on Dask distributed; exit 1 "
                                     "if any log failed")
    p.add_argument("logs", nargs="+")
    p.add_argument("--out", required=True)
    p.add_argument("--config", default=None)
    p.add_argument("--scheduler", default=None,
                   help="address of a running Dask scheduler (default: a local cluster)")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes of the local cluster (default: all cores)")
    p.add_argument("--overwrite", **overwrite)
    p.set_defaults(func=cmd_batch)

    p = sub.add_parser("evaluate", help="relations metric of a run's trajectory")
    p.add_argument("dir")
    p.add_argument("--relations", required=True)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("render", help="render a trained map at any resolution")
    p.add_argument("map")
    p.add_argument("--out", required=True)
    p.add_argument("--resolution", type=_positive_float, default=0.05)
    p.add_argument("--position-sigma", type=_non_negative_float, default=0.0, metavar="M",
                   help="render the predictive occupancy of positions known to N(x, M² I)")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("export", help="write a 3D map as an OctoMap binary tree (.bt)")
    p.add_argument("map")
    p.add_argument("--bt", required=True, help="output .bt file")
    p.add_argument("--resolution", type=_positive_float, default=0.1)
    p.set_defaults(func=cmd_export)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except (SlamHilbertError, OSError) as exc:
        if args.verbose:
            log.exception("failed")
        print(f"slam-hilbert: error: {_one_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("slam-hilbert: interrupted", file=sys.stderr)
        return 130


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and not isinstance(exc, SlamHilbertError):
        where = f"{exc.filename}: " if exc.filename else ""
        text = f"{where}{exc.strerror or exc}"
    else:
        text = str(exc)
    return " ".join(text.split())
