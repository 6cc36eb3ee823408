"""Odometry / laser clock offset of the raw logs: the relations' answer against the
estimate the replay makes from the scans alone (``input.odom_time_offset = "auto"``).

For each candidate offset δ, odometry is interpolated at every relation's laser stamps
+ δ and the relations metric is computed for odometry alone, over relations shorter than
3 s (where odometry drift is small and a clock offset shows as rotation error in turns).
The best δ is the offset the ground truth supports; ``estimate_odom_time_offset`` finds
its own from matched scan pairs in turns, without the relations.

    python experiments/odom_lag.py [--log intel fr079]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from common import require, save_result, table

from slam_hilbert.evaluation.metrics import odometry_offset_errors
from slam_hilbert.io import index_log, read_log
from slam_hilbert.io.carmen import read_relations
from slam_hilbert.io.convert import carmen_to_mcap
from slam_hilbert.slam.odom_lag import estimate_odom_time_offset

LOGS = {"intel": ("intel/intel.clf.bz2", "intel/intel.relations"),
        "fr079": ("fr079/fr079.clf.bz2", "fr079/fr079.relations")}
OFFSETS = np.round(np.arange(-0.30, 0.101, 0.01), 3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--log", nargs="+", choices=sorted(LOGS), default=sorted(LOGS))
    args = ap.parse_args()
    rows, summary = [], []
    for name in args.log:
        clf, rel_path = (require(p) for p in LOGS[name])
        with tempfile.TemporaryDirectory() as tmp:
            mcap = Path(tmp) / "log.mcap"
            carmen_to_mcap(clf, mcap)
            idx = index_log(mcap)
            err = odometry_offset_errors(read_relations(rel_path), idx.odom_times,
                                         idx.odom_poses, OFFSETS)
            t = time.perf_counter()
            est = estimate_odom_time_offset(read_log(mcap, index=idx), idx.odom_times,
                                            idx.odom_poses)
            t_est = time.perf_counter() - t
        rows += [{"log": name, "offset_s": float(o), "odometry_rot_err_deg": float(e)}
                 for o, e in zip(OFFSETS, err, strict=True)]
        best = int(np.argmin(err))
        at_est = float(np.interp(est.offset, OFFSETS, err))
        summary.append({"log": name, "relations_best_s": float(OFFSETS[best]),
                        "rot_err_at_best_deg": float(err[best]),
                        "rot_err_at_zero_deg": float(err[np.argmin(np.abs(OFFSETS))]),
                        "scan_estimate_s": est.offset, "rot_err_at_estimate_deg": at_est,
                        "scan_pairs": est.pairs, "reliable": est.reliable,
                        "estimate_s": round(t_est, 2)})
    print(table(rows, ["log", "offset_s", "odometry_rot_err_deg"]))
    print(table(summary, list(summary[0])))
    save_result("odom_lag", {"rows": rows, "summary": summary})


if __name__ == "__main__":
    main()
