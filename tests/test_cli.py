"""The command line end to end: outputs written, errors as one line with exit status 1."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from slam_hilbert import load_map
from slam_hilbert.cli import main
from slam_hilbert.io.tum import read_tum


def test_demo_writes_every_output(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    for name in ("map.npz", "trajectory.tum", "keyframes.tum", "map.png", "map.mcap",
                 "metrics.json", "config.toml"):
        assert (out / name).stat().st_size > 0, name
    m = json.loads((out / "metrics.json").read_text())
    assert m["scans"] == 1800 and 0 < m["keyframes"] < m["scans"]
    times, _ = read_tum(out / "trajectory.tum")
    assert len(times) == m["scans"] and np.all(np.diff(times) > 0)
    hmap = load_map(out / "map.npz")
    assert hmap.occupancy(np.array([[500.0, 500.0]]))[0] == 0.5
    assert "keyframes" in capsys.readouterr().out
    # the written configuration reproduces the run
    again = tmp_path / "again"
    assert main(["replay", "data/demo.mcap", "--out", str(again),
                 "--config", str(out / "config.toml")]) == 0
    assert (again / "keyframes.tum").read_text() == (out / "keyframes.tum").read_text()


def test_user_errors_are_one_line_and_exit_1(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not mcap")
    r = subprocess.run([sys.executable, "-m", "slam_hilbert", "replay", str(bad), "--out",
                        str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 1
    assert r.stderr.strip().count("\n") == 0 and "bad.mcap" in r.stderr
    cfg = tmp_path / "c.toml"
    cfg.write_text("[map]\nalpha = 'big'\n")
    r = subprocess.run([sys.executable, "-m", "slam_hilbert", "replay", "data/demo.mcap",
                        "--out", str(tmp_path / "o"), "--config", str(cfg)],
                       capture_output=True, text=True)
    assert r.returncode == 1 and "alpha" in r.stderr and "Traceback" not in r.stderr


def test_render_at_another_resolution(tmp_path):
    out = tmp_path / "d"
    assert main(["demo", "--out", str(out)]) == 0
    assert main(["render", str(out / "map.npz"), "--out", str(tmp_path / "r.png"),
                 "--resolution", "0.2"]) == 0
    assert (tmp_path / "r.png").stat().st_size > 1000
