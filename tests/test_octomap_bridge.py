"""OctoMap side by side: the baseline fed rays, and Hilbert maps written as ``.bt`` that
the OctoMap library reads back (skipped without octomap-python)."""

from __future__ import annotations

import numpy as np
import pytest

from slam_hilbert import HilbertMap, SparseFeatures
from slam_hilbert.cli.main import main
from slam_hilbert.errors import InputError
from slam_hilbert.sensors.cloud import ray_samples

octomap = pytest.importorskip("octomap")

from slam_hilbert.viz.octomap_export import OctoMapBaseline, export_octree, read_octree  # noqa: E402


def wall_scan(n: int = 4000, seed: int = 0) -> np.ndarray:
    """Returns of a sensor at the origin from a wall x = 3 m (|y|, |z| < 2 m)."""
    rng = np.random.default_rng(seed)
    return np.column_stack([np.full(n, 3.0), rng.uniform(-2, 2, n), rng.uniform(-2, 2, n)])


def test_octomap_baseline_sees_the_wall_and_the_free_space_before_it():
    om = OctoMapBaseline(0.1)
    om.insert(wall_scan(), np.zeros(3))
    p = om.occupancy(np.array([[3.02, 0.1, 0.1], [1.5, 0.0, 0.0], [-5.0, 0.0, 0.0]]))
    assert p[0] > 0.6 and p[1] < 0.5 and p[2] == 0.5  # one miss: OctoMap's 0.4


def test_exported_bt_reads_back_with_the_maps_occupied_and_free_space(tmp_path):
    X, y, _ = ray_samples(wall_scan(), np.eye(4), rng=np.random.default_rng(1))
    hm = HilbertMap(SparseFeatures(radius=0.3)).fit(X, y, epochs=2)
    bounds = (-0.5, 4.0, -2.5, 2.5, -2.5, 2.5)
    hm.save(tmp_path / "m.npz", extra={"bounds": bounds})
    assert main(["export", str(tmp_path / "m.npz"), "--bt", str(tmp_path / "m.bt"),
                 "--resolution", "0.1"]) == 0
    tree = read_octree(tmp_path / "m.bt")
    assert tree.getResolution() == pytest.approx(0.1)
    probe = np.array([[3.0, 0.0, 0.0], [1.0, 0.5, -0.5], [2.0, -1.0, 1.0]])
    expect = hm.occupancy(probe) > 0.5
    assert expect.tolist() == [True, False, False]  # the map itself (independent truth)
    got = [tree.isNodeOccupied(tree.search(p)) for p in probe]
    assert got == expect.tolist()
    # space the map never saw stays unknown in the tree
    with pytest.raises(octomap.NullPointerException):
        tree.search(np.array([-0.4, 2.4, 2.4])).getOccupancy()


def test_a_map_trained_only_through_partial_fit_exports(tmp_path):
    """No stored bounds: the tree covers the nonzero weights' extent (plus the kernel's
    width), through the API and through ``export`` on a plainly saved map; the wall
    reads occupied and the space before it free, as in the map itself."""
    X, y, _ = ray_samples(wall_scan(), np.eye(4), rng=np.random.default_rng(1))
    hm = HilbertMap(SparseFeatures(radius=0.3))
    for s in range(0, len(X), 2000):
        hm.partial_fit(X[s : s + 2000], y[s : s + 2000])
    info = export_octree(hm, tmp_path / "api.bt", 0.1)
    assert info["occupied_cells"] > 0 and info["free_cells"] > 0
    hm.save(tmp_path / "m.npz")
    assert main(["export", str(tmp_path / "m.npz"), "--bt", str(tmp_path / "cli.bt"),
                 "--resolution", "0.1"]) == 0
    probe = np.array([[3.0, 0.0, 0.0], [1.0, 0.5, -0.5], [2.0, -1.0, 1.0]])
    expect = (hm.occupancy(probe) > 0.5).tolist()
    assert expect == [True, False, False]
    for name in ("api.bt", "cli.bt"):
        tree = read_octree(tmp_path / name)
        assert [tree.isNodeOccupied(tree.search(p)) for p in probe] == expect


def test_export_refuses_2d_maps(tmp_path):
    X = np.random.default_rng(0).uniform(-1, 1, (200, 2))
    hm = HilbertMap(SparseFeatures()).fit(X, (X[:, 0] > 0).astype(float), epochs=1)
    with pytest.raises(InputError, match="only 3D"):
        export_octree(hm, tmp_path / "x.bt", 0.1, (0, 1, 0, 1, 0, 1))


def _held_out_misses(tree, returns: np.ndarray) -> float:
    """Share of held-out returns whose cell the tree marks free."""
    free = 0
    for p in returns:
        try:
            node = tree.search(p)
            free += not tree.isNodeOccupied(node)
        except octomap.NullPointerException:
            pass
    return free / len(returns)


