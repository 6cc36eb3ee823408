"""Offline replay of a log into a Hilbert map, and the files a run writes.

The stepper (``MappingBackend``) takes one scan at a time; ``run_replay`` drives it over a
log and writes the contract's outputs. Results already computed are written even when the log
turns out damaged part-way.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .backend import MappingBackend
from .config import RunConfig, to_toml
from .errors import ConfigError, SlamHilbertError
from .evaluation import ate_rms, world_auc
from .features import FourierFeatures, NystroemFeatures, SparseFeatures
from .geometry import compose, transform_points
from .hilbert_map import HilbertMap
from .io.foxglove import FoxgloveWriter
from .io.mcap_log import ReadStats, ScanRecord, index_log, read_log, read_world
from .io.tum import write_tum
from .render import rasterize, save_png
from .sim import World
from .slam.odom_lag import estimate_odom_time_offset

log = logging.getLogger(__name__)


def make_map(cfg: RunConfig) -> HilbertMap:
    """The Hilbert map a run configuration describes."""
    f = cfg.features
    if f.kind == "sparse":
        feats = SparseFeatures(radius=f.radius, spacing_ratio=f.spacing_ratio)
    elif f.kind in ("fourier", "nystroem"):
        kw = {k: v for k, v in (("n_components", f.n_components), ("gamma", f.gamma))
              if v is not None}
        cls = FourierFeatures if f.kind == "fourier" else NystroemFeatures
        feats = cls(random_state=cfg.map.seed, **kw)
    else:
        raise ConfigError(f"features.kind must be sparse, fourier or nystroem, not {f.kind!r}")
    return HilbertMap(feats, alpha=cfg.map.alpha, l1_ratio=cfg.map.l1_ratio,
                      average=cfg.map.average, random_state=cfg.map.seed)


def run_replay(log_path: str | Path, out_dir: str | Path, cfg: RunConfig,
               progress: Callable[[int, int], None] | None = None,
               on_finish: Callable[[MappingBackend], None] | None = None) -> dict:
    """Map a whole log and write map.npz, trajectory.tum, keyframes.tum, map.png,
    map.mcap, metrics.json and config.toml into ``out_dir``; returns the metrics.
    ``on_finish`` gets the backend once the outputs are written (benchmarks, experiments)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(to_toml(cfg.to_dict()))
    t_start = time.perf_counter()
    stats = ReadStats()
    idx = index_log(log_path, cfg.input.scan_topic, cfg.input.odom_topic, stats,
                    repair_reversing=cfg.input.odom_repair_reversing)
    backend = MappingBackend(cfg, make_map(cfg))
    t_io = time.perf_counter() - t_start
    t = time.perf_counter()
    offset = resolve_odom_time_offset(log_path, idx, cfg)
    t_offset = time.perf_counter() - t
    try:
        t = time.perf_counter()
        for i, rec in enumerate(read_log(log_path, reorder_window=cfg.input.reorder_window,
                                         max_odom_gap=cfg.input.max_odom_gap, stats=stats,
                                         index=idx, odom_time_offset=offset)):
            backend.step(rec)
            if progress:
                progress(i + 1, stats.scans)
        backend.finish()
        t_loop = time.perf_counter() - t  # the final rebuild's time is in "mapping"
    except SlamHilbertError as exc:
        log.error("replay stopped early: %s; writing what was computed", exc)
        stats.skipped["stopped early"] += 1
        t_loop = time.perf_counter() - t
    finally:
        stage = dict(backend.timing)
        stage["io"] = t_io + max(0.0, t_loop - sum(backend.timing.values()))
        stage["odometry offset estimate"] = t_offset
        metrics = _write_outputs(out, backend, idx, stats, cfg, time.perf_counter() - t_start,
                                 stage, {"odom_time_offset_s": offset})
    if on_finish:
        on_finish(backend)
    return metrics


