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
from collections import Counter
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import InputError, SlamHilbertError

if TYPE_CHECKING:
    from .progress import Progress

log = logging.getLogger("slam_hilbert.cli")


@contextmanager
def _progress(desc: str, unit: str = "scan", total: int | None = None,
              finished: tuple[type[BaseException], ...] = ()) -> Iterator[Progress]:
    """Progress of a long command: a bar on a terminal, a line every 10 s elsewhere. The
    closing line is printed when the work ends or raises one of ``finished`` (a stop
    with outputs written), not before a failure's one-line error."""
    from .progress import Progress

    progress = Progress(desc, unit, total)
    try:
        yield progress
    except finished:
        progress.close()
        raise
    except BaseException:
        progress.close(summary=False)
        raise
    progress.close()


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
    if metrics.get("log_truncated"):
        rows.append(("log", "ends early (truncated or damaged): mapped up to the damage"))
    for what in ("skipped", "repaired"):
        if metrics.get(what):
            rows.append((what, ", ".join(f"{n} {why}" for why, n in
                                         sorted(metrics[what].items()))))
    for warning in metrics.get("warnings", []):
        rows.append(("warning", warning))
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

    try:
        with _progress("replay", finished=(ReplayInterrupted,)) as progress:
            metrics = run_replay(log_path, args.out, cfg, progress,
                                 overwrite=args.overwrite, notify=progress.note)
    except ReplayInterrupted as stop:
        print(summary(stop.metrics, args.out))
        print(f"slam-hilbert: {stop}; partial outputs in {args.out}/", file=sys.stderr)
        return EXIT_STATUS[stop.signal_name]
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

    target = args.bt or args.pgm
    suffix = ".bt" if args.bt else ".pgm"
    if Path(target).suffix.lower() != suffix:
        raise InputError(f"{target}: give the file the suffix {suffix}")
    check_output_file(target)
    hmap = load_map(args.map)
    if args.bt:
        from .octomap_bridge import export_bt

        info = export_bt(hmap, args.bt, args.resolution or 0.1)
        print(f"wrote {args.bt}: {info['occupied_cells']:,} occupied and "
              f"{info['free_cells']:,} free cells at {info['resolution']} m, "
              f"{info['bytes']:,} bytes")
        return 0
    from .io.nav_map import write_nav_map
    from .render import rasterize, saved_map_bounds

    bounds = saved_map_bounds(hmap, args.map)
    if len(bounds) != 4:
        raise InputError(f"{args.map}: a 3D map; --pgm writes 2D maps (use --bt)")
    res = args.resolution or 0.05
    raster = rasterize(hmap.occupancy, bounds, res)
    yaml_path = write_nav_map(raster.prob, raster.origin, res, args.pgm)
    h, w = raster.prob.shape
    print(f"wrote {args.pgm} ({w} x {h} pixels at {res} m) and {yaml_path}")
    return 0


def cmd_convert(args: argparse.Namespace) -> int:
    from .io.bags import bag_to_mcap, is_bag
    from .io.convert import carmen_to_mcap
    from .io.files import MCAP_MAGIC, check_output_file, read_magic

    check_output_file(args.out)
    if not Path(args.log).exists():
        raise InputError(f"{args.log}: no such file or folder")
    if Path(args.log).is_file() and read_magic(args.log, 8) == MCAP_MAGIC:
        raise InputError(f"{args.log}: already an MCAP log; replay it directly "
                         f"(slam-hilbert replay {args.log} --out DIR)")
    if is_bag(args.log):
        with _progress("convert", unit="message") as progress:
            count = [0]

            def one_more(n: int) -> None:
                count[0] += n
                progress(count[0])

            info = bag_to_mcap(args.log, args.out, one_more)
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
    from .batch import BatchInterrupted, markdown_table, run_batch
    from .config import load_config

    cfg = load_config(args.config)
    done = [0]
    try:
        with _progress("batch", "log", len(args.logs), (BatchInterrupted,)) as progress:

            def finished(row: dict) -> None:
                done[0] += 1
                progress.note(f"  {Path(row['log']).name}: {row['status']}"
                              + (f" ({row['reason']})" if row.get("reason") else ""))
                progress(done[0], len(args.logs))

            rows = run_batch(args.logs, args.out, cfg, args.scheduler, args.workers,
                             args.overwrite, finished, notify=progress.note)
    except BatchInterrupted as stop:
        print(markdown_table(stop.rows, _BATCH_COLUMNS))
        print(f"slam-hilbert: {stop}; summary in {args.out}/summary.md", file=sys.stderr)
        return 130
    print(markdown_table(rows, _BATCH_COLUMNS))
    bad = [r for r in rows if r["status"] != "ok"]
    print(f"{len(rows) - len(bad)} of {len(rows)} logs replayed"
          + (" (" + ", ".join(f"{n} {s}" for s, n in sorted(
              Counter(r["status"] for r in bad).items())) + ")" if bad else "")
          + f"; summary in {args.out}/summary.md")
    return 1 if bad else 0