def test_max_rule_keeps_a_thin_wall_that_centres_miss(tmp_path):
    """A wall on a cell boundary (x = 3.0 m at 0.2 m cells): its cells' centres lie 0.1 m
    off it, where the map already leans free; taking each cell's largest value keeps the
    held-out returns occupied, at OctoMap's own rate or better."""
    rng = np.random.default_rng(2)
    scan = wall_scan(8000, seed=3)
    scan[:, 0] += rng.normal(0, 0.01, len(scan))
    X, y, _ = ray_samples(scan, np.eye(4), rng=np.random.default_rng(1))
    hm = HilbertMap(SparseFeatures(radius=0.3)).fit(X, y, epochs=2)
    bounds = (0.0, 4.0, -2.0, 2.0, -2.0, 2.0)
    held = wall_scan(600, seed=9)
    held[:, 0] += rng.normal(0, 0.01, len(held))
    info = export_octree(hm, tmp_path / "max.bt", 0.2, bounds)
    export_octree(hm, tmp_path / "centre.bt", 0.2, bounds, rule="centre")
    om = OctoMapBaseline(0.2)
    om.insert(scan, np.zeros(3))
    om.write_bt(tmp_path / "octomap.bt")
    misses = {name: _held_out_misses(read_octree(tmp_path / f"{name}.bt"), held)
              for name in ("max", "centre", "octomap")}
    assert misses["centre"] > 0.2, misses  # the failure the rule is for
    assert misses["max"] <= misses["octomap"] + 0.005, misses
    # the free space in front of the wall stays free: rays of the map pass through it
    tree = read_octree(tmp_path / "max.bt")
    assert not tree.isNodeOccupied(tree.search(np.array([1.5, 0.1, 0.1])))
    assert info["leaves"] == info["occupied_leaves"] + info["free_leaves"] > 0
    assert info["leaves"] <= info["occupied_cells"] + info["free_cells"]  # pruned
    with pytest.raises(InputError, match=r"suffix \.bt"):
        export_octree(hm, tmp_path / "x.octree", 0.2, bounds)


@pytest.mark.parametrize("intercept", [False, True])
def test_cells_out_of_the_maps_reach_are_skipped_exactly(intercept):
    """Cells farther from every centre that matters than the support plus half a diagonal
    are left unqueried; every cell's value is the one of querying them all."""
    from slam_hilbert.viz.octomap_export import Reach, cell_log_odds
    from slam_hilbert.viz.render3d import voxel_centres

    X, y, _ = ray_samples(wall_scan(), np.eye(4), rng=np.random.default_rng(1))
    hm = HilbertMap(SparseFeatures(radius=0.3), fit_intercept=intercept).fit(X, y, epochs=1)
    C = voxel_centres((-2.0, 6.0, -4.0, 4.0, -4.0, 4.0), 0.2)
    reach = Reach.of(hm, 0.2)
    live = reach.mask(C)
    assert 0.05 < live.mean() < 0.9  # most of the box is beyond the rays
    for rule in ("max", "centre"):
        every = cell_log_odds(hm, C, 0.2, rule, reach=Reach(None, np.inf))
        assert np.array_equal(cell_log_odds(hm, C, 0.2, rule, reach=reach), every)
        assert (every[~live] == 0.0).all() and (every[live] != 0.0).mean() > 0.5


def test_ot_export_keeps_each_cells_log_odds(tmp_path):
    """An ``.ot`` tree holds the map's log-odds per cell (OctoMap stores float32) within
    OctoMap's clamping thresholds, which a reader of the file applies (the file does not
    carry them), so a planner reading probabilities sees the map's, not three levels."""
    X, y, _ = ray_samples(wall_scan(), np.eye(4), rng=np.random.default_rng(1))
    hm = HilbertMap(SparseFeatures(radius=0.3)).fit(X, y, epochs=2)
    hm.save(tmp_path / "m.npz", extra={"bounds": [0.0, 4.0, -2.0, 2.0, -2.0, 2.0]})
    assert main(["export", str(tmp_path / "m.npz"), "--ot", str(tmp_path / "m.ot"),
                 "--resolution", "0.2", "--cell-rule", "centre"]) == 0
    tree = read_octree(tmp_path / "m.ot")
    lo, hi = tree.getClampingThresMinLog(), tree.getClampingThresMaxLog()
    leaves = [(leaf.getCoordinate(), leaf.getValue()) for leaf in tree.begin_leafs()
              if abs(leaf.getSize() - 0.2) < 1e-9]
    centres = np.array([c for c, _ in leaves])
    got = np.array([v for _, v in leaves])
    expect = np.clip(hm.log_odds(centres), lo, hi)
    assert len(leaves) > 100 and np.allclose(got, expect, rtol=1e-5, atol=1e-5)
    assert got.min() >= lo - 1e-6 and got.max() <= hi + 1e-6
    inside = got[(got > lo + 1e-3) & (got < hi - 1e-3)]
    assert len({round(float(v), 3) for v in inside}) > 10  # more than three levels
    with pytest.raises(InputError, match="suffix"):
        export_octree(hm, tmp_path / "m.tree", 0.2)
