"""Map adaptation after loop closure on Intel (paper section 5.6, Table 4).

The project's own SLAM provides both trajectories: "before loop closure" is the front end
alone (scan matching, no closures), "after" the full pose graph. 5% of the keyframes are
withheld as test data at their corrected poses. Maps: the one built before the closure,
that map plus 1/2/3/5 passes over the corrected data (point or Gaussian inputs from the
marginals), and a map from the corrected data only (5 passes).

    python experiments/table4_adaptation.py [--quick] [--kind nystroem_tiled] [--rewarm-clock T]
                                            [--rewarm-scale S]

``--kind`` maps with another feature kind (the SLAM runs are the same): with tiled
Nyström the Gaussian column uses the closed-form mean map instead of quadrature.
"""

from __future__ import annotations

import argparse
import copy
import tempfile
import time
from pathlib import Path

import numpy as np
from common import figure, require, result_paths, save_result, table

from slam_hilbert.config import RunConfig
from slam_hilbert.evaluation.metrics import roc_auc
from slam_hilbert.features import CONFIGURABLE_KINDS
from slam_hilbert.geometry.se2 import between, compose, transform_points
from slam_hilbert.io import read_log
from slam_hilbert.io.convert import carmen_to_mcap
from slam_hilbert.maps.mapping import make_map, rewarm_clocks, sample_shifts
from slam_hilbert.sensors.uncertainty import sample_covariances
from slam_hilbert.slam.system import SlamSystem

PAPER = {"before": 0.54, "1 pass": 0.86, "2 passes": 0.89, "3 passes": 0.90,
         "5 passes": 0.91, "only after, 5 passes": 0.93}


def run_backend(log: Path, loops: bool, max_scans: int | None) -> SlamSystem:
    cfg = RunConfig()
    cfg.adaptation.mode = "none"
    cfg.adaptation.final_map = "online"
    if not loops:
        cfg.loop_closure.enabled = False
    b = SlamSystem(cfg, make_map(cfg))
    for i, rec in enumerate(read_log(log)):
        if max_scans and i >= max_scans:
            break
        b.step(rec)
    return b


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="first 5,000 scans only")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kind", default="sparse", choices=CONFIGURABLE_KINDS,
                    help="feature kind of the maps (default: the library's, sparse)")
    ap.add_argument("--rewarm-clock", type=float, default=None,
                    help="[adaptation] rewarm_clock of the passes (default: the library's)")
    ap.add_argument("--rewarm-scale", type=float, default=None,
                    help="[adaptation] rewarm_scale (m; default: the library's)")
    args = ap.parse_args()
    clf = require("intel/intel.clf.bz2")
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "intel.mcap"
        carmen_to_mcap(clf, log)
        n = 5000 if args.quick else None
        before = run_backend(log, False, n)
        after = run_backend(log, True, n)
    kb, ka = before.keyframe_poses(), after.keyframe_poses()
    assert len(kb) == len(ka), "keyframe selection follows odometry, so both runs agree"
    covs = after.keyframe_covariances()
    kfs = after.keyframes
    rng = np.random.default_rng(args.seed)
    test = np.zeros(len(kfs), bool)
    test[rng.choice(len(kfs), max(1, len(kfs) // 20), replace=False)] = True
    train = [k for k in range(len(kfs)) if not test[k] and len(kfs[k].samples)]

    def pts(k, poses):
        return transform_points(compose(poses[k], kfs[k].mount), kfs[k].samples.points)

    Xt = np.vstack([pts(k, ka) for k in np.flatnonzero(test)])
    yt = np.concatenate([kfs[k].samples.labels for k in np.flatnonzero(test)])
    cfg = RunConfig()
    cfg.features.kind = args.kind
    if args.rewarm_clock is not None:
        cfg.adaptation.rewarm_clock = args.rewarm_clock
    if args.rewarm_scale is not None:
        cfg.adaptation.rewarm_scale = args.rewarm_scale
    stale = make_map(cfg)
    for k in train:
        stale.partial_fit(pts(k, kb), kfs[k].samples.labels)
    X = np.vstack([pts(k, ka) for k in train])
    y = np.concatenate([kfs[k].samples.labels for k in train])
    C = np.concatenate([sample_covariances(ka[k], covs[k], kfs[k].mount, kfs[k].samples,
                                           cfg.adaptation.range_sigma)[1] for k in train])
    # each keyframe's samples restart their weights' clocks by how far it moved
    reach = np.array([kfs[k].samples.range.mean() for k in train])
    shifts = sample_shifts(between(kb[train], ka[train]), reach)
    clocks = np.repeat(rewarm_clocks(cfg.adaptation.rewarm_clock, shifts,
                                     cfg.adaptation.rewarm_scale),
                       [len(kfs[k].samples) for k in train])
    rows = [{"map": "before", "auc": roc_auc(yt, stale.occupancy(Xt)), "paper": 0.54}]
    for inputs in ("point", "gaussian"):
        probe = copy.deepcopy(stale)
        t = time.perf_counter()
        phi = probe.featurize(X, C if inputs == "gaussian" else None)
        t_feat = time.perf_counter() - t
        done = 0
        for passes, label in ((1, "1 pass"), (2, "2 passes"), (3, "3 passes"),
                              (5, "5 passes")):
            t = time.perf_counter()
            if done == 0:
                probe.rewarm(phi, clocks)
            probe.partial_fit_features(phi, y, np.ones(len(y)), passes=passes - done)
            done = passes
            rows.append({"map": f"before + corrected, {label} ({inputs})",
                         "auc": roc_auc(yt, probe.occupancy(Xt)), "paper": PAPER[label],
                         "seconds": time.perf_counter() - t + (t_feat if passes == 1 else 0)})
    fresh = make_map(cfg).fit(X, y, epochs=5)
    rows.append({"map": "only after, 5 passes", "auc": roc_auc(yt, fresh.occupancy(Xt)),
                 "paper": 0.93})
    print(f"{len(kfs)} keyframes, {len(after.closures)} loop closures; test: "
          f"{test.sum()} keyframes, {len(yt)} samples")
    print(table(rows, ["map", "auc", "paper", "seconds"]))
    name = ("table4_adaptation" + ("" if args.kind == "sparse" else f"_{args.kind}")
            + ("" if args.rewarm_clock is None else f"_rewarm{args.rewarm_clock:g}")
            + ("" if args.rewarm_scale is None else f"_scale{args.rewarm_scale:g}"))
    save_result(result_paths(name, args.quick).name,
                {"seed": args.seed, "kind": args.kind, "rows": rows, "keyframes": len(kfs),
                 "closures": len(after.closures)})
    _plot(rows, result_paths(name, args.quick).png)


def _plot(rows: list[dict], path: Path) -> None:
    with figure(path, figsize=(6, 4)) as (_fig, ax):
        for inputs, style in (("point", "o-"), ("gaussian", "s--")):
            r = [x for x in rows if x["map"].endswith(f"({inputs})")]
            ax.plot([1, 2, 3, 5], [x["auc"] for x in r], style, label=f"adapted, {inputs} inputs")
        ax.plot([1, 2, 3, 5], [0.86, 0.89, 0.90, 0.91], "k:", label="paper, adapted")
        ax.axhline(rows[0]["auc"], color="r", lw=0.8, label="before closure")
        ax.axhline(rows[-1]["auc"], color="g", lw=0.8, label="only corrected data, 5 passes")
        ax.set_xlabel("SGD passes over the corrected data")
        ax.set_ylabel("held-out AUC")
        ax.legend(fontsize=8)


if __name__ == "__main__":
    main()
