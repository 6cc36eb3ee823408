"""Odometry / laser clock offset of the raw logs, measured against the relations.

For each candidate offset δ, odometry is interpolated at every relation's laser stamps
+ δ and the relations metric is computed for odometry alone, over relations shorter than
3 s (where odometry drift is small and a clock offset shows as rotation error in turns).
The best δ is what ``input.odom_time_offset`` should be set to for that log.

    python experiments/odom_lag.py [--log intel fr079]
"""

from __future__ import annotations

import argparse

import numpy as np
from common import require, save_result, table

from slam_hilbert.geometry import between, interpolate_poses
from slam_hilbert.io.carmen import read_carmen, read_relations

LOGS = {"intel": ("intel/intel.clf.bz2", "intel/intel.relations"),
        "fr079": ("fr079/fr079.clf.bz2", "fr079/fr079.relations")}
OFFSETS = np.round(np.arange(-0.30, 0.101, 0.02), 3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--log", nargs="+", choices=sorted(LOGS), default=sorted(LOGS))
    args = ap.parse_args()
    rows, best = [], {}
    for name in args.log:
        clf, rel_path = (require(p) for p in LOGS[name])
        lg = read_carmen(clf)
        rel = read_relations(rel_path)
        ot, op = lg.odom_times, lg.odom_poses
        r = rel[(rel[:, 1] - rel[:, 0] < 3.0) & (rel[:, 0] > ot[0] + 1) & (rel[:, 1] < ot[-1] - 1)]
        for off in OFFSETS:
            e = between(r[:, 2:5], between(interpolate_poses(r[:, 0] + off, ot, op),
                                           interpolate_poses(r[:, 1] + off, ot, op)))
            rows.append({"log": name, "offset_s": float(off), "relations": len(r),
                         "rot_err_deg": float(np.degrees(np.abs(e[:, 2])).mean()),
                         "trans_err_m": float(np.hypot(e[:, 0], e[:, 1]).mean())})
        mine = [x for x in rows if x["log"] == name]
        best[name] = min(mine, key=lambda x: x["rot_err_deg"])
    print(table(rows, ["log", "offset_s", "relations", "rot_err_deg", "trans_err_m"]))
    for name, b in best.items():
        zero = next(x for x in rows if x["log"] == name and x["offset_s"] == 0.0)
        print(f"{name}: best offset {b['offset_s']:+.2f} s, odometry rotation error "
              f"{b['rot_err_deg']:.2f} deg (at 0 s: {zero['rot_err_deg']:.2f} deg)")
    save_result("odom_lag", {"rows": rows, "best": best})


if __name__ == "__main__":
    main()
