"""Full multi-pass SGD vs one-pass incremental SGD (paper section 5.2, Fig. 7).

Intel corrected log, a random subsample of the training samples (paper protocol split),
Nyström (1,000 centres) and sparse features, features computed once beforehand. Full:
80 shuffled passes over all samples. Incremental: the same samples in log order, cut
into 80 consecutive batches, each seen once. After every iteration the SGD objective
over all samples is recorded (not timed), and at the end the held-out AUC.

    python experiments/sgd_convergence.py [--quick] [--workers N] [--samples 40000]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from common import (
    add_pool_args,
    figure,
    make_features,
    require,
    result_paths,
    run_pool,
    save_result,
    table,
)

from slam_hilbert import HilbertMap
from slam_hilbert.evaluation.metrics import roc_auc
from slam_hilbert.evaluation.protocols import load_carmen_posed, paper_split
from slam_hilbert.maps.sgd import logistic_objective

ITERATIONS = 80
PAPER_S = {("nystroem", "full"): 21.0, ("sparse", "full"): 1.0,
           ("nystroem", "incremental"): 0.3, ("sparse", "incremental"): 0.02}


def objective(m: HilbertMap, phi, y: np.ndarray) -> float:
    """The objective SGD minimises (``HilbertMap.objective``) on precomputed features."""
    w = m.coef_[: phi.shape[1]]
    f = np.asarray(phi @ w).ravel() + m.intercept_
    touch = (np.bincount(phi.indices, minlength=phi.shape[1]) / phi.shape[0]
             if sp.issparse(phi) else None)
    return logistic_objective(f, y, w, m.effective_alpha, m.l1_ratio, touch)


def job(kind: str, n_samples: int, seed: int, quick: bool) -> dict:
    posed = load_carmen_posed(require("intel/intel.gfs.log"))
    split = paper_split(posed[::4] if quick else posed, seed=seed)
    X = np.vstack([x for x, _ in split.train])
    y = np.concatenate([y for _, y in split.train])
    keep = np.sort(np.random.default_rng(seed).choice(len(X), min(n_samples, len(X)),
                                                      replace=False))
    X, y = X[keep], y[keep]
    t = time.perf_counter()
    proto = HilbertMap(make_features(kind, X, **({} if kind == "sparse"
                                                 else {"random_state": seed})))
    phi = proto.featurize(X)
    feature_s = time.perf_counter() - t
    w = np.ones(len(y))
    out = {"kind": kind, "samples": len(y), "features": int(phi.shape[1]),
           "feature_s": feature_s}
    batches = np.array_split(np.arange(len(y)), ITERATIONS)
    for mode in ("full", "incremental"):
        m = HilbertMap(proto.features, random_state=seed)
        curve, sgd_s = [], 0.0
        for it in range(ITERATIONS):
            rows = np.arange(len(y)) if mode == "full" else batches[it]
            t = time.perf_counter()
            m.partial_fit_features(phi[rows], y[rows], w[rows])
            sgd_s += time.perf_counter() - t
            curve.append(objective(m, phi, y))
        auc = roc_auc(split.test_y, m.occupancy(split.test_X))
        out[mode] = {"objective": curve, "sgd_s": sgd_s, "auc": auc,
                     "paper_s": PAPER_S[(kind, mode)]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    add_pool_args(ap)
    ap.add_argument("--samples", type=int, default=40000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    n = min(args.samples, 8000) if args.quick else args.samples
    results = run_pool(job, [(k, n, args.seed, args.quick) for k in ("nystroem", "sparse")],
                       args.workers, args.scheduler)
    rows = [{"features": r["kind"], "mode": mode, "final objective": r[mode]["objective"][-1],
             "sgd_s": r[mode]["sgd_s"], "paper_s": r[mode]["paper_s"], "auc": r[mode]["auc"],
             "feature_s": r["feature_s"]}
            for r in results for mode in ("full", "incremental")]
    print(f"{results[0]['samples']} samples, {ITERATIONS} iterations")
    print(table(rows, ["features", "mode", "final objective", "sgd_s", "paper_s", "auc",
                       "feature_s"]))
    paths = result_paths("sgd_convergence", args.quick)
    save_result(paths.name, {"seed": args.seed, "iterations": ITERATIONS, "results": results,
                       "rows": rows})
    _plot(results, paths.png)


def _plot(results: list[dict], path: Path) -> None:
    with figure(path, 1, 2, figsize=(10, 3.8)) as (fig, axes):
        for r in results:
            for mode, style in (("full", "-"), ("incremental", "--")):
                c = r[mode]["objective"]
                it = np.arange(1, len(c) + 1)
                label = f"{r['kind']}, {mode}"
                axes[0].plot(it, c, style, label=label)
                axes[1].plot(it * r[mode]["sgd_s"] / len(c), c, style, label=label)
        axes[0].set_xlabel("iteration")
        axes[1].set_xlabel("SGD wall time [s]")
        axes[1].set_xscale("log")
        for ax in axes:
            ax.set_ylabel("objective")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        fig.suptitle("Intel-Lab: full vs incremental SGD")


if __name__ == "__main__":
    main()
