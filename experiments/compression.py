"""Map size vs data (compression): non-zero weights and bytes of ``map.npz`` as training
points accumulate, against count grids of every resolution on the same data.

Intel corrected log, paper protocol split, sparse features (defaults), one pass. After
10, 20, …, 100% of the training scans: samples seen, non-zero weights, the saved map's
bytes (``map.npz``, with the full SGD state so training can resume) and a query-only
size (non-zero weights as int32 index + float32 value), and the held-out AUC. Grids: the
observed cells' counts saved the same way (compressed npz) and query-only (observed cells
as int32 index + float32 probability), at 0.05–0.5 m.

    python experiments/compression.py [--quick]
"""

from __future__ import annotations

import argparse
import io
import tempfile
from pathlib import Path

import numpy as np
from common import figure, grid_counts, require, result_paths, save_result, table, timed_auc

from slam_hilbert import HilbertMap, SparseFeatures
from slam_hilbert.evaluation.protocols import load_carmen_posed, paper_split

FRACTIONS = tuple(np.round(np.arange(0.1, 1.01, 0.1), 2))
RESOLUTIONS = (0.05, 0.1, 0.15, 0.2, 0.3, 0.5)


def _npz_bytes(**arrays) -> int:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getbuffer().nbytes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="every fourth scan")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    posed = load_carmen_posed(require("intel/intel.gfs.log"))
    split = paper_split(posed[::4] if args.quick else posed, seed=args.seed)
    m = HilbertMap(SparseFeatures())
    marks = {max(1, round(f * len(split.train))): f for f in FRACTIONS}
    rows, seen = [], 0
    with tempfile.TemporaryDirectory() as tmp:
        for i, (X, y) in enumerate(split.train, 1):
            m.partial_fit(X, y)
            seen += len(y)
            if i in marks:
                path = Path(tmp) / "map.npz"
                m.save(path)
                nnz = int(np.count_nonzero(m.coef_))
                auc, _ = timed_auc(m.occupancy, split)
                rows.append({"map": "sparse Hilbert map", "data": marks[i], "samples": seen,
                             "nonzero": nnz, "npz_bytes": path.stat().st_size,
                             "query_bytes": 8 * nnz, "auc": auc})
    for res in RESOLUTIONS:
        g, _ = grid_counts(split, res, raycast=False)
        seen_cells = (g.hits_ + g.misses_) > 0
        auc, _ = timed_auc(g.occupancy, split)
        rows.append({"map": f"count grid {res} m", "data": 1.0, "samples": split.n_train,
                     "nonzero": int(seen_cells.sum()),
                     "npz_bytes": _npz_bytes(hits=g.hits_, misses=g.misses_,
                                             blocks=g.lattice_.block_coords),
                     "query_bytes": 8 * int(seen_cells.sum()), "auc": auc})
    final = rows[len(marks) - 1]
    grids = [r for r in rows if r["map"].startswith("count grid")]
    best = max(grids, key=lambda r: r["auc"])
    as_good = [r for r in grids if r["auc"] >= final["auc"]]
    summary = {"hilbert_auc": final["auc"], "hilbert_npz_bytes": final["npz_bytes"],
               "hilbert_query_bytes": final["query_bytes"], "best_grid": best["map"],
               "best_grid_auc": best["auc"], "best_grid_npz_bytes": best["npz_bytes"],
               "best_grid_query_bytes": best["query_bytes"],
               "grid_of_equal_auc": as_good[0]["map"] if as_good else None,
               "bytes_per_sample_hilbert": final["npz_bytes"] / final["samples"]}
    print(table(rows, ["map", "data", "samples", "nonzero", "npz_bytes", "query_bytes", "auc"]))
    print(summary)
    paths = result_paths("compression", args.quick)
    save_result(paths.name, {"seed": args.seed, "rows": rows, "summary": summary})
    _plot(rows, paths.png)


def _plot(rows: list[dict], path: Path) -> None:
    hm = [r for r in rows if r["map"].startswith("sparse")]
    gr = [r for r in rows if r["map"].startswith("count grid")]
    with figure(path, 1, 2, figsize=(10, 3.8)) as (fig, axes):
        axes[0].plot([r["samples"] for r in hm], [r["npz_bytes"] / 1e6 for r in hm], "-o",
                     label="Hilbert map, map.npz")
        axes[0].plot([r["samples"] for r in hm], [r["query_bytes"] / 1e6 for r in hm], "-s",
                     label="Hilbert map, non-zero weights")
        axes[0].set_xlabel("training samples")
        axes[0].set_ylabel("MB")
        axes[0].legend(fontsize=8)
        axes[1].plot([r["query_bytes"] / 1e6 for r in gr], [r["auc"] for r in gr], "--s",
                     label="count grids 0.05–0.5 m")
        for r in gr:
            axes[1].annotate(r["map"].split()[-2], (r["query_bytes"] / 1e6, r["auc"]), fontsize=7)
        axes[1].plot([hm[-1]["query_bytes"] / 1e6], [hm[-1]["auc"]], "o", color="C3",
                     label="sparse Hilbert map")
        axes[1].set_xscale("log")
        axes[1].set_xlabel("query-only size [MB]")
        axes[1].set_ylabel("held-out AUC")
        axes[1].legend(fontsize=8)
        for ax in axes:
            ax.grid(alpha=0.3)
        fig.suptitle("Intel-Lab: map size")


if __name__ == "__main__":
    main()
