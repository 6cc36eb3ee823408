"""GP occupancy map vs Hilbert maps on a small simulated world (paper section 5.3, Table 3).

The bundled demo log's office world: samples of every sixth scan at its true pose for
training, test points along other scans' beams labelled by the world's geometry. GPOM is
scikit-learn's GaussianProcessClassifier (``gpom`` extra) on a random subsample, since
it is O(n³); the Hilbert maps use all samples, one pass, defaults (``--quick``: one
500-sample GPOM, 2,000 Fourier and 300 Nyström features).

    python experiments/gpom_synthetic.py [--quick] [--workers N]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from common import (
    GaussianProcessMap,
    add_pool_args,
    bar_chart,
    make_features,
    result_paths,
    run_pool,
    save_result,
    table,
)

from slam_hilbert import HilbertMap, OccupancyGrid
from slam_hilbert.evaluation.metrics import roc_auc
from slam_hilbert.evaluation.protocols import simulated_split

PAPER = {"gpom": (1.00, 38.0), "sparse": (1.00, 3.2), "fourier": (0.98, 1.2),
         "nystroem": (0.98, 6.9)}


def job(method: str, gp_points: int, seed: int, quick: bool) -> dict:
    train, Xt, yt = simulated_split(seed)
    X = np.vstack([x for x, _ in train])
    y = np.concatenate([y for _, y in train])
    t = time.perf_counter()
    if method == "gpom":
        occupancy = GaussianProcessMap(gp_points, seed).fit(X, y).occupancy
        label = f"GPOM ({gp_points} samples)"
    elif method == "grid":
        g = OccupancyGrid(0.1)
        for x, yy in train:
            g.add_points(x, yy)
        occupancy, label = g.occupancy, "count grid 0.1 m"
    else:
        kw = {} if method == "sparse" else {"random_state": seed}
        if quick and method != "sparse":
            kw["n_components"] = 2000 if method == "fourier" else 300
        m = HilbertMap(make_features(method, X, **kw))
        for x, yy in train:
            m.partial_fit(x, yy)
        occupancy, label = m.occupancy, f"{method} Hilbert map"
    fit_s = time.perf_counter() - t
    t = time.perf_counter()
    auc = roc_auc(yt, occupancy(Xt))
    paper = PAPER.get(method, (None, None))
    return {"method": label, "auc": auc, "fit_s": fit_s, "query_s": time.perf_counter() - t,
            "train_samples": len(y), "test_points": len(yt), "paper_auc": paper[0],
            "paper_s": paper[1]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    add_pool_args(ap)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    sizes = (500,) if args.quick else (1000, 2000, 3000)
    jobs = ([("gpom", n, args.seed, args.quick) for n in sizes]
            if GaussianProcessMap.available() else [])
    if not jobs:
        print("scikit-learn not installed (pip install -e '.[gpom]'): GPOM skipped")
    jobs += [(m, 0, args.seed, args.quick) for m in ("sparse", "fourier", "nystroem", "grid")]
    rows = run_pool(job, jobs, args.workers, args.scheduler)
    print(f"{rows[0]['train_samples']} training samples, {rows[0]['test_points']} test points")
    print(table(rows, ["method", "auc", "fit_s", "query_s", "paper_auc", "paper_s"]))
    paths = result_paths("gpom_synthetic", args.quick)
    save_result(paths.name, {"seed": args.seed, "rows": rows})
    bar_chart(rows, "method", paths.png,
              "Synthetic world: GPOM vs Hilbert maps", time_key="fit_s")


if __name__ == "__main__":
    main()
