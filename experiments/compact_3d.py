"""Compact and faithful 3D maps on OctoMap's own scan (``octomap/scan.dat.bz2``, 5 % of
the beams held out, as in table5_3d.py):

1. the size–AUC front of query-only files (``export --compact``): sparse maps over kernel
   radius × L1 share × 8 / 16 bits a weight, each file read back by ``load_map`` and
   scored on the held-out samples, beside OctoMap's trees (``.bt`` bytes, AUC) at
   0.05–0.3 m;
2. exported trees (``export --bt`` / ``--ot``) read back by octomap-python at 0.1 and
   0.2 m, each cell by its centre value or by the largest value inside it: AUC on the held-out
   samples, the share of held-out returns that fall in cells marked free, leaves after
   pruning and bytes, beside OctoMap's own tree at the same resolution.

    python experiments/compact_3d.py [--quick]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from common import figure, result_paths, save_result, table
from table5_3d import scan_split, train_hilbert

from slam_hilbert.evaluation.metrics import roc_auc
from slam_hilbert.io.octomap_tree import have_octomap
from slam_hilbert.maps.compact import write_compact_map
from slam_hilbert.maps.hilbert_map import load_map
from slam_hilbert.viz.octomap_export import (
    OctoMapBaseline,
    export_octree,
    read_octree,
    tree_occupancy,
)

RADII = (0.3, 0.5, 1.0, 1.5, 2.0, 3.0)
L1_RATIOS = (0.15, 0.9)
OCTOMAP_RESOLUTIONS = (0.05, 0.1, 0.2, 0.3)
EXPORT_RESOLUTIONS = (0.1, 0.2)


def free_share(occupancy: np.ndarray) -> float:
    """Share of returns whose cell reads free (p < 0.5; unknown is exactly 0.5)."""
    return float(np.mean(occupancy < 0.5))


def front_rows(split, tmp: Path, quick: bool) -> list[dict]:
    _, _, Xtr, ytr, Xte, yte, _ = split
    rows = []
    radii = RADII[::2] if quick else RADII
    for r in radii:
        for l1 in L1_RATIOS:
            hm, dt = train_hilbert("sparse", Xtr, ytr, 1, {"l1_ratio": l1}, radius=r)
            full_auc = roc_auc(yte, hm.occupancy(Xte))
            for bits in (8, 16):
                info = write_compact_map(hm, tmp / "m.hmap", bits)
                auc = roc_auc(yte, load_map(tmp / "m.hmap").occupancy(Xte))
                rows.append({"map": f"sparse r {r} m, l1 {l1}, {bits} bit", "radius": r,
                             "l1_ratio": l1, "bits": bits, "bytes": info["bytes"],
                             "nonzero_weights": info["nonzero_weights"],
                             "auc": round(auc, 4), "full_map_auc": round(full_auc, 4),
                             "train_s": round(dt, 2)})
                print(rows[-1], flush=True)
    return rows


def octomap_rows(split, tmp: Path) -> tuple[list[dict], dict]:
    points, held, _, _, Xte, yte, train_pts = split
    rows, trees = [], {}
    for res in OCTOMAP_RESOLUTIONS:
        om = OctoMapBaseline(res)
        om.insert(train_pts, np.zeros(3))
        size = om.write_bt(tmp / "o.bt")
        tree = read_octree(tmp / "o.bt")
        rows.append({"map": f"OctoMap {res} m", "resolution": res, "bytes": size,
                     "auc": round(roc_auc(yte, tree_occupancy(tree, Xte)), 4),
                     "returns_in_free": round(free_share(tree_occupancy(tree,
                                                                        points[held])), 4),
                     "leaves": tree.getNumLeafNodes()})
        trees[res] = rows[-1]
        print(rows[-1], flush=True)
    return rows, trees


def export_rows(split, tmp: Path, octomap: dict) -> list[dict]:
    points, held, Xtr, ytr, Xte, yte, _ = split
    hm, _ = train_hilbert("sparse", Xtr, ytr, 1)
    bounds = tuple(float(v) for pair in zip(points.min(0) - 0.5, points.max(0) + 0.5,
                                             strict=True) for v in pair)
    rows = []
    for res in EXPORT_RESOLUTIONS:
        for rule, suffix in (("centre", ".bt"), ("max", ".bt"), ("centre", ".ot"),
                             ("max", ".ot")):
            t = time.perf_counter()
            info = export_octree(hm, tmp / f"h{suffix}", res, bounds, rule=rule)
            dt = time.perf_counter() - t
            tree = read_octree(tmp / f"h{suffix}")
            om = octomap[res]
            row = {"map": f"Hilbert sparse → {suffix} {res} m, {rule}", "resolution": res,
                   "rule": rule, "bytes": info["bytes"], "leaves": info["leaves"],
                   "auc": round(roc_auc(yte, tree_occupancy(tree, Xte)), 4),
                   "returns_in_free": round(free_share(tree_occupancy(tree,
                                                                      points[held])), 4),
                   "export_s": round(dt, 1), "octomap_auc": om["auc"],
                   "octomap_returns_in_free": om["returns_in_free"]}
            row["auc_lead"] = round(row["auc"] - om["auc"], 4)
            row["free_excess"] = round(row["returns_in_free"] - om["returns_in_free"], 4)
            rows.append(row)
            print(row, flush=True)
    return rows


def front_figure(front: list[dict], octo: list[dict], path: Path) -> None:
    with figure(path, 1, 1, figsize=(7, 4.5)) as (_fig, ax):
        for bits, marker in ((8, "o"), (16, "s")):
            for l1, colour in zip(L1_RATIOS, ("tab:blue", "tab:green"), strict=True):
                pts = sorted((r["bytes"], r["auc"], r["radius"]) for r in front
                             if r["bits"] == bits and r["l1_ratio"] == l1)
                if not pts:
                    continue
                xs, ys, _ = zip(*pts, strict=True)
                ax.plot(xs, ys, marker=marker, color=colour, alpha=0.8,
                        label=f"Hilbert .hmap, {bits} bit, L1 share {l1}")
                if bits == 8:
                    for x, y, r in pts:
                        ax.annotate(f"{r:g} m", (x, y), fontsize=7, xytext=(3, -9),
                                    textcoords="offset points")
        ax.plot([r["bytes"] for r in octo], [r["auc"] for r in octo], "^-", color="tab:red",
                label="OctoMap .bt")
        for r in octo:
            ax.annotate(f"{r['resolution']:g} m", (r["bytes"], r["auc"]), fontsize=7,
                        xytext=(3, 3), textcoords="offset points")
        ax.set_xscale("log")
        ax.set_xlabel("file size [bytes]")
        ax.set_ylabel("AUC, held-out beams")
        ax.set_title("OctoMap scan: query-only Hilbert maps vs OctoMap trees", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower left")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="a quarter of the scan, 3 radii")
    args = ap.parse_args(argv)
    if not have_octomap():
        sys.exit("octomap-python is needed: pip install 'slam_hilbert[octomap]'")
    paths = result_paths("compact_3d", args.quick)
    split = scan_split(args.quick)
    with tempfile.TemporaryDirectory() as tmp:
        octo, by_res = octomap_rows(split, Path(tmp))
        exports = export_rows(split, Path(tmp), by_res)
        front = front_rows(split, Path(tmp), args.quick)
    front_figure(front, octo, paths.png)
    best = max(octo, key=lambda r: r["auc"])
    fits = [r for r in front if r["bytes"] <= best["bytes"]]
    top = max(fits, key=lambda r: r["auc"]) if fits else None
    print("\nquery-only files\n" + table(front, ["map", "bytes", "nonzero_weights", "auc",
                                                 "full_map_auc"]))
    print("\nOctoMap\n" + table(octo, ["map", "bytes", "leaves", "auc", "returns_in_free"]))
    print("\nexported trees\n" + table(exports, ["map", "bytes", "leaves", "auc",
                                                  "octomap_auc", "returns_in_free",
                                                  "octomap_returns_in_free", "export_s"]))
    if top:
        print(f"\nbest OctoMap: {best['map']} ({best['bytes']:,} bytes, AUC {best['auc']}); "
              f"best query-only file no larger: {top['map']} ({top['bytes']:,} bytes, AUC "
              f"{top['auc']}, lead {top['auc'] - best['auc']:+.4f})")
    save_result(paths.name, {"quick": args.quick, "front": front, "octomap": octo,
                             "exports": exports, "best_octomap": best,
                             "best_query_only_within_its_size": top})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
