"""ROC AUC against brute force, the occupancy grid against a known geometry, beam sampling."""

from __future__ import annotations

import numpy as np
import pytest

from slam_hilbert import InputError, LaserScan, OccupancyGrid, SamplingConfig, roc_auc
from slam_hilbert.scan import sample_beams


def _brute_auc(y, s):
    pos, neg = s[y == 1], s[y == 0]
    gt = (pos[:, None] > neg[None, :]).sum()
    eq = (pos[:, None] == neg[None, :]).sum()
    return (gt + 0.5 * eq) / (len(pos) * len(neg))


def test_roc_auc_equals_pairwise_count_with_ties():
    rng = np.random.default_rng(0)
    for _ in range(5):
        y = rng.integers(0, 2, 500)
        s = np.round(rng.normal(y * 0.7, 1.0), 1)  # rounding creates many ties
        assert roc_auc(y, s) == pytest.approx(_brute_auc(y, s), abs=1e-12)
    assert roc_auc([0, 1], [0.2, 0.2]) == 0.5
    assert roc_auc([0, 0, 1], [0.1, 0.2, 0.9]) == 1.0
    with pytest.raises(InputError):
        roc_auc([1, 1], [0.1, 0.2])


def test_grid_ray_casting_on_a_wall():
    g = OccupancyGrid(resolution=0.1)
    ang = np.linspace(-0.5, 0.5, 50)
    r = 5.0 / np.cos(ang)  # wall at x = 5.05 (the middle of a cell column)
    ends = np.column_stack([r * np.cos(ang) + 0.05, r * np.sin(ang)])
    g.integrate_scan(np.array([0.05, 0.0]), ends)
    p_wall = g.occupancy(ends)
    free = np.column_stack([np.full(20, 2.55), np.linspace(-0.5, 0.5, 20)])
    assert (p_wall > 0.5).all()
    assert (g.occupancy(free) < 0.5).all()
    np.testing.assert_allclose(g.occupancy(np.array([[-3.0, 4.0], [20.0, 0.0]])), 0.5)


def test_log_odds_grid_clamps():
    g = OccupancyGrid(resolution=0.5, model="log_odds", clamp=2.0)
    for _ in range(20):
        g.add_points(np.array([[0.2, 0.2]]), np.array([1]))
    assert g.occupancy(np.array([[0.2, 0.2]]))[0] == pytest.approx(1 / (1 + np.exp(-2.0)))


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


def test_removed_beams_split_keeps_test_beams_out_of_training_scans():
    """With beams held out, the training scans a ray-casting baseline sees carry only the
    kept beams: no test return lies on any of their beams."""
    from slam_hilbert.evaluation import PosedScan, paper_split

    n = 90
    scans = [PosedScan(LaserScan(float(i), 2.0 + 0.01 * np.arange(n) + i, -1.0, 2.0 / n,
                                 0.1, 30.0), np.array([0.0, 0.0, 0.0])) for i in range(3)]
    split = paper_split(scans, seed=1, removed_beams=0.4)
    hits = split.test_X[split.test_y == 1]
    test_ranges = np.round(np.hypot(hits[:, 0], hits[:, 1]), 6)
    for p in split.train_scans:
        assert p.beams is not None and len(p.beams) == n - round(0.4 * n)
        kept = np.round(np.asarray(p.scan.ranges)[p.beams], 6)
        assert not np.isin(kept, test_ranges).any()
    # and every removed beam is tested: 40% of 3 x 90 returns
    assert len(test_ranges) == 3 * round(0.4 * n)
