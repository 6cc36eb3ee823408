"""The Intel log as MCAP, ROS 1 bag and ROS 2 sqlite3 bag: the same replay from each.

    python experiments/bag_formats.py

Converts the raw CARMEN log to MCAP, writes the same messages as a ROS 1 ``.bag`` and a
ROS 2 bag folder with rosbags' writers, replays each with the default configuration and
prints the relations error, the replay time and the read time of each format (the three
relations figures should agree to well under a millimetre).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from bench_io import throughput
from common import require, save_result, table

from slam_hilbert.config import RunConfig
from slam_hilbert.evaluation.metrics import relations_error
from slam_hilbert.io.carmen import read_relations
from slam_hilbert.io.convert import carmen_to_mcap, mcap_to_bag
from slam_hilbert.io.tum import read_tum
from slam_hilbert.pipeline.run import run_replay


def main() -> None:
    clf, rel = require("intel/intel.clf.bz2"), require("intel/intel.relations")
    relations = read_relations(rel)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        logs = {"mcap": tmp / "intel.mcap", "ros1 bag": tmp / "intel.bag",
                "ros2 bag (db3)": tmp / "intel_db3"}
        carmen_to_mcap(clf, logs["mcap"])
        mcap_to_bag(logs["mcap"], logs["ros1 bag"], "ros1")
        mcap_to_bag(logs["mcap"], logs["ros2 bag (db3)"], "ros2")
        for fmt, log in logs.items():
            read = throughput(log)
            t = time.perf_counter()
            m = run_replay(log, tmp / f"run_{log.name}", RunConfig())
            wall = time.perf_counter() - t
            r = relations_error(*read_tum(tmp / f"run_{log.name}" / "trajectory.tum"),
                                relations)
            rows.append({"format": fmt, "scans": m["scans"], "trans_mean_m": r["trans_mean_m"],
                         "rot_mean_deg": r["rot_mean_deg"], "replay_s": wall,
                         "read_scans_per_s": read["scans_per_s_with_index"]})
            print(f"{fmt}: {r['trans_mean_m']:.5f} m, {r['rot_mean_deg']:.4f} deg, replay "
                  f"{wall:.1f} s, read {read['scans_per_s_with_index']:,.0f} scans/s", flush=True)
    print(table(rows, ["format", "scans", "trans_mean_m", "rot_mean_deg", "replay_s",
                       "read_scans_per_s"]))
    spread = max(r["trans_mean_m"] for r in rows) - min(r["trans_mean_m"] for r in rows)
    print(f"largest difference of the relations error between formats: {spread:.2e} m")
    save_result("bag_formats", {"rows": rows, "spread_m": spread})


if __name__ == "__main__":
    main()
