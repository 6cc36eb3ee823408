"""Noisy inputs (paper section 5.5): point vs distribution features under position noise.

Training samples from the simulated office world at true poses, each point moved by
isotropic Gaussian noise (σ = 0.2 m). Maps: noise-free points (the reference), noisy
points, noisy points as Gaussians N(x, σ²I) with the closed-form expected features and
with Monte Carlo estimates (n draws), and the count grid. AUC against the world's true
occupancy on noise-free test beams; for several Nyström kernel widths γ, since the
benefit of distribution inputs depends on how the kernel's width compares with the noise.

    python experiments/noisy_inputs.py [--quick] [--gammas 2 8 32] [--workers N]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from common import add_pool_args, figure, result_paths, run_pool, save_result, table

from slam_hilbert import HilbertMap, NystroemFeatures, OccupancyGrid
from slam_hilbert.demo import demo_log
from slam_hilbert.evaluation.metrics import roc_auc
from slam_hilbert.evaluation.protocols import ground_truth_samples, world_test_points
from slam_hilbert.io import index_log, read_log, read_world
from slam_hilbert.sensors.scan import SamplingConfig
from slam_hilbert.sim.world2d import World

DEMO = demo_log()


def job(gamma: float, sigma: float, seed: int, quick: bool) -> list[dict]:
    """Every map of the comparison for one Nyström kernel width γ (1/m²)."""
    rng = np.random.default_rng(seed)
    idx = index_log(DEMO)
    world = World.from_json(read_world(idx))
    recs = list(read_log(DEMO, index=idx))
    step = 12 if quick else 6
    train = recs[::step]
    test = recs[step // 2 :: step * 2]
    gt = (idx.ground_truth_times, idx.ground_truth_poses)
    parts = ground_truth_samples(train, *gt, SamplingConfig(), rng)
    X, y = np.vstack([x for x, _ in parts]), np.concatenate([y for _, y in parts])
    Pt, yt = world_test_points(world, test, *gt, rng)
    Xn = X + rng.normal(0, sigma, X.shape)
    cov = np.broadcast_to(np.eye(2) * sigma**2, (len(X), 2, 2))
    feats = NystroemFeatures(n_components=1000, gamma=gamma, random_state=seed).fit(X)

    def hilbert(points, covs=None, method="exact", n_samples=50):
        m = HilbertMap(feats)
        t = time.perf_counter()
        phi = (feats.transform(points) if covs is None else
               feats.transform_gaussian(points, covs, method=method, n_samples=n_samples,
                                        random_state=seed))
        t_feat = time.perf_counter() - t
        m.partial_fit_features(phi, y, np.ones(len(y)), passes=1)
        return roc_auc(yt, m.occupancy(Pt)), t_feat

    rows = []
    a_ref, t = hilbert(X)
    rows.append({"map": "noise-free points (reference)", "auc": a_ref, "feature_s": t})
    a_pt, t = hilbert(Xn)
    rows.append({"map": f"noisy points (σ = {sigma} m)", "auc": a_pt, "feature_s": t})
    a_cf, t_cf = hilbert(Xn, cov)
    rows.append({"map": "noisy, Gaussian inputs, closed form", "auc": a_cf, "feature_s": t_cf})
    for n in (5, 20, 50):  # Monte Carlo, the paper's estimator
        a, t = hilbert(Xn, cov, "monte_carlo", n)
        rows.append({"map": f"noisy, Gaussian inputs, Monte Carlo n = {n}", "auc": a,
                     "feature_s": t, "n": n})
    for res in (0.1, 0.2):
        g = OccupancyGrid(res).add_points(Xn, y)
        rows.append({"map": f"count grid {res} m, noisy points",
                     "auc": roc_auc(yt, g.occupancy(Pt))})
    for r in rows:
        r.update(gamma=gamma, of_noise_free=r["auc"] / a_ref, train_samples=len(y),
                 test_points=len(yt))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    add_pool_args(ap)
    ap.add_argument("--sigma", type=float, default=0.2)
    ap.add_argument("--gammas", type=float, nargs="+", default=[2.0, 8.0, 32.0],
                    help="Nyström kernel widths γ [1/m²] (default 2: the library default)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    parts = run_pool(job, [(g, args.sigma, args.seed, args.quick) for g in args.gammas],
                     args.workers, args.scheduler)
    rows = [r for part in parts for r in part]
    print(f"{rows[0]['train_samples']} training samples, {rows[0]['test_points']} test points")
    print(table(rows, ["gamma", "map", "auc", "of_noise_free", "feature_s"]))
    for part in parts:
        cf = next(r for r in part if "closed form" in r["map"])
        pt = next(r for r in part if r["map"].startswith("noisy points"))
        mc = [r for r in part if "Monte Carlo" in r["map"] and r["auc"] >= cf["auc"] - 0.002]
        line = (f"γ = {cf['gamma']:g}: closed form − noisy points = "
                f"{cf['auc'] - pt['auc']:+.4f} AUC; ")
        line += (f"cheapest Monte Carlo within 0.002 AUC: n = {mc[0]['n']}, "
                 f"{mc[0]['feature_s'] / cf['feature_s']:.1f}x the closed form's time"
                 if mc else "no Monte Carlo size up to n = 50 comes within 0.002 AUC")
        print(line)
    paths = result_paths("noisy_inputs", args.quick)
    save_result(paths.name, {"sigma": args.sigma, "seed": args.seed, "gammas": args.gammas,
                       "rows": rows})
    _plot(rows, paths.png)


def _plot(rows: list[dict], path: Path) -> None:
    """AUC against the true world per kernel width, one line per kind of input."""
    gammas = sorted({r["gamma"] for r in rows})
    kinds = [("noise-free points", "noise-free points"), ("noisy points", "noisy points"),
             ("closed form", "Gaussian inputs, closed form"),
             ("n = 5", "Gaussian inputs, Monte Carlo n = 5"),
             ("n = 50", "Gaussian inputs, Monte Carlo n = 50")]
    with figure(path, 1, 2, figsize=(10, 3.8)) as (_fig, (ax, bx)):
        for key, label in kinds:
            pts = [next(r for r in rows if r["gamma"] == g and key in r["map"]) for g in gammas]
            ax.plot(gammas, [p["auc"] for p in pts], "-o", ms=4, label=label)
            bx.plot(gammas, [p["feature_s"] for p in pts], "-o", ms=4, label=label)
        for a, ylabel in ((ax, "AUC against the true world"), (bx, "feature time [s]")):
            a.set_xscale("log")
            a.set_xticks(gammas, [f"{g:g}" for g in gammas])
            a.minorticks_off()
            a.set_xlabel("Nyström γ [1/m²]")
            a.set_ylabel(ylabel)
            a.grid(alpha=0.3)
        ax.legend(fontsize=7)


if __name__ == "__main__":
    main()
