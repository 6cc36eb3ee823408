"""Offline replay of a log into a Hilbert map, and the files a run writes.

The stepper (``Mapper``) takes one scan at a time; ``run_replay`` drives it over a log and
writes the contract's outputs. Results already computed are written even when the log
turns out damaged part-way.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import RunConfig, to_toml
from .errors import ConfigError
from .evaluation import world_auc
from .features import FourierFeatures, NystroemFeatures, SparseFeatures
from .geometry import between, compose, transform_points
from .hilbert_map import HilbertMap
from .io.foxglove import FoxgloveWriter
from .io.mcap_log import ReadStats, ScanRecord, index_log, read_log, read_world
from .io.tum import write_tum
from .render import rasterize, save_png
from .scan import SamplingConfig, sample_beams
from .sim import World

log = logging.getLogger(__name__)


def make_map(cfg: RunConfig) -> HilbertMap:
    """The Hilbert map a run configuration describes."""
    f = cfg.features
    if f.kind == "sparse":
        feats = SparseFeatures(radius=f.radius, spacing_ratio=f.spacing_ratio)
    elif f.kind == "fourier":
        feats = FourierFeatures(f.n_components, f.gamma, cfg.map.seed)
    elif f.kind == "nystroem":
        feats = NystroemFeatures(f.n_components, f.gamma, cfg.map.seed)
    else:
        raise ConfigError(f"features.kind must be sparse, fourier or nystroem, not {f.kind!r}")
    return HilbertMap(feats, alpha=cfg.map.alpha, l1_ratio=cfg.map.l1_ratio,
                      average=cfg.map.average, random_state=cfg.map.seed)


@dataclass
class Mapper:
    """Keyframe selection and online map training from posed scans (poses as given)."""

    cfg: RunConfig
    hmap: HilbertMap = field(init=False)
    times: list[float] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    keyframes: list[int] = field(default_factory=list)
    samples: int = 0
    map_seconds: float = 0.0

    def __post_init__(self) -> None:
        self.hmap = make_map(self.cfg)
        m = self.cfg.map
        self.sampling = SamplingConfig(m.free_per_metre, m.hit_margin, m.no_return_length)
        self.rng = np.random.default_rng(m.seed)

    def _is_keyframe(self, t: float, pose: np.ndarray) -> bool:
        if not self.keyframes:
            return True
        k = self.keyframes[-1]
        d = between(self.poses[k], pose)
        kc = self.cfg.keyframes
        return bool(np.hypot(d[0], d[1]) >= kc.distance or abs(d[2]) >= kc.rotation
                    or t - self.times[k] >= kc.interval)

    def step(self, rec: ScanRecord) -> bool:
        """Add one scan; returns True if it became a keyframe (and trained the map)."""
        pose = rec.odom_pose
        key = self._is_keyframe(rec.scan.stamp, pose)
        self.times.append(rec.scan.stamp)
        self.poses.append(pose)
        if key:
            self.keyframes.append(len(self.poses) - 1)
            s = sample_beams(rec.scan, self.sampling, self.rng)
            if len(s):
                t0 = time.perf_counter()
                pts = transform_points(compose(pose, rec.mount), s.points)
                self.hmap.partial_fit(pts, s.labels)
                self.map_seconds += time.perf_counter() - t0
                self.samples += len(s)
        return key

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.times), np.asarray(self.poses).reshape(-1, 3)


def run_replay(log_path: str | Path, out_dir: str | Path, cfg: RunConfig,
               progress: Callable[[int, int], None] | None = None) -> dict:
    """Map a whole log and write map.npz, trajectory.tum, keyframes.tum, map.png,
    map.mcap, metrics.json and config.toml into ``out_dir``; returns the metrics."""
    if cfg.poses != "given":
        raise ConfigError(f"poses = {cfg.poses!r}: this build maps with the log's own poses "
                          "only; use poses = \"given\"")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(to_toml(cfg.to_dict()))
    t_start = time.perf_counter()
    stats = ReadStats()
    idx = index_log(log_path, cfg.input.scan_topic, cfg.input.odom_topic, stats)
    mapper = Mapper(cfg)
    scans_kept: list[ScanRecord] = []
    try:
        for i, rec in enumerate(read_log(log_path, reorder_window=cfg.input.reorder_window,
                                         max_odom_gap=cfg.input.max_odom_gap, stats=stats,
                                         index=idx)):
            if mapper.step(rec):
                scans_kept.append(rec)
            if progress:
                progress(i + 1, stats.scans)
    finally:
        metrics = _write_outputs(out, mapper, scans_kept, idx, stats, cfg,
                                 time.perf_counter() - t_start)
    return metrics


def _write_outputs(out: Path, mapper: Mapper, keyscans: list[ScanRecord], idx, stats,
                   cfg: RunConfig, wall: float) -> dict:
    times, poses = mapper.trajectory()
    metrics: dict = {"scans": int(stats.scans), "keyframes": len(mapper.keyframes),
                     "loop_closures": 0, "samples": int(mapper.samples),
                     "skipped": dict(stats.skipped), "log_truncated": stats.truncated,
                     "poses": cfg.poses, "map_train_s": round(mapper.map_seconds, 3)}
    if len(times):
        write_tum(out / "trajectory.tum", times, poses)
        kf = np.asarray(mapper.keyframes)
        write_tum(out / "keyframes.tum", times[kf], poses[kf])
    if mapper.hmap.is_fitted:
        mapper.hmap.save(out / "map.npz", extra={"config": cfg.to_dict()})
        world_json = read_world(idx)
        if world_json is not None and len(idx.ground_truth_times):
            metrics["auc"] = world_auc(mapper.hmap.occupancy, World.from_json(world_json),
                                       keyscans, idx.ground_truth_times,
                                       idx.ground_truth_poses)
        bounds = _bounds(poses, keyscans)
        raster = rasterize(mapper.hmap.occupancy, bounds, cfg.map.render_resolution)
        save_png(raster, out / "map.png", f"Hilbert map ({cfg.features.kind})", poses)
        with FoxgloveWriter(out / "map.mcap") as fw:
            t_end = float(times[-1]) if len(times) else 0.0
            fw.grid(t_end, raster)
            fw.poses(t_end, poses[np.asarray(mapper.keyframes)])
            for rec, k in zip(keyscans, mapper.keyframes, strict=False):
                t = rec.scan.stamp
                fw.transform(t, "map", "base_link", poses[k])
                fw.transform(t, "base_link", rec.scan.frame_id or "laser", rec.mount)
                fw.scan(t, rec.scan.ranges, rec.scan.angle_min, rec.scan.angle_increment,
                        rec.scan.frame_id or "laser")
    metrics["wall_time_s"] = round(wall, 3)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def _bounds(poses: np.ndarray, keyscans: list[ScanRecord], margin: float = 1.0):
    pts = [poses[:, :2]] if len(poses) else []
    for rec in keyscans[:: max(1, len(keyscans) // 200)]:
        e = rec.scan.endpoints()
        if len(e):
            pts.append(transform_points(compose(rec.odom_pose, rec.mount), e))
    allp = np.vstack(pts) if pts else np.zeros((1, 2))
    lo, hi = allp.min(0) - margin, allp.max(0) + margin
    return (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))
