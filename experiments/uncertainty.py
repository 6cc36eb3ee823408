"""Where do distribution features pay? Point inputs vs Gaussian inputs, paired by seed.

Four regimes, each scored against independent truth:

* ``drift``   simulated campus world, one lap on weak dead-reckoned odometry, no loop
  closure: samples at the drifted poses; Gaussian inputs from the odometry marginals
  propagated along the lap (J Σ Jᵀ + range noise); AUC against the true world.
* ``noisy``   the paper's section 5.5: office world at true poses, every sample moved by
  N(0, σ² I), σ = 0.2 m (``noisy_0.4``: 0.4 m; ``noisy_0.4_sparse``: 0.4 m and a scan
  every 2 s instead of 0.5 s, a sparse survey); Gaussian inputs N(x, σ² I); also
  predictive queries with the same σ.
* ``thin``    a hall of 0.1 m posts, table legs and door frames; every scan's pose
  perturbed by a known N(0, Σ_pose); AUC on test points within 0.6 m of a thin structure.
* ``outdoor`` Freiburg campus (real log), 75% of every second scan's beams removed;
  Gaussian inputs from the sensor's range and bearing noise (σ_b r across the beam);
  AUC on the removed beams (skipped without the public logs).

Maps: tiled Nyström (closed-form Gaussian features) and sparse features (Gauss–Hermite
quadrature); in the noisy regimes also the control "points, matched kernel": point
inputs on the RBF width γ/(1 + 2γσ²) that isotropic Gaussian inputs amount to. Inputs
wider than ``--max-sigma`` are presented as points, as adaptation does. Per regime: AUC
mean and spread over seeds, training seconds (features + SGD), the paired difference to
point inputs with its 95% t-interval, and the cost ratio.

    python experiments/uncertainty.py [--seeds 5] [--regimes drift noisy ...] [--update]
                                      [--quick] [--workers N]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from common import add_pool_args, figure, result_paths, run_pool, save_result, table
from scipy import stats

from slam_hilbert import HilbertMap, SparseFeatures, TiledNystroemFeatures
from slam_hilbert.evaluation.metrics import roc_auc
from slam_hilbert.evaluation.protocols import data_root, load_carmen_posed, paper_split
from slam_hilbert.geometry.se2 import between, compose, inverse, transform_points
from slam_hilbert.maps.mapping import wide_inputs
from slam_hilbert.sensors.scan import BeamSamples, LaserScan, SamplingConfig, sample_beams
from slam_hilbert.sensors.uncertainty import sample_covariances, sensor_covariances
from slam_hilbert.sim.world2d import (
    SimConfig,
    World,
    campus_world,
    laser_ranges,
    office_world,
    route_poses,
)
from slam_hilbert.sim.world2d import _box as box
from slam_hilbert.viz.render2d import rasterize

REGIMES = ("drift", "noisy", "noisy_0.4", "noisy_0.4_sparse", "thin", "outdoor")
KINDS = {"nystroem_tiled": lambda: TiledNystroemFeatures(), "sparse": lambda: SparseFeatures()}
MOUNT = np.array([0.1, 0.0, 0.0])


# ---- simulated data ------------------------------------------------------------------------
def thin_world() -> World:
    """A 24 × 14 m hall: a grid of 0.1 m posts, four tables on 0.06 m legs, two door frames."""
    segs = box(0, 0, 24, 14)
    for x in np.arange(4.0, 21.0, 2.5):
        for y in (4.0, 10.0):
            segs += box(x - 0.05, y - 0.05, x + 0.05, y + 0.05)
    for tx, ty in ((6.0, 7.0), (11.0, 7.0), (16.0, 7.0), (20.0, 7.0)):
        for dx in (-0.5, 0.5):
            for dy in (-0.3, 0.3):
                segs += box(tx + dx - 0.03, ty + dy - 0.03, tx + dx + 0.03, ty + dy + 0.03)
    for x in (8.75, 14.25):  # door frames: two 0.1 m jambs 0.9 m apart
        segs += box(x - 0.05, 12.0, x + 0.05, 14.0) + box(x - 0.05, 0.0, x + 0.05, 2.0)
    route = np.array([[2, 2], [22, 2], [22, 12], [2, 12]], float)
    return World("thin", np.asarray(segs, float), route)


def _scan(world: World, pose: np.ndarray, cfg: SimConfig, rng) -> LaserScan:
    ranges = laser_ranges(world, compose(pose, MOUNT), cfg, rng)
    return LaserScan(0.0, ranges, -0.5 * cfg.fov, cfg.fov / (cfg.beams - 1), 0.05, cfg.max_range)


def _true_test_points(world: World, poses: np.ndarray, cfg: SimConfig, rng,
                      near: World | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Points along beams from the true poses, labelled by the world: occupied within 0.1
    m of a wall, free beyond 0.25 m (the band between left out); with ``near``, only points
    within 0.6 m of its walls."""
    sampling = SamplingConfig(free_per_metre=2.0, hit_margin=0.0, no_return_length=2.0)
    pts = []
    for p in poses:
        s = sample_beams(_scan(world, p, cfg, rng), sampling, rng)
        pts.append(transform_points(compose(p, MOUNT), s.points))
    P = np.vstack(pts)
    d = world.distance(P)
    keep = (d <= 0.1) | (d > 0.25)
    if near is not None:
        keep &= near.distance(P) < 0.6
    return P[keep], (d[keep] <= 0.1).astype(float)


