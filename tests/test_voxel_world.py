"""The voxel world (a real map's occupied cells as a simulator's world) against analytic
ranges and distances, OctoMap's own ray casting on a real building, and a log written
through it that the replay scores."""

from __future__ import annotations

import json

import numpy as np
import pytest

from slam_hilbert.errors import InputError
from slam_hilbert.evaluation.protocols import data_root
from slam_hilbert.sim.voxel_world import VoxelWorld


def _wall(cell: float = 0.1) -> VoxelWorld:
    """A slab of cells filling x ∈ [2, 2.2], y, z ∈ [−2, 2]."""
    g = np.arange(-2.0 + cell / 2, 2.0, cell)
    y, z = np.meshgrid(g, g, indexing="ij")
    centres = [np.stack([np.full(y.size, x), y.ravel(), z.ravel()], 1)
               for x in (2.0 + cell / 2, 2.0 + 1.5 * cell)]
    return VoxelWorld(np.vstack(centres), cell)


def test_rays_stop_at_the_wall_s_face_exactly_and_miss_beyond_it():
    world = _wall()
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(2000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origin = np.array([0.3, 0.1, -0.2])
    r = world.raycast(origin, dirs, 30.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (2.0 - origin[0]) / dirs[:, 0]
    hit = origin + t[:, None] * dirs
    expect = (dirs[:, 0] > 0) & (np.abs(hit[:, 1:]) < 2.0).all(1)
    edge = (np.abs(np.abs(hit[:, 1:]) - 2.0) < 1e-6).any(1)  # grazing the slab's rim
    assert np.array_equal(np.isfinite(r)[~edge], expect[~edge])
    np.testing.assert_allclose(r[expect & ~edge], t[expect & ~edge], atol=1e-9)
    short = world.raycast(origin, dirs, 2.5)
    assert np.array_equal(np.isfinite(short), np.isfinite(r) & (r <= 2.5))


def test_signed_distance_is_the_exact_distance_to_the_nearest_cube():
    world = VoxelWorld(np.array([[0.5, 0.5, 0.5], [3.5, 0.5, 0.5]]), 1.0)
    pts = np.array([[2.0, 0.5, 0.5], [0.5, 2.5, 0.5], [2.0, 2.0, 2.0], [0.6, 0.5, 0.5]])
    np.testing.assert_allclose(world.signed_distance(pts),
                               [1.0, 1.5, np.sqrt(3.0), -0.4], atol=1e-12)
    assert world.occupied(pts, within=1.0).tolist() == [True, False, False, True]


def test_a_voxel_world_survives_its_attachment_bytes_and_refuses_others():
    world = _wall(0.2)
    back = VoxelWorld.from_bytes(world.to_bytes())
    assert np.array_equal(back.grid, world.grid) and back.cell == world.cell
    np.testing.assert_allclose(back.lo, world.lo)
    with pytest.raises(InputError, match="not a voxel world"):
        VoxelWorld.from_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(InputError):
        VoxelWorld(np.zeros((0, 3)), 0.1)


@pytest.mark.realdata
def test_rays_in_a_real_building_agree_with_octomap_s_own_ray_casting():
    """OctoMap's ``castRay`` on its own tree of Freiburg building 079 and our traversal of
    the same cells: the same first cell, so ranges within one cell's diagonal."""
    octomap = pytest.importorskip("octomap")
    bt = data_root() / "octomap" / "geb079.bt"
    if not bt.exists():
        pytest.skip(f"{bt} not found (set SLAM_HILBERT_DATA)")
    world = VoxelWorld.from_octomap(bt)
    tree = octomap.OcTree(0.1)
    tree.readBinary(str(bt).encode())
    rng = np.random.default_rng(1)
    dirs = rng.normal(size=(300, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origin = np.array([3.0, 0.0, 0.8])  # in the corridor
    ours = world.raycast(origin, dirs, 20.0)
    theirs = np.full(len(dirs), np.inf)
    for i, d in enumerate(dirs):
        end = np.zeros(3)
        if tree.castRay(origin, d, end, ignoreUnknownCells=True, maxRange=20.0):
            theirs[i] = np.linalg.norm(end - origin)  # the hit cell's centre
    both = np.isfinite(ours) & np.isfinite(theirs)
    assert both.mean() > 0.9 and np.array_equal(np.isfinite(ours), np.isfinite(theirs))
    assert np.abs(ours[both] - theirs[both]).max() <= np.sqrt(3) * world.cell


def test_a_walk_through_a_voxel_world_replays_with_its_truth(tmp_path):
    """A log written by ``write_posed_log`` through a voxel world carries it: the replay
    scores its map against the cells (AUC) and its track against the true walk."""
    from slam_hilbert.cli.main import main
    from slam_hilbert.sim.posed_log import walked_poses, write_posed_log
    from slam_hilbert.sim.world3d import LidarSimConfig, offices_world

    boxes = offices_world()
    g = np.arange(0.05, 12.0, 0.1)  # the first offices' solids, sampled into 0.1 m cells
    x, y, z = np.meshgrid(g, g - 5.0, np.arange(-0.05, 2.7, 0.1), indexing="ij")
    cells = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    world = VoxelWorld(cells[boxes.signed_distance(cells) <= 0.0], 0.1)
    steps = [(0.0, 0.0)] * 3 + [(0.3, 0.0)] * 20
    truth = walked_poses(steps, (1.5, 1.15, 0.0), 0.9)
    lidar = LidarSimConfig(rings=16, azimuths=360)
    write_posed_log(tmp_path / "walk.mcap", world, truth, lidar, 0.5)
    assert main(["replay", str(tmp_path / "walk.mcap"), "--out", str(tmp_path / "run")]) == 0
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["ate_rms_m"] < 0.03 and m["auc"] > 0.97, (m["ate_rms_m"], m["auc"])
    assert m["frontend_doubtful_fits"] == 0 and "warnings" not in m


def test_an_unreadable_octomap_file_is_a_clear_error(tmp_path):
    pytest.importorskip("octomap")
    bad = tmp_path / "bad.bt"
    bad.write_bytes(b"# not an octree\n" + bytes(range(256)))
    with pytest.raises(InputError, match="not a readable OctoMap"):
        VoxelWorld.from_octomap(bad)
    with pytest.raises(InputError, match="no such OctoMap file"):
        VoxelWorld.from_octomap(tmp_path / "missing.bt")


def test_a_damaged_voxel_world_attachment_is_warned_about_and_not_scored(tmp_path, caplog):
    from slam_hilbert.io.cloud_log import VOXEL_WORLD_ATTACHMENT, index_cloud_log
    from slam_hilbert.pipeline.cloud_truth import WorldTests
    from slam_hilbert.sensors.cloud import CloudSamplingConfig
    from slam_hilbert.sim.posed_log import walked_poses, write_posed_log
    from slam_hilbert.sim.world3d import LidarSimConfig

    log = tmp_path / "w.mcap"
    write_posed_log(log, _wall(0.2), walked_poses([(0.1, 0.0)] * 3, (0.0, 0.0, 0.0), 0.0),
                    LidarSimConfig(rings=4, azimuths=36), 0.5)
    index = index_cloud_log(log)
    assert WorldTests.of_log(index, CloudSamplingConfig(), log).world is not None
    index.attachments[VOXEL_WORLD_ATTACHMENT] = b"damaged"
    assert WorldTests.of_log(index, CloudSamplingConfig(), log).world is None
    assert "world attachment is malformed" in caplog.text


@pytest.mark.realdata
@pytest.mark.slow
def test_a_lidar_carried_through_a_real_building_without_odometry_keeps_its_track(tmp_path):
    """Real geometry (OctoMap's cells of Freiburg building 079): a 32-beam lidar carried
    down its corridor, frames 0.5 s apart, turning about in three frames of 60° and
    walking back, no odometry. The track stays within 5 cm of the truth after alignment
    (KISS-ICP and GenZ-ICP lose this kind of track by metres:
    ``experiments/real_geometry_3d.py``), no fit is doubted, and the map scores against
    the cells as the full-size run does."""
    pytest.importorskip("octomap")
    bt = data_root() / "octomap" / "geb079.bt"
    if not bt.exists():
        pytest.skip(f"{bt} not found (set SLAM_HILBERT_DATA)")
    from slam_hilbert.cli.main import main
    from slam_hilbert.sim.posed_log import walked_poses, write_posed_log
    from slam_hilbert.sim.world3d import LidarSimConfig

    world = VoxelWorld.from_octomap(bt)
    steps = ([(0.0, 0.0)] * 3 + [(0.36, 0.0)] * 14 + [(0.0, np.radians(60.0))] * 3
             + [(0.36, 0.0)] * 10)
    truth = walked_poses(steps, (-4.0, -0.05, 0.0), 0.78)
    lidar = LidarSimConfig(rings=32, azimuths=512, fov_up=np.radians(45.0),
                           fov_down=np.radians(-45.0), max_range=40.0)
    write_posed_log(tmp_path / "walk.mcap", world, truth, lidar, 0.5)
    assert main(["replay", str(tmp_path / "walk.mcap"), "--out", str(tmp_path / "run")]) == 0
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["ate_rms_m"] < 0.05 and m["auc"] > 0.98, (m["ate_rms_m"], m["auc"])
    assert m["frontend_doubtful_fits"] == 0 and m["frontend_heading_searches"] >= 1