def resolve_odom_time_offset(log_path: str | Path, idx, cfg: RunConfig) -> float:
    """``input.odom_time_offset`` in seconds: the configured number, or with ``"auto"`` the
    estimate from the log's own scans (``slam.odom_lag``), zero when it is not reliable."""
    value = cfg.input.odom_time_offset
    if not isinstance(value, str):
        return float(value)
    if value != "auto":
        raise ConfigError(f"input.odom_time_offset must be seconds or 'auto', not {value!r}")
    records = read_log(log_path, reorder_window=cfg.input.reorder_window,
                       max_odom_gap=cfg.input.max_odom_gap, index=idx)
    est = estimate_odom_time_offset(records, idx.odom_times, idx.odom_poses)
    if not est.reliable:
        log.info("odometry time offset: no clear estimate from %d scan pairs; using 0 s",
                 est.pairs)
        return 0.0
    log.info("odometry time offset: %+.3f s (from %d scan pairs in turns)", est.offset,
             est.pairs)
    return est.offset


def _write_outputs(out: Path, backend: MappingBackend, idx, stats, cfg: RunConfig,
                   wall: float, stage: dict, extra: dict) -> dict:
    times, poses = backend.trajectory()
    kposes = backend.keyframe_poses()
    keyscans = [kf.record for kf in backend.keyframes]
    metrics: dict = {"scans": int(stats.scans), "keyframes": len(backend.keyframes),
                     "loop_closures": len(backend.closures),
                     "samples": int(sum(len(kf.samples) for kf in backend.keyframes)),
                     "skipped": dict(stats.skipped), "repaired": dict(stats.repaired),
                     "log_truncated": stats.truncated,
                     "poses": cfg.poses, "slam_counts": dict(backend.counts),
                     "stage_s": {k: round(v, 3) for k, v in stage.items()},
                     "map_train_s": round(stage.get("mapping", 0.0), 3),
                     "closures": [{"from": c.j, "to": c.k, "correction_m": round(c.correction, 4),
                                   "score": round(c.score, 3),
                                   "relative_pose": [round(float(v), 5) for v in c.relative]}
                                  for c in backend.closures]}
    if len(times):
        write_tum(out / "trajectory.tum", times, poses)
        write_tum(out / "keyframes.tum", np.array([kf.stamp for kf in backend.keyframes]),
                  kposes)
    hmap = backend.hmap
    if hmap.is_fitted:
        world_json = read_world(idx)
        if world_json is not None and len(idx.ground_truth_times):
            world = World.from_json(world_json)
            metrics["auc"] = world_auc(hmap.occupancy, world, keyscans,
                                       idx.ground_truth_times, idx.ground_truth_poses)
            metrics["ate_rms_m"] = ate_rms(times, poses, idx.ground_truth_times,
                                           idx.ground_truth_poses)
        bounds = _bounds(kposes, keyscans)
        hmap.save(out / "map.npz", extra={"config": cfg.to_dict(), "bounds": bounds})
        raster = rasterize(hmap.occupancy, bounds, cfg.map.render_resolution)
        save_png(raster, out / "map.png", f"Hilbert map ({cfg.features.kind}, poses: "
                 f"{cfg.poses})", poses)
        with FoxgloveWriter(out / "map.mcap") as fw:
            t_end = float(times[-1]) if len(times) else 0.0
            fw.grid(t_end, raster)
            fw.poses(t_end, kposes)
            for rec, kp in zip(keyscans, kposes, strict=True):
                t = rec.scan.stamp
                fw.transform(t, "map", "base_link", kp)
                fw.transform(t, "base_link", rec.scan.frame_id or "laser", rec.mount)
                fw.scan(t, rec.scan.ranges, rec.scan.angle_min, rec.scan.angle_increment,
                        rec.scan.frame_id or "laser")
    metrics.update(extra)
    metrics["wall_time_s"] = round(wall, 3)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def _bounds(poses: np.ndarray, keyscans: list[ScanRecord], margin: float = 1.0):
    pts = [poses[:, :2]] if len(poses) else []
    step = max(1, len(keyscans) // 300)
    for rec, pose in zip(keyscans[::step], poses[::step], strict=True):
        e = rec.scan.endpoints()
        if len(e):
            pts.append(transform_points(compose(pose, rec.mount), e))
    allp = np.vstack(pts) if pts else np.zeros((1, 2))
    lo, hi = allp.min(0) - margin, allp.max(0) + margin
    return (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))
