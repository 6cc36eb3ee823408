"""The command line end to end: outputs written, errors as one line with exit status 1."""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from slam_hilbert import load_map
from slam_hilbert.cli.main import main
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
    assert m["training_auc"] > 0.95 and "warnings" not in m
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
@pytest.mark.venv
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
    # off a terminal: the first run's compilation is a step of its own, then a closing
    # progress line with the rate
    assert "compiling kernels (first run only" in r.stderr and m["kernel_compilation_s"] > 1
    assert "replay: 1,800 scans" in r.stderr and "scans/s" in r.stderr


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "run"
    assert main(["demo", "--out", str(out)]) == 0
    return out


def test_version_and_every_option_is_described(capsys):
    from slam_hilbert import __version__
    from slam_hilbert.cli.parser import build_parser

    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0 and capsys.readouterr().out.strip() == (
        f"slam-hilbert {__version__}")
    parser = build_parser()
    commands = parser._subparsers._group_actions[0].choices
    assert set(commands) == {"demo", "simulate", "convert", "replay", "batch", "evaluate",
                             "render", "export", "info"}
    for name, sub in commands.items():
        text = " ".join(sub.format_help().split())
        assert "examples:" in text and f"slam-hilbert {name}" in text, name
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            assert action.help and len(action.help) > 10, (name, action.dest)
            if action.option_strings and action.default is not None \
                    and action.default is not False:
                assert f"(default: {action.default})" in text, (name, action.dest)


def test_export_pgm_reads_back_in_map_server_terms(demo_run, tmp_path):
    """PGM + YAML as map_server / nav2 read them (PIL and PyYAML, not our code): the grey
    level of every cell gives the map's occupancy at the cell's centre within one level,
    and trinary thresholds put walls, free space and unexplored space where they are."""
    yaml = pytest.importorskip("yaml")
    from PIL import Image

    pgm = tmp_path / "m.pgm"
    assert main(["export", str(demo_run / "map.npz"), "--pgm", str(pgm),
                 "--resolution", "0.1"]) == 0
    meta = yaml.safe_load((tmp_path / "m.yaml").read_text())
    assert meta["image"] == "m.pgm" and meta["resolution"] == 0.1 and meta["negate"] == 0
    img = np.asarray(Image.open(tmp_path / meta["image"]), dtype=float)
    h, w = img.shape
    p_file = (255.0 - img) / 255.0  # negate: 0
    x0, y0, _ = meta["origin"]
    rows, cols = np.mgrid[0:h, 0:w]
    X = np.column_stack([x0 + (cols.ravel() + 0.5) * 0.1,
                         y0 + (h - 1 - rows.ravel() + 0.5) * 0.1])  # row 0 is the top
    p_map = load_map(demo_run / "map.npz").occupancy(X)
    assert np.abs(p_file.ravel() - p_map).max() <= 1.0 / 255 + 1e-9
    # in map_server's terms, against the simulator's walls
    from slam_hilbert.io import index_log, read_world
    from slam_hilbert.sim.world2d import World

    world = World.from_json(read_world(index_log(demo_log())))
    d = world.distance(X)
    occupied = p_file.ravel() > meta["occupied_thresh"]
    free = p_file.ravel() < meta["free_thresh"]
    assert occupied.sum() > 500 and free.sum() > 2 * occupied.sum()
    assert np.median(d[occupied]) < 0.2 and np.quantile(d[free], 0.05) > 0.05
    assert (~occupied & ~free).sum() > 0  # unexplored corners stay unknown


