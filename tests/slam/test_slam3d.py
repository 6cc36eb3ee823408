"""3D SLAM parts against independent truth: the simulator's world and true poses, exact
transforms, and Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest

from slam_hilbert.geometry.se3 import (
    adjoint,
    apply,
    euler_to_quaternion,
    increment,
    invert,
    make_transform,
    rotation_exp,
    rotation_log,
    transform_error,
)
from slam_hilbert.maps.cloud_mapping import point_covariances
from slam_hilbert.sim.world3d import LidarSimConfig, aisles_world, lidar_directions, lidar_points
from slam_hilbert.slam.icp3d import (
    GrowingRows,
    VoxelCounts,
    VoxelHashMap,
    first_per_voxel,
    plane_normals,
    register,
)
from slam_hilbert.slam.lidar_odometry import LidarOdometry, LidarOdometryConfig
from slam_hilbert.slam.loop_closure3d import LoopClosure3DConfig, submap, verify
from slam_hilbert.slam.pose_graph3d import PoseGraph3D

CFG = LidarSimConfig(world="aisles", rings=16, azimuths=360)


def _pose(x, y, yaw, z=0.6):
    return make_transform(np.array([x, y, z]), euler_to_quaternion(0.0, 0.0, yaw))


def _cloud(world, T, seed=0):
    pts = lidar_points(world, T, lidar_directions(CFG), CFG, np.random.default_rng(seed))
    return pts[np.isfinite(pts).all(axis=1)]



def test_plane_normals_compiled_and_numpy_agree_with_the_true_planes():
    """Noisy patches of known planes: both paths find the plane's normal (up to sign,
    which point-to-plane ICP does not see) and call it planar; on those and on noisy lines
    (whose two small spreads are alike) the compiled path equals NumPy's batched eigh to
    rounding."""
    rng = np.random.default_rng(4)
    k, patches, truth = 16, [], []
    for i in range(600):
        u, v = np.linalg.qr(rng.normal(size=(3, 3)))[0][:, :2].T
        spread = rng.uniform(-0.3, 0.3, (k, 2))
        if i % 2:  # a line: one direction only
            spread[:, 1] = 0.0
        patches.append(spread[:, :1] * u + spread[:, 1:] * v + rng.normal(scale=0.003, size=(k, 3))
                       + rng.uniform(-30, 30, 3))
        truth.append(np.cross(u, v))
    pts, truth = np.vstack(patches), np.array(truth)
    nb = np.arange(len(pts)).reshape(-1, k)
    for compiled in (True, False):
        normals, planarity = plane_normals(pts, nb, compiled=compiled)
        plane = np.arange(len(nb)) % 2 == 0
        assert np.abs(np.einsum("ij,ij->i", normals[plane], truth[plane])).min() > 0.99
        assert planarity[plane].min() > 0.99
        assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    n0, p0 = plane_normals(pts, nb, compiled=False)
    n1, p1 = plane_normals(pts, nb, compiled=True)
    assert np.abs(p0 - p1).max() < 1e-6
    assert np.abs(np.abs(np.einsum("ij,ij->i", n0, n1)) - 1)[p0 > 0.5].max() < 1e-9


def test_growing_rows_and_voxel_counts_keep_what_was_put_in():
    """The map's buffers against plain arrays: appends across growth, a keep, and the
    per-voxel counts against ``np.unique``."""
    rng = np.random.default_rng(6)
    rows, plain = GrowingRows(3), np.zeros((0, 3))
    counts, keys = VoxelCounts(), np.zeros(0, np.int64)
    for _ in range(30):
        new = rng.normal(size=(int(rng.integers(0, 50)), 3))
        rows.append(new)
        plain = np.vstack([plain, new])
        k = rng.integers(0, 40, len(new))
        uniq, n = np.unique(k, return_counts=True)
        counts.add(uniq, n)
        keys = np.concatenate([keys, k])
    assert np.array_equal(rows.rows, plain)
    mask = rng.uniform(size=len(plain)) < 0.5
    rows.keep(mask)
    assert np.array_equal(rows.rows, plain[mask])
    counts.remove(keys[~mask])
    uniq, n = np.unique(keys[mask], return_counts=True)
    assert np.array_equal(counts.count(uniq), n)
    assert np.array_equal(counts.count(np.array([-5, 99])), [0, 0])

def test_rotation_exp_and_log_are_inverse_and_adjoint_moves_twists():
    rng = np.random.default_rng(0)
    for _ in range(20):
        w = rng.normal(0, 1.0, 3)
        w *= min(1.0, 3.0 / np.linalg.norm(w))
        R = rotation_exp(w)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.allclose(rotation_log(R), w, atol=1e-9)
    # Ad_T ξ in the parent frame equals T exp(ξ) T⁻¹ to first order
    T = make_transform(np.array([1.0, -2.0, 0.5]), euler_to_quaternion(0.3, -0.2, 1.1))
    xi = 1e-6 * rng.normal(size=6)
    body = T @ increment(xi) @ invert(T)  # (ω, v) on the left of T's child frame
    left = adjoint(T) @ xi
    assert np.allclose(rotation_log(body[:3, :3]), left[:3], atol=1e-12)
    assert np.allclose(body[:3, 3], left[3:], atol=1e-11)


def test_point_to_plane_icp_recovers_a_known_motion():
    """A cloud taken 0.4 m and 4° further on, registered from the start pose onto a map
    of the first cloud, lands on the true relative motion."""
    world = aisles_world()
    A, B = _pose(10.0, 3.0, 0.0), _pose(10.4, 3.05, np.radians(4.0))
    vm = VoxelHashMap(0.3)
    for s in range(5):  # sweeps leading up to A, in A's frame, as the front end holds them
        T = _pose(9.5 + 0.1 * s, 3.0, 0.0)
        vm.add(apply(invert(A) @ T, first_per_voxel(_cloud(world, T, seed=s), 0.15)),
               np.zeros(3))
    truth = invert(A) @ B
    source = first_per_voxel(_cloud(world, B, seed=9), 0.45)
    reg = register(source, vm, np.eye(4), 1.0, (np.inf, np.inf))
    dt, dr = transform_error(truth, reg.pose)
    assert dt < 0.01 and np.degrees(dr) < 0.1, (dt, np.degrees(dr))
    assert reg.inliers > 0.9
    # the compiled system and NumPy's are the same iterations, to rounding
    numpy_reg = register(source, vm, np.eye(4), 1.0, (np.inf, np.inf), compiled=False)
    assert np.abs(numpy_reg.pose - reg.pose).max() < 1e-9
    assert numpy_reg.iterations == reg.iterations
    assert np.allclose(numpy_reg.hessian, reg.hessian, rtol=1e-9, atol=1e-9)


BLOBS = np.random.default_rng(9).uniform([-14, -1, 0.2], [14, 1, 2.3], (40, 3))


def _corridor(rng: np.random.Generator, blobs: int) -> np.ndarray:
    """A corridor along x (walls at y = ±1.2 and a floor, 30 m long: no plane of it says
    where along x one is) with ``blobs`` of the fixed clutter (5 cm spheres of points:
    no plane at all); a new draw of points on the same geometry each call, 5 mm noise."""
    n = 6000
    walls = np.c_[rng.uniform(-15, 15, n), np.where(rng.random(n) < 0.5, -1.2, 1.2),
                  rng.uniform(0, 2.5, n)]
    floor = np.c_[rng.uniform(-15, 15, n), rng.uniform(-1.2, 1.2, n), np.zeros(n)]
    clutter = [c + rng.normal(scale=0.05, size=(150, 3)) for c in BLOBS[:blobs]]
    pts = np.vstack([walls, floor, *clutter])
    return pts + rng.normal(scale=0.005, size=pts.shape)


def _corridor_fit(blobs: int, **kwargs):
    rng = np.random.default_rng(3)
    vm = VoxelHashMap(0.3)
    vm.add(_corridor(rng, blobs), np.zeros(3))
    truth = make_transform(np.array([0.25, 0.03, 0.0]), euler_to_quaternion(0, 0, 0.01))
    source = apply(invert(truth), _corridor(rng, blobs)[::3])
    return truth, source, vm, register(source, vm, np.eye(4), 0.5, (np.inf, np.inf),
                                       **kwargs)


def test_point_to_point_terms_add_the_clutter_s_information_along_the_corridor():
    """GenZ-ICP's mix (``point_weight``): the non-planar correspondences' point-to-point
    terms double the information along the corridor's axis in a cluttered corridor
    (planes alone weight clutter by its small planarity) and the fit still lands on the
    true motion; the compiled and NumPy systems agree with the terms on."""
    truth, source, vm, planes = _corridor_fit(40)
    _, _, _, mixed = _corridor_fit(40, point_weight=1.0)
    assert mixed.hessian[3, 3] > 1.5 * planes.hessian[3, 3], (mixed.hessian[3, 3],
                                                               planes.hessian[3, 3])
    err = invert(truth) @ mixed.pose
    assert np.abs(err[:3, 3]).max() < 0.02, err[:3, 3]
    assert np.degrees(np.linalg.norm(rotation_log(err[:3, :3]))) < 0.2
    numpy_mixed = register(source, vm, np.eye(4), 0.5, (np.inf, np.inf), point_weight=1.0,
                           compiled=False)
    assert np.abs(numpy_mixed.pose - mixed.pose).max() < 1e-9
    assert np.allclose(numpy_mixed.hessian, mixed.hessian, rtol=1e-9, atol=1e-9)


def test_voxel_map_neighbours_are_those_of_one_tree_over_all_its_points():
    """The settled and recent trees answer as one k-d tree over the map's points would,
    with recent points waiting, across rebuilds and a prune of points out of range."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(3)
    vm = VoxelHashMap(0.2, max_per_voxel=5, max_distance=8.0)
    vm.add(rng.uniform(-6, 6, (20000, 3)), np.zeros(3))
    origin, waiting, sizes = np.zeros(3), 0, []
    for _ in range(30):
        origin = origin + np.array([0.3, 0.0, 0.0])
        vm.add(origin + rng.uniform(-3, 3, (300, 3)), origin)
        waiting = max(waiting, len(vm) - vm._n_settled)
        sizes.append(len(vm))
        q = origin + rng.uniform(-6, 6, (400, 3))
        full = cKDTree(vm.points)
        d_ref, _ = full.query(q, distance_upper_bound=0.3)
        d, i = vm.nearest(q, distance_upper_bound=0.3)
        hit = np.isfinite(d)
        assert np.array_equal(hit, np.isfinite(d_ref))
        assert np.allclose(d[hit], d_ref[hit])
        assert np.allclose(np.linalg.norm(vm.points[i[hit]] - q[hit], axis=1), d[hit])
        assert (i[~hit] == len(vm)).all()
        d16, _ = full.query(q, k=16)
        nb = vm.neighbours(q, 16)
        assert np.allclose(np.linalg.norm(vm.points[nb] - q[:, None], axis=2), d16)
    assert waiting > 300  # answers merged from both trees were checked
    assert min(np.diff(sizes)) < 0  # and a prune happened on the way


