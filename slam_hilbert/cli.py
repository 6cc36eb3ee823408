"""``slam-hilbert`` command line: demo, simulate, convert, replay, evaluate, render."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from .errors import SlamHilbertError

DEMO_LOG = Path(__file__).resolve().parent.parent / "data" / "demo.mcap"


def _progress(desc: str):
    """A progress callback: tqdm when installed and on a terminal, else sparse log lines."""
    try:
        from tqdm import tqdm

        bar = tqdm(desc=desc, unit="scan", disable=not sys.stderr.isatty())
    except ImportError:  # pragma: no cover
        bar = None
    state = {"last": time.monotonic()}

    def update(i: int, _n: int) -> None:
        if bar is not None and not bar.disable:
            bar.update(1)
        elif time.monotonic() - state["last"] > 5.0:
            print(f"{desc}: {i} scans", file=sys.stderr)
            state["last"] = time.monotonic()

    return update, bar


def cmd_replay(args: argparse.Namespace, log_path: Path | None = None) -> dict:
    from .config import load_config
    from .replay import run_replay

    cfg = load_config(args.config)
    if getattr(args, "poses", None):
        cfg.poses = args.poses
    if getattr(args, "scan_topic", None):
        cfg.input.scan_topic = args.scan_topic
    if getattr(args, "odom_topic", None):
        cfg.input.odom_topic = args.odom_topic
    path = log_path or Path(args.log)
    update, bar = _progress("replay")
    try:
        metrics = run_replay(path, args.out, cfg, update)
    finally:
        if bar is not None:
            bar.close()
    return metrics


def _summary(metrics: dict, out: str) -> str:
    auc = metrics.get("auc")
    lines = [
        f"scans {metrics['scans']}, keyframes {metrics['keyframes']}, "
        f"loop closures {metrics['loop_closures']}, poses {metrics['poses']}",
        f"AUC vs true world {auc:.4f}, trajectory error {metrics['ate_rms_m']:.4f} m RMS"
        if auc is not None else "AUC / trajectory error: the log has no ground-truth world",
        f"wall time {metrics['wall_time_s']:.2f} s (map training {metrics['map_train_s']:.2f} s)",
    ]
    if metrics.get("odom_time_offset_s"):
        lines.append(f"odometry looked up {metrics['odom_time_offset_s']:+.3f} s from the "
                     "scan stamps ([input] odom_time_offset)")
    for what in ("skipped", "repaired"):
        if metrics.get(what):
            lines.append(f"{what}: {metrics[what]}")
    lines.append(f"outputs in {out}/")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="slam-hilbert", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("demo", help="replay the bundled demo log end to end")
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--config", default=None)

    p = sub.add_parser("simulate", help="write a simulated MCAP log")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--world", default="office")
    p.add_argument("--duration", type=float, default=180.0)

    p = sub.add_parser("convert", help="convert a CARMEN log to MCAP")
    p.add_argument("log")
    p.add_argument("--out", required=True)
    p.add_argument("--pose-source", choices=["auto", "scan", "odom", "laser"], default="auto")

    p = sub.add_parser("replay", help="map an MCAP log")
    p.add_argument("log")
    p.add_argument("--out", required=True)
    p.add_argument("--config", default=None)
    p.add_argument("--poses", choices=["slam", "given"], default=None,
                   help="slam (default) or the log's own poses")
    p.add_argument("--scan-topic", default=None)
    p.add_argument("--odom-topic", default=None)

    p = sub.add_parser("evaluate", help="relations metric of a run's trajectory")
    p.add_argument("dir")
    p.add_argument("--relations", required=True)

    p = sub.add_parser("render", help="render a trained map at any resolution")
    p.add_argument("map")
    p.add_argument("--out", required=True)
    p.add_argument("--resolution", type=float, default=0.05)

    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return _dispatch(args)
    except SlamHilbertError as exc:
        print(f"slam-hilbert: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("slam-hilbert: interrupted", file=sys.stderr)
        return 130


def _dispatch(args: argparse.Namespace) -> int:
    if args.cmd == "demo":
        if not DEMO_LOG.exists():
            raise SlamHilbertError(f"demo log {DEMO_LOG} is missing")
        args.poses = None
        metrics = cmd_replay(args, DEMO_LOG)
        print(_summary(metrics, args.out))
    elif args.cmd == "replay":
        print(_summary(cmd_replay(args), args.out))
    elif args.cmd == "simulate":
        from .sim import SimConfig, simulate

        info = simulate(args.out, SimConfig(world=args.world, seed=args.seed,
                                            duration=args.duration))
        print(f"wrote {args.out}: {info['scans']} scans in world {info['world']}")
    elif args.cmd == "convert":
        from .io.convert import carmen_to_mcap

        info = carmen_to_mcap(args.log, args.out, args.pose_source)
        print(f"wrote {args.out}: {info['scans']} scans, odometry from {info['odometry']}")
    elif args.cmd == "evaluate":
        from .io.carmen import read_relations
        from .io.tum import read_tum
        from .metrics import relations_error

        d = Path(args.dir)
        times, poses = read_tum(d / "trajectory.tum")
        res = relations_error(times, poses, read_relations(args.relations))
        mpath = d / "metrics.json"
        metrics = json.loads(mpath.read_text()) if mpath.exists() else {}
        metrics["relations"] = res
        mpath.write_text(json.dumps(metrics, indent=2))
        print(f"relations ({res['count']}): translation {res['trans_mean_m']:.4f} ± "
              f"{res['trans_std_m']:.4f} m, rotation {res['rot_mean_deg']:.3f} ± "
              f"{res['rot_std_deg']:.3f} deg")
    elif args.cmd == "render":
        from .hilbert_map import load_map
        from .render import rasterize, save_png

        hmap = load_map(args.map)
        b = hmap.map_metadata_.get("bounds")
        if b is None:
            pos = hmap.features.center_positions(
                hmap.coef_.nonzero()[0]) if hasattr(hmap.features, "center_positions") else None
            if pos is None or not len(pos):
                raise SlamHilbertError(f"{args.map}: cannot infer the map's extent")
            b = (pos[:, 0].min(), pos[:, 0].max(), pos[:, 1].min(), pos[:, 1].max())
        save_png(rasterize(hmap.occupancy, tuple(b), args.resolution), args.out,
                 f"Hilbert map at {args.resolution} m")
        print(f"wrote {args.out}")
    return 0
