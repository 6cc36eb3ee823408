"""Small synthetic labelled worlds for unit tests."""

from __future__ import annotations

import numpy as np


def disc_world(n: int, seed: int, radius: float = 2.0):
    """Points in a 10 m square labelled by a disc obstacle of ``radius`` at the origin."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-5, 5, (n, 2))
    y = (np.hypot(X[:, 0], X[:, 1]) < radius).astype(float)
    return X, y


def copy_log(src, dst, odom_times: np.ndarray | None = None,
             odom_poses: np.ndarray | None = None, edit_scan=None, **writer) -> None:
    """Copy a (simulated) log with its odometry replaced by the given track (default: the
    same); mounting, world and ground truth unchanged; ``edit_scan(scan)`` may return the
    scan to write instead (``LaserScan``), or None to drop it; ``writer`` goes to
    ``LogWriter`` (e.g. ``compress=False``)."""
    from slam_hilbert.io import (
        GROUND_TRUTH_TOPIC,
        WORLD_ATTACHMENT,
        LogWriter,
        index_log,
        read_log,
    )

    idx = index_log(src)
    if odom_times is None:
        odom_times, odom_poses = idx.odom_times, idx.odom_poses
    with LogWriter(dst, **writer) as w:
        w.write_mount(idx.odom_times[0], idx.mount)
        if WORLD_ATTACHMENT in idx.attachments:
            w.write_attachment(WORLD_ATTACHMENT, idx.attachments[WORLD_ATTACHMENT])
        for t, p in zip(idx.ground_truth_times, idx.ground_truth_poses, strict=True):
            w.write_odometry(t, p, topic=GROUND_TRUTH_TOPIC, frame_id="map")
        for t, p in zip(odom_times, odom_poses, strict=True):
            w.write_odometry(t, p)
        for rec in read_log(src, index=idx):
            s = edit_scan(rec.scan) if edit_scan else rec.scan
            if s is None:
                continue
            w.write_scan(s.stamp, s.ranges, s.angle_min, s.angle_increment, s.range_min,
                         s.range_max)


def write_small_log(path, stamps, n_beams=10, odom_span=(0.0, 10.0), extra=None,
                    chunk_size=1 << 20) -> None:
    """A tiny MCAP log: odometry x = t every 0.05 s over ``odom_span``, a laser mounted
    0.2 m ahead, a scan of ``n_beams`` ranges 1–2 m at each of ``stamps``; ``extra(writer)``
    may add more (damaged) messages."""
    from slam_hilbert.io import LogWriter

    with LogWriter(path, chunk_size=chunk_size) as w:
        w.write_mount(0.0, np.array([0.2, 0.0, 0.0]))
        for t in np.arange(odom_span[0], odom_span[1] + 1e-9, 0.05):
            w.write_odometry(t, np.array([t, 0.0, 0.0]))
        for t in stamps:
            w.write_scan(t, np.linspace(1, 2, n_beams), -0.5, 0.1, 0.1, 10.0)
        if extra:
            extra(w)