def test_front_end_survives_an_odometry_jump_by_constant_velocity():
    """Odometry that jumps 2.3 m up and tilts 5° for one cloud (a world-frame random walk
    far from its origin does this): the constant-velocity prior is tried too and wins,
    so the track stays on the truth instead of locking onto the racks 2.7 m higher."""
    world = aisles_world()
    fe = LidarOdometry(LidarOdometryConfig())
    mount = make_transform(np.array([0.2, 0.0, 0.6]), euler_to_quaternion(0.0, 0.14, 0.0))
    errors = []
    jump = make_transform(np.array([-0.2, -0.1, 2.3]), euler_to_quaternion(-0.08, -0.06, 0.0))
    start = _pose(8.0, 9.5, 0.0, z=0.0)
    for k in range(30):
        truth = _pose(8.0 + 0.15 * k, 9.5, 0.0, z=0.0)
        odom = truth @ jump if k == 20 else truth
        pose = fe.step(_cloud(world, truth @ mount, seed=k), mount, odom)
        # the front end's frame is the first cloud's base_link
        errors.append(transform_error(invert(start) @ truth, pose))
    e = np.array(errors)
    assert e[:, 0].max() < 0.03 and np.degrees(e[:, 1]).max() < 0.5, e.round(3)
    assert fe.prior_switches >= 1