_BATCH_COLUMNS = ("log", "status", "scans", "loop_closures", "relations_m", "ate_rms_m",
                  "wall_time_s", "reason")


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
    if args.position_sigma > MAX_POSITION_SIGMA:
        raise InputError(f"--position-sigma {args.position_sigma:g}: at most "
                         f"{MAX_POSITION_SIGMA:g} m (wider noise blurs any indoor map to "
                         "nothing)")
    render_map_file(args.map, args.out, args.resolution, args.position_sigma)
    print(f"wrote {args.out}")
    return 0


MAX_POSITION_SIGMA = 5.0  # m: wider position noise blurs any indoor map to nothing


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None


def _positive_float(text: str) -> float:
    value = _number(text)
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"{text} must be a finite number > 0")
    return value


def _non_negative_float(text: str) -> float:
    value = _number(text)
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"{text} must be a finite number >= 0")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text} must be >= 1")
    return value


class _Help(argparse.RawDescriptionHelpFormatter):
    """The default after every option that has one (and does not describe it already);
    examples kept as written."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        shown = action.default is not None and action.default is not False \
            and action.default != argparse.SUPPRESS
        if action.option_strings and shown and "default" not in text:
            text += " (default: %(default)s)"
        return text


EXAMPLES = """examples:
  slam-hilbert demo                                   # the bundled log into runs/demo/
  slam-hilbert simulate --out office.mcap --seed 3
  slam-hilbert convert intel.clf.bz2 --out intel.mcap
  slam-hilbert replay intel.mcap --out runs/intel
  slam-hilbert evaluate runs/intel --relations intel.relations
  slam-hilbert render runs/intel/map.npz --out map_2cm.png --resolution 0.02
  slam-hilbert export runs/intel/map.npz --pgm map.pgm      # map_server / nav2
  slam-hilbert batch logs/*.mcap --out runs/batch --workers 2

slam-hilbert COMMAND --help describes each command's options."""


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="slam-hilbert", formatter_class=_Help, epilog=EXAMPLES,
        description="SLAM-integrated Hilbert maps: continuous occupancy maps learned online "
        "on a GTSAM pose graph, from MCAP, ROS bag and CARMEN logs.")
    parser.add_argument("--version", action="version", version=f"slam-hilbert {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="log progress details; full tracebacks on errors")
    sub = parser.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    def command(name: str, help: str, examples: str, func) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help, description=help, formatter_class=_Help,
                           epilog="examples:\n" + examples)
        p.set_defaults(func=func)
        return p

    overwrite = {"action": "store_true",
                 "help": "write into a non-empty folder that is not a previous run"}
    config = {"default": None, "metavar": "FILE.toml",
              "help": "configuration overriding the built-in defaults (a run's "
                      "config.toml reproduces it)"}

    p = command("demo", "replay the bundled demo log (a simulated office) end to end",
                "  slam-hilbert demo\n  slam-hilbert demo --out /tmp/demo --overwrite",
                cmd_demo)
    p.add_argument("--out", default="runs/demo", metavar="DIR", help="run folder to write")
    p.add_argument("--config", **config)
    p.add_argument("--overwrite", **overwrite)

    p = command("simulate", "write a simulated MCAP log with its ground truth and world",
                "  slam-hilbert simulate --out office.mcap --seed 3\n"
                "  slam-hilbert simulate --out campus.mcap --world campus --duration 600\n"
                "  slam-hilbert simulate --3d --out warehouse.mcap", cmd_simulate)
    p.add_argument("--out", required=True, metavar="FILE.mcap", help="log file to write")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of every random draw (odometry noise, range noise, path)")
    p.add_argument("--world", default=None,
                   help="office, campus, twin_rooms, distinct_rooms; with --3d: warehouse "
                        "(default: office, or warehouse with --3d)")
    p.add_argument("--duration", type=_positive_float, default=None, metavar="S",
                   help="seconds driven (default 180; 60 with --3d)")
    p.add_argument("--3d", dest="three_d", action="store_true",
                   help="a 3D world and a 16-ring lidar: PointCloud2 + TF + odometry")

    p = command("convert", "convert a CARMEN log or a ROS bag to the project's MCAP layout",
                "  slam-hilbert convert intel.clf.bz2 --out intel.mcap\n"
                "  slam-hilbert convert log.bag --out log.mcap", cmd_convert)
    p.add_argument("log", help="CARMEN file (.clf, .log, .gfs.log, .gz/.bz2), ROS 1 .bag or "
                               "ROS 2 bag folder")
    p.add_argument("--out", required=True, metavar="FILE.mcap", help="MCAP file to write")
    p.add_argument("--pose-source", choices=["auto", "scan", "odom", "laser"], default="auto",
                   help="CARMEN: where the odometry comes from (auto: the laser lines' "
                        "odometry, else ODOM lines)")

    p = command("replay", "SLAM and mapping of a log (MCAP, ROS 1 bag, ROS 2 bag folder)",
                "  slam-hilbert replay intel.mcap --out runs/intel\n"
                "  slam-hilbert replay corrected.mcap --out runs/c --poses given\n"
                "  slam-hilbert replay log.bag --out runs/b --scan-topic /front/scan",
                cmd_replay)
    p.add_argument("log", help="MCAP file, ROS 1 .bag, or ROS 2 bag folder")
    p.add_argument("--out", required=True, metavar="DIR", help="run folder to write")
    p.add_argument("--config", **config)
    p.add_argument("--poses", choices=["slam", "given"], default=None,
                   help="slam: estimate the trajectory; given: map with the log's own "
                        "poses (default: [poses] of the configuration, slam)")
    p.add_argument("--scan-topic", default=None, metavar="TOPIC",
                   help="scan or cloud topic (default: /scan or /points, else the only one)")
    p.add_argument("--odom-topic", default=None, metavar="TOPIC",
                   help="odometry topic (default: /odom, else the only one, else /tf)")
    p.add_argument("--overwrite", **overwrite)

    p = command("batch", "replay many logs as jobs on Dask distributed; exit 1 if any log "
                         "failed or was cut short",
                "  slam-hilbert batch a.mcap b.bag c_ros2/ --out runs/batch\n"
                "  slam-hilbert batch logs/*.mcap --out runs/b --scheduler tcp://head:8786",
                cmd_batch)
    p.add_argument("logs", nargs="+", metavar="LOG", help="logs to replay, any input format")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="folder for one run folder per log and summary.csv / summary.md")
    p.add_argument("--config", **config)
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="a running Dask scheduler, tcp://host:port (default: a local "
                        "cluster on this machine)")
    p.add_argument("--workers", type=_positive_int, default=None, metavar="N",
                   help="worker processes of the local cluster (default: one per core)")
    p.add_argument("--overwrite", **overwrite)

    p = command("evaluate", "relations metric (Kümmerle et al. 2009) of a run's trajectory",
                "  slam-hilbert evaluate runs/intel --relations intel.relations",
                cmd_evaluate)
    p.add_argument("dir", help="run folder holding trajectory.tum")
    p.add_argument("--relations", required=True, metavar="FILE",
                   help="relations file (id1 id2 x y z roll pitch yaw per line)")

    p = command("render", "draw a trained map as a picture at any resolution",
                "  slam-hilbert render runs/intel/map.npz --out map.png\n"
                "  slam-hilbert render map.npz --out fine.png --resolution 0.02\n"
                "  slam-hilbert render map.npz --out blur.png --position-sigma 0.2",
                cmd_render)
    p.add_argument("map", help="a run's map.npz (2D or 3D)")
    p.add_argument("--out", required=True, metavar="FILE",
                   help="picture to write: .png, .pdf, .svg, .jpg")
    p.add_argument("--resolution", type=_positive_float, default=0.05, metavar="M",
                   help="metres per pixel")
    p.add_argument("--position-sigma", type=_non_negative_float, default=0.0, metavar="M",
                   help="render the predictive occupancy of positions known to N(x, M² I) "
                        f"(at most {MAX_POSITION_SIGMA:g} m)")

    p = command("export", "write a map for other tools: an OctoMap tree (.bt, 3D) or a "
                          "ROS map_server / nav2 map (.pgm + .yaml, 2D)",
                "  slam-hilbert export runs/w/map.npz --bt w.bt --resolution 0.1\n"
                "  slam-hilbert export runs/intel/map.npz --pgm intel.pgm", cmd_export)
    p.add_argument("map", help="a run's map.npz")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--bt", default=None, metavar="FILE.bt",
                      help="OctoMap binary tree of a 3D map")
    what.add_argument("--pgm", default=None, metavar="FILE.pgm",
                      help="occupancy image of a 2D map, with FILE.yaml beside it")
    p.add_argument("--resolution", type=_positive_float, default=None, metavar="M",
                   help="cell size in metres (default: 0.1 for .bt, 0.05 for .pgm)")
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
