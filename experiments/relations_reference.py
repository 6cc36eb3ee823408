"""Where did a replay go wrong? A reference trajectory fitted to the relations.

The relations of a public log (Kümmerle 2009) are relative poses between scan stamps.
This script fits a reference trajectory to them (a GTSAM graph over the run's scan
stamps: relations as tight factors, the run's own scan-to-scan increments as loose ones
to bridge the stamps no relation touches, initialised at the run's trajectory), checks
that it reproduces the relations, and then lists the keyframe steps where the run
disagrees with the reference: the places to look at. It also plots the position error
along the log. Diagnosis only: nothing here feeds back into the replay.

    python experiments/relations_reference.py RUN_DIR RELATIONS [--top 20]

FR079 before the odometry repairs showed steps off by +0.9 to +1.3 m exactly where the
robot backed up; that is how the reversing defect of its odometry was found.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gtsam
import numpy as np
from common import figure

from slam_hilbert.evaluation.metrics import relations_error
from slam_hilbert.geometry.se2 import between
from slam_hilbert.io.carmen import read_relations
from slam_hilbert.io.tum import read_tum


def fit_reference(times: np.ndarray, poses: np.ndarray, relations: np.ndarray,
                  loose=(0.2, 0.2, 0.1), tight=(0.005, 0.005, 0.002)) -> np.ndarray:
    """Poses at ``times`` that satisfy the relations (stamps matched within 1 ms)."""
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()

    def pose2(p):
        return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))

    g.add(gtsam.PriorFactorPose2(0, pose2(poses[0]),
                                 gtsam.noiseModel.Diagonal.Sigmas(np.full(3, 1e-3))))
    loose_n = gtsam.noiseModel.Diagonal.Sigmas(np.array(loose))
    tight_n = gtsam.noiseModel.Diagonal.Sigmas(np.array(tight))
    steps = between(poses[:-1], poses[1:])
    for i, p in enumerate(poses):
        v.insert(i, pose2(p))
        if i:
            g.add(gtsam.BetweenFactorPose2(i - 1, i, pose2(steps[i - 1]), loose_n))
    a = np.clip(np.searchsorted(times, relations[:, 0]), 0, len(times) - 1)
    b = np.clip(np.searchsorted(times, relations[:, 1]), 0, len(times) - 1)
    ok = (np.abs(times[a] - relations[:, 0]) < 1e-3) & (np.abs(times[b] - relations[:, 1]) < 1e-3)
    for i, j, rel in zip(a[ok], b[ok], relations[ok, 2:5], strict=True):
        g.add(gtsam.BetweenFactorPose2(int(i), int(j), pose2(rel), tight_n))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(200)
    res = gtsam.LevenbergMarquardtOptimizer(g, v, params).optimize()
    return np.array([[res.atPose2(i).x(), res.atPose2(i).y(), res.atPose2(i).theta()]
                     for i in range(len(times))])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a replay's output directory")
    ap.add_argument("relations", type=Path)
    ap.add_argument("--top", type=int, default=20, help="keyframe steps to list")
    args = ap.parse_args()
    times, poses = read_tum(args.run / "trajectory.tum")
    ktimes, _ = read_tum(args.run / "keyframes.tum")
    rel = read_relations(args.relations)
    ref = fit_reference(times, poses, rel)
    fit = relations_error(times, ref, rel)
    run = relations_error(times, poses, rel)
    print(f"reference fits the relations to {fit['trans_mean_m']:.4f} m / "
          f"{fit['rot_mean_deg']:.3f} deg (the run: {run['trans_mean_m']:.4f} m / "
          f"{run['rot_mean_deg']:.3f} deg)")
    k = np.clip(np.searchsorted(times, ktimes), 0, len(times) - 1)
    est, truth = between(poses[k[:-1]], poses[k[1:]]), between(ref[k[:-1]], ref[k[1:]])
    err = between(truth, est)
    size = np.hypot(err[:, 0], err[:, 1]) + np.abs(err[:, 2])  # m + rad, for ranking
    print(f"keyframe steps most at odds with the reference (top {args.top}):")
    for i in np.argsort(-size)[: args.top]:
        print(f"  keyframe {i}->{i + 1} (scans {k[i]}->{k[i + 1]}): error "
              f"({err[i, 0]:+.3f} m, {err[i, 1]:+.3f} m, {np.degrees(err[i, 2]):+.2f} deg); "
              f"reference step ({truth[i, 0]:+.2f} m, {truth[i, 1]:+.2f} m, "
              f"{np.degrees(truth[i, 2]):+.1f} deg)")
    drift = np.hypot(*(poses[:, :2] - ref[:, :2]).T)
    out = args.run / "relations_reference.png"
    with figure(out, figsize=(9, 3.5)) as (_, ax):
        ax.plot(np.arange(len(drift)), drift, lw=0.8)
        ax.set_xlabel("scan")
        ax.set_ylabel("position vs reference (m)")
        ax.set_title("run against the relations' reference trajectory")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