def _adjoint_inverse(u: np.ndarray) -> np.ndarray:
    """SE(2) adjoint of u⁻¹ (body-frame perturbations carried through one increment u)."""
    inv = inverse(u)
    ci, si = np.cos(inv[2]), np.sin(inv[2])
    return np.array([[ci, -si, inv[1]], [si, ci, -inv[0]], [0.0, 0.0, 1.0]])


def drift_data(seed: int, quick: bool):
    """One lap of the campus world on weak odometry: per-scan (means, covs, labels) at the
    dead-reckoned poses, the true test points."""
    rng = np.random.default_rng(seed)
    world = campus_world()
    cfg = SimConfig(world="campus", speed=1.0, beams=180, max_range=20.0)
    trans, rot, rot_per_m = 0.03, 0.03, 0.004  # weak odometry, no systematic bias
    lap = 168.0
    times = np.arange(0.0, lap / cfg.speed, 1.0 if quick else 0.5)
    truth = route_poses(world, cfg, times)
    est, cov = truth[0].copy(), np.zeros((3, 3))
    parts = []
    for k in range(len(truth)):
        if k:
            local = between(truth[k - 1], truth[k])
            dist = np.hypot(local[0], local[1])
            sd = np.array([trans * dist, 0.5 * trans * dist,
                           rot * abs(local[2]) + rot_per_m * dist])
            noisy = local + rng.normal(0.0, sd)
            est = compose(est, noisy)
            A = _adjoint_inverse(noisy)
            cov = A @ cov @ A.T + np.diag(sd**2)
        samples = sample_beams(_scan(world, truth[k], cfg, rng), SamplingConfig(), rng)
        means, covs = sample_covariances(est, cov, MOUNT, samples, range_sigma=0.01)
        parts.append((means, covs, samples.labels))
    test = _true_test_points(world, truth[1::4], cfg, rng)
    return parts, test, (0.0, 60.0, 0.0, 40.0)


def noisy_data(seed: int, quick: bool, sigma: float = 0.2, every: float = 0.5):
    rng = np.random.default_rng(seed)
    world = office_world()
    cfg = SimConfig()
    times = np.arange(0.0, 180.0, 2.0 * every if quick else every)
    truth = route_poses(world, cfg, times)
    parts = []
    for p in truth:
        s = sample_beams(_scan(world, p, cfg, rng), SamplingConfig(), rng)
        X = transform_points(compose(p, MOUNT), s.points)
        parts.append((X + rng.normal(0.0, sigma, X.shape),
                      np.broadcast_to(np.eye(2) * sigma**2, (len(X), 2, 2)), s.labels))
    test = _true_test_points(world, truth[1::4], cfg, rng)
    return parts, test, (0.0, 24.0, 0.0, 16.0)


def thin_data(seed: int, quick: bool):
    rng = np.random.default_rng(seed)
    world = thin_world()
    cfg = SimConfig(speed=0.6)
    pose_cov = np.diag([0.1**2, 0.1**2, 0.02**2])  # per-scan pose error, known
    times = np.arange(0.0, 100.0, 1.0 if quick else 0.5)
    truth = route_poses(world, cfg, times)
    parts = []
    for p in truth:
        s = sample_beams(_scan(world, p, cfg, rng), SamplingConfig(), rng)
        est = compose(p, rng.multivariate_normal(np.zeros(3), pose_cov))
        means, covs = sample_covariances(est, pose_cov, MOUNT, s, range_sigma=0.01)
        parts.append((means, covs, s.labels))
    thin = World("thin only", thin_world().segments[4:], world.route)  # all but the hall
    test = _true_test_points(world, truth[1::4], cfg, rng, near=thin)
    return parts, test, (0.0, 24.0, 0.0, 14.0)


