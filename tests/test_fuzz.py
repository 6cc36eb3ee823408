"""Property-based fuzzing of every input the commands read: MCAP bytes, CDR payloads,
CARMEN lines, TOML configurations and map files. The contract: a successful run whose
metrics account for every scan message, or exit 1 with one line — never a traceback, never
exit 0 with a map built from garbage. Example counts are bounded (and derandomised) so
the default test run stays short."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from worlds import copy_log

from slam_hilbert import HilbertMap, SparseFeatures, load_map
from slam_hilbert.cli.main import main
from slam_hilbert.config import RunConfig, config_from_dict, to_toml
from slam_hilbert.errors import ConfigError, LogFormatError, SlamHilbertError
from slam_hilbert.io.carmen import read_carmen
from slam_hilbert.io.ros2_msgs import (
    decode_laser_scan,
    decode_odometry,
    decode_tf,
    encode_laser_scan,
    encode_odometry,
    encode_tf,
)
from slam_hilbert.sim.world2d import SimConfig, simulate

FAST = settings(max_examples=200, deadline=None, derandomize=True)
SLOW = settings(max_examples=12, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])

# scan-message skip reasons (metrics.json "skipped"): with the scans used they account for
# every scan message of a log read to its end
SCAN_REASONS = ("undecodable_scan", "empty_scan", "bad_angle_increment",
                "beam_count_does_not_match_angles", "no_valid_range",
                "outside_odometry_time_span", "inside_odometry_gap",
                "out_of_order_beyond_reorder_window", "duplicate_scan_stamp", "too_many_beams")


def _mutate(data: bytes, edits: list[tuple[int, int]], cut: float | None) -> bytes:
    out = bytearray(data)
    for pos, value in edits:
        out[pos % len(out)] = value
    if cut is not None:
        out = out[: int(cut * len(out))]
    return bytes(out)


EDITS = st.lists(st.tuples(st.integers(0, 1 << 30), st.integers(0, 255)), max_size=8)
CUT = st.none() | st.floats(0.0, 1.0)


# ---- CDR payloads ------------------------------------------------------------------------
PAYLOADS = [
    (decode_laser_scan, encode_laser_scan(12.5, "laser", -1.0, 0.01, 0.1, 30.0,
                                          np.linspace(1, 3, 200))),
    (decode_odometry, encode_odometry(3.0, "odom", "base_link", np.array([1.0, 2.0, 0.3]),
                                      (0.2, 0.1))),
    (decode_tf, encode_tf([(1.0, "base_link", "laser", np.array([0.2, 0.0, 0.0]))])),
]


@FAST
@given(which=st.integers(0, 2), edits=EDITS, cut=CUT)
def test_damaged_cdr_payloads_decode_or_raise_a_named_error(which, edits, cut):
    decode, payload = PAYLOADS[which]
    try:
        decode(_mutate(payload, edits, cut), "fuzzed")
    except LogFormatError as exc:
        assert "fuzzed" in str(exc)


@FAST
@given(data=st.binary(max_size=300))
def test_random_bytes_as_cdr(data):
    for decode, _ in PAYLOADS:
        try:
            decode(data, "random")
        except LogFormatError:
            pass


# ---- CARMEN lines --------------------------------------------------------------------------
def _carmen_lines() -> list[str]:
    lines = ["PARAM robot_front_laser_max 80.0 1.0 host 1.0"]
    for k in range(6):
        t = 1.0 + 0.1 * k
        ranges = " ".join(f"{1.0 + 0.01 * b:.2f}" for b in range(8))
        lines.append(f"ODOM {0.05 * k:.2f} 0 0 0.5 0 0 {t:.1f} host {t:.1f}")
        lines.append(f"FLASER 8 {ranges} {0.05 * k:.2f} 0 0 {0.05 * k:.2f} 0 0 {t:.1f} host "
                     f"{t:.1f}")
    return lines


TOKENS = st.sampled_from(["", "x", "nan", "inf", "-1", "0", "1e309", "180", "FLASER",
                          "ODOM", "PARAM", "#", "ROBOTLASER1", "3.5", "-0", "1e-320"])


@settings(max_examples=150, deadline=None, derandomize=True)
@given(line=st.integers(0, 12), op=st.sampled_from(["replace", "delete", "insert", "cut"]),
       at=st.integers(0, 30), token=TOKENS)
def test_damaged_carmen_lines_parse_or_name_the_line(tmp_path_factory, line, op, at, token):
    lines = _carmen_lines()
    tok = lines[line].split()
    i = at % len(tok)
    if op == "replace":
        tok[i] = token
    elif op == "delete":
        del tok[i]
    elif op == "insert":
        tok.insert(i, token)
    else:
        tok = tok[:i]
    lines[line] = " ".join(tok)
    path = tmp_path_factory.mktemp("carmen") / "f.log"
    path.write_text("\n".join(lines) + "\n")
    try:
        log = read_carmen(path)
    except LogFormatError as exc:
        assert f"f.log:{line + 1}" in str(exc) or "f.log" in str(exc)
        return
    # what parses is what the lines say: one scan per laser line, its declared beams
    assert len(log.scans) == sum(ln.split()[:1] == ["FLASER"] for ln in lines)
    for s in log.scans:
        assert len(s.ranges) == int(lines[s.line - 1].split()[1])


# ---- TOML configurations ---------------------------------------------------------------------
SECTIONS = [f.name for f in RunConfig.__dataclass_fields__.values()] + ["slam", "bogus"]
KEYS = sorted({k for section in (RunConfig().to_dict().values()) if isinstance(section, dict)
               for k in section} | {"loop_radius", "adapt", "nonsense"})
VALUES = (st.integers(-10, 10**6) | st.floats(allow_nan=True, allow_infinity=True)
          | st.booleans() | st.sampled_from(["auto", "cauchy", "sparse", "rebuild", "x", ""])
          | st.lists(st.floats(-1, 1), max_size=4))


@FAST
@given(data=st.dictionaries(st.sampled_from(SECTIONS),
                            st.dictionaries(st.sampled_from(KEYS), VALUES, max_size=4)
                            | VALUES, max_size=4))
def test_random_configs_load_or_name_the_key(data):
    try:
        cfg = config_from_dict(data)
    except ConfigError as exc:
        assert str(exc).startswith("config ") and "\n" not in str(exc)
        return
    assert config_from_dict(tomllib.loads(to_toml(cfg.to_dict()))) == cfg


# ---- map files -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def map_bytes(tmp_path_factory) -> bytes:
    rng = np.random.default_rng(0)
    X = rng.uniform(-3, 3, (3000, 2))
    y = (np.hypot(*X.T) < 1.5).astype(float)
    m = HilbertMap(SparseFeatures()).fit(X, y, epochs=1)
    path = tmp_path_factory.mktemp("map") / "m.npz"
    m.save(path, extra={"bounds": (-3.0, 3.0, -3.0, 3.0)})
    return path.read_bytes()


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=EDITS, cut=CUT)
def test_damaged_map_files_load_or_fail_cleanly(tmp_path_factory, map_bytes, capsys, edits,
                                                cut):
    d = tmp_path_factory.mktemp("m")
    path = d / "m.npz"
    path.write_bytes(_mutate(map_bytes, edits, cut))
    try:
        hmap = load_map(path)
    except SlamHilbertError as exc:
        assert "m.npz" in str(exc)
    else:
        p = hmap.occupancy(np.random.default_rng(1).uniform(-3, 3, (200, 2)))
        assert np.all((p >= 0) & (p <= 1))
    rc = main(["render", str(path), "--out", str(d / "r.png"), "--resolution", "0.1"])
    err = capsys.readouterr().err
    assert rc in (0, 1) and "Traceback" not in err
    assert rc == 0 or err.strip().count("\n") == 0


# ---- MCAP logs, end to end -------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_log(tmp_path_factory):
    """12 s of the simulated office, uncompressed so that damage reaches the payloads."""
    d = tmp_path_factory.mktemp("fuzzlog")
    info = simulate(d / "sim.mcap", SimConfig(seed=2, duration=12.0))
    copy_log(d / "sim.mcap", d / "tiny.mcap", compress=False, chunk_size=1 << 14)
    return (d / "tiny.mcap").read_bytes(), info["scans"]


@pytest.mark.slow
@SLOW
@given(edits=EDITS, cut=CUT)
def test_damaged_logs_replay_with_every_scan_accounted_or_exit_1(tmp_path_factory, tiny_log,
                                                                 capsys, edits, cut):
    data, n_scans = tiny_log
    d = tmp_path_factory.mktemp("run")
    log = d / "log.mcap"
    log.write_bytes(_mutate(data, edits, cut))
    rc = main(["replay", str(log), "--out", str(d / "out")])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    if rc == 1:
        assert err.strip().splitlines()[-1].startswith("slam-hilbert: error:")
        return
    assert rc == 0
    m = json.loads((d / "out" / "metrics.json").read_text())
    accounted = m["scans"] + sum(m["skipped"].get(r, 0) for r in SCAN_REASONS)
    assert accounted <= n_scans and (m["log_truncated"] or accounted == n_scans)
    assert m["scans"] >= 1
    if "auc" in m:  # what was mapped is the true world, not garbage
        assert m["auc"] >= 0.9


# ---- transform trees ---------------------------------------------------------------------
FRAMES = ("map", "odom", "base_link", "lidar", "imu")
EDGE = st.tuples(st.sampled_from(FRAMES), st.sampled_from(FRAMES), st.booleans(),
                 st.floats(0.0, 10.0), st.floats(-np.pi, np.pi),
                 st.sampled_from([0.0, 1.0, np.nan, np.inf]))


@settings(max_examples=150, deadline=None, derandomize=True)
@given(edges=st.lists(EDGE, max_size=10), t=st.floats(-1.0, 12.0))
def test_any_transform_tree_answers_lookups_without_looping(edges, t):
    """Random edges among five frames (cycles, two parents, self edges, NaN): adding
    either works or is a named error; every lookup returns None or a rigid transform whose
    inverse is the reverse lookup; ``root`` returns or names the cycle. Never loops."""
    from slam_hilbert.geometry.se3 import euler_to_quaternion
    from slam_hilbert.io.cloud_log import TransformTree

    tree = TransformTree()
    for parent, child, static, stamp, yaw, scale in edges:
        try:
            tree.add(stamp, parent, child, np.array([scale, 0.5, 0.0]) * 1.0,
                     euler_to_quaternion(0.0, 0.0, yaw), static=static)
        except LogFormatError as exc:
            assert "transform" in str(exc) or "parents" in str(exc)
    for a in FRAMES:
        try:
            tree.root(a)
        except LogFormatError as exc:
            assert "cycle" in str(exc)
        for b in FRAMES:
            T = tree.lookup(a, b, t)
            if T is None:
                continue
            assert np.isfinite(T).all()
            np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
            back = tree.lookup(b, a, t)
            assert back is not None
            np.testing.assert_allclose(T @ back, np.eye(4), atol=1e-9)


# ---- PointCloud2 layouts -----------------------------------------------------------------
@FAST
@given(n=st.integers(0, 40), dtype=st.sampled_from(["f4", "f8"]), height=st.sampled_from([1, 2]),
       big=st.booleans(), padding=st.integers(0, 9), extra=st.sampled_from(
           [{}, {"intensity": "f4"}, {"ring": "u2", "t": "f8"}]), nan_rows=st.integers(0, 5),
       edits=EDITS, cut=CUT)
def test_point_cloud2_layouts_round_trip_and_damage_is_named(n, dtype, height, big, padding,
                                                            extra, nan_rows, edits, cut):
    from slam_hilbert.io.pointcloud2 import decode_point_cloud2, encode_point_cloud2

    n -= n % height
    rng = np.random.default_rng(n)
    pts = rng.uniform(-50, 50, (n, 3))
    pts[: min(nan_rows, n), 1] = np.nan
    fields = {k: rng.uniform(0, 100, n).astype(v) for k, v in extra.items()}
    data = encode_point_cloud2(4.5, "lidar", pts, fields, dtype, height, big, padding)
    msg = decode_point_cloud2(data, "fuzzed")
    finite = np.isfinite(pts).all(axis=1)
    tol = 1e-4 if dtype == "f4" else 0
    np.testing.assert_allclose(msg.points, pts[finite], atol=tol * 50)
    assert msg.non_finite == (~finite).sum() and msg.stamp == 4.5
    try:  # any damage: decoded (some points) or one named error
        out = decode_point_cloud2(_mutate(data, edits, cut), "fuzzed")
        assert out.points.shape[1] == 3 and np.isfinite(out.points).all()
    except LogFormatError as exc:
        assert "fuzzed" in str(exc)


# ---- render / export / batch arguments ---------------------------------------------------
@pytest.fixture(scope="module")
def small_map(tmp_path_factory):
    from worlds import disc_world

    d = tmp_path_factory.mktemp("argmap")
    HilbertMap().fit(*disc_world(3000, 0), epochs=1).save(
        d / "map.npz", extra={"bounds": (-5.0, 5.0, -5.0, 5.0)})
    return d / "map.npz"


NUMBER = st.sampled_from(["0", "-1", "1e-9", "0.005", "0.05", "0.3", "2", "1e9", "inf",
                          "nan", "abc", "1e308"])


@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(command=st.sampled_from(["render", "export-pgm", "export-bt"]), resolution=NUMBER,
       sigma=NUMBER, suffix=st.sampled_from([".png", ".pgm", ".bt", ".txt", ".svg", ""]))
def test_render_and_export_arguments_give_a_file_or_one_line(tmp_path_factory, small_map,
                                                             capsys, command, resolution,
                                                             sigma, suffix):
    import time

    out = tmp_path_factory.mktemp("args") / f"out{suffix}"
    if command == "render":
        argv = ["render", str(small_map), "--out", str(out), "--resolution", resolution,
                "--position-sigma", sigma]
    else:
        argv = ["export", str(small_map), "--" + command.split("-")[1], str(out),
                "--resolution", resolution]
    t = time.perf_counter()
    try:
        rc = main(argv)
    except SystemExit as stop:  # argparse: a value it refuses, exit 2 with the option
        assert stop.code == 2
        assert "--" in capsys.readouterr().err
        return
    err = capsys.readouterr().err.strip()
    assert time.perf_counter() - t < 60
    if rc == 0:
        assert out.is_file() and out.stat().st_size > 0
    else:
        assert rc == 1 and err.startswith("slam-hilbert: error:") and err.count("\n") == 0
        assert not out.exists()


BOUNDS = st.one_of(
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), max_size=7),
    st.sampled_from([None, "abc", [], ["0", "1", "2", "3"], [[0, 1], [2, 3]], 7,
                     [5.0, -5.0, 5.0, -5.0], [-5.0, 5.0, -5.0, 5.0, 0.0, 1.0], True]))


@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(bounds=BOUNDS, command=st.sampled_from(["render", "export-pgm", "export-bt"]))
def test_map_files_whose_bounds_lie_render_and_export_or_fail_in_one_line(
        tmp_path_factory, small_map, capsys, bounds, command):
    """The stored bounds of a map file are metadata anyone can write: NaN, short, text,
    nested, inverted, or of the other dimension. The map's own weights then give the
    extent (with a warning), or the command says in one line why it cannot."""
    d = tmp_path_factory.mktemp("lying")
    hmap = load_map(small_map)
    hmap.save(d / "map.npz", extra={} if bounds is None else {"bounds": bounds})
    out = d / ("out.png" if command == "render" else
               "out.pgm" if command == "export-pgm" else "out.bt")
    argv = (["render", str(d / "map.npz"), "--out", str(out)] if command == "render" else
            ["export", str(d / "map.npz"), "--" + command.split("-")[1], str(out)])
    rc = main(argv)
    err = [line for line in capsys.readouterr().err.splitlines()
           if not line.startswith(("WARNING", "render:", "export:"))]
    assert "Traceback" not in "\n".join(err)
    if rc == 0:
        assert out.is_file() and out.stat().st_size > 0 and not err
    else:
        assert rc == 1 and len(err) == 1 and err[0].startswith("slam-hilbert: error:"), err


MALFORMED_ADDRESS = st.sampled_from(["tcp://", "tcp://:", "tcp://[::1", "http://127.0.0.1:1",
                                     "127.0.0.1", "tcp://127.0.0.1:x", "tcp://127.0.0.1:-5",
                                     "::", "ucx", "tcp://127.0.0.1:99999", ""])


@SLOW
@given(workers=st.sampled_from(["1", "0", "-1", "x", "1.5", "999999999999"]),
       scheduler=st.none() | MALFORMED_ADDRESS)
def test_batch_arguments_are_checked_before_any_work(tmp_path_factory, capsys, workers,
                                                     scheduler):
    """Worker counts and scheduler addresses that cannot work: exit 2 (argparse) or one
    line, in seconds, before a cluster starts or a log is read (the log here is absent,
    so reaching it would be a different error)."""
    pytest.importorskip("distributed")
    import time

    d = tmp_path_factory.mktemp("bargs")
    argv = ["batch", str(d / "absent.mcap"), "--out", str(d / "b"), "--workers", workers]
    if scheduler is not None:
        argv += ["--scheduler", scheduler]
    elif workers == "1":  # a valid local batch would start a cluster: not this test's case
        argv[-1] = "0"
    t = time.perf_counter()
    try:
        rc = main(argv)
    except SystemExit as stop:
        assert stop.code == 2 and "--workers" in capsys.readouterr().err
        return
    err = capsys.readouterr().err.strip()
    assert rc == 1 and err.count("\n") == 0, err
    assert ("--scheduler" in err) if scheduler is not None else ("--workers" in err), err
    assert time.perf_counter() - t < 15


# ---- far from the origin ------------------------------------------------------------------
@settings(max_examples=15, deadline=None, derandomize=True)
@given(offset=st.tuples(st.floats(-1e7, 1e7), st.floats(-1e7, 1e7), st.floats(-1e4, 1e4)),
       radius=st.sampled_from([0.05, 0.5, 2.0]), dim=st.sampled_from([2, 3]))
def test_a_map_anywhere_on_earth_answers_as_at_home(offset, radius, dim):
    """UTM and ECEF coordinates reach 10,000 km: a map trained there answers its queries
    as the same map near (0, 0) does, up to the float rounding of the coordinates."""
    rng = np.random.default_rng(0)
    X = rng.uniform(-3.0, 3.0, (3000, dim))
    y = (np.linalg.norm(X[:, :2], axis=1) > 2.0).astype(float)
    o = np.array(offset[:dim])
    home = HilbertMap(SparseFeatures(radius=radius), random_state=0).partial_fit(X, y)
    far = HilbertMap(SparseFeatures(radius=radius), random_state=0).partial_fit(X + o, y)
    Q = rng.uniform(-3.0, 3.0, (500, dim))
    # the far map's lattice sits on its own 1 km grid: compare maps, not weights
    diff = np.abs(far.occupancy(Q + o) - home.occupancy(Q))
    assert np.median(diff) < 0.05 and np.quantile(diff, 0.9) < 0.2
    assert (far.features.origin_ is not None) == (np.abs(X + o).max() > 1e5)
