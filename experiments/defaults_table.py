"""The evidence behind two defaults, on every AUC protocol at hand (one pass, one scan per
``partial_fit``, AUC on held-out samples):

* ``fit_intercept`` of the sparse map (off by default), now that unexplored space reads
  0.5 with it on (the known-space mask);
* the whitening of tiled Nyström features (``"symmetric"`` by default, ``"eigen"`` the
  earlier basis), points and Gaussian inputs.

Protocols: Intel corrected log, 10 % of the scans held out (paper split), 0–90 % of every
scan's beams removed, seeds 0–2 at 0 % and 90 %; Freiburg campus, 75 % removed; the
simulated world, clean and with 0.4 m position noise (seeds 0–2). Beside each Intel row
the best count grid (0.1 / 0.2 m, samples or rays), beside campus its best grid.

    python experiments/defaults_table.py [--quick]
"""

from __future__ import annotations

import argparse

import numpy as np
from common import grid_counts, require, save_result, table

from slam_hilbert import HilbertMap, SparseFeatures, TiledNystroemFeatures
from slam_hilbert.evaluation.metrics import roc_auc
from slam_hilbert.evaluation.protocols import load_carmen_posed, paper_split, simulated_split


def one_pass_auc(make, train, Xt, yt, covariances=None) -> float:
    m = make()
    for X, y in train:
        m.partial_fit(X, y, covariances=covariances)
    return roc_auc(yt, m.occupancy(Xt))


def best_grid(split) -> float:
    aucs = []
    for res in (0.1, 0.2):
        for raycast in (False, True):
            g, _ = grid_counts(split, res, raycast)
            aucs.append(roc_auc(split.test_y, g.occupancy(split.test_X)))
    return max(aucs)


def protocols(quick: bool):
    """(name, training scans, test points, test labels, best count grid or None)."""
    for seed in (0,) if quick else (0, 1, 2):
        train, Xt, yt = simulated_split(seed)
        yield f"simulated world, seed {seed}", train, Xt, yt, None, None
        rng = np.random.default_rng(seed + 100)
        noisy = [(x + rng.normal(0.0, 0.4, x.shape), y) for x, y in train]
        yield f"simulated, 0.4 m noise, seed {seed}", noisy, Xt, yt, None, 0.4
    posed = load_carmen_posed(require("intel/intel.gfs.log"))
    levels = (0.0, 0.9) if quick else (0.0, 0.1, 0.3, 0.5, 0.7, 0.9)
    for removed in levels:
        for seed in (0, 1, 2) if removed in (0.0, 0.9) and not quick else (0,):
            s = paper_split(posed, seed=seed, removed_beams=removed)
            yield (f"Intel, {removed:.0%} removed, seed {seed}", s.train, s.test_X, s.test_y,
                   best_grid(s), None)
    if not quick:
        campus = load_carmen_posed(require("fr-campus/freiburg-campus-corrected.log.gz"))
        s = paper_split(campus, seed=0, removed_beams=0.75)
        yield "Freiburg campus, 75% removed, seed 0", s.train, s.test_X, s.test_y, \
            best_grid(s), None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="one seed, 0 and 90 %, no campus")
    args = ap.parse_args()
    rows = []
    for name, train, Xt, yt, grid, noise in protocols(args.quick):
        row = {"protocol": name, "best_grid": grid}
        row["sparse"] = one_pass_auc(lambda: HilbertMap(SparseFeatures()), train, Xt, yt)
        row["sparse_intercept"] = one_pass_auc(
            lambda: HilbertMap(SparseFeatures(), fit_intercept=True), train, Xt, yt)
        for whitening in ("eigen", "symmetric"):
            row[f"tiled_{whitening}"] = one_pass_auc(
                lambda w=whitening: HilbertMap(TiledNystroemFeatures(whitening=w)),
                train, Xt, yt)
            if noise:
                row[f"tiled_{whitening}_gaussian"] = one_pass_auc(
                    lambda w=whitening: HilbertMap(TiledNystroemFeatures(whitening=w)),
                    train, Xt, yt, covariances=np.eye(2) * noise**2)
        rows.append(row)
        print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()},
              flush=True)
    cols = ["protocol", "sparse", "sparse_intercept", "tiled_eigen", "tiled_symmetric",
            "tiled_eigen_gaussian", "tiled_symmetric_gaussian", "best_grid"]
    print(table(rows, cols))
    save_result("defaults_table_quick" if args.quick else "defaults_table", {"rows": rows})


if __name__ == "__main__":
    main()
