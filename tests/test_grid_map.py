"""The count / log-odds grid baseline."""

from __future__ import annotations

import numpy as np
import pytest

from slam_hilbert import OccupancyGrid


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
