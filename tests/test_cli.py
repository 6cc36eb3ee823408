"""The command line end to end: outputs written, errors as one line with exit status 1."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from slam_hilbert import load_map
from slam_hilbert.cli import main
from slam_hilbert.demo import demo_log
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
    assert main(["replay", str(demo_log()), "--out", str(again),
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
    r = subprocess.run([sys.executable, "-m", "slam_hilbert", "replay", str(demo_log()),
                        "--out", str(tmp_path / "o"), "--config", str(cfg)],
                       capture_output=True, text=True)
    assert r.returncode == 1 and "alpha" in r.stderr and "Traceback" not in r.stderr


def _one_line_error(capsys, argv, *expected) -> None:
    assert main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("slam-hilbert: error:") and err.count("\n") == 0, err
    for text in expected:
        assert text in err, err


def test_bad_paths_are_one_line_errors(tmp_path, capsys):
    _one_line_error(capsys, ["evaluate", str(tmp_path / "missing"), "--relations", "x"],
                    "missing", "no such run folder")
    from worlds import disc_world

    from slam_hilbert import HilbertMap

    truncated = tmp_path / "cut.npz"
    out = tmp_path / "d"
    out.mkdir()
    HilbertMap().fit(*disc_world(2000, 0), epochs=1).save(out / "map.npz")
    truncated.write_bytes((out / "map.npz").read_bytes()[:5000])
    _one_line_error(capsys, ["render", str(truncated), "--out", str(tmp_path / "r.png")],
                    "cut.npz")
    _one_line_error(capsys, ["render", str(out / "map.npz"), "--out", str(tmp_path)],
                    "is a folder")
    _one_line_error(capsys, ["convert", str(out / "map.npz"), "--out", str(tmp_path)],
                    "is a folder")
    _one_line_error(capsys, ["simulate", "--out", str(tmp_path / "nowhere" / "x.mcap")],
                    "nowhere", "does not exist")
    _one_line_error(capsys, ["replay", str(tmp_path / "absent.mcap"), "--out",
                             str(tmp_path / "o")], "absent.mcap")
    assert not (tmp_path / "r.png").exists()


@pytest.mark.slow
def test_demo_runs_from_a_plain_install_in_any_folder(tmp_path):
    """``pip install .`` (not editable) into a fresh environment, then ``slam-hilbert
    demo`` from an unrelated folder: the demo log comes from the installed package."""
    import os
    import site
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    # The dependencies come from the environment running the tests (a venv or not): a
    # .pth file puts its site-packages after the new environment's own, so the package
    # built below is the one imported.
    inner = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()"
                            "['purelib'])"], capture_output=True, text=True, check=True)
    outer = [p for p in site.getsitepackages() if Path(p).is_dir()]
    (Path(inner.stdout.strip()) / "outer_environment.pth").write_text("\n".join(outer) + "\n")
    r = subprocess.run([str(py), "-m", "pip", "install", "--quiet", "--no-deps", str(root)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([str(venv / "bin" / "slam-hilbert"), "demo", "--out", "demo_run"],
                       cwd=elsewhere, capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    where = subprocess.run([str(py), "-c", "import slam_hilbert; print(slam_hilbert.__file__)"],
                           cwd=elsewhere, capture_output=True, text=True, env=env).stdout
    assert str(venv) in where  # the installed copy ran, not the checkout
    m = json.loads((elsewhere / "demo_run" / "metrics.json").read_text())
    assert m["scans"] == 1800 and m["ate_rms_m"] < 0.01
