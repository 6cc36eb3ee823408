"""Training samples drawn from laser beams."""

from __future__ import annotations

import numpy as np

from slam_hilbert import LaserScan, SamplingConfig
from slam_hilbert.sensors.scan import sample_beams


def test_beam_sampling_density_margin_and_no_returns():
    n = 2000
    ranges = np.full(n, 10.0)
    ranges[::4] = np.nan  # no return
    scan = LaserScan(0.0, ranges, -np.pi / 2, np.pi / n, 0.1, 30.0)
    cfg = SamplingConfig(free_per_metre=2.0, hit_margin=0.2, no_return_length=3.0)
    s = sample_beams(scan, cfg, np.random.default_rng(0))
    hits = s.labels == 1
    assert hits.sum() == n - n // 4
    np.testing.assert_allclose(s.range[hits], 10.0)
    free_hit_beams = (~hits) & ~np.isnan(ranges[s.beam])
    assert s.range[free_hit_beams].max() <= 9.8
    # about 2 per metre over 9.8 m on returns, over 3 m on no-returns
    expected = 2.0 * (9.8 * (n - n // 4) + 3.0 * (n // 4))
    assert abs((~hits).sum() - expected) < 0.03 * expected
    assert s.range[(~hits) & np.isnan(ranges[s.beam])].max() <= 3.0


def test_one_stamp_interpolation_is_the_batch_one_bit_for_bit():
    from slam_hilbert.geometry.se2 import interpolate_pose, interpolate_poses

    rng = np.random.default_rng(3)
    times = np.cumsum(rng.uniform(0.01, 0.2, 300))
    poses = np.column_stack([np.cumsum(rng.normal(0, 0.1, (300, 2)), axis=0),
                             rng.uniform(-np.pi, np.pi, 300)])
    t = np.concatenate([rng.uniform(times[0] - 1, times[-1] + 1, 500), times[::7]])
    batch = interpolate_poses(t, times, poses)
    one = np.array([interpolate_pose(float(s), times, poses) for s in t])
    assert np.array_equal(batch, one)
    # midway between two stamps: the mean position, the heading along the short arc
    p = interpolate_pose(0.5, np.array([0.0, 1.0]), np.array([[0, 0, 3.0], [2, 4, -3.0]]))
    np.testing.assert_allclose(p[:2], [1.0, 2.0], atol=1e-12)
    assert abs(abs(p[2]) - np.pi) < 1e-12  # 3 → −3 rad crosses ±π, not 0


def test_one_pose_arithmetic_agrees_with_the_batch_and_with_geometry():
    from slam_hilbert.geometry.se2 import between, compose, inverse, wrap_angle

    rng = np.random.default_rng(5)
    a = np.column_stack([rng.uniform(-50, 50, (400, 2)), rng.uniform(-9, 9, 400)])
    b = np.column_stack([rng.uniform(-50, 50, (400, 2)), rng.uniform(-9, 9, 400)])
    one = np.array([compose(p, q) for p, q in zip(a, b, strict=True)])
    np.testing.assert_allclose(one, compose(a, b), rtol=0, atol=1e-12)
    np.testing.assert_allclose([between(p, q) for p, q in zip(a, b, strict=True)],
                               between(a, b), rtol=0, atol=1e-12)
    np.testing.assert_allclose([inverse(p) for p in a], inverse(a), rtol=0, atol=1e-12)
    assert all(-np.pi <= wrap_angle(float(t)) < np.pi for t in a[:, 2])
    # a quarter turn then one metre ahead lands one metre to the left; a ⊕ ⊖a is the origin
    np.testing.assert_allclose(compose(np.array([1.0, 2.0, np.pi / 2]),
                                       np.array([1.0, 0.0, 0.0])), [1.0, 3.0, np.pi / 2],
                               atol=1e-12)
    np.testing.assert_allclose(compose(a[0], inverse(a[0])), [0, 0, 0], atol=1e-12)


def test_endpoints_are_the_polar_returns_of_the_valid_beams():
    from slam_hilbert.sensors.scan import LaserScan

    ranges = np.array([1.0, np.nan, 2.0, 50.0, 0.01, 3.0])
    for start in (-1.0, 0.3):  # two layouts, so the kept directions cannot be mixed up
        scan = LaserScan(0.0, ranges, start, 0.25, 0.05, 10.0)
        a = start + 0.25 * np.array([0, 2, 5])
        r = ranges[[0, 2, 5]]
        np.testing.assert_allclose(scan.endpoints(),
                                   np.column_stack([r * np.cos(a), r * np.sin(a)]), atol=1e-14)