def test_front_end_survives_a_jump_of_the_odometry_s_heading():
    """The odometry's frame turns 90° about the robot between two clouds (a heading
    reset, a bad IMU message) and stays turned: the one increment across the jump says
    the robot spun, constant velocity is tried beside it and wins, and every later
    increment is right again, so the track never turns with it."""
    world = aisles_world()
    fe = LidarOdometry(LidarOdometryConfig())
    mount = make_transform(np.array([0.2, 0.0, 0.6]), euler_to_quaternion(0.0, 0.14, 0.0))
    start = _pose(8.0, 9.5, 0.0, z=0.0)
    turned = None
    errors = []
    for k in range(30):
        truth = _pose(8.0 + 0.15 * k, 9.5, 0.0, z=0.0)
        if k == 20:  # about the robot's place at the jump
            turned = truth @ _pose(0.0, 0.0, np.pi / 2, z=0.0) @ invert(truth)
        odom = turned @ truth if turned is not None else truth
        pose = fe.step(_cloud(world, truth @ mount, seed=k), mount, odom)
        errors.append(transform_error(invert(start) @ truth, pose))
    e = np.array(errors)
    assert e[:, 0].max() < 0.03 and np.degrees(e[:, 1]).max() < 0.5, e.round(3)
    assert fe.prior_switches >= 1 and fe.failures == 0


