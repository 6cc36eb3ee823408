"""I/O benchmark: reading + decoding scans from MCAP and ROS bags, memory against length.

    python experiments/bench_io.py

Prints scans/s for 180-beam scans (the Intel log converted to MCAP when the public data
is present, else a simulated log) from MCAP, a ROS 1 bag and a ROS 2 sqlite3 bag of the
same messages, and the peak traced memory of streaming simulated logs of increasing
length (flat = streaming works).
"""

from __future__ import annotations

import tempfile
import time
import tracemalloc
from pathlib import Path

from common import save_result

from slam_hilbert.evaluation.protocols import data_root
from slam_hilbert.io import ReadStats, index_log, read_log
from slam_hilbert.io.convert import carmen_to_mcap, mcap_to_bag
from slam_hilbert.sim.world2d import SimConfig, simulate


def throughput(path: Path) -> dict:
    t = time.perf_counter()
    idx = index_log(path)
    t_index = time.perf_counter() - t
    stats = ReadStats()
    t = time.perf_counter()
    n = sum(1 for _ in read_log(path, stats=stats, index=idx))
    t_scans = time.perf_counter() - t
    return {"log": path.name, "format": _format(path), "scans": n, "index_s": t_index,
            "scan_stream_s": t_scans, "scans_per_s": n / t_scans,
            "scans_per_s_with_index": n / (t_scans + t_index)}


def _format(path: Path) -> str:
    return "ros1 bag" if path.suffix == ".bag" else "ros2 bag" if path.is_dir() else "mcap"


def peak_memory(path: Path) -> float:
    idx = index_log(path)
    tracemalloc.start()
    for _ in read_log(path, index=idx):
        pass
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak / 2**20


def main() -> None:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        intel = data_root() / "intel" / "intel.clf.bz2"
        if intel.exists():
            t = time.perf_counter()
            carmen_to_mcap(intel, tmp / "intel.mcap")
            print(f"convert intel.clf.bz2 -> MCAP: {time.perf_counter() - t:.2f} s (target < 30)")
            source = tmp / "intel.mcap"
        else:
            source = tmp / "sim.mcap"
            simulate(source, SimConfig(duration=300.0))
        rows.append(throughput(source))
        for fmt, name in (("ros1", "log.bag"), ("ros2", "log_db3")):
            mcap_to_bag(source, tmp / name, fmt)
            rows.append(throughput(tmp / name))
        if intel.exists():
            simulate(tmp / "sim.mcap", SimConfig(duration=300.0))
            rows.append(throughput(tmp / "sim.mcap"))
        for r in rows:
            print(f"{r['log']} ({r['format']}): {r['scans']} scans, {r['scans_per_s']:,.0f} "
                  f"scans/s streamed, {r['scans_per_s_with_index']:,.0f} scans/s including "
                  f"the odometry index pass")
        mem = []
        for minutes in (5, 20, 60):
            p = tmp / f"long{minutes}.mcap"
            simulate(p, SimConfig(duration=60.0 * minutes))
            mb = peak_memory(p)
            mem.append({"minutes": minutes, "scans": int(minutes * 600), "peak_mib": mb,
                        "file_mib": p.stat().st_size / 2**20})
            print(f"{minutes:3d} min log ({p.stat().st_size / 2**20:.0f} MiB): "
                  f"peak traced memory while streaming {mb:.1f} MiB")
    save_result("bench_io", {"throughput": rows, "memory": mem})


if __name__ == "__main__":
    main()
