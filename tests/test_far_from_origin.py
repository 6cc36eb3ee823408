"""Logs far from the origin, as real outdoor logs in UTM are (northing 5,300 km): the same
log moved there replays to the same trajectory and map as at home, in 2D and 3D, and a
map saved there reads back the same; a map asked to span more than its lattice keys can
name refuses with a clear error instead of sharing weights between places."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from slam_hilbert.cli.main import main
from slam_hilbert.errors import InputError
from slam_hilbert.features import SparseFeatures
from slam_hilbert.geometry.se3 import quaternion_to_matrix
from slam_hilbert.io.mcap_writer import LogWriter
from slam_hilbert.io.ros2_msgs import (
    decode_odometry3d,
    decode_tf3d,
    encode_odometry,
    encode_tf3d,
)
from slam_hilbert.maps.hilbert_map import HilbertMap, load_map
from slam_hilbert.sim.world2d import SimConfig, simulate
from slam_hilbert.sim.world3d import LidarSimConfig, simulate_3d

UTM = np.array([512_345.0, 5_300_123.0, 0.0])  # m: an easting and a northing in Europe


def moved_odometry(src: Path, dst: Path, offset: np.ndarray) -> None:
    """``src`` with its odometry frame moved by ``offset`` (x, y, z): ``/odom`` and TF
    odom → base_link shifted, map → odom shifted back, so the world (ground truth,
    clouds) stays where it was and only the odometry's coordinates are far away."""
    with open(src, "rb") as fh, LogWriter(dst) as w:
        reader = make_reader(fh)
        for att in reader.iter_attachments():
            w.write_attachment(att.name, att.data, att.media_type)
        for schema, channel, msg in reader.iter_messages(log_time_order=True):
            data, t = msg.data, msg.log_time * 1e-9
            if channel.topic == "/odom":
                stamp, frame, child, pose, vx = decode_odometry3d(data)
                p = np.array(pose)
                p[:3] += offset
                data = encode_odometry(stamp, frame, child, p, (vx, 0.0))
            elif channel.topic == "/tf":
                moved = []
                for stamp, parent, child, tr, q in decode_tf3d(data):
                    if (parent, child) == ("odom", "base_link"):
                        tr = tr + offset
                    elif (parent, child) == ("map", "odom"):
                        R = quaternion_to_matrix(q)
                        tr = tr - R @ offset
                    moved.append((stamp, parent, child, tr, q))
                data = encode_tf3d(moved)
            w.write_raw(channel.topic, schema.name, t, data)


def _replay(log: Path, out: Path) -> dict:
    assert main(["replay", str(log), "--out", str(out)]) == 0
    return json.loads((out / "metrics.json").read_text())


def test_a_map_in_utm_coordinates_learns_and_reads_back_as_at_home(tmp_path):
    rng = np.random.default_rng(0)
    th = rng.uniform(0, 2 * np.pi, 30_000)
    wall = rng.random(len(th)) < 0.5
    r = np.where(wall, 3.0, rng.uniform(0.0, 2.5, len(th)))
    X = np.column_stack([r * np.cos(th), r * np.sin(th)])
    y = wall.astype(float)
    home = HilbertMap(SparseFeatures(radius=0.5), random_state=0).partial_fit(X, y)
    far = HilbertMap(SparseFeatures(radius=0.5), random_state=0).partial_fit(X + UTM[:2], y)
    Q = rng.uniform(-4, 4, (5000, 2))
    assert np.abs(far.log_odds(Q + UTM[:2]) - home.log_odds(Q)).max() < 1e-6
    far.save(tmp_path / "far.npz")
    back = load_map(tmp_path / "far.npz")
    assert np.abs(back.log_odds(Q + UTM[:2]) - home.log_odds(Q)).max() < 1e-6
    nz = np.flatnonzero(back.coef_)
    assert np.abs(back.features.center_positions(nz) - UTM[:2]).max() < 4.0
    # 3D, with the finest kernel the configuration allows (keys reach ±419 km there)
    X3 = np.column_stack([X, rng.uniform(0, 2, len(X))])
    m3 = HilbertMap(SparseFeatures(radius=0.05), random_state=0).partial_fit(X3 + UTM, y)
    assert m3.features.origin_ is not None and np.isfinite(m3.log_odds(X3[:10] + UTM)).all()
    with pytest.raises(InputError, match="km from the map's origin"):
        m3.partial_fit(X3[:10] + UTM + [2_000_000.0, 0.0, 0.0], y[:10])


def test_a_2d_log_with_utm_odometry_replays_as_at_home(tmp_path):
    log = tmp_path / "home.mcap"
    simulate(log, SimConfig(seed=3, duration=20.0))
    far = tmp_path / "far.mcap"
    moved_odometry(log, far, UTM * [1, 1, 0])
    home, away = _replay(log, tmp_path / "h"), _replay(far, tmp_path / "f")
    assert away["ate_rms_m"] == pytest.approx(home["ate_rms_m"], abs=0.003)
    assert away["auc"] == pytest.approx(home["auc"], abs=0.003) and away["auc"] > 0.99
    t_home = np.loadtxt(tmp_path / "h" / "trajectory.tum")
    t_far = np.loadtxt(tmp_path / "f" / "trajectory.tum")
    assert np.abs(t_far[:, 1:3] - UTM[:2] - t_home[:, 1:3]).max() < 0.02


@pytest.mark.long
def test_a_3d_log_with_utm_odometry_replays_as_at_home(tmp_path):
    log = tmp_path / "home.mcap"
    simulate_3d(log, LidarSimConfig(duration=6.0, azimuths=180, scan_rate=5.0))
    far = tmp_path / "far.mcap"
    moved_odometry(log, far, UTM)
    home, away = _replay(log, tmp_path / "h"), _replay(far, tmp_path / "f")
    assert away["ate_rms_m"] == pytest.approx(home["ate_rms_m"], abs=0.003)
    assert away["ate_rms_m"] < 0.02
    assert away["auc"] == pytest.approx(home["auc"], abs=0.003) and away["auc"] > 0.98
