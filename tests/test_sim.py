"""The simulator against its own geometry, and the bundled demo log against its seed."""

from __future__ import annotations

import numpy as np
import pytest

from slam_hilbert.demo import demo_log
from slam_hilbert.geometry.se2 import compose, interpolate_poses, transform_points
from slam_hilbert.io import index_log, read_log, read_world
from slam_hilbert.sim.world2d import WORLDS, SimConfig, World, simulate

DEMO = demo_log()


def test_raycast_is_exact_on_a_box():
    w = World("box", np.array([[0, -5, 0, 5], [10, -5, 10, 5], [-5, 5, 15, 5],
                               [-5, -5, 15, -5]], float), np.zeros((1, 2)))
    r = w.raycast(np.array([5.0, 0.0, 0.0]), np.array([0.0, np.pi, np.pi / 4, np.pi / 2]), 50)
    np.testing.assert_allclose(r, [5, 5, 5 * np.sqrt(2), 5], atol=1e-12)
    assert np.isinf(w.raycast(np.array([5.0, 0, 0]), np.array([0.0]), 4.0)).all()


def test_the_district_has_a_large_buildings_extent_and_distances_bounded_exactly():
    from slam_hilbert.sim.world2d import route_poses

    w = WORLDS["district"]()
    ends = w.segments.reshape(-1, 2)
    assert np.all(np.ptp(ends, axis=0) >= [500, 250])  # the held-out building log's extent
    route = route_poses(w, SimConfig(world="district"), np.arange(0.0, 2600.0, 0.5))
    assert w.distance(route[:, :2]).min() > 3.0  # the streets are clear
    rng = np.random.default_rng(2)
    pts = np.vstack([rng.uniform(ends.min(0), ends.max(0), (6000, 2)),  # and near walls
                     w.segments[rng.integers(0, len(w.segments), 3000), :2]
                     + rng.normal(0, 0.2, (3000, 2))])
    full, bounded = w.distance(pts), w.distance(pts, within=0.25)
    near = full <= 0.25
    assert 500 < near.sum() < len(pts)
    np.testing.assert_array_equal(bounded[near], full[near])  # the same walls measured
    assert np.isinf(bounded[~near]).all()


@pytest.mark.parametrize("world", sorted(WORLDS))
def test_simulated_endpoints_lie_on_the_walls(tmp_path, world):
    cfg = SimConfig(world=world, seed=3, duration=30.0, range_noise=0.01)
    out = tmp_path / "x.mcap"
    simulate(out, cfg)
    idx = index_log(out)
    w = World.from_json(read_world(idx))
    d = []
    for rec in read_log(out, index=idx):
        gt = interpolate_poses(np.array([rec.scan.stamp]), idx.ground_truth_times,
                               idx.ground_truth_poses)[0]
        d.append(w.distance(transform_points(compose(gt, rec.mount), rec.scan.endpoints())))
    d = np.concatenate(d)
    assert len(d) > 10000
    assert np.quantile(d, 0.997) < 3.5 * cfg.range_noise  # Gaussian noise along the beam
    assert d.max() < 6 * cfg.range_noise


def test_odometry_drifts_from_the_ground_truth():
    idx = index_log(DEMO)
    gt = interpolate_poses(idx.odom_times, idx.ground_truth_times, idx.ground_truth_poses)
    err = np.hypot(*(idx.odom_poses[:, :2] - gt[:, :2]).T)
    assert err[-1] > 1.0  # metres of drift by the end: mapping without SLAM smears walls
    assert np.all(np.diff(idx.ground_truth_times) > 0)


def test_demo_log_is_regenerated_from_its_seed(tmp_path):
    """The seed fixes every random draw; the arithmetic after it (numpy's sin, cos and exp)
    may differ in the last digit between CPUs, so the values are compared within 1e-9,
    and the structure (topics, stamps, counts, the world) exactly."""
    out = tmp_path / "demo.mcap"
    simulate(out, SimConfig(seed=0))
    assert DEMO.stat().st_size < 2 * 1024 * 1024
    a, b = index_log(out), index_log(DEMO)
    assert read_world(a) == read_world(b)
    for name in ("odom_times", "ground_truth_times"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    for name in ("odom_poses", "ground_truth_poses", "mount"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-9)
    scans_a, scans_b = list(read_log(out, index=a)), list(read_log(DEMO, index=b))
    assert len(scans_a) == len(scans_b) == 1800
    for ra, rb in zip(scans_a, scans_b, strict=True):
        assert ra.scan.stamp == rb.scan.stamp
        np.testing.assert_array_equal(np.isfinite(ra.scan.ranges), np.isfinite(rb.scan.ranges))
        ok = np.isfinite(ra.scan.ranges)
        np.testing.assert_allclose(ra.scan.ranges[ok], rb.scan.ranges[ok], rtol=0, atol=1e-9)
        np.testing.assert_allclose(ra.odom_pose, rb.odom_pose, rtol=0, atol=1e-9)


def test_a_wheel_radius_bias_stretches_the_odometry_by_its_fraction(tmp_path):
    out = tmp_path / "biased.mcap"
    simulate(out, SimConfig(seed=1, duration=60.0, wheel_radius_bias=0.03,
                            odom_trans_noise=0.0, odom_rot_noise=0.0, odom_rot_per_metre=0.0,
                            heading_bias=0.0))
    idx = index_log(out)
    odo = np.hypot(*np.diff(idx.odom_poses[:, :2], axis=0).T).sum()
    gt = np.hypot(*np.diff(idx.ground_truth_poses[:, :2], axis=0).T).sum()
    assert odo / gt == pytest.approx(1.03, abs=0.003)
