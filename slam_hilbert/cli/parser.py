"""The ``slam-hilbert`` argument parser: sub-commands, their options and examples, and the
argument types that reject bad numbers with a one-line message."""

from __future__ import annotations

import argparse
import math

from .commands import (
    MAX_POSITION_SIGMA,
    cmd_batch,
    cmd_convert,
    cmd_demo,
    cmd_evaluate,
    cmd_export,
    cmd_info,
    cmd_render,
    cmd_replay,
    cmd_simulate,
)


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


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not 0 <= value < 2**63:
        raise argparse.ArgumentTypeError(f"{text}: a seed is a whole number from 0 to 2^63-1")
    return value


MAX_SIM_DURATION = 86_400.0  # s: a simulated day (a 2D log ~0.7 GB; 3D is refused sooner)


def _sim_duration(text: str) -> float:
    value = _positive_float(text)
    if value > MAX_SIM_DURATION:
        raise argparse.ArgumentTypeError(f"{text} s: at most {MAX_SIM_DURATION:,.0f} s (a day)")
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
  slam-hilbert info intel.mcap                        # topics, counts, duration
  slam-hilbert replay intel.mcap --out runs/intel
  slam-hilbert replay intel.mcap --out runs/first --duration 120
  slam-hilbert replay intel.mcap --out runs/loc --start 120 --prior runs/first --localize
  slam-hilbert evaluate runs/intel --relations intel.relations
  slam-hilbert render runs/intel/map.npz --out map_2cm.png --resolution 0.02
  slam-hilbert export runs/intel/map.npz --pgm map.pgm      # map_server / nav2
  slam-hilbert batch logs/*.mcap --out runs/batch --workers 2

slam-hilbert COMMAND --help describes each command's options."""


def _odom_origin(text: str) -> tuple[float, float, float]:
    """``X,Y,DEG`` → (x, y, θ rad)."""
    try:
        x, y, deg = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give X,Y,DEG, e.g. 3,-2,30") from None
    if not all(math.isfinite(v) for v in (x, y, deg)):
        raise argparse.ArgumentTypeError(f"{text!r}: must be finite")
    return (x, y, math.radians(deg))


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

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

    def window(p: argparse.ArgumentParser) -> None:
        p.add_argument("--start", type=_non_negative_float, default=None, metavar="S",
                       help="begin S seconds after the log's first scan (default: 0)")
        p.add_argument("--duration", type=_positive_float, default=None, metavar="S",
                       help="only S seconds of scans from the start (default: to the end)")
        p.add_argument("--max-scans", type=_positive_int, default=None, metavar="N",
                       help="at most N scans (default: all)")

    p = command("info", "what a log holds: format, duration, topics with their message "
                        "types, counts and rates, and which sensor a replay would use",
                "  slam-hilbert info intel.mcap\n  slam-hilbert info log.bag", cmd_info)
    p.add_argument("log", help="MCAP file, ROS 1 .bag, or ROS 2 bag folder")

    p = command("simulate", "write a simulated MCAP log with its ground truth and world",
                "  slam-hilbert simulate --out office.mcap --seed 3\n"
                "  slam-hilbert simulate --out campus.mcap --world campus --duration 600\n"
                "  slam-hilbert simulate --3d --out warehouse.mcap", cmd_simulate)
    p.add_argument("--out", required=True, metavar="FILE.mcap", help="log file to write")
    p.add_argument("--seed", type=_seed, default=0,
                   help="seed of every random draw (odometry noise, range noise, path)")
    p.add_argument("--world", default=None,
                   help="office, campus, twin_rooms, distinct_rooms, ring, plain_ring, "
                        "excursion, hall, district (540 x 250 m); with --3d: warehouse, "
                        "aisles (200 m loop), offices (a furnished office corridor) "
                        "(default: office, or warehouse with --3d)")
    p.add_argument("--duration", type=_sim_duration, default=None, metavar="S",
                   help="seconds driven (default 180; 60 with --3d; at most a day)")
    p.add_argument("--3d", dest="three_d", action="store_true",
                   help="a 3D world and a lidar at 10 Hz: PointCloud2 + TF + odometry")
    p.add_argument("--lidar", default="vlp16", choices=["vlp16", "os1-64"],
                   help="with --3d: 16 rings x 360 beams (vlp16) or 64 x 1024 (os1-64)")
    p.add_argument("--odom-origin", type=_odom_origin, default="0,0,0",
                   metavar="X,Y,DEG",
                   help="2D: the odometry frame's offset from the world (m, m, degrees), "
                        "as a second robot or a restarted driver has it (default: 0,0,0)")

    p = command("convert", "convert a CARMEN log or a ROS bag to the project's MCAP "
                           "layout, or cut a part of any log (--start / --duration / "
                           "--max-scans)",
                "  slam-hilbert convert intel.clf.bz2 --out intel.mcap\n"
                "  slam-hilbert convert log.bag --out log.mcap\n"
                "  slam-hilbert convert intel.mcap --out intel_10min.mcap --duration 600",
                cmd_convert)
    p.add_argument("log", help="CARMEN file (.clf, .log, .gfs.log, .gz/.bz2), ROS 1 .bag, "
                               "ROS 2 bag folder, or an MCAP log to cut")
    p.add_argument("--out", required=True, metavar="FILE.mcap", help="MCAP file to write")
    p.add_argument("--pose-source", choices=["auto", "scan", "odom", "laser"], default="auto",
                   help="CARMEN: where the odometry comes from (auto: the laser lines' "
                        "odometry, else ODOM lines)")
    window(p)

    p = command("replay", "SLAM and mapping of a log (MCAP, ROS 1 bag, ROS 2 bag folder)",
                "  slam-hilbert replay intel.mcap --out runs/intel\n"
                "  slam-hilbert replay corrected.mcap --out runs/c --poses given\n"
                "  slam-hilbert replay log.bag --out runs/b --scan-topic /front/scan\n"
                "  slam-hilbert replay intel.mcap --out runs/i --start 60 --max-scans 500\n"
                "  slam-hilbert replay second.mcap --out runs/loc --prior runs/first "
                "--localize\n"
                "  slam-hilbert replay second.mcap --out runs/both --prior runs/first",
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
    p.add_argument("--prior", default=None, metavar="RUN_DIR",
                   help="a previous 2D run to start from: the session goes on (its graph "
                        "and map extended, loops closed between the logs), or with "
                        "--localize the log is tracked in its map; its files stay untouched")
    p.add_argument("--localize", action="store_true",
                   help="with --prior: poses in the prior's map frame, the map left as it is")
    window(p)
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
                "  slam-hilbert render map.npz --out blur.png --position-sigma 0.2\n"
                "  slam-hilbert render runs/w/map.npz --out w.png --z 0.5 1.5",
                cmd_render)
    p.add_argument("map", help="a run's map.npz (2D or 3D)")
    p.add_argument("--out", required=True, metavar="FILE",
                   help="picture to write: .png, .pdf, .svg, .jpg")
    p.add_argument("--resolution", type=_positive_float, default=0.05, metavar="M",
                   help="metres per pixel")
    p.add_argument("--position-sigma", type=_non_negative_float, default=0.0, metavar="M",
                   help="render the predictive occupancy of positions known to N(x, M² I) "
                        f"(at most {MAX_POSITION_SIGMA:g} m)")
    p.add_argument("--z", type=_number, nargs="+", default=None, metavar="H",
                   help="3D maps: heights (m) of the slices drawn (default: those of the "
                        "replay's map.png)")

    p = command("export", "write a map for other tools: an OctoMap tree (.bt, 3D), a "
                          "ROS map_server / nav2 map (.pgm + .yaml, 2D) or a small "
                          "query-only map (.hmap, for load_map)",
                "  slam-hilbert export runs/w/map.npz --bt w.bt --resolution 0.1\n"
                "  slam-hilbert export runs/intel/map.npz --pgm intel.pgm\n"
                "  slam-hilbert export runs/w/map.npz --pgm w.pgm --z-min 0.2 --z-max 1.8\n"
                "  slam-hilbert export runs/w/map.npz --compact w.hmap --bits 8", cmd_export)
    p.add_argument("map", help="a run's map.npz")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--bt", default=None, metavar="FILE.bt",
                      help="OctoMap binary tree of a 3D map")
    what.add_argument("--pgm", default=None, metavar="FILE.pgm",
                      help="occupancy image (map_server / nav2) with FILE.yaml beside it; "
                           "a 3D map is projected over a band of heights")
    what.add_argument("--ot", default=None, metavar="FILE.ot",
                      help="OctoMap tree of a 3D map keeping each cell's log-odds")
    what.add_argument("--compact", default=None, metavar="FILE.hmap",
                      help="query-only map: non-zero weights, quantised, read by load_map")
    p.add_argument("--bits", type=int, choices=(8, 16), default=8,
                   help="bits per weight of a --compact map")
    p.add_argument("--cell-rule", choices=("max", "centre"), default="max",
                   help="--bt / --ot: a cell is occupied by the largest map value inside it "
                        "(max: free only when all of it is free) or by its centre's")
    p.add_argument("--resolution", type=_positive_float, default=None, metavar="M",
                   help="cell size in metres (default: 0.1 for .bt / .ot, 0.05 for .pgm)")
    p.add_argument("--z-min", type=_number, default=None, metavar="Z",
                   help="--pgm of a 3D map: lowest height projected (default: 0.1 m above "
                        "the trajectory's median height)")
    p.add_argument("--z-max", type=_number, default=None, metavar="Z",
                   help="--pgm of a 3D map: highest height projected (default: 2.0 m above "
                        "the trajectory's median height)")
    return parser