def test_evo_ape_on_ground_truth_tum_is_the_runs_ate(demo_run):
    evo = shutil.which("evo_ape")
    if evo is None:
        pytest.skip("evo is not installed (dev extra)")
    m = json.loads((demo_run / "metrics.json").read_text())
    r = subprocess.run([evo, "tum", "ground_truth.tum", "trajectory.tum", "--align",
                        "--no_warnings"], cwd=demo_run, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rmse = float(next(line.split()[1] for line in r.stdout.splitlines()
                      if line.strip().startswith("rmse")))
    assert rmse == pytest.approx(m["ate_rms_m"], rel=1e-3, abs=1e-6)


def test_first_hour_mistakes_are_one_line_errors(demo_run, tmp_path, capsys):
    npz = str(demo_run / "map.npz")
    _one_line_error(capsys, ["render", npz, "--out", str(tmp_path / "map.txt")],
                    "map.txt", ".png")
    _one_line_error(capsys, ["render", str(demo_run / "map.png"), "--out",
                             str(tmp_path / "x.png")], "not a slam_hilbert map file",
                    "npz")
    _one_line_error(capsys, ["render", npz, "--out", str(tmp_path / "x.png"),
                             "--position-sigma", "1e6"], "--position-sigma")
    _one_line_error(capsys, ["convert", str(demo_log()), "--out", str(tmp_path / "c.mcap")],
                    "already an MCAP log")
    _one_line_error(capsys, ["export", npz, "--pgm", str(tmp_path / "m.bt")], ".pgm")
    _one_line_error(capsys, ["export", npz, "--bt", str(tmp_path / "m.bt")], "3D")
    _one_line_error(capsys, ["export", npz, "--pgm", str(tmp_path / "m.pgm"),
                             "--resolution", "1e-5"], "pixels")
    missing = tmp_path / "nothing_here.mcap"
    _one_line_error(capsys, ["replay", str(missing), "--out", str(tmp_path / "r")],
                    "nothing_here.mcap", "no such file")
    assert not (tmp_path / "r").exists()  # no run folder for a log that is not there
    with pytest.raises(SystemExit):  # argparse: exit 2 with the option named
        main(["export", npz, "--pgm", str(tmp_path / "m.pgm"), "--resolution", "inf"])
    assert "finite" in capsys.readouterr().err
    # a trajectory with NaN poses: evaluate names the line instead of printing nan
    bad = tmp_path / "nan_run"
    bad.mkdir()
    lines = (demo_run / "trajectory.tum").read_text().splitlines()
    lines[5] = "1.0 nan nan 0 0 0 0 1"
    (bad / "trajectory.tum").write_text("\n".join(lines) + "\n")
    rel = tmp_path / "r.relations"
    rel.write_text("1.0 2.0 0.1 0 0 0 0 0\n")
    _one_line_error(capsys, ["evaluate", str(bad), "--relations", str(rel)],
                    "trajectory.tum:6", "finite")


def test_a_3d_map_renders_as_slices_and_exports_as_bt(tmp_path, capsys):
    from PIL import Image

    from slam_hilbert.sim.world3d import LidarSimConfig, simulate_3d

    log = tmp_path / "w.mcap"
    simulate_3d(log, LidarSimConfig(duration=4.0, azimuths=90))
    assert main(["replay", str(log), "--out", str(tmp_path / "run")]) == 0
    npz = str(tmp_path / "run" / "map.npz")
    assert main(["render", npz, "--out", str(tmp_path / "r.png"), "--resolution", "0.1"]) == 0
    w, h = Image.open(tmp_path / "r.png").size
    assert 800 <= w <= 1800 and 500 <= h <= 1400  # a grid that reads on a laptop screen
    w, h = Image.open(tmp_path / "run" / "map.png").size
    assert w / h < 2.5
    capsys.readouterr()
    _one_line_error(capsys, ["export", npz, "--pgm", str(tmp_path / "m.pgm"), "--z-min", "3",
                             "--z-max", "1"], "--z-min 3", "above")  # a 3D map's band
    _one_line_error(capsys, ["export", npz, "--bt", str(tmp_path / "m.bt"),
                             "--resolution", "0.001"], "cells", "at least")
    _one_line_error(capsys, ["export", npz, "--bt", str(tmp_path / "m.bt"),
                             "--resolution", "1e9"], "coarser than the whole map")
    _one_line_error(capsys, ["export", npz, "--bt", str(tmp_path / "m.txt")], ".bt")
    assert not (tmp_path / "m.bt").exists()