def test_a_cloud_with_nothing_in_range_is_a_counted_failure_that_keeps_the_prior():
    world = aisles_world()
    fe = LidarOdometry(LidarOdometryConfig())
    mount = np.eye(4)
    for k in range(6):
        truth = _pose(8.0 + 0.15 * k, 9.5, 0.0)
        cloud = _cloud(world, truth, seed=k) if k != 3 else np.zeros((10, 3))
        pose = fe.step(cloud, mount, truth)
    assert fe.failures == 1 and fe.empty_clouds == 1
    assert transform_error(invert(_pose(8.0, 9.5, 0.0)) @ truth, pose)[0] < 0.03


def test_loop_verification_finds_a_place_from_a_wrong_guess_and_rejects_another_place():
    world = aisles_world()
    cfg = LoopClosure3DConfig()
    poses = np.array([_pose(20.0 + 1.0 * k, 9.5, 0.0) for k in range(5)])
    clouds = [first_per_voxel(_cloud(world, T, seed=k), cfg.voxel) for k, T in enumerate(poses)]
    target = submap(clouds, poses, 2, cfg)
    new = _pose(22.3, 9.8, np.radians(5.0))
    source = first_per_voxel(_cloud(world, new, seed=7), cfg.voxel)
    truth = invert(poses[2]) @ new
    wrong = truth @ increment(np.array([0, 0, np.radians(6.0), 0.9, -0.8, 0.0]))
    reg = verify(source, target, wrong, 0.5, np.radians(3.0), cfg)
    assert reg is not None
    dt, dr = transform_error(truth, reg.pose)
    assert dt < 0.03 and np.degrees(dr) < 0.3
    # a cloud of another aisle, guessed at the same place, does not verify
    elsewhere = first_per_voxel(_cloud(world, _pose(30.0, 22.5, np.pi), seed=8), cfg.voxel)
    assert verify(elsewhere, target, truth, 0.5, np.radians(3.0), cfg) is None


def test_pose3_graph_spreads_a_loop_correction_and_keeps_exact_data_exact():
    """A square of four 10 m sides with odometry that over-turns by 2° each corner: the
    loop factor back to the start pulls the last pose home."""
    truth = [_pose(0, 0, 0, 0), _pose(10, 0, np.pi / 2, 0), _pose(10, 10, np.pi, 0),
             _pose(0, 10, -np.pi / 2, 0), _pose(0, 0, 0, 0)]
    g = PoseGraph3D()
    g.add_first(truth[0])
    bend = make_transform(np.zeros(3), euler_to_quaternion(0, 0, np.radians(2.0)))
    cov = np.diag([1e-4] * 3 + [1e-2] * 3)
    for k in range(1, 5):
        rel = invert(truth[k - 1]) @ truth[k] @ bend
        g.add_keyframe(g.pose(k - 1) @ rel, rel, cov)
    g.update()
    drifted = transform_error(truth[4], g.pose(4))[0]
    g.add_loop(0, 4, np.eye(4), np.diag([1e-6] * 3 + [1e-4] * 3))
    g.update(3)
    closed = transform_error(truth[4], g.pose(4))[0]
    assert drifted > 0.5 and closed < 0.05, (drifted, closed)
    m = g.marginal(2)
    assert m.shape == (6, 6) and np.all(np.linalg.eigvalsh(m) > 0)


