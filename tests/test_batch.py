"""``slam-hilbert batch``: logs as independent jobs on a local Dask cluster; a broken log is
reported in its row and does not stop the others."""

from __future__ import annotations

import csv

import pytest

from slam_hilbert.cli import main
from slam_hilbert.sim import SimConfig, simulate


@pytest.mark.slow
def test_batch_replays_every_log_and_reports_the_broken_one(tmp_path, capsys):
    pytest.importorskip("distributed")
    logs = []
    for seed in (1, 2):
        logs.append(tmp_path / f"good{seed}.mcap")
        simulate(logs[-1], SimConfig(seed=seed, duration=20.0))
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(logs[0].read_bytes()[:3000])
    out = tmp_path / "batch"
    rc = main(["batch", *map(str, [logs[0], broken, logs[1]]), "--out", str(out),
               "--workers", "2"])
    printed = capsys.readouterr().out
    assert rc == 1  # only because one log failed
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert [r["status"] for r in rows] == ["ok", "failed", "ok"]
    assert "broken.mcap" in rows[1]["reason"] and "LaserScan" in rows[1]["reason"]
    for r, name in ((rows[0], "good1"), (rows[2], "good2")):
        assert int(r["scans"]) == 200 and float(r["ate_rms_m"]) < 0.05
        for f in ("map.npz", "trajectory.tum", "metrics.json", "map.png"):
            assert (out / name / f).exists()
    assert "| log" in (out / "summary.md").read_text() and "2 of 3 logs" in printed
    # all good: exit 0
    assert main(["batch", str(logs[0]), "--out", str(tmp_path / "b2"), "--workers", "1"]) == 0
