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
