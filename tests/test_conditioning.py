"""Odometry conditioning: the reversing repair against a true path and the FR079 relations."""

from __future__ import annotations

import numpy as np
import pytest

from slam_hilbert.io import ReadStats, index_log, read_log
from slam_hilbert.io.carmen import read_relations
from slam_hilbert.io.conditioning import resign_reversing
from slam_hilbert.io.convert import carmen_to_mcap


def _arc_drive(speeds: np.ndarray, yaw_rate: float = 0.3, dt: float = 0.1):
    """Odometry of a drive on an arc, integrated with the signed speeds (truth) and with
    their magnitudes (a driver that ignores reversing)."""
    def integrate(v):
        p = np.zeros((len(v), 3))
        for i in range(1, len(v)):
            th = p[i - 1, 2]
            p[i] = p[i - 1] + [v[i] * dt * np.cos(th), v[i] * dt * np.sin(th), yaw_rate * dt]
        return p
    return integrate(speeds), integrate(np.abs(speeds))


def test_reversing_odometry_is_re_signed_back_onto_the_true_path():
    v = np.r_[np.full(20, 0.5), np.zeros(3), np.full(15, -0.4), np.full(10, 0.3)]
    truth, buggy = _arc_drive(v)
    fixed, n = resign_reversing(buggy, v)
    assert n == 15
    np.testing.assert_allclose(fixed, truth, atol=1e-12)
    same, n0 = resign_reversing(truth, v)  # a healthy track is left alone
    assert n0 == 0 and np.array_equal(same, truth)
    assert resign_reversing(buggy, np.zeros(len(v)))[1] == 0  # no velocities: no repair
    # a twist filled in the odometry frame: forward along +x, backing up along -x, then
    # forward along -x (heading π) — vx < 0 in the last two, a mix the |v| defect never gives
    heading = np.r_[np.zeros(41), np.full(20, np.pi)]
    v_world = np.r_[0.0, np.full(20, 0.5), np.full(40, -0.5)]
    track = np.column_stack([np.cumsum(v_world * 0.1), np.zeros(61), heading])
    assert resign_reversing(track, v_world)[1] == 0


def test_carmen_velocities_reach_the_repair(tmp_path):
    v = np.r_[np.full(10, 0.5), np.full(10, -0.5)]
    _, buggy = _arc_drive(v, yaw_rate=0.0)
    lines = [f"ODOM {x:.6f} {y:.6f} {th:.6f} {s} 0 0 {100 + 0.1 * i:.3f} host 0"
             for i, ((x, y, th), s) in enumerate(zip(buggy, v, strict=True))]
    lines.append("FLASER 3 1.0 1.0 1.0 0 0 0 0 0 0 101.85 host 0")
    p = tmp_path / "rev.clf"
    p.write_text("\n".join(lines) + "\n")
    out = tmp_path / "rev.mcap"
    carmen_to_mcap(p, out)
    stats = ReadStats()
    (rec,) = list(read_log(out, stats=stats))  # 0.45 m out, then 0.475 m back by 1.85 s
    np.testing.assert_allclose(rec.odom_pose, [-0.025, 0, 0], atol=1e-6)
    assert stats.repaired["odometry_forward_while_reversing"] == 10
    raw = index_log(out, repair_reversing=False)
    assert raw.odom_poses[-1, 0] == pytest.approx(0.95)


@pytest.mark.realdata
def test_fr079_reversing_repair_against_the_relations(shared_data, tmp_path):
    """FR079's odometry advances while the robot backs up: with the repair, no relation
    shorter than 3 s is off by more than 0.3 m under odometry alone (30 are without)."""
    from slam_hilbert.geometry.se2 import between, interpolate_poses

    out = tmp_path / "fr.mcap"
    carmen_to_mcap(shared_data / "fr079" / "fr079.clf.bz2", out)
    rel = read_relations(shared_data / "fr079" / "fr079.relations")
    rel = rel[rel[:, 1] - rel[:, 0] < 3.0]
    bad = []
    for repair in (False, True):
        idx = index_log(out, repair_reversing=repair)
        est = between(interpolate_poses(rel[:, 0], idx.odom_times, idx.odom_poses),
                      interpolate_poses(rel[:, 1], idx.odom_times, idx.odom_poses))
        e = between(rel[:, 2:5], est)
        bad.append(int((np.hypot(e[:, 0], e[:, 1]) > 0.3).sum()))
    assert bad[0] >= 20 and bad[1] == 0
