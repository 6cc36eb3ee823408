"""What a newcomer meets in the first hour, each checked against an independent reading:
the hint to ``convert``, ``info`` and the time window, progress on long steps, counts
that other tools read back the same, ``ground_truth.tum`` and the aligned ATE in 3D,
``render --z`` and the trajectory, a quiet ``batch``, the projected PGM of a 3D map and
the pose graph as g2o."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from slam_hilbert.cli.main import main
from slam_hilbert.demo import demo_log
from slam_hilbert.sim.world2d import SimConfig, simulate
from slam_hilbert.sim.world3d import LidarSimConfig, World3D, simulate_3d

ROOT = Path(__file__).resolve().parents[1]
SMALL_3D = LidarSimConfig(duration=5.0, azimuths=180, scan_rate=5.0)


@pytest.fixture(scope="module")
def run3d(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("first3d")
    simulate_3d(tmp / "w.mcap", SMALL_3D)
    assert main(["replay", str(tmp / "w.mcap"), "--out", str(tmp / "run")]) == 0
    return tmp / "run"


@pytest.fixture(scope="module")
def run2d(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("first2d")
    simulate(tmp / "o.mcap", SimConfig(seed=3, duration=20.0))
    assert main(["replay", str(tmp / "o.mcap"), "--out", str(tmp / "run")]) == 0
    return tmp / "run"


# 1 -----------------------------------------------------------------------------------
def test_a_carmen_log_given_to_replay_names_the_convert_command(tmp_path, capsys):
    clf = tmp_path / "intel.clf"
    clf.write_text("PARAM robot_front_laser_max 81.9\nODOM 0 0 0 0 0 0 1.0 host 1.0\n")
    assert main(["replay", str(clf), "--out", str(tmp_path / "r")]) == 1
    err = capsys.readouterr().err
    assert "CARMEN" in err and f"slam-hilbert convert {clf} --out intel.mcap" in err
    other = tmp_path / "notes.txt"
    other.write_text("hello")
    assert main(["replay", str(other), "--out", str(tmp_path / "r2")]) == 1
    assert "slam-hilbert convert LOG" in capsys.readouterr().err


# 2 -----------------------------------------------------------------------------------
def test_info_counts_what_the_mcap_library_reads(capsys):
    from mcap.reader import make_reader

    assert main(["info", str(demo_log())]) == 0
    out = capsys.readouterr().out
    counts: dict[str, int] = {}
    with open(demo_log(), "rb") as fh:
        for _s, ch, _m in make_reader(fh).iter_messages():
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
    for topic, n in counts.items():
        row = next(line for line in out.splitlines() if line.strip().startswith(topic + " "))
        assert f"{n:,} msgs" in row
    assert "/scan (2D scans, 1,800)" in out and "duration     179.950 s" in out


def test_a_window_of_a_log_replays_and_cuts_the_scans_it_names(tmp_path, capsys):
    from slam_hilbert.io.log_info import log_info

    cut = tmp_path / "cut.mcap"
    assert main(["convert", str(demo_log()), "--out", str(cut), "--start", "30",
                 "--duration", "20"]) == 0
    info = log_info(cut)
    assert info["topics"]["/scan"]["messages"] in (200, 201)  # 10 Hz, both ends inside
    assert info["attachments"] == 1  # the simulated world travels with the cut
    capsys.readouterr()
    out = tmp_path / "run"
    assert main(["replay", str(cut), "--out", str(out), "--max-scans", "60",
                 "--start", "2"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["scans"] == 60 and m["auc"] > 0.95  # scored against the world attachment
    times = np.loadtxt(out / "trajectory.tum")[:, 0]
    first_scan = 1000.0 + 30.0  # the demo's scans start at 1000 s, every 0.1 s
    assert len(times) == 60 and times[0] == pytest.approx(first_scan + 2.0, abs=0.11)
    assert "max_scans = 60" in (out / "config.toml").read_text()
    with pytest.raises(SystemExit):
        main(["replay", str(cut), "--out", str(out), "--max-scans", "0"])


def test_convert_of_a_carmen_log_takes_a_window(tmp_path, capsys):
    lines = []
    for i in range(50):
        t = 100.0 + i
        lines.append(f"ODOM {0.1 * i} 0 0 0.1 0 0 {t} host {t}")
        lines.append("FLASER 180 " + " ".join(["2.0"] * 180) +
                     f" {0.1 * i} 0 0 {0.1 * i} 0 0 {t + 0.01} host {t + 0.01}")
    clf = tmp_path / "a.clf"
    clf.write_text("\n".join(lines) + "\n")
    assert main(["convert", str(clf), "--out", str(tmp_path / "a.mcap"), "--start", "10",
                 "--max-scans", "5"]) == 0
    assert "5 scans" in capsys.readouterr().out
    from slam_hilbert.io.log_info import log_info

    assert log_info(tmp_path / "a.mcap")["topics"]["/scan"]["messages"] == 5


# 3 -----------------------------------------------------------------------------------
def test_long_steps_say_what_they_do_off_a_terminal(run3d, tmp_path, capsys, monkeypatch):
    """Every step after the scans that runs past ``STEP_NOTE_AFTER`` (0 here, so all of
    them) is said when it has run that long and again with its time at the end."""
    pytest.importorskip("octomap")
    from slam_hilbert.pipeline import replay

    monkeypatch.setattr(replay, "STEP_NOTE_AFTER", 0.0)
    assert main(["replay", str(run3d.parent / "w.mcap"), "--out", str(tmp_path / "r")]) == 0
    lines = capsys.readouterr().err.splitlines()
    for step in ("rebuilding the map at the final poses", "drawing map.png and map.mcap"):
        said = [line for line in lines if line.startswith(step)]
        assert len(said) == 2 and said[0].endswith(" …") and said[1].endswith(" s"), said
    assert main(["export", str(run3d / "map.npz"), "--bt", str(tmp_path / "m.bt"),
                 "--resolution", "0.3"]) == 0
    assert "export: " in capsys.readouterr().err  # the closing line: cells, rate, time
    assert main(["render", str(run3d / "map.npz"), "--out", str(tmp_path / "m.png")]) == 0
    assert "render: 6 panels" in capsys.readouterr().err


# 4 -----------------------------------------------------------------------------------
def test_printed_leaf_counts_are_octomaps_and_ot_values_within_its_clamping(run3d,
                                                                          tmp_path, capsys):
    octomap = pytest.importorskip("octomap")
    bt, ot = tmp_path / "m.bt", tmp_path / "m.ot"
    assert main(["export", str(run3d / "map.npz"), "--bt", str(bt), "--resolution",
                 "0.2"]) == 0
    printed = capsys.readouterr().out
    tree = octomap.OcTree(str(bt).encode())
    assert f"{tree.getNumLeafNodes():,} leaves after pruning" in printed
    assert main(["export", str(run3d / "map.npz"), "--ot", str(ot), "--resolution",
                 "0.2"]) == 0
    full = octomap.OcTree.read(str(ot).encode())
    assert f"{full.getNumLeafNodes():,} leaves as written" in capsys.readouterr().out
    lo, hi = full.getClampingThresMin(), full.getClampingThresMax()
    p = np.array([leaf.getOccupancy() for leaf in full.begin_leafs()])
    assert len(p) > 100 and p.min() >= lo - 1e-6 and p.max() <= hi + 1e-6
    assert p.min() < 0.2 and p.max() > 0.9  # both ends of the clamp are reached


# 5 -----------------------------------------------------------------------------------
def test_evaluate_says_how_many_relations_fell_outside_the_trajectory(run2d, tmp_path,
                                                                      capsys):
    t = np.loadtxt(run2d / "trajectory.tum")[:, 0]
    rel = tmp_path / "r.relations"
    inside = [f"{t[i]} {t[i + 5]} 0.5 0 0 0 0 0" for i in range(0, 30, 3)]
    outside = [f"{t[-1] + 10 + i} {t[-1] + 11 + i} 0.5 0 0 0 0 0" for i in range(4)]
    rel.write_text("\n".join(inside + outside) + "\n")
    assert main(["evaluate", str(run2d), "--relations", str(rel)]) == 0
    out = capsys.readouterr().out
    assert "relations (10)" in out and "4 of 14 relations left out" in out


# 6 -----------------------------------------------------------------------------------
def test_3d_run_writes_ground_truth_and_the_aligned_ate_evo_reports(run3d):
    pytest.importorskip("evo")
    m = json.loads((run3d / "metrics.json").read_text())
    assert (run3d / "ground_truth.tum").exists()
    r = subprocess.run(["evo_ape", "tum", str(run3d / "ground_truth.tum"),
                        str(run3d / "trajectory.tum"), "--align"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rmse = float(next(line.split()[1] for line in r.stdout.splitlines()
                      if line.strip().startswith("rmse")))
    assert rmse == pytest.approx(m["ate_rms_m"], rel=1e-3, abs=1e-6)
    assert m["ate_unaligned_m"] >= m["ate_rms_m"]


# 7 -----------------------------------------------------------------------------------
def test_render_draws_the_replays_slices_or_the_heights_asked_with_the_trajectory(run3d):
    from PIL import Image

    from slam_hilbert.maps.hilbert_map import load_map
    from slam_hilbert.viz.render2d import stored_slice_heights, trajectory_beside

    heights = stored_slice_heights(load_map(run3d / "map.npz"))
    assert heights and len(heights) == 4  # what the replay's map.png was drawn at
    traj = trajectory_beside(run3d / "map.npz")
    assert traj.shape == (len(np.loadtxt(run3d / "trajectory.tum")), 3)
    out = run3d.parent / "two.png"
    assert main(["render", str(run3d / "map.npz"), "--out", str(out), "--z", "0.5",
                 "1.5"]) == 0
    four = Image.open(run3d / "map.png").size
    two = Image.open(out).size
    assert two[1] < four[1]  # one row of slices instead of two


# 8 -----------------------------------------------------------------------------------
def test_a_batch_is_quiet_when_another_dashboard_holds_port_8787(tmp_path):
    pytest.importorskip("distributed")
    log = tmp_path / "a.mcap"
    simulate(log, SimConfig(seed=2, duration=5.0))
    holder = socket.socket()
    try:
        holder.bind(("127.0.0.1", 8787))
        holder.listen()
    except OSError:
        pytest.skip("port 8787 is taken and cannot be held here")
    try:
        r = subprocess.run([sys.executable, "-m", "slam_hilbert", "batch", str(log),
                            "--out", str(tmp_path / "b"), "--workers", "1"],
                           capture_output=True, text=True)
    finally:
        holder.close()
    assert r.returncode == 0, r.stderr
    assert "already in use" not in r.stderr and "Warning" not in r.stderr


# 9 -----------------------------------------------------------------------------------
def test_readme_stands_alone():
    text = (ROOT / "README.md").read_text()
    assert "CONTRACT" not in text
    for name in ("Kümmerle", "Radish", "intel.clf.bz2", "fr079.clf.bz2", "scan.dat.bz2"):
        assert name in text


# 10 ----------------------------------------------------------------------------------
def test_pgm_of_a_3d_map_is_its_height_band_and_agrees_with_the_true_world(run3d):
    from slam_hilbert.io.cloud_log import WORLD3D_ATTACHMENT, index_cloud_log

    pgm = run3d.parent / "w.pgm"
    assert main(["export", str(run3d / "map.npz"), "--pgm", str(pgm), "--resolution",
                 "0.1"]) == 0
    raw = pgm.read_bytes()
    head = raw.split(b"\n", 4)
    w, h = map(int, head[2].split())
    img = np.frombuffer(head[4], np.uint8).reshape(h, w)[::-1]  # row 0 at the lowest y
    meta = {k.strip(): v.strip() for k, v in (line.split(":", 1) for line in
            pgm.with_suffix(".yaml").read_text().splitlines())}
    res = float(meta["resolution"])
    x0, y0 = (float(v) for v in meta["origin"].strip("[]").split(",")[:2])
    world = World3D.from_json(index_cloud_log(run3d.parent / "w.mcap").attachments[
        WORLD3D_ATTACHMENT].decode())
    rows, cols = np.indices(img.shape)
    xy = np.column_stack([x0 + (cols.ravel() + 0.5) * res, y0 + (rows.ravel() + 0.5) * res])
    band = np.linspace(0.1, 2.0, 20)  # base_link runs on the floor, z = 0
    d = np.min([world.signed_distance(np.column_stack([xy, np.full(len(xy), z)]))
                for z in band], axis=0)
    occupied, free = img.ravel() < 89, img.ravel() > 191  # p > 0.65, p < 0.25
    assert occupied.sum() > 200 and free.sum() > 2000
    assert (d[occupied] < 0.35).mean() > 0.9  # a surface within a kernel's reach
    assert (d[free] > 0.05).mean() > 0.97


def test_pgm_yaml_reads_back_for_any_file_name_and_any_resolution(run2d, tmp_path):
    yaml = pytest.importorskip("yaml")
    from slam_hilbert.io.nav_map import write_nav_map, yaml_float

    for name in ("a #1.pgm", "b: c.pgm", "[d]*.pgm"):
        y = write_nav_map(np.full((2, 3), 0.5), np.array([1e17, -2.0]), 1e17, tmp_path / name)
        meta = yaml.safe_load(y.read_text())
        assert meta["image"] == name and meta["resolution"] == 1e17
        assert meta["origin"] == [1e17, -2.0, 0.0]
    assert yaml.safe_load(yaml_float(2e-5)) == 2e-5 and "." in yaml_float(1e17)
    assert main(["export", str(run2d / "map.npz"), "--pgm", str(tmp_path / "c.pgm"),
                 "--resolution", "500"]) == 1


# 11 ----------------------------------------------------------------------------------
def test_the_pose_graph_reads_into_gtsam_at_the_run_s_keyframe_poses(run2d, run3d):
    import gtsam

    graph, values = gtsam.readG2o(str(run2d / "graph.g2o"), False)
    key = np.loadtxt(run2d / "keyframes.tum")
    m = json.loads((run2d / "metrics.json").read_text())["graph"]
    assert values.size() == len(key) == m["vertices"] and graph.size() == m["edges"]
    xy = np.array([[values.atPose2(k).x(), values.atPose2(k).y()] for k in range(len(key))])
    assert np.abs(xy - key[:, 1:3]).max() < 1e-5
    assert graph.size() >= len(key) - 1  # a chain at least, plus matches and closures
    graph3, values3 = gtsam.readG2o(str(run3d / "graph.g2o"), True)
    assert values3.size() >= 2 and graph3.size() >= values3.size() - 1
    # a factor's information survives the trip: GTSAM's own error of the estimate is small
    assert graph3.error(values3) < 1e-3 * graph3.size() + 1.0
    first = np.loadtxt(run3d / "trajectory.tum")[0, 1:4]  # keyframe 0 is the first cloud
    assert np.abs(values3.atPose3(0).translation() - first).max() < 1e-5