def outdoor_data(seed: int, quick: bool, bearing_sigma: float = 0.005):
    path = data_root() / "fr-campus" / "freiburg-campus-corrected.log.gz"
    if not path.exists():
        return None
    posed = load_carmen_posed(path)[:: 8 if quick else 2]
    split = paper_split(posed, seed=seed, removed_beams=0.75)
    parts = []
    for (X, y), p in zip(split.train, split.train_scans, strict=True):
        d = X - p.sensor_pose[:2]  # range and map-frame bearing: covariances in the map frame
        polar = BeamSamples(np.linalg.norm(d, axis=1), np.arctan2(d[:, 1], d[:, 0]), y,
                            np.arange(len(y)))
        parts.append((X, sensor_covariances(polar, 0.02, bearing_sigma), y))
    X = np.vstack([x for x, _ in split.train])
    cx, cy = np.median(X, axis=0)
    return parts, (split.test_X, split.test_y), (cx - 30.0, cx + 30.0, cy - 20.0, cy + 20.0)


DATA = {"drift": drift_data, "noisy": noisy_data,
        "noisy_0.4": lambda seed, quick: noisy_data(seed, quick, sigma=0.4),
        "noisy_0.4_sparse": lambda seed, quick: noisy_data(seed, quick, sigma=0.4, every=2.0),
        "thin": thin_data, "outdoor": outdoor_data}


# ---- maps ------------------------------------------------------------------------------------
def train(features, parts, gaussian: bool, max_sigma: float, intercept: bool):
    """One pass, one scan per call; returns the map and the seconds spent (features + SGD)."""
    m = HilbertMap(features, fit_intercept=intercept)
    t = time.perf_counter()
    for X, C, y in parts:
        if not gaussian:
            m.partial_fit(X, y)
            continue
        wide = wide_inputs(C, max_sigma)
        if (~wide).any():
            m.partial_fit(X[~wide], y[~wide], covariances=C[~wide])
        if wide.any():
            m.partial_fit(X[wide], y[wide])
    return m, time.perf_counter() - t


def job(regime: str, seed: int, quick: bool, max_sigma: float, draw: bool) -> list[dict]:
    data = DATA[regime](seed, quick)
    if data is None:
        return []
    parts, (Pt, yt), bounds = data
    intercept = regime == "outdoor"  # the sparse outdoor setting (campus_removed.py)
    rows = []
    for kind in KINDS:
        for gaussian in (False, True):
            m, t_train = train(KINDS[kind](), parts, gaussian, max_sigma, intercept)
            method = "gaussian" if gaussian else "points"
            row = {"regime": regime, "kind": kind, "method": method, "seed": seed,
                   "auc": roc_auc(yt, m.occupancy(Pt)), "train_s": t_train,
                   "n_train": int(sum(len(y) for _, _, y in parts)), "n_test": len(yt)}
            if draw:
                row["raster"] = rasterize(m.occupancy, bounds, 0.1).prob.astype(np.float32)
                row["bounds"] = bounds
            rows.append(row)
            if regime.startswith("noisy") and gaussian:  # the query blurred as training was
                sigma2 = parts[0][1][0, 0, 0]
                t = time.perf_counter()
                auc = roc_auc(yt, m.occupancy(Pt, covariances=np.eye(2) * sigma2))
                rows.append({**{k: v for k, v in row.items() if k not in ("raster", "bounds")},
                             "method": "gaussian + predictive query", "auc": auc,
                             "query_s": time.perf_counter() - t})
        if regime.startswith("noisy") and kind == "nystroem_tiled":
            # control: points on the kernel that N(x, σ²I) inputs turn γ into, γ/(1 + 2γσ²)
            sigma2 = parts[0][1][0, 0, 0]
            gamma = TiledNystroemFeatures().gamma
            wide = TiledNystroemFeatures(gamma=gamma / (1.0 + 2.0 * gamma * sigma2))
            m, t_train = train(wide, parts, False, max_sigma, intercept)
            rows.append({"regime": regime, "kind": kind, "method": "points, matched kernel",
                         "seed": seed, "auc": roc_auc(yt, m.occupancy(Pt)),
                         "train_s": t_train})
    return rows


