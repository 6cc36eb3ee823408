"""Map-evaluation protocols shared by tests, benchmarks and experiments.

The paper's protocol (section 5.1): train on scans at known poses, hold some data out,
score the map by ROC AUC on the held-out beams' occupied / free samples.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry.se2 import transform_points
from ..sensors.scan import BeamSamples, LaserScan, SamplingConfig, sample_beams


def data_root() -> Path:
    """Where the public logs live: ``$SLAM_HILBERT_DATA`` or ``../shared/data``."""
    return Path(os.environ.get("SLAM_HILBERT_DATA", "../shared/data"))


@dataclass
class PosedScan:
    """A scan with the map-frame pose of its laser; ``beams`` (indices) limits it to the
    beams a map may use (None: all), e.g. the kept beams when some are held out."""

    scan: LaserScan
    sensor_pose: np.ndarray
    beams: np.ndarray | None = None


def holdout_blocks(n_scans: int, fraction: float, block: int, seed: int) -> np.ndarray:
    """Boolean mask of held-out scans: whole blocks of ``block`` consecutive scans."""
    if not 0 < fraction < 1:
        raise InputError("fraction must be in (0, 1)")
    n_blocks = int(np.ceil(n_scans / block))
    k = max(1, round(fraction * n_scans / block))
    chosen = np.random.default_rng(seed).choice(n_blocks, k, replace=False)
    mask = np.zeros(n_scans, bool)
    for b in chosen:
        mask[b * block : (b + 1) * block] = True
    return mask


def world_samples(
    posed: PosedScan,
    config: SamplingConfig,
    rng: np.random.Generator,
    beams: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, BeamSamples]:
    """Samples of one scan in the map frame: points ``(N, 2)``, labels ``(N,)``, raw samples."""
    s = sample_beams(posed.scan, config, rng, beams)
    return transform_points(posed.sensor_pose, s.points), s.labels, s


def split_beams(n_beams: int, removed: float, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Random split of a scan's beam indices into (kept, removed) with the given fraction."""
    perm = rng.permutation(n_beams)
    k = round(removed * n_beams)
    return np.sort(perm[k:]), np.sort(perm[:k])


