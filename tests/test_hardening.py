"""Damaged and unusual input, interrupted runs, output folders: a clear error or a counted
skip, never a traceback, never silently wrong output, never lost results."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from worlds import copy_log, write_small_log

from slam_hilbert import load_map
from slam_hilbert.cli.main import main
from slam_hilbert.config import RunConfig
from slam_hilbert.demo import demo_log
from slam_hilbert.errors import LogFormatError
from slam_hilbert.io import ReadStats, index_log, read_log
from slam_hilbert.io.carmen import read_carmen
from slam_hilbert.pipeline.replay import ReplayFailed
from slam_hilbert.pipeline.run import run_replay
from slam_hilbert.sim.world2d import SimConfig, simulate
from slam_hilbert.slam.system import SlamSystem


@pytest.fixture(scope="module")
def small_log(tmp_path_factory) -> Path:
    """40 s of the simulated office (400 scans, one loop started)."""
    path = tmp_path_factory.mktemp("logs") / "small.mcap"
    simulate(path, SimConfig(seed=4, duration=40.0))
    return path


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("slam-hilbert: error:") and err.count("\n") == 0, err
    return err


# ---- interrupted and failing runs ----------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize(("sig", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_stopped_replay_writes_what_it_computed(tmp_path, sig, status):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "slam_hilbert", "demo", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # signal half a second into the replay itself (the run folder says "running" once
    # the log is indexed; the demo's 1,800 scans then take a few seconds)
    manifest = out / "manifest.json"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (
            manifest.exists() and "running" in manifest.read_text()):
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == status, err
    assert "Traceback" not in err
    m = json.loads((out / "metrics.json").read_text())
    assert m["interrupted"] is True and 0 < m["scans"] < 1800
    lines = (out / "trajectory.tum").read_text().splitlines()
    assert len(lines) == m["scans"]
    hmap = load_map(out / "map.npz")
    assert hmap.is_fitted and (out / "map.png").exists() and (out / "map.mcap").exists()
    assert json.loads((out / "manifest.json").read_text())["status"] == "interrupted"


def test_an_unexpected_error_keeps_the_partial_outputs(tmp_path, small_log, monkeypatch,
                                                       capsys):
    real_step = SlamSystem.step

    def failing_step(self, rec):
        if len(self.scan_track) == 150:
            raise RuntimeError("injected fault")
        return real_step(self, rec)

    monkeypatch.setattr(SlamSystem, "step", failing_step)
    with pytest.raises(ReplayFailed, match=r"after 151 scans.*injected fault"):
        run_replay(small_log, tmp_path / "lib", RunConfig())
    assert main(["replay", str(small_log), "--out", str(tmp_path / "cli")]) == 1
    assert "injected fault" in _error_line(capsys)
    m = json.loads((tmp_path / "cli" / "metrics.json").read_text())
    assert "injected fault" in m["error"] and m["skipped"]["stopped_early"] == 1
    assert len((tmp_path / "cli" / "trajectory.tum").read_text().splitlines()) == 150
    assert load_map(tmp_path / "cli" / "map.npz").is_fitted


# ---- odometry --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def demo_odometry():
    idx = index_log(demo_log())
    return idx.odom_times, idx.odom_poses


@pytest.mark.slow
@pytest.mark.parametrize("defect", ["nan", "jump_1km", "reset_1km"])
def test_odometry_defects_are_counted_and_do_not_hurt_the_map(tmp_path, demo_odometry,
                                                              defect):
    times, poses = demo_odometry[0], demo_odometry[1].copy()
    i = len(times) // 2
    if defect == "nan":
        poses[i] = np.nan
    elif defect == "jump_1km":
        poses[i, 0] += 1000.0
    else:  # the driver's origin moves by 1 km and the track carries on from there
        poses[i:, 0] += 1000.0
    log = tmp_path / "defect.mcap"
    copy_log(demo_log(), log, times, poses)
    m = run_replay(log, tmp_path / "run", RunConfig())
    assert m["ate_rms_m"] <= 0.05 and m["auc"] >= 0.99
    counted = {"nan": ("skipped", "nonfinite_odometry"),
               "jump_1km": ("skipped", "implausible_odometry_messages"),
               "reset_1km": ("repaired", "odometry_jumps_bridged")}[defect]
    assert m[counted[0]][counted[1]] == 1


def test_odometry_with_no_finite_message_is_one_line(tmp_path, small_log, capsys):
    idx = index_log(small_log)
    log = tmp_path / "nan.mcap"
    copy_log(small_log, log, idx.odom_times, np.full_like(idx.odom_poses, np.nan))
    assert main(["replay", str(log), "--out", str(tmp_path / "o")]) == 1
    assert "no usable odometry" in _error_line(capsys)


# ---- scans -----------------------------------------------------------------------------
@pytest.mark.parametrize("damage", ["all_nan", "range_max_below_min", "zero_increment",
                                    "all_one_stamp"])
def test_a_log_without_usable_scans_exits_1_with_the_counts(tmp_path, small_log, capsys,
                                                            damage):
    def edit(s):
        if damage == "all_nan":
            return dataclasses.replace(s, ranges=np.full_like(s.ranges, np.nan))
        if damage == "range_max_below_min":
            return dataclasses.replace(s, range_min=5.0, range_max=1.0)
        if damage == "zero_increment":
            return dataclasses.replace(s, angle_increment=0.0)
        return dataclasses.replace(s, stamp=1005.0)

    log = tmp_path / "bad.mcap"
    copy_log(small_log, log, edit_scan=edit)
    assert main(["replay", str(log), "--out", str(tmp_path / "o")]) == 1
    err = _error_line(capsys)
    reason = {"all_nan": "no_valid_range", "range_max_below_min": "no_valid_range",
              "zero_increment": "bad_angle_increment",
              "all_one_stamp": "duplicate_scan_stamp"}[damage]
    assert reason in err and "ground-truth" not in err
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["skipped"][reason] >= 399


def test_duplicated_scans_are_dropped_and_counted(tmp_path):
    p = tmp_path / "dup.mcap"
    write_small_log(p, [1.0, 2.0, 2.0, 2.0, 3.0])
    st = ReadStats()
    assert [r.scan.stamp for r in read_log(p, stats=st)] == [1.0, 2.0, 3.0]
    assert st.skipped["duplicate_scan_stamp"] == 2


def test_an_unreadable_laser_mounting_is_an_error(tmp_path):
    p = tmp_path / "mount.mcap"
    write_small_log(p, [1.0], extra=lambda w: w.write_raw("/tf_static", "tf2_msgs/msg/TFMessage",
                                                     0.5, b"\x00\x01\x00\x00\x07"))
    # the good mount message is readable: fine; a channel with only garbage is not
    q = tmp_path / "garbage_mount.mcap"
    from slam_hilbert.io import LogWriter

    with LogWriter(q) as w:
        for t in np.arange(0.0, 5.0, 0.05):
            w.write_odometry(t, np.array([t, 0.0, 0.0]))
        w.write_scan(1.0, np.ones(10), -0.5, 0.1, 0.1, 10.0)
        w.write_raw("/tf_static", "tf2_msgs/msg/TFMessage", 0.0, b"\x00\x01\x00\x00\x07")
    assert index_log(p).mount[0] == pytest.approx(0.2)
    with pytest.raises(LogFormatError, match=r"tf_static.*mounting"):
        index_log(q)


def test_far_returns_and_huge_scans_stay_bounded(tmp_path, small_log):
    """A 1e6 m (or 1e8 m) return with range_max = inf would add free space along its whole
    beam; returns beyond [input] max_range are no-returns instead. Scans with more beams
    than [input] max_beams are refused and counted."""
    def edit(s):
        r = s.ranges.copy()
        r[5] = 1e6 if s.stamp < 1020 else 1e8
        big = np.ones(1_000_000) if abs(s.stamp - 1010.0) < 1e-6 else None
        return dataclasses.replace(s, ranges=big if big is not None else r,
                                   range_max=np.inf)

    log = tmp_path / "far.mcap"
    copy_log(small_log, log, edit_scan=edit)
    t = time.perf_counter()
    m = run_replay(log, tmp_path / "run", RunConfig())
    took = time.perf_counter() - t
    assert m["skipped"]["too_many_beams"] == 1 and m["scans"] == 399
    assert m["samples"] < 400 * 180 * 20  # ≤ ~15 m of free space per beam at 1/m
    assert took < 60 and m["auc"] >= 0.99
    mem = m["memory_mib"]  # samples at 13 bytes (float64 range, int32 beam, a bool label)
    assert mem["training_samples"] == pytest.approx(13 * m["samples"] / 2**20, abs=0.06)
    # each keyframe's 180 float64 ranges and at most 180 returns of two float64 coordinates
    assert 0 < mem["keyframe_scans"] <= m["keyframes"] * 180 * 24 / 2**20 + 0.06
    assert mem["map_sgd_state"] > 0 and mem["peak_rss"] > sum(
        v for k, v in mem.items() if k != "peak_rss")


# ---- output files and folders ----------------------------------------------------------
def test_out_onto_a_foreign_folder_is_refused_unless_overwrite(tmp_path, small_log, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    assert main(["replay", str(small_log), "--out", str(out)]) == 1
    assert "--overwrite" in _error_line(capsys) and not (out / "map.npz").exists()
    assert main(["replay", str(small_log), "--out", str(out), "--overwrite"]) == 0
    assert (out / "notes.txt").read_text() == "keep me" and (out / "map.npz").exists()


def test_a_rerun_leaves_no_stale_file_of_the_previous_run(tmp_path, small_log, capsys):
    out = tmp_path / "run"
    assert main(["replay", str(small_log), "--out", str(out)]) == 0
    assert (out / "map.npz").exists()
    broken = tmp_path / "broken.mcap"
    copy_log(small_log, broken,
             edit_scan=lambda s: dataclasses.replace(s, ranges=np.full_like(s.ranges, np.nan)))
    assert main(["replay", str(broken), "--out", str(out)]) == 1
    capsys.readouterr()
    names = {p.name for p in out.iterdir()}
    assert "map.npz" not in names and "trajectory.tum" not in names
    assert json.loads((out / "metrics.json").read_text())["scans"] == 0
    assert not [n for n in names if n.endswith(".tmp")]


def test_a_failed_convert_keeps_the_good_file(tmp_path, capsys):
    good = tmp_path / "good.clf"
    rows = ["PARAM robot_front_laser_max 80.0 1.0 host 1.0"]
    for k in range(20):
        t = 1.0 + 0.1 * k
        rows.append(f"ODOM {0.01 * k} 0 0 0.1 0 0 {t} host {t}")
        rows.append("FLASER 4 1.0 1.1 1.2 1.3 " + f"{0.01 * k} 0 0 {0.01 * k} 0 0 {t} host {t}")
    good.write_text("\n".join(rows) + "\n")
    out = tmp_path / "log.mcap"
    assert main(["convert", str(good), "--out", str(out)]) == 0
    before = out.read_bytes()
    bad = tmp_path / "bad.clf"
    bad.write_text("\n".join([*rows[:5], "FLASER 4 1.0 1.1 1.2 nope 0 0 0 0 0 0 2.0 h 2.0"]))
    assert main(["convert", str(bad), "--out", str(out)]) == 1
    assert "bad.clf:6" in _error_line(capsys)
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.clf", "good.clf", "log.mcap"]


def test_evaluate_never_writes_nan(tmp_path, small_log, capsys):
    from slam_hilbert.io.files import write_json

    out = tmp_path / "run"
    run_replay(small_log, out, RunConfig())
    before = (out / "metrics.json").read_text()
    rel = tmp_path / "nan.relations"
    rel.write_text("1001.0 1002.0 0.5 0 0 0 0 0\n1003.0 1004.0 nan 0 0 0 0 0\n")
    assert main(["evaluate", str(out), "--relations", str(rel)]) == 1
    assert "nan.relations:2" in _error_line(capsys)
    assert (out / "metrics.json").read_text() == before
    write_json(tmp_path / "m.json", {"a": float("nan"), "b": [1.0, float("inf")]})
    text = (tmp_path / "m.json").read_text()
    assert json.loads(text) == {"a": None, "b": [1.0, None]} and "NaN" not in text


def test_render_resolution_is_the_pixel_size(tmp_path, small_log, capsys):
    from PIL import Image

    out = tmp_path / "run"
    run_replay(small_log, out, RunConfig())
    sizes = {}
    for res in (0.05, 0.1):
        png = tmp_path / f"r{res}.png"
        assert main(["render", str(out / "map.npz"), "--out", str(png),
                     "--resolution", str(res)]) == 0
        sizes[res] = Image.open(png).size
    b = load_map(out / "map.npz").map_metadata_["bounds"]
    map_px = round((b[1] - b[0]) / 0.05)
    assert sizes[0.05][0] - sizes[0.1][0] == pytest.approx(map_px / 2, abs=2)
    capsys.readouterr()
    assert main(["render", str(out / "map.npz"), "--out", str(tmp_path / "noext")]) == 1
    assert "suffix" in _error_line(capsys)


def test_render_with_position_uncertainty_blurs_the_map(tmp_path, small_log, capsys):
    from slam_hilbert.viz.render2d import render_map_file

    out = tmp_path / "run"
    run_replay(small_log, out, RunConfig())
    sharp = render_map_file(out / "map.npz", tmp_path / "a.png", 0.1).prob
    assert main(["render", str(out / "map.npz"), "--out", str(tmp_path / "b.png"),
                 "--resolution", "0.1", "--position-sigma", "0.3"]) == 0
    blurred = render_map_file(out / "map.npz", tmp_path / "c.png", 0.1, 0.3).prob
    assert blurred.shape == sharp.shape
    # walls spread: fewer confidently occupied pixels, more uncertain ones
    assert (blurred > 0.9).sum() < 0.8 * (sharp > 0.9).sum()
    assert (np.abs(blurred - 0.5) < 0.2).sum() > (np.abs(sharp - 0.5) < 0.2).sum()
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["render", str(out / "map.npz"), "--out", str(tmp_path / "d.png"),
              "--position-sigma", "-1"])
    assert "must be a finite number >= 0" in capsys.readouterr().err


def test_a_map_too_large_for_the_render_resolution_is_drawn_coarser(tmp_path, small_log,
                                                                    monkeypatch):
    """An outdoor log at the default 0.05 m can exceed the picture limits (Freiburg campus:
    300 m x 280 m); the replay still finishes and draws a coarser picture within them.
    The limits are lowered here so that the small log exceeds them quickly."""
    from PIL import Image

    from slam_hilbert.viz import render2d as render

    monkeypatch.setattr(render, "MAX_IMAGE_SIDE", 1500)
    monkeypatch.setattr(render, "MAX_IMAGE_CELLS", 1_000_000)
    cfg = RunConfig()
    cfg.output.render_resolution = 0.002
    m = run_replay(small_log, tmp_path / "run", cfg)
    used = m["map_picture_resolution_m"]
    b = load_map(tmp_path / "run" / "map.npz").map_metadata_["bounds"]
    area = (b[1] - b[0]) * (b[3] - b[2])
    assert area / 0.002**2 > 1_000_000  # really too large at the configured resolution
    assert used > 0.002 and area / used**2 <= 1_000_000
    ny, nx = render.raster_shape(b, used)
    assert max(nx, ny) <= 1500 and nx * ny <= 1_000_000
    w, h = Image.open(tmp_path / "run" / "map.png").size
    assert nx < w < nx + 300 and ny < h < ny + 200  # one cell per pixel, plus margins


# ---- CARMEN ----------------------------------------------------------------------------
def _flaser(n_declared: int, n_values: int, t: float = 1.0) -> str:
    ranges = " ".join("2.0" for _ in range(n_values))
    return f"FLASER {n_declared} {ranges} 0 0 0 0 0 0 {t} host {t}"


@pytest.mark.parametrize(("declared", "values"), [(179, 180), (170, 180), (181, 180)])
def test_carmen_beam_counts_must_match_the_line(tmp_path, declared, values):
    p = tmp_path / "c.log"
    p.write_text(_flaser(180, 180) + "\n" + _flaser(declared, values, 2.0) + "\n")
    with pytest.raises(LogFormatError, match=rf"c\.log:2: FLASER declares {declared} beams"):
        read_carmen(p)


def test_carmen_params_and_unknown_lines(tmp_path, capsys):
    p = tmp_path / "c.log"
    p.write_text("PARAM robot_front_laser_max far 1 host 1\n" + _flaser(180, 180) + "\n")
    with pytest.raises(LogFormatError, match=r"c\.log:1: PARAM robot_front_laser_max"):
        read_carmen(p)
    q = tmp_path / "d.log"
    q.write_text("NEFF 1 2 3\nSYNC 1\nNEFF 4\n" + "\n".join(
        f"ODOM 0 0 0 0 0 0 {t} host {t}\n" + _flaser(180, 180, t) for t in (1.0, 2.0)))
    assert dict(read_carmen(q).skipped) == {"NEFF": 2, "SYNC": 1}
    assert main(["convert", str(q), "--out", str(tmp_path / "d.mcap")]) == 0
    assert "2 NEFF, 1 SYNC" in capsys.readouterr().out


# ---- installs without a writable package folder ------------------------------------------
@pytest.mark.skipif(shutil.which("unshare") is None, reason="needs unshare(1)")
def test_commands_run_from_a_read_only_install(tmp_path):
    """Neither the package folder nor $HOME writable (a read-only install, a container
    user): compiled kernels are cached elsewhere or not at all; commands still run."""
    import slam_hilbert

    ro = tmp_path / "ro"
    shutil.copytree(Path(slam_hilbert.__file__).parent, ro / "slam_hilbert",
                    ignore=shutil.ignore_patterns("__pycache__"))
    script = (f"mount --bind {ro} {ro} && mount -o remount,ro,bind {ro} && "
              f"{sys.executable} -m slam_hilbert simulate --out {tmp_path}/s.mcap "
              "--duration 5")
    env = {**os.environ, "HOME": str(ro), "PYTHONPATH": str(ro), "TMPDIR": str(ro)}
    env.pop("NUMBA_CACHE_DIR", None)
    r = subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c", script],
                       env=env, capture_output=True, text=True, cwd=tmp_path)
    if "mount" in r.stderr and r.returncode != 0 and "slam" not in r.stderr:
        pytest.skip(f"cannot make a read-only mount here: {r.stderr.strip()}")
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr and (tmp_path / "s.mcap").stat().st_size > 0


def test_a_replay_with_tiled_nystroem_features_maps_saves_and_renders(tmp_path, small_log):
    """``[features] kind = "nystroem_tiled"`` end to end: SLAM replay (Gaussian-input
    adaptation under ``distribution = "auto"``), the map scored against the simulator's
    world, saved, reloaded bit for bit, and rendered, also without stored bounds."""
    from slam_hilbert.features import TiledNystroemFeatures
    from slam_hilbert.viz.render2d import render_map_file

    cfg = RunConfig()
    cfg.features.kind = "nystroem_tiled"
    out = tmp_path / "run"
    m = run_replay(small_log, out, cfg)
    assert m["auc"] > 0.97
    hmap = load_map(out / "map.npz")
    assert isinstance(hmap.features, TiledNystroemFeatures)
    assert "nystroem_tiled" in (out / "config.toml").read_text()
    raster = render_map_file(out / "map.npz", tmp_path / "r.png", 0.1)
    assert raster.prob.max() > 0.9 and raster.prob.min() < 0.1
    hmap.map_metadata_.pop("bounds")
    hmap.save(tmp_path / "nobounds.npz")
    assert render_map_file(tmp_path / "nobounds.npz", tmp_path / "r2.png", 0.2).prob.size > 0


def test_the_blurred_render_is_the_exact_predictive_occupancy(tmp_path, small_log):
    """The filtered log-odds raster equals the expectation E[f(x + u)] of each pixel —
    a 20,000-sample Monte Carlo average — within 0.01 (the per-point quadrature is off by
    ~0.013 there), and a wide σ renders in seconds, not minutes."""
    from slam_hilbert.viz.render2d import blurred_raster, saved_map_bounds

    out = tmp_path / "run"
    run_replay(small_log, out, RunConfig())
    hmap = load_map(out / "map.npz")
    b = saved_map_bounds(hmap, out / "map.npz")
    raster = blurred_raster(hmap, b, 0.1, 0.3)
    rng = np.random.default_rng(0)
    rows = rng.integers(0, raster.prob.shape[0], 40)
    cols = rng.integers(0, raster.prob.shape[1], 40)
    X = np.column_stack([b[0] + (cols + 0.5) * 0.1, b[2] + (rows + 0.5) * 0.1])
    U = rng.normal(0.0, 0.3, (20000, 2))
    mc = 1.0 / (1.0 + np.exp(-np.array([hmap.log_odds(x + U).mean() for x in X])))
    assert np.abs(raster.prob[rows, cols] - mc).max() < 0.01
    assert np.ptp(mc) > 0.3  # the probes see walls and free space, not just 0.5
    t = time.perf_counter()
    wide = blurred_raster(hmap, b, 0.1, 5.0)
    assert time.perf_counter() - t < 30 and np.abs(wide.prob - 0.5).max() < 0.45


def test_a_truncated_log_is_named_once_with_where_it_stops(tmp_path, small_log, capsys,
                                                           caplog):
    """Cut part-way: one warning naming the byte and the error type, the summary says the
    log ends early, metrics say so; cut before any channel record: exit 1 saying the file
    ends early (not 'no LaserScan channel')."""
    import logging

    data = small_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with caplog.at_level(logging.WARNING, logger="slam_hilbert"):
        assert main(["replay", str(cut), "--out", str(tmp_path / "r")]) == 0
    warned = [r.getMessage() for r in caplog.records if "ends early" in r.getMessage()]
    assert len(warned) == 1 and f"of {len(data) // 2:,}" in warned[0], warned
    assert "()" not in warned[0]
    out = capsys.readouterr().out
    assert "ends early (truncated or damaged)" in out
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert m["log_truncated"] and 0 < m["scans"] < 400
    head = tmp_path / "head.mcap"
    head.write_bytes(data[:40])
    assert main(["replay", str(head), "--out", str(tmp_path / "h")]) == 1
    err = _error_line(capsys)
    assert "ends early" in err and "before any sensor_msgs/msg/LaserScan channel" in err


def test_a_replay_reads_the_scans_of_its_log_once(tmp_path, small_log, monkeypatch):
    """The odometry offset estimate and the replay share one read of the file (the
    estimate's scans are kept for the replay): the same outputs as two reads."""
    import slam_hilbert.io.mcap_reader as reader

    reads = []
    original = reader.iter_messages

    def counted(*args, **kwargs):
        reads.append(args[0])
        yield from original(*args, **kwargs)

    monkeypatch.setattr(reader, "iter_messages", counted)
    once = run_replay(small_log, tmp_path / "once", RunConfig())
    assert len(reads) == 1
    monkeypatch.setattr(reader.ScanCache, "take", lambda self: None)  # no cache: two reads
    twice = run_replay(small_log, tmp_path / "twice", RunConfig())
    assert len(reads) == 3
    assert (tmp_path / "once" / "trajectory.tum").read_bytes() == (
        tmp_path / "twice" / "trajectory.tum").read_bytes()
    assert once["odom_time_offset_s"] == twice["odom_time_offset_s"]