def summarise(rows: list[dict]) -> list[dict]:
    """Per (regime, kind, method): AUC mean and sd over seeds; the paired difference to
    point inputs with its 95% t-interval; the cost ratio."""
    out = []
    keys = dict.fromkeys((r["regime"], r["kind"], r["method"]) for r in rows)
    for regime, kind, method in keys:
        mine = {r["seed"]: r for r in rows if (r["regime"], r["kind"], r["method"]) ==
                (regime, kind, method)}
        base = {r["seed"]: r for r in rows if (r["regime"], r["kind"], r["method"]) ==
                (regime, kind, "points")}
        seeds = sorted(set(mine) & set(base))
        a = np.array([mine[s]["auc"] for s in seeds])
        d = a - np.array([base[s]["auc"] for s in seeds])
        half = (stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d))
                if len(d) > 1 else float("nan"))
        cost = np.mean([mine[s]["train_s"] for s in seeds]) / np.mean(
            [base[s]["train_s"] for s in seeds])
        out.append({"regime": regime, "kind": kind, "method": method, "seeds": len(seeds),
                    "auc_mean": float(a.mean()), "auc_sd": float(a.std(ddof=1)) if len(a) > 1
                    else 0.0, "diff_mean": float(d.mean()), "diff_ci_low": float(d.mean() - half),
                    "diff_ci_high": float(d.mean() + half),
                    "train_s": float(np.mean([mine[s]["train_s"] for s in seeds])),
                    "cost_ratio": float(cost)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    add_pool_args(ap)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--regimes", nargs="+", default=list(REGIMES), choices=REGIMES)
    ap.add_argument("--update", action="store_true",
                    help="keep the other regimes' rows of the saved results (rerun a few)")
    ap.add_argument("--max-sigma", type=float, default=0.5,
                    help="m: wider Gaussian inputs are presented as points")
    args = ap.parse_args()
    seeds = range(2 if args.quick and args.seeds > 2 else args.seeds)
    jobs = [(g, s, args.quick, args.max_sigma, s == 0) for g in args.regimes for s in seeds]
    t = time.perf_counter()
    rows = [r for part in run_pool(job, jobs, args.workers, args.scheduler) for r in part]
    wall = time.perf_counter() - t
    if not rows:
        raise SystemExit("no regime could run")
    drawn = [r for r in rows if "raster" in r]
    paths = result_paths("uncertainty", args.quick)
    if args.update and paths.json.exists():
        kept = json.loads(paths.json.read_text())["rows"]
        rows = [r for r in kept if r["regime"] not in args.regimes] + rows
    summary = summarise(rows)
    print(table(summary, ["regime", "kind", "method", "seeds", "auc_mean", "auc_sd",
                          "diff_mean", "diff_ci_low", "diff_ci_high", "train_s",
                          "cost_ratio"]))
    print(f"total {wall:.0f} s with {args.workers} workers")
    save_result(paths.name, {"seeds_this_run": len(seeds), "max_sigma": args.max_sigma,
                             "wall_s": wall, "summary": summary,
                             "rows": [{k: v for k, v in r.items() if k not in ("raster", "bounds")}
                                      for r in rows]})
    drawn_keys = {(r["regime"], r["kind"]) for r in drawn}
    gains = [s for s in summary if s["method"] != "points"
             and (s["regime"], s["kind"]) in drawn_keys]
    if gains and drawn:
        top = max(gains, key=lambda s: s["diff_mean"])
        _plot(drawn, top, paths.png)


def _plot(drawn: list[dict], top: dict, path) -> None:
    """Seed-0 maps of the regime and kind where Gaussian inputs gained most."""
    pick = [r for r in drawn if (r["regime"], r["kind"]) == (top["regime"], top["kind"])]
    with figure(path, 1, len(pick), figsize=(5.5 * len(pick), 4.2), dpi=100) as (_f, axes):
        for ax, r in zip(np.atleast_1d(axes), pick, strict=True):
            ax.imshow(r["raster"], origin="lower", extent=r["bounds"], cmap="RdBu_r", vmin=0,
                      vmax=1, interpolation="nearest")
            ax.set_title(f"{r['regime']}, {r['kind']}, {r['method']}\nAUC {r['auc']:.4f} "
                         f"(seed 0)", fontsize=9)
            ax.set_xticks([])
            ax.set_yticks([])


if __name__ == "__main__":
    main()