@pytest.mark.parametrize("seed", [0, 1])
def test_point_covariances_match_monte_carlo_of_the_pose(seed):
    rng = np.random.default_rng(seed)
    T = make_transform(np.array([3.0, 1.0, 0.2]), euler_to_quaternion(0.1, -0.05, 0.7))
    pts = rng.uniform(-8, 8, (5, 3))
    L = np.diag([0.002, 0.002, 0.004, 0.03, 0.02, 0.01])
    cov6 = L @ L.T
    draws = np.array([apply(T @ increment(L @ rng.normal(size=6)), pts) for _ in range(20000)])
    mc = np.array([np.cov(draws[:, i].T) for i in range(len(pts))])
    # (ω, v) steps on the right of T: the body-frame error of GTSAM's convention, to first
    # order in the small spreads used here
    ana = point_covariances(pts, T, cov6, 0.0)
    for a, m in zip(ana, mc, strict=True):
        assert np.linalg.norm(a - m) < 0.03 * np.linalg.norm(m)


def _walker_errors(world, steps, start, seed=0, replace=None):
    """The front end without odometry on a walker's clouds (``walked_poses``): each
    consecutive pair's error against the truth (m, rad), and the front end. ``replace``
    maps a frame number to a cloud that stands in for that frame's."""
    from slam_hilbert.sim.posed_log import walked_poses

    truth = walked_poses(steps, start, 0.9, seed=seed)
    fe = LidarOdometry(LidarOdometryConfig())
    poses = []
    for k, T in enumerate(truth):
        cloud = replace[k] if replace and k in replace else _cloud(world, T, seed=k)
        poses.append(fe.step(cloud, np.eye(4), None))
    errors = [transform_error(invert(truth[k - 1]) @ truth[k],
                              invert(poses[k - 1]) @ poses[k]) for k in range(1, len(truth))]
    return np.array(errors), fe


TURNS_APART = ([(0.0, 0.0)] * 6 + [(0.36, 0.0)] * 30
               + [(0.0, np.radians(a)) for a in (43, 40, 35, 32, 30)] + [(0.36, 0.0)] * 20
               + [(0.0, np.radians(a)) for a in (43, 30, 17, -40, -35, -15)]
               + [(0.36, 0.0)] * 6)


def test_front_end_without_odometry_holds_frames_far_apart_with_sharp_turns():
    """A walker's frames 0.5 s apart without odometry, down a furnished office corridor
    (degenerate along its axis but for doors and what is seen through them): it turns
    about in five frames of 30–43° (after which the adaptive threshold is at its widest,
    2 m, so that a fit 30° off keeps nearly every point within it), walks back, then
    turns 43°, 30°, 17°, −40°, −35°, −15° in turn. Constant velocity foresees none of the
    turns; the fit's share within a voxel tells the wrong fits, the heading search finds
    the right ones, and every frame pair stays on the truth (the inlier share alone lost
    the track here: up to 3.6 m and 174° off on one pair)."""
    from slam_hilbert.sim.world3d import offices_world

    e, fe = _walker_errors(offices_world(), TURNS_APART, (2.0, 1.15, 0.0))
    assert e[:, 0].max() < 0.1 and np.degrees(e[:, 1]).max() < 2.0, e.round(3)
    assert fe.searches >= 5 and fe.doubtful == 0 and fe.failures == 0


def test_a_cloud_that_fits_nowhere_is_counted_doubtful_and_kept_out_of_the_map():
    """One frame carries a cloud of another place (the warehouse's, in the aisles): no
    heading fits it, so it is counted doubtful (the replay warns) and not merged, and the
    frames after it still register to an unspoilt map: their pairs across it and after
    it match the truth."""
    from slam_hilbert.sim.world3d import warehouse_world

    steps = [(0.3, 0.0)] * 16
    stranger = _cloud(warehouse_world(), _pose(12.0, 3.0, 1.0, z=0.9))
    e, fe = _walker_errors(aisles_world(), steps, (8.0, 9.5, 0.0), replace={8: stranger})
    assert fe.doubtful == 1 and fe.first_doubtful == 8
    fine = np.delete(e, [7, 8], axis=0)  # the pairs into and out of the stranger
    assert fine[:, 0].max() < 0.05 and np.degrees(fine[:, 1]).max() < 1.0, e.round(3)
