"""The sub-commands of ``slam-hilbert``: one small function each (demo, simulate, convert,
replay, batch, evaluate, render, export); the work is done by library functions."""

from __future__ import annotations

import argparse
import logging
import sys
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import InputError

if TYPE_CHECKING:
    from ..progress import Progress

log = logging.getLogger("slam_hilbert.cli")

MAX_POSITION_SIGMA = 5.0  # m: wider position noise blurs any indoor map to nothing


@contextmanager
def _progress(desc: str, unit: str = "scan", total: int | None = None,
              finished: tuple[type[BaseException], ...] = ()) -> Iterator[Progress]:
    """Progress of a long command: a bar on a terminal, a line every 10 s elsewhere. The
    closing line is printed when the work ends or raises one of ``finished`` (a stop
    with outputs written), not before a failure's one-line error."""
    from ..progress import Progress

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
    if metrics.get("dimension") == 3 and metrics.get("poses") == "given":
        rows = [("clouds", metrics["scans"]), ("samples", metrics["samples"]),
                ("poses", f"given ({metrics.get('pose_source')})")]
    elif metrics.get("dimension") == 3:
        rows = [("clouds", metrics["scans"]), ("keyframes", metrics["keyframes"]),
                ("loop closures", metrics["loop_closures"]), ("samples", metrics["samples"]),
                ("poses", "slam (3D)")]
    else:
        rows = [("scans", metrics["scans"]), ("keyframes", metrics["keyframes"]),
                ("loop closures", metrics["loop_closures"]), ("poses", metrics["poses"])]
    if metrics.get("auc") is not None:
        rows.append(("AUC", f"{metrics['auc']:.4f} against the true world"))
    if metrics.get("ate_rms_m") is not None:
        rows.append(("trajectory error", f"{metrics['ate_rms_m']:.4f} m RMS (aligned)"))
    if metrics.get("auc") is None and metrics.get("ate_rms_m") is None:
        rows.append(("AUC / trajectory error", "no ground truth in the log"))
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
    from ..config import load_config
    from ..pipeline.run import run_replay

    cfg = load_config(args.config)
    if getattr(args, "poses", None):
        cfg.poses = args.poses
    if getattr(args, "scan_topic", None):
        cfg.input.scan_topic = args.scan_topic
    if getattr(args, "odom_topic", None):
        cfg.input.odom_topic = args.odom_topic
    for key in ("start", "duration", "max_scans"):
        if getattr(args, key, None) is not None:
            setattr(cfg.input, key, getattr(args, key))
    from ..pipeline.replay import EXIT_STATUS, ReplayInterrupted

    try:
        with _progress("replay", finished=(ReplayInterrupted,)) as progress:
            metrics = run_replay(log_path, args.out, cfg, progress,
                                 overwrite=args.overwrite, notify=progress.note,
                                 prior=getattr(args, "prior", None),
                                 localize=getattr(args, "localize", False))
    except ReplayInterrupted as stop:
        print(summary(stop.metrics, args.out))
        print(f"slam-hilbert: {stop}; partial outputs in {args.out}/", file=sys.stderr)
        return EXIT_STATUS[stop.signal_name]
    print(summary(metrics, args.out))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from ..demo import demo_log

    return _replay(demo_log(), args)


def cmd_replay(args: argparse.Namespace) -> int:
    return _replay(Path(args.log), args)


