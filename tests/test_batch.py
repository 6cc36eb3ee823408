"""``slam-hilbert batch``: logs as independent jobs on a local Dask cluster; a broken log is
reported in its row and does not stop the others."""

from __future__ import annotations

import csv

import pytest

from slam_hilbert.cli.main import main
from slam_hilbert.sim.world2d import SimConfig, simulate


@pytest.mark.slow
@pytest.mark.long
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


def _server(reply: bytes):
    """A TCP server on a free loopback port answering every connection with ``reply``
    (not Dask's protocol); returns its address and a stop function."""
    import socket
    import threading

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    srv.settimeout(0.2)
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except OSError:
                continue
            try:
                conn.recv(4096)
                conn.sendall(reply)
            except OSError:
                pass

    threading.Thread(target=serve, daemon=True).start()
    return f"tcp://127.0.0.1:{srv.getsockname()[1]}", lambda: (stop.set(), srv.close())


@pytest.mark.parametrize("case", ["malformed", "http", "garbage", "nobody"])
def test_a_scheduler_that_is_not_one_is_a_clear_error_in_seconds(tmp_path, capsys, case):
    pytest.importorskip("distributed")
    import time

    stop = None
    if case == "malformed":
        address, expect = "tcp://nohost::x", "not a scheduler address"
    elif case == "nobody":
        address, expect = "tcp://127.0.0.1:9", "no Dask scheduler answered"
    else:
        reply = (b"HTTP/1.0 400 Bad Request\r\n\r\n" if case == "http" else b"\xff" * 64)
        address, stop = _server(reply)
        expect = "scheduler"
    t = time.perf_counter()
    try:
        rc = main(["batch", str(tmp_path / "x.mcap"), "--out", str(tmp_path / "b"),
                   "--scheduler", address])
    finally:
        if stop:
            stop()
    err = capsys.readouterr().err.strip()
    assert rc == 1 and err.count("\n") == 0 and expect in err and address in err, err
    assert time.perf_counter() - t < 60


@pytest.mark.parametrize("workers", ["0", "-1", "two"])
def test_batch_workers_must_be_a_positive_count(tmp_path, capsys, workers):
    with pytest.raises(SystemExit) as stop:
        main(["batch", "x.mcap", "--out", str(tmp_path), "--workers", workers])
    assert stop.value.code == 2 and "--workers" in capsys.readouterr().err


@pytest.mark.slow
def test_batch_reports_a_truncated_log_and_survives_ctrl_c(tmp_path):
    """A log cut part-way is 'partial' (mapped up to the cut, exit 1, truncated column);
    Ctrl-C mid-batch writes the summary, marks the unfinished logs interrupted (their
    manifests too) and exits 130."""
    pytest.importorskip("distributed")
    import os
    import signal
    import subprocess
    import sys
    import time

    good = tmp_path / "good.mcap"
    simulate(good, SimConfig(seed=1, duration=20.0))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    out = tmp_path / "b"
    assert main(["batch", str(good), str(cut), "--out", str(out), "--workers", "1"]) == 1
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert [r["status"] for r in rows] == ["ok", "partial"]
    assert rows[1]["truncated"] == "yes" and "ends early" in rows[1]["reason"]
    assert 0 < int(rows[1]["scans"]) < int(rows[0]["scans"])

    long_log = tmp_path / "long.mcap"
    simulate(long_log, SimConfig(seed=2, duration=240.0))
    out = tmp_path / "stopped"
    proc = subprocess.Popen([sys.executable, "-m", "slam_hilbert", "batch", str(long_log),
                             str(good), "--out", str(out), "--workers", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    manifest = out / "long" / "manifest.json"
    deadline = time.time() + 120
    while time.time() < deadline and not (manifest.exists()
                                          and '"running"' in manifest.read_text()):
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    _out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "CancelledError" not in err
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert [r["status"] for r in rows] == ["interrupted", "interrupted"]
    assert '"running"' not in manifest.read_text()


def test_batch_says_where_it_runs_and_how_far_each_log_is(tmp_path):
    pytest.importorskip("distributed")
    from slam_hilbert.config import RunConfig
    from slam_hilbert.pipeline.batch import run_batch

    log = tmp_path / "a.mcap"
    simulate(log, SimConfig(seed=3, duration=60.0))
    lines: list[str] = []
    rows = run_batch([log], tmp_path / "b", RunConfig(), workers=1, notify=lines.append,
                     progress_every=0.3)
    assert rows[0]["status"] == "ok" and int(rows[0]["scans"]) == 600
    assert lines[0] == "batch on a local cluster: 1 worker"
    assert any(line.strip().startswith("a: ") and "of 600 scans" in line for line in lines)
