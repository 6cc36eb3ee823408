"""Parameter sensitivity (paper section 5.4, Fig. 8): AUC vs regularisation strength α,
kernel width and L1 ratio, one at a time, the others at their defaults.

Intel corrected log (every third scan; ``--quick``: every twelfth and 200 Nyström
centres instead of 1,000), paper protocol split, one pass with one scan per call.
Kernel width: γ of the Nyström RBF kernel exp(−γ‖x−x'‖²), and the radius of the sparse
kernel (its support; γ ≈ 1/radius²). The L1 ratio is the share of α on the ‖w‖₁
penalty, the rest on ½‖w‖², as the paper's α and L1 ratio.

    python experiments/sensitivity.py [--quick] [--workers N]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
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

ALPHAS = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1)
L1_RATIOS = (0.0, 0.15, 0.3, 0.5, 0.7, 0.9, 1.0)
WIDTHS = {"nystroem": ("gamma", (0.5, 1.0, 2.0, 4.0, 8.0, 16.0), 2.0),
          "sparse": ("radius", (0.25, 0.35, 0.5, 0.7, 1.0, 1.4), 0.5)}


def job(kind: str, width: float, sweep: str, quick: bool, seed: int) -> list:
    """Features of one kernel width, computed once per scan; then one map per setting of
    the ``sweep`` (``width``: the defaults only; ``alpha``; ``l1_ratio``)."""
    posed = load_carmen_posed(require("intel/intel.gfs.log"))
    split = paper_split(posed[:: 12 if quick else 3], seed=seed)
    name, _, _ = WIDTHS[kind]
    X = np.vstack([x for x, _ in split.train])
    t = time.perf_counter()
    kw = {name: width} if kind == "sparse" else {name: width, "random_state": seed,
                                                  "n_components": 200 if quick else 1000}
    proto = HilbertMap(make_features(kind, X, **kw))
    phis = [proto.featurize(x) for x, _ in split.train]
    feature_s = time.perf_counter() - t
    defaults = HilbertMap(proto.features)
    alpha0 = defaults.effective_alpha
    settings = {"width": [("width", width, alpha0, defaults.l1_ratio)],
                "alpha": [("alpha", a, a, defaults.l1_ratio) for a in ALPHAS],
                "l1_ratio": [("l1_ratio", r, alpha0, r) for r in L1_RATIOS]}[sweep]
    rows = []
    for param, value, alpha, l1 in settings:
        m = HilbertMap(proto.features, alpha=alpha, l1_ratio=l1, random_state=seed)
        t = time.perf_counter()
        for phi, (_, y) in zip(phis, split.train, strict=True):
            m.partial_fit_features(phi, y, np.ones(len(y)))
        rows.append({"features": kind, "param": param if param != "width" else name,
                     "value": value, "auc": roc_auc(split.test_y, m.occupancy(split.test_X)),
                     "sgd_s": time.perf_counter() - t, "feature_s": feature_s,
                     "nonzero_weights": int(np.count_nonzero(m.coef_))})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    add_pool_args(ap)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    jobs = [(kind, default, sweep, args.quick, args.seed)
            for kind, (_, _, default) in WIDTHS.items() for sweep in ("alpha", "l1_ratio")]
    jobs += [(kind, w, "width", args.quick, args.seed)
             for kind, (_, widths, _) in WIDTHS.items() for w in widths]
    t = time.perf_counter()
    rows = [r for part in run_pool(job, jobs, args.workers, args.scheduler) for r in part]
    wall = time.perf_counter() - t
    rows.sort(key=lambda r: (r["features"], r["param"], r["value"]))
    print(table(rows, ["features", "param", "value", "auc", "nonzero_weights", "sgd_s"]))
    print(f"total {wall:.0f} s with {args.workers} workers")
    paths = result_paths("sensitivity", args.quick)
    save_result(paths.name, {"seed": args.seed, "wall_s": wall, "rows": rows})
    _plot(rows, paths.png)


def _plot(rows: list[dict], path: Path) -> None:
    params = [("alpha", "regularisation strength α", True),
              ("width", "kernel width (Nyström γ [1/m²], sparse radius [m])", True),
              ("l1_ratio", "L1 ratio", False)]
    with figure(path, 3, 1, figsize=(6, 9)) as (fig, axes):
        for ax, (param, label, log) in zip(axes, params, strict=True):
            for kind in WIDTHS:
                key = WIDTHS[kind][0] if param == "width" else param
                pts = sorted((r["value"], r["auc"]) for r in rows
                             if r["features"] == kind and r["param"] == key)
                ax.plot([p[0] for p in pts], [p[1] for p in pts], "-o", ms=4, label=kind)
            ax.set_xlabel(label)
            ax.set_ylabel("AUC")
            if log:
                ax.set_xscale("log")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        fig.suptitle("Intel-Lab: sensitivity to parameters")


if __name__ == "__main__":
    main()