def cmd_simulate(args: argparse.Namespace) -> int:
    from ..io.files import check_output_file
    from ..sim.world2d import SimConfig, simulate

    check_output_file(args.out)
    if args.three_d:
        from ..sim.world3d import LidarSimConfig, lidar_model, simulate_3d

        info = simulate_3d(args.out, LidarSimConfig(
            world=args.world or "warehouse", seed=args.seed,
            duration=args.duration if args.duration is not None else 60.0,
            **lidar_model(args.lidar)))
        print(f"wrote {args.out}: {info['scans']} clouds of {info['rays_per_cloud']} beams "
              f"in 3D world {info['world']}")
        return 0
    info = simulate(args.out, SimConfig(world=args.world or "office", seed=args.seed,
                                        duration=args.duration if args.duration is not None
                                        else 180.0, odom_origin=args.odom_origin))
    print(f"wrote {args.out}: {info['scans']} scans in world {info['world']}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from ..io.files import check_output_file
    from ..maps.hilbert_map import load_map

    target = args.bt or args.ot or args.pgm or args.compact
    suffix = (".bt" if args.bt else ".ot" if args.ot else ".pgm" if args.pgm
              else ".hmap")
    if Path(target).suffix.lower() != suffix:
        raise InputError(f"{target}: give the file the suffix {suffix}")
    check_output_file(target)
    hmap = load_map(args.map)
    if args.compact:
        from ..maps.compact import write_compact_map

        info = write_compact_map(hmap, args.compact, args.bits)
        print(f"wrote {args.compact}: {info['nonzero_weights']:,} non-zero weights at "
              f"{info['bits']} bits, {info['bytes']:,} bytes")
        return 0
    if args.bt or args.ot:
        from ..viz.octomap_export import export_octree

        with _progress("export", unit="cell") as progress:
            info = export_octree(hmap, target, args.resolution or 0.1, rule=args.cell_rule,
                                 progress=progress)
        print(f"wrote {target}: {info['occupied_cells']:,} occupied and "
              f"{info['free_cells']:,} free cells at {info['resolution']} m by their "
              f"{info['rule']} value; {info['leaves']:,} leaves "
              f"{'after pruning' if args.bt else 'as written'} "
              f"({info['occupied_leaves']:,} occupied, {info['free_leaves']:,} free), "
              f"{info['bytes']:,} bytes")
        return 0
    return _export_pgm(hmap, args)


def _export_pgm(hmap, args: argparse.Namespace) -> int:
    """``export --pgm``: a 2D map as it is, a 3D one as its height band projected."""

    from ..io.nav_map import band_occupancy, write_nav_map
    from ..viz.render2d import rasterize, saved_map_bounds

    bounds = saved_map_bounds(hmap, args.map)
    res = args.resolution or 0.05
    occupancy, band = hmap.occupancy, ""
    if len(bounds) == 6:
        z_lo, z_hi = _height_band(args, bounds)
        occupancy = band_occupancy(hmap.occupancy, z_lo, z_hi)
        bounds, band = bounds[:4], f", heights {z_lo:.2f} … {z_hi:.2f} m projected"
    elif args.z_min is not None or args.z_max is not None:
        raise InputError(f"{args.map}: a 2D map; --z-min / --z-max choose the height band "
                         "of a 3D map")
    longest = max(bounds[1] - bounds[0], bounds[3] - bounds[2])
    if res > longest / 2:
        raise InputError(f"--resolution {res:g}: at most half the map's longer side "
                         f"({longest:.2f} m), or the image has a pixel or two")
    raster = rasterize(occupancy, bounds, res)
    yaml_path = write_nav_map(raster.prob, raster.origin, res, args.pgm)
    h, w = raster.prob.shape
    print(f"wrote {args.pgm} ({w} x {h} pixels at {res} m{band}) and {yaml_path}")
    return 0


ROBOT_BAND = (0.1, 2.0)  # m above base_link: a ground robot's body, floor excluded


def _height_band(args: argparse.Namespace, bounds: tuple[float, ...]) -> tuple[float, float]:
    """The band of heights a 3D map is projected over: ``--z-min`` / ``--z-max``, else
    ``ROBOT_BAND`` above the median height of the run's trajectory (``trajectory.tum``
    beside the map), else above the map's floor (its lowest surface)."""
    import numpy as np

    from ..viz.render2d import trajectory_beside

    traj = trajectory_beside(args.map)
    base = (float(np.median(traj[:, 2])) if traj is not None and len(traj)
            else bounds[4] + 0.5)  # the bounds hold a 0.5 m margin below the floor
    z_lo = args.z_min if args.z_min is not None else base + ROBOT_BAND[0]
    z_hi = args.z_max if args.z_max is not None else base + ROBOT_BAND[1]
    if not z_lo <= z_hi:
        raise InputError(f"--z-min {z_lo:g} is above --z-max {z_hi:g}")
    return z_lo, z_hi


def _window(args: argparse.Namespace):
    from ..io.window import ScanWindow

    return ScanWindow(args.start or 0.0, args.duration, args.max_scans)


def cmd_convert(args: argparse.Namespace) -> int:
    from ..io.bags import is_bag
    from ..io.convert import bag_to_mcap, carmen_to_mcap, cut_mcap
    from ..io.files import MCAP_MAGIC, check_output_file, read_magic
    from ..io.frame_folder import frame_folder_to_mcap, is_frame_folder

    check_output_file(args.out)
    if not Path(args.log).exists():
        raise InputError(f"{args.log}: no such file or folder")
    window = _window(args)
    if Path(args.log).is_file() and read_magic(args.log, 8) == MCAP_MAGIC:
        if window.whole_log:
            raise InputError(f"{args.log}: already an MCAP log; replay it directly "
                             f"(slam-hilbert replay {args.log} --out DIR), or cut a part of "
                             "it with --start / --duration / --max-scans")
        if Path(args.out).resolve() == Path(args.log).resolve():
            raise InputError(f"{args.out}: the cut would overwrite its own source")
        with _progress("convert", unit="message") as progress:
            info = cut_mcap(args.log, args.out, window, _counter(progress))
        listed = ", ".join(f"{n} on {t}" for t, n in sorted(info["messages"].items()))
        print(f"wrote {args.out}: {info['scans']} scans, {window.describe()} ({listed})")
        return 0
    if is_frame_folder(args.log):
        with _progress("convert", unit="frame") as progress:
            info = frame_folder_to_mcap(args.log, args.out, window=window,
                                        progress=_counter(progress))
        print(f"wrote {args.out}: {info['scans']} {info['format']} frames, stamps from "
              f"{info['stamps']}" + (", poses.txt as /ground_truth" if info["poses"] else ""))
        return 0
    if is_bag(args.log):
        with _progress("convert", unit="message") as progress:
            info = bag_to_mcap(args.log, args.out, _counter(progress), window)
        listed = ", ".join(f"{n} on {t}" for t, n in sorted(info["messages"].items()))
        print(f"wrote {args.out}: {info['scans']} scans ({listed})")
        return 0
    info = carmen_to_mcap(args.log, args.out, args.pose_source, window=window)
    print(f"wrote {args.out}: {info['scans']} scans, odometry from {info['odometry']}")
    if info["skipped_lines"]:
        listed = ", ".join(f"{n} {kind}" for kind, n in sorted(info["skipped_lines"].items()))
        print(f"lines of other message types skipped: {listed}")
    return 0


def _counter(progress: Progress):
    """A callback adding ``n`` to a running count shown by ``progress``."""
    count = [0]

    def one_more(n: int) -> None:
        count[0] += n
        progress(count[0])

    return one_more


def cmd_info(args: argparse.Namespace) -> int:
    from ..io.log_info import format_info, log_info

    print(format_info(args.log, log_info(args.log)))
    return 0


def cmd_batch(args: argparse.Namespace) -> int:
    from ..config import load_config
    from ..pipeline.batch import BatchInterrupted, markdown_table, run_batch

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
    from ..evaluation.protocols import evaluate_run

    res = evaluate_run(args.dir, args.relations)
    print(f"relations ({res['count']}): translation {res['trans_mean_m']:.4f} ± "
          f"{res['trans_std_m']:.4f} m, rotation {res['rot_mean_deg']:.3f} ± "
          f"{res['rot_std_deg']:.3f} deg")
    if res["left_out"]:
        print(f"{res['left_out']:,} of {res['count'] + res['left_out']:,} relations left out: "
              "their stamps fall outside the trajectory (or over 0.5 s from any of its "
              "stamps)")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from ..io.files import check_output_file
    from ..viz.render2d import render_map_file

    check_output_file(args.out)
    if args.position_sigma > MAX_POSITION_SIGMA:
        raise InputError(f"--position-sigma {args.position_sigma:g}: at most "
                         f"{MAX_POSITION_SIGMA:g} m (wider noise blurs any indoor map to "
                         "nothing)")
    if args.z is not None and not all(abs(h) < 1e6 for h in args.z):
        raise InputError(f"--z {' '.join(map(str, args.z))}: finite heights in metres")
    with _progress("render", unit="panel") as progress:
        render_map_file(args.map, args.out, args.resolution, args.position_sigma,
                        heights=args.z, notify=progress.note, progress=progress)
    print(f"wrote {args.out}")
    return 0