def ground_truth_samples(scans, gt_times: np.ndarray, gt_poses: np.ndarray,
                         config: SamplingConfig, rng: np.random.Generator,
                         ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Map-frame samples ``(X, y)`` of each scan record, cast from its ground-truth pose."""
    from ..geometry.se2 import compose, interpolate_poses

    out = []
    for rec in scans:
        gt = interpolate_poses(np.array([rec.scan.stamp]), gt_times, gt_poses)[0]
        s = sample_beams(rec.scan, config, rng)
        out.append((transform_points(compose(gt, rec.mount), s.points), s.labels))
    return out


def world_test_points(world, scans, gt_times: np.ndarray, gt_poses: np.ndarray,
                      rng: np.random.Generator, occupied_within: float = 0.1,
                      free_beyond: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Test points along the beams of ``scans`` (ground-truth poses) labelled by the world:
    occupied within ``occupied_within`` m of a wall, free beyond ``free_beyond`` m; the
    ambiguous band between is left out."""
    cfg = SamplingConfig(free_per_metre=2.0, hit_margin=0.0, no_return_length=2.0)
    parts = ground_truth_samples(scans, gt_times, gt_poses, cfg, rng)
    if not parts:
        raise InputError("no scans to evaluate")
    P = np.vstack([x for x, _ in parts])
    d = world.distance(P, within=free_beyond)  # beyond it: inf, free all the same
    keep = (d <= occupied_within) | (d > free_beyond)
    return P[keep], (d[keep] <= occupied_within).astype(float)


MAX_TEST_SCANS = 500  # scans whose test points score a map against its world, at most
# (~5,000 test points a scan: the AUC of a long log then sorts a bounded array)
TEST_CHUNK = 64  # scans turned into test points (and scored) at a time


def world_auc(occupancy, world, scans, gt_times: np.ndarray, gt_poses: np.ndarray,
              every: int = 5, seed: int = 0, occupied_within: float = 0.1,
              free_beyond: float = 0.25) -> float:
    """AUC of a map against a simulated world's true occupancy, on the test points of
    every ``every``-th scan (``world_test_points``), or of ``MAX_TEST_SCANS`` evenly
    spread ones on a long log. The points are made and scored ``TEST_CHUNK`` scans at a
    time (one random stream, so the same points as all at once): memory stays bounded
    by the chunk, not the log."""
    from .metrics import roc_auc

    chosen = scans[:: max(every, -(-len(scans) // MAX_TEST_SCANS))]
    if not len(chosen):
        raise InputError("no scans to evaluate")
    rng = np.random.default_rng(seed)
    labels, scores = [], []
    for s in range(0, len(chosen), TEST_CHUNK):
        P, y = world_test_points(world, chosen[s : s + TEST_CHUNK], gt_times, gt_poses, rng,
                                 occupied_within, free_beyond)
        labels.append(y)
        scores.append(occupancy(P))
    return roc_auc(np.concatenate(labels), np.concatenate(scores))


MIN_FIT_SAMPLES = 200  # training samples below which a map says next to nothing
BLANK_MAP_AUC = 0.6  # a map that ranks its own training samples no better is nearly blank


def fit_warning(occupancy, X: np.ndarray, y: np.ndarray, max_samples: int = 20000,
                seed: int = 0, n_trained: int | None = None
                ) -> tuple[float | None, str | None]:
    """AUC of a trained map on (a random subset of) its own training samples, and a
    warning when it is near chance: settings that leave the map blank (kernels far wider
    or narrower than the data, a crushing regularisation) show here even without ground
    truth. With one class only (every sample a return, or none), or too few samples
    trained on (``n_trained``, default the samples given) to say anything, the AUC is
    None and the warning says why."""
    from .metrics import roc_auc

    if len(y) == 0:
        return None, "the map has no training samples"
    if y.min() == y.max():
        what = "occupied (returns)" if y[0] > 0.5 else "free (no return anywhere)"
        return None, (f"all {len(y):,} training samples checked are {what}: the map "
                      "cannot tell surfaces from free space")
    n = len(y) if n_trained is None else int(n_trained)
    if n < MIN_FIT_SAMPLES:
        return None, (f"the map learnt from only {n:,} samples (at least "
                      f"{MIN_FIT_SAMPLES} make a map worth the name)")
    if len(y) > max_samples:
        keep = np.random.default_rng(seed).choice(len(y), max_samples, replace=False)
        X, y = X[keep], y[keep]
    auc = float(roc_auc(y, occupancy(X)))
    if auc >= BLANK_MAP_AUC:
        return auc, None
    return auc, (f"the map separates its own training samples at AUC {auc:.2f} (0.5 is "
                 "chance): the [features] / [map] settings leave it nearly blank")


def false_closures(run_dir: str | Path, log_path: str | Path, max_trans: float = 0.2,
                   max_rot_deg: float = 3.0) -> int:
    """Loop closures of a replay (``run_dir``'s metrics.json and keyframes.tum) whose
    measured relative pose is off the simulated log's ground truth by more than
    ``max_trans`` m or ``max_rot_deg`` degrees."""
    from ..geometry.se2 import between, interpolate_poses
    from ..io.mcap_index import index_log
    from ..io.tum import read_tum

    idx = index_log(log_path)
    if not len(idx.ground_truth_times):
        raise InputError(f"{log_path} has no ground truth to check closures against")
    t, _ = read_tum(Path(run_dir) / "keyframes.tum")
    gt = interpolate_poses(t, idx.ground_truth_times, idx.ground_truth_poses)
    bad = 0
    for c in json.loads((Path(run_dir) / "metrics.json").read_text())["closures"]:
        e = between(between(gt[c["from"]], gt[c["to"]]), np.array(c["relative_pose"]))
        bad += bool(np.hypot(e[0], e[1]) > max_trans or abs(e[2]) > np.radians(max_rot_deg))
    return bad


def evaluate_run(run_dir: str | Path, relations_path: str | Path) -> dict:
    """Relations error (Kümmerle et al. 2009) of ``run_dir/trajectory.tum``, also added to
    ``run_dir/metrics.json`` (created if missing) under ``relations``."""
    from ..io.carmen import read_relations
    from ..io.files import write_json
    from ..io.tum import read_tum
    from .metrics import relations_error

    d = Path(run_dir)
    if not d.is_dir():
        raise InputError(f"{d}: no such run folder")
    if not (d / "trajectory.tum").is_file():
        raise InputError(f"{d}: no trajectory.tum (not a replay's output folder)")
    times, poses = read_tum(d / "trajectory.tum")
    res = relations_error(times, poses, read_relations(relations_path))
    mpath = d / "metrics.json"
    try:
        metrics = json.loads(mpath.read_text()) if mpath.exists() else {}
    except ValueError as exc:
        raise InputError(f"{mpath}: not valid JSON ({exc})") from exc
    metrics["relations"] = res
    write_json(mpath, metrics)
    return res


def load_carmen_posed(path: str | Path, max_range: float | None = None) -> list[PosedScan]:
    """Scans of a (corrected) CARMEN log at the laser poses the log gives."""
    from ..io.carmen import read_carmen
    from ..io.convert import RANGE_MIN

    lg = read_carmen(path, max_range)
    return [PosedScan(LaserScan(s.stamp, s.ranges, s.angle_min, s.angle_increment, RANGE_MIN,
                                s.max_range), s.laser_pose) for s in lg.scans]


@dataclass
class Split:
    """Training batches (one per scan, in log order) and pooled held-out samples."""

    train: list[tuple[np.ndarray, np.ndarray]]
    train_scans: list[PosedScan]
    test_X: np.ndarray
    test_y: np.ndarray

    @property
    def n_train(self) -> int:
        return sum(len(y) for _, y in self.train)


def paper_split(posed: list[PosedScan], config: SamplingConfig | None = None, seed: int = 0,
                holdout_fraction: float = 0.1, block: int = 40,
                removed_beams: float = 0.0) -> Split:
    """The paper's protocol. With ``removed_beams`` = 0: hold out ``holdout_fraction`` of the
    scans in blocks of ``block`` consecutive scans. With ``removed_beams`` > 0: remove that
    fraction of every scan's beams and test on the removed beams (Fig. 3)."""
    cfg = config or SamplingConfig()
    rng = np.random.default_rng(seed)
    train, scans, tx, ty = [], [], [], []
    if removed_beams > 0:
        for p in posed:
            keep, gone = split_beams(len(p.scan.ranges), removed_beams, rng)
            X, y, _ = world_samples(p, cfg, rng, keep)
            if len(y):
                train.append((X, y))
                scans.append(PosedScan(p.scan, p.sensor_pose, keep))
            Xt, yt, _ = world_samples(p, cfg, rng, gone)
            tx.append(Xt)
            ty.append(yt)
    else:
        hold = holdout_blocks(len(posed), holdout_fraction, block, seed)
        for p, h in zip(posed, hold, strict=True):
            X, y, _ = world_samples(p, cfg, rng)
            if h:
                tx.append(X)
                ty.append(y)
            elif len(y):
                train.append((X, y))
                scans.append(p)
    return Split(train, scans, np.vstack(tx), np.concatenate(ty))


def align_se2(est: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Least-squares rigid alignment (rotation + translation) of ``est`` xy onto ``ref``;
    returns the aligned poses (Umeyama without scale)."""
    a, b = est[:, :2], ref[:, :2]
    ma, mb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ma).T @ (b - mb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, d]) @ u.T
    out = est.copy()
    out[:, :2] = (a - ma) @ rot.T + mb
    out[:, 2] = est[:, 2] + np.arctan2(rot[1, 0], rot[0, 0])
    return out


def ate_rms(times: np.ndarray, poses: np.ndarray, gt_times: np.ndarray,
            gt_poses: np.ndarray, align: bool = True) -> float:
    """Absolute trajectory error (RMS of position, metres) after SE(2) alignment (or, with
    ``align`` off, in the frames as they stand)."""
    from ..geometry.se2 import interpolate_poses

    inside = (times >= gt_times[0]) & (times <= gt_times[-1])
    ref = interpolate_poses(times[inside], gt_times, gt_poses)
    aligned = align_se2(poses[inside], ref) if align else poses[inside]
    return float(np.sqrt(np.mean(np.sum((aligned[:, :2] - ref[:, :2]) ** 2, axis=1))))


# ---- regression cases: the map-quality figures guarded by tests/test_regression_auc.py
# (and printed by experiments/auc_report.py); each returns an AUC against independent truth
def simulated_split(seed: int = 0):
    """Training samples (every 6th demo scan at its true pose) and test points labelled
    by the simulator's geometry (within 0.1 m of a wall = occupied, beyond 0.25 m free):
    ``(train [(X, y)], X_test, y_test)``."""
    from ..demo import demo_log
    from ..io.mcap_index import index_log, read_world
    from ..io.mcap_reader import read_log
    from ..sim.world2d import World

    rng = np.random.default_rng(seed)
    demo = demo_log()
    idx = index_log(demo)
    world = World.from_json(read_world(idx))
    recs = list(read_log(demo, index=idx))
    gt = (idx.ground_truth_times, idx.ground_truth_poses)
    train = ground_truth_samples(recs[::6], *gt, SamplingConfig(), rng)
    Xt, yt = world_test_points(world, recs[3::24], *gt, rng)
    return train, Xt, yt


REGRESSION_FEATURES = {"sparse": {}, "fourier": {"n_components": 2000},
                       "nystroem": {"n_components": 300}, "nystroem_tiled": {}}


def hilbert_auc(train, Xt: np.ndarray, yt: np.ndarray, kind: str,
                shuffle_labels: bool = False) -> float:
    """A default Hilbert map of ``kind`` (``REGRESSION_FEATURES``) trained one scan per
    call; ``shuffle_labels`` breaks it on purpose (a guard must catch that)."""
    from ..features import make_features
    from ..maps.hilbert_map import HilbertMap
    from .metrics import roc_auc

    features = make_features(kind, **REGRESSION_FEATURES[kind])
    if kind == "nystroem":
        features.fit(np.vstack([x for x, _ in train]))
    m = HilbertMap(features)
    rng = np.random.default_rng(1)
    for x, y in train:
        m.partial_fit(x, rng.permutation(y) if shuffle_labels else y)
    return roc_auc(yt, m.occupancy(Xt))


def grid_auc(train, Xt: np.ndarray, yt: np.ndarray, resolution: float = 0.1) -> float:
    """The count-grid baseline on the same samples."""
    from ..maps.grid_map import OccupancyGrid
    from .metrics import roc_auc

    g = OccupancyGrid(resolution)
    for x, y in train:
        g.add_points(x, y)
    return roc_auc(yt, g.occupancy(Xt))


def noisy_input_aucs(sigma: float = 0.4, seed: int = 0) -> dict[str, float]:
    """The regime where distribution inputs pay (experiments/uncertainty.py): the demo
    world's training samples moved by N(0, σ² I), tiled Nyström trained one scan per
    call on the noisy points, and on the same points as Gaussians N(x, σ² I) (closed
    form); AUC against the simulator's geometry: ``{"points": …, "gaussian": …}``."""
    from ..features import TiledNystroemFeatures
    from ..maps.hilbert_map import HilbertMap
    from .metrics import roc_auc

    train, Xt, yt = simulated_split(seed)
    rng = np.random.default_rng(seed + 100)
    noisy = [(x + rng.normal(0.0, sigma, x.shape), y) for x, y in train]
    out = {}
    for name, cov in (("points", None), ("gaussian", np.eye(2) * sigma**2)):
        m = HilbertMap(TiledNystroemFeatures())
        for x, y in noisy:
            m.partial_fit(x, y, covariances=cov)
        out[name] = roc_auc(yt, m.occupancy(Xt))
    return out


def campus_quick_aucs(removed: float = 0.75) -> dict[str, float] | None:
    """Freiburg campus corrected log, every fourth scan, ``removed`` of every scan's beams
    held out (paper Table 2), seed 0: AUC of the sparse map with a learnt intercept (the
    sparse outdoor setting) and of sample-count grids at 0.3 / 0.5 / 0.7 / 1.0 m (None
    without data)."""
    from ..features import SparseFeatures
    from ..maps.hilbert_map import HilbertMap
    from .metrics import roc_auc

    path = data_root() / "fr-campus" / "freiburg-campus-corrected.log.gz"
    if not path.exists():
        return None
    split = paper_split(load_carmen_posed(path)[::4], seed=0, removed_beams=removed)
    m = HilbertMap(SparseFeatures(), fit_intercept=True)
    for x, y in split.train:
        m.partial_fit(x, y)
    out = {"sparse_intercept": roc_auc(split.test_y, m.occupancy(split.test_X))}
    for res in (0.3, 0.5, 0.7, 1.0):
        out[f"count_grid_{res}m"] = grid_auc(split.train, split.test_X, split.test_y, res)
    return out


def intel_quick_auc() -> float | None:
    """Sparse map on the Intel corrected log, paper protocol, seed 0 (None without data)."""
    from ..features import SparseFeatures
    from ..maps.hilbert_map import HilbertMap
    from .metrics import roc_auc

    path = data_root() / "intel" / "intel.gfs.log"
    if not path.exists():
        return None
    split = paper_split(load_carmen_posed(path), seed=0)
    m = HilbertMap(SparseFeatures())
    for x, y in split.train:
        m.partial_fit(x, y)
    return roc_auc(split.test_y, m.occupancy(split.test_X))
