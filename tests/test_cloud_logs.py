"""3D observations and logs: SE(3) and the transform tree, ray sampling, point-cloud
files, a tilted and offset lidar placed by TF, odometry as the pose source, and the 3D
replay against the simulated world's true occupancy."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from slam_hilbert.cli.main import main
from slam_hilbert.errors import LogFormatError
from slam_hilbert.geometry.se3 import (
    apply,
    euler_to_quaternion,
    interpolate_transform,
    invert,
    make_transform,
    matrix_to_quaternion,
    quaternion_to_matrix,
)
from slam_hilbert.io.cloud_files import read_ply, read_point_file, write_ply
from slam_hilbert.io.cloud_log import TransformTree, index_cloud_log, read_clouds
from slam_hilbert.io.mcap_writer import LogWriter
from slam_hilbert.io.tum import read_tum
from slam_hilbert.maps.hilbert_map import load_map
from slam_hilbert.sensors.cloud import (
    CloudSamplingConfig,
    deskewed,
    ray_samples,
    voxel_downsample,
)
from slam_hilbert.sim.world3d import LidarSimConfig, simulate_3d, warehouse_world

TILTED = LidarSimConfig(duration=12.0, mount_xyz=(0.3, 0.1, 0.8),
                        mount_rpy=(np.radians(6.0), np.radians(20.0), np.radians(30.0)),
                        azimuths=180, scan_rate=2.0)


def _rot(axis: int, a: float) -> np.ndarray:
    """Rotation by ``a`` about axis 0, 1 or 2 (right-handed)."""
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def test_quaternions_follow_ros_rpy_and_round_trip():
    r, p, y = 0.3, -0.4, 2.0
    R = quaternion_to_matrix(euler_to_quaternion(r, p, y))
    np.testing.assert_allclose(R, _rot(2, y) @ _rot(1, p) @ _rot(0, r), atol=1e-12)
    for q in np.random.default_rng(0).normal(size=(20, 4)):
        q /= np.linalg.norm(q)
        q = q if q[3] >= 0 else -q
        np.testing.assert_allclose(matrix_to_quaternion(quaternion_to_matrix(q)), q, atol=1e-12)


def test_transform_tree_chains_and_interpolates():
    tree = TransformTree()
    qz = lambda a: np.array([0, 0, np.sin(a / 2), np.cos(a / 2)])  # noqa: E731
    tree.add(0.0, "map", "odom", np.array([1.0, 0, 0]), qz(0.0))
    tree.add(2.0, "map", "odom", np.array([3.0, 0, 0]), qz(np.pi / 2))
    tree.add(0.0, "odom", "base_link", np.array([0, 2.0, 0]), qz(0.0), static=True)
    tree.add(0.0, "base_link", "lidar", np.array([0, 0, 1.0]), euler_to_quaternion(0, 0.5, 0),
             static=True)
    T = tree.lookup("map", "lidar", 1.0)
    expect = (make_transform([2.0, 0, 0], qz(np.pi / 4)) @ make_transform([0, 2.0, 0], qz(0))
              @ make_transform([0, 0, 1.0], euler_to_quaternion(0, 0.5, 0)))
    np.testing.assert_allclose(T, expect, atol=1e-12)
    np.testing.assert_allclose(tree.lookup("lidar", "map", 1.0), invert(expect), atol=1e-12)
    assert tree.lookup("map", "lidar", 2.5) is None  # past the dynamic edge
    assert tree.root("lidar") == "map"
    with pytest.raises(LogFormatError, match="two parents"):
        tree.add(0.0, "map", "base_link", np.zeros(3), qz(0))
    assert interpolate_transform(5.0, np.array([1.0]), np.zeros((1, 3)),
                                 np.array([[0, 0, 0, 1.0]])) is not None


def test_ray_samples_follow_the_sampling_rules():
    pts = np.array([[10.0, 0, 0], [0, 0, 4.0], [0.0, 0.01, 0], [0.0, -500.0, 0]])
    pose = make_transform([1.0, 2.0, 3.0], euler_to_quaternion(0, 0, np.pi / 2))
    cfg = CloudSamplingConfig(free_per_metre=50.0, hit_margin=0.1, no_return_length=2.0,
                              max_range=100.0)
    X, y, counts = ray_samples(pts, pose, cfg, np.random.default_rng(0))
    assert counts == {"too_close": 1, "no_return": 1}
    np.testing.assert_allclose(X[y == 1], apply(pose, pts[:2]), atol=1e-12)
    free = X[y == 0]
    d = np.linalg.norm(free - pose[:3, 3], axis=1)
    assert abs(len(free) - 50 * (9.9 + 3.9 + 2.0)) < 40  # counts per metre, rounded at random
    assert d.max() < 9.9 + 1e-9
    # the no-return ray (world direction +x after the yaw) is free up to 2 m only
    along_x = free[(np.abs(free[:, 1] - 2.0) < 1e-9) & (np.abs(free[:, 2] - 3.0) < 1e-9)]
    assert 80 < len(along_x) < 120 and along_x[:, 0].max() - 1.0 <= 2.0 + 1e-9


def test_voxel_downsample_keeps_one_centroid_per_voxel():
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.05, 0.07], [0.51, 0.0, 0.0]])
    out = voxel_downsample(pts, 0.1)
    np.testing.assert_allclose(out, [[0.02, 0.03, 0.04], [0.51, 0.0, 0.0]])
    assert voxel_downsample(pts, 0.0) is pts


def test_deskew_moves_each_point_by_the_exact_motion_at_its_time():
    """Each point is carried by exp(ω t) and v t of its own time (Rodrigues, checked against
    SciPy's rotation vectors); a sweep without rotation is only translated."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(5)
    pts, t = rng.normal(scale=10.0, size=(2000, 3)), rng.uniform(0.0, 0.1, 2000)
    omega, v = np.array([0.3, -0.2, 1.5]), np.array([1.0, 0.2, 0.0])
    truth = Rotation.from_rotvec(t[:, None] * omega).apply(pts) + t[:, None] * v
    assert np.abs(deskewed(pts, t, omega, v) - truth).max() < 1e-12
    assert np.abs(deskewed(pts, t, np.zeros(3), v) - (pts + t[:, None] * v)).max() < 1e-12


def test_point_files_text_and_ply(tmp_path):
    pts = np.random.default_rng(1).normal(size=(50, 3)).astype(np.float32).astype(float)
    lines = "".join(f"{float(a)!r} {float(b)!r} {float(c)!r}\n" for a, b, c in pts)
    (tmp_path / "s.dat").write_text("# x y z\n" + lines + "\n")
    np.testing.assert_array_equal(read_point_file(tmp_path / "s.dat"), pts)
    for binary in (True, False):
        write_ply(tmp_path / "s.ply", pts, binary=binary)
        np.testing.assert_allclose(read_point_file(tmp_path / "s.ply"), pts, atol=1e-5)
    # a big-endian PLY with doubles and an extra property, written by hand
    head = (b"ply\nformat binary_big_endian 1.0\ncomment made by hand\nelement vertex 2\n"
            b"property double x\nproperty uchar intensity\nproperty double y\n"
            b"property double z\nend_header\n")
    body = b"".join(np.array(x, ">f8").tobytes() + bytes([7]) + np.array(y, ">f8").tobytes()
                    + np.array(z, ">f8").tobytes() for x, y, z in pts[:2])
    (tmp_path / "b.ply").write_bytes(head + body)
    np.testing.assert_array_equal(read_ply(tmp_path / "b.ply"), pts[:2])
    (tmp_path / "bad.dat").write_text("1 2 three\n")
    with pytest.raises(LogFormatError, match="x y z"):
        read_point_file(tmp_path / "bad.dat")


@pytest.fixture(scope="module")
def tilted_log(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("sim3d") / "tilted.mcap"
    simulate_3d(path, TILTED)
    return path


def test_a_tilted_offset_lidar_is_placed_by_tf(tilted_log):
    """The returns, placed by map → odom → base_link → lidar, lie on the true surfaces (to
    the range noise); ignoring the mount's tilt puts them decimetres off."""
    idx = index_cloud_log(tilted_log)
    assert idx.pose_source == "tf"
    world = warehouse_world()
    errs, untilted = [], []
    for rec in read_clouds(tilted_log, idx):
        errs.append(np.abs(world.signed_distance(apply(rec.sensor_pose, rec.points))))
        wrong = rec.base_pose @ make_transform(TILTED.mount_xyz, [0, 0, 0, 1.0])
        untilted.append(np.abs(world.signed_distance(apply(wrong, rec.points))))
    errs, untilted = np.concatenate(errs), np.concatenate(untilted)
    assert np.median(errs) < 0.01 and np.quantile(errs, 0.95) < 0.03
    assert np.median(untilted) > 0.1


def test_odometry_places_clouds_when_tf_has_no_moving_edge(tmp_path):
    """A log with /odom and /tf_static only: base_link's pose comes from the odometry."""
    world = warehouse_world()
    rng = np.random.default_rng(0)
    q_mount = euler_to_quaternion(0.0, 0.2, 0.0)
    mount = make_transform([0.1, 0.0, 0.7], q_mount)
    dirs = rng.normal(size=(400, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    path = tmp_path / "odom3d.mcap"
    with LogWriter(path) as w:
        w.write_tf3d(0.0, "base_link", "lidar", mount[:3, 3], q_mount, topic="/tf_static")
        for k in range(11):
            t = 10.0 + 0.5 * k
            pose7 = np.array([3.0 + 0.3 * k, 3.0, 0.0, 0, 0, np.sin(0.05 * k), np.cos(0.05 * k)])
            w.write_odometry(t, pose7)
            if k % 2 and k < 10:  # a cloud half-way to the next odometry message
                h = k + 0.5
                T = make_transform([3.0 + 0.3 * h, 3.0, 0.0],
                                   [0, 0, np.sin(0.05 * h), np.cos(0.05 * h)]) @ mount
                r = world.raycast(T[:3, 3], dirs @ T[:3, :3].T, 30.0)
                w.write_cloud(t + 0.25, dirs * r[:, None])  # between two odometry stamps
    idx = index_cloud_log(path)
    assert idx.pose_source.startswith("odometry")
    recs = list(read_clouds(path, idx))
    assert len(recs) == 5  # k = 1, 3, 5, 7, 9
    for rec in recs:
        assert np.abs(world.signed_distance(apply(rec.sensor_pose, rec.points))).max() < 0.02


def test_3d_replay_with_given_poses_maps_the_true_world(tilted_log, tmp_path):
    out = tmp_path / "run"
    assert main(["replay", str(tilted_log), "--out", str(out), "--poses", "given"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["dimension"] == 3 and metrics["scans"] == 24
    assert metrics["auc"] >= 0.98
    hmap = load_map(out / "map.npz")
    assert hmap.features.dim_ == 3 and len(hmap.map_metadata_["bounds"]) == 6
    # the trajectory is base_link's true 3D path (the log's TF is the ground truth)
    t, poses = read_tum(out / "trajectory.tum")
    idx = index_cloud_log(tilted_log)
    gt = np.array([np.interp(t, idx.ground_truth_times, idx.ground_truth_poses[:, i])
                   for i in range(2)]).T
    np.testing.assert_allclose(poses[:, :2], gt, atol=1e-3)
    schemas = json.loads((Path(__file__).parent / "data" / "foxglove_schemas.json").read_text())
    seen = set()
    with open(out / "map.mcap", "rb") as fh:
        for schema, _ch, msg in make_reader(fh).iter_messages():
            body = json.loads(msg.data)
            jsonschema.validate(body, schemas[schema.name])
            seen.add(schema.name)
            if schema.name == "foxglove.PointCloud":
                cells = np.frombuffer(base64.b64decode(body["data"]), "<f4").reshape(-1, 4)
                assert len(cells) > 1000 and (cells[:, 3] > 0.5).all()
                # occupied cells lie on the world's surfaces
                d = warehouse_world().signed_distance(cells[:, :3].astype(float))
                assert np.median(np.abs(d)) < 0.15
    assert seen == {"foxglove.PointCloud", "foxglove.PosesInFrame"}
    assert (out / "map.png").stat().st_size > 10_000


def test_a_3d_log_without_transforms_is_a_clear_error(tmp_path, capsys):
    path = tmp_path / "notf.mcap"
    with LogWriter(path) as w:
        w.write_cloud(1.0, np.ones((10, 3)))
    assert main(["replay", str(path), "--out", str(tmp_path / "r")]) == 1
    err = capsys.readouterr().err
    assert "no usable cloud" in err and "no_transform_to_fixed_frame_at_stamp" in err


def _cloud_log(path: Path, tfs: list[tuple[str, str]], points: np.ndarray,
               frame: str = "lidar") -> Path:
    """Two clouds in ``frame`` (the second with 1 mm of sensor noise: a repeated cloud
    would be dropped as stale) and static identity transforms ``(parent, child)``."""
    noise = np.random.default_rng(11).normal(0.0, 1e-3, points.shape)
    with LogWriter(path) as w:
        for parent, child in tfs:
            w.write_tf3d(0.0, parent, child, np.zeros(3), np.array([0, 0, 0, 1.0]),
                         topic="/tf_static")
        for t, pts in ((1.0, points), (2.0, points + noise)):
            w.write_cloud(t, pts, frame_id=frame)
    return path


def _within(seconds: int):
    """Fail (not hang) a call that loops: SIGALRM after ``seconds``."""
    import signal

    def expired(_sig, _frame):
        raise TimeoutError(f"did not return within {seconds} s")

    signal.signal(signal.SIGALRM, expired)
    signal.alarm(seconds)


def test_a_transform_cycle_away_from_the_sensor_does_not_hang(tmp_path):
    """base_link <-> odom form a cycle while the lidar hangs from map: the clouds are
    placed (base_link's pose falls back to the sensor's), nothing loops."""
    rng = np.random.default_rng(1)
    pts = rng.uniform(-5, 5, (300, 3))
    path = _cloud_log(tmp_path / "cyc.mcap", [("map", "lidar"), ("odom", "base_link"),
                                              ("base_link", "odom")], pts)
    _within(30)
    try:
        tree = index_cloud_log(path).tree
        assert tree.lookup("map", "base_link", 1.0) is None
        with pytest.raises(LogFormatError, match="cycle"):
            tree.root("odom")
        recs = list(read_clouds(path, index_cloud_log(path)))
        assert len(recs) == 2
        np.testing.assert_allclose(recs[0].sensor_pose, np.eye(4))
        assert main(["replay", str(path), "--out", str(tmp_path / "r")]) == 0
    finally:
        import signal

        signal.alarm(0)
    assert (tmp_path / "r" / "map.npz").is_file()


@pytest.mark.parametrize("case", ["cycle_through_sensor", "all_points_at_origin"])
def test_a_3d_log_with_nothing_to_map_fails_with_the_reason(tmp_path, capsys, case):
    rng = np.random.default_rng(2)
    if case == "cycle_through_sensor":
        tfs = [("odom", "base_link"), ("base_link", "lidar"), ("lidar", "odom")]
        pts, reason = rng.uniform(-5, 5, (300, 3)), "transform_tree_cycle_through_sensor_frame"
    else:
        tfs = [("map", "base_link"), ("base_link", "lidar")]
        pts, reason = np.zeros((300, 3)), "cloud_points_closer_than_min_range"
    path = _cloud_log(tmp_path / f"{case}.mcap", tfs, pts)
    out = tmp_path / "r"
    assert main(["replay", str(path), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no usable" in err and reason in err
    assert json.loads((out / "manifest.json").read_text())["status"] == "failed"
    assert not (out / "map.npz").exists()


def test_min_range_drops_the_robots_own_body_and_dense_clouds_are_thinned(tmp_path):
    """``[input] min_range`` drops returns from the robot's body (a ring at 0.3 m); a
    cloud whose rays would give more samples than the budget is thinned, counted, and
    the replay stays within it."""
    import slam_hilbert.pipeline.clouds as p3

    rng = np.random.default_rng(3)
    world = rng.uniform(-6, 6, (100_000, 3))
    ang = rng.uniform(0, 2 * np.pi, 500)
    body = np.column_stack([0.3 * np.cos(ang), 0.3 * np.sin(ang), np.zeros(500)])
    path = _cloud_log(tmp_path / "body.mcap", [("map", "base_link"), ("base_link", "lidar")],
                      np.vstack([world, body]))
    cfg = tmp_path / "c.toml"
    cfg.write_text("poses = \"given\"\n\n[input]\nmin_range = 0.5\n\n"  # every cloud sampled
                   "[sampling]\ncloud_budget = 150000\n")
    assert main(["replay", str(path), "--out", str(tmp_path / "r"), "--config", str(cfg)]) == 0
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    thinned = m["skipped"]["cloud_points_thinned_to_the_sample_budget"]
    assert 2 * 60_000 < thinned < 2 * 100_500  # most points of both clouds
    assert m["samples"] <= 2 * 150_000 * 1.05
    # the body ring and the few world points within 0.5 m are dropped; with the default
    # 5 cm only world points that close would be
    close = m["skipped"]["cloud_points_closer_than_min_range"]
    kept = 1 - thinned / (2 * 100_500)
    assert close >= 0.8 * 2 * 500 * kept
    pts = rng.uniform(-1, 1, (50, 3))
    sampling = CloudSamplingConfig(1.0, 0.1, 2.0, 30.0, budget=10_000)
    assert len(p3.thin_points(pts, sampling, rng)) == 50
    # the budget counts each ray from the sensor (the points' frame), wherever it stands:
    # 1,000 rays of 10 m give 11,000 samples, so 10,000 leave 909 of them
    far = 10.0 * pts[:1] / np.linalg.norm(pts[:1]) * np.ones((1000, 1))
    assert len(p3.thin_points(far, sampling, rng)) == 909


def test_truth_tests_of_a_long_log_stay_evenly_spread_in_bounded_memory(monkeypatch):
    """Every fifth cloud is tested; past the cap, every second test is dropped and the
    spacing doubles, so the tests stay even over the whole log and never pass the cap."""
    import slam_hilbert.pipeline.cloud_truth as ct

    monkeypatch.setattr(ct, "MAX_TEST_CLOUDS", 10)

    class Marked(ct.WorldTests):
        def add(self, rec):
            self._P.append(rec)
            self._y.append(rec)

    tests = Marked(None, None, CloudSamplingConfig())
    for i in range(23):
        tests.offer(i)
    assert tests._P == list(range(0, 23, 5))
    for i in range(23, 1000):
        tests.offer(i)
        assert len(tests._P) <= 10
    gaps = np.diff(tests._P)
    assert len(set(gaps)) == 1 and gaps[0] >= 100 and tests._P[0] == 0
