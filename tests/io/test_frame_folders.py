"""Folders of lidar frames as 3D users keep them (KITTI ``.bin`` with ``times.txt`` and
``poses.txt``, PCD in its three encodings with a per-point time field, PLY): each read
back to the points written, replayed without odometry onto the truth ``poses.txt``
gives, and a mixed or empty folder refused in one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from slam_hilbert.cli.main import main
from slam_hilbert.errors import SlamHilbertError
from slam_hilbert.geometry.se3 import invert
from slam_hilbert.io.cloud_files import write_ply
from slam_hilbert.io.cloud_log import index_cloud_log, read_clouds
from slam_hilbert.io.frames import lzf_decompress, read_frame
from slam_hilbert.sim.world3d import LidarSimConfig, simulate_3d

EPOCH = 1.7e9  # s: a stamp of these years, as drivers name frames


def lzf_compress(data: bytes) -> bytes:
    """A small LZF encoder: runs of one byte as back references, the rest as literals
    (enough to exercise both kinds of chunk the decoder reads)."""
    out, i, n = bytearray(), 0, len(data)
    lit = bytearray()

    def flush() -> None:
        while lit:
            part = lit[:32]
            out.append(len(part) - 1)
            out.extend(part)
            del lit[:32]

    while i < n:
        run = 1
        while i + run < n and data[i + run] == data[i] and run < 265:
            run += 1
        if run >= 4:  # one literal byte, then copy it run - 1 times from 1 back
            lit.append(data[i])
            flush()
            length = run - 1 - 2
            if length < 7:
                out.append(length << 5)
            else:
                out.extend([7 << 5, length - 7])
            out.append(0)
            i += run
        else:
            lit.append(data[i])
            i += 1
    flush()
    return bytes(out)


def write_pcd(path: Path, points: np.ndarray, times: np.ndarray | None, kind: str,
              time_field: str = "t") -> None:
    fields = ["x", "y", "z"] + ([time_field] if times is not None else [])
    tdt = {"t": ("U", 4, "<u4", 1e9), "time": ("F", 4, "<f4", 1.0),
           "timestamp": ("F", 8, "<f8", 1.0), "offset_time": ("U", 4, "<u4", 1e9)}
    cols = [points[:, k].astype("<f4") for k in range(3)]
    types, sizes = ["F"] * 3, [4] * 3
    if times is not None:
        t, s, dt, scale = tdt[time_field]
        cols.append((times * scale).astype(dt))
        types.append(t)
        sizes.append(s)
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {' '.join(fields)}\nSIZE "
            f"{' '.join(map(str, sizes))}\nTYPE {' '.join(types)}\nCOUNT "
            f"{' '.join(['1'] * len(fields))}\nWIDTH {len(points)}\nHEIGHT 1\n"
            f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\nDATA {kind}\n").encode()
    if kind == "ascii":
        body = "\n".join(" ".join(repr(float(c[i])) for c in cols)
                         for i in range(len(points))).encode() + b"\n"
    elif kind == "binary":
        rec = np.empty(len(points), [(f, c.dtype) for f, c in zip(fields, cols, strict=True)])
        for f, c in zip(fields, cols, strict=True):
            rec[f] = c
        body = rec.tobytes()
    else:
        raw = b"".join(c.tobytes() for c in cols)
        packed = lzf_compress(raw)
        body = np.array([len(packed), len(raw)], "<u4").tobytes() + packed
    path.write_bytes(head + body)


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Clouds (sensor frame) and true sensor poses (first frame's coordinates) of a
    simulated drive, 2 frames a second."""
    tmp = tmp_path_factory.mktemp("frames")
    simulate_3d(tmp / "w.mcap", LidarSimConfig(duration=10.0, azimuths=180, scan_rate=2.0,
                                               speed=1.0))
    idx = index_cloud_log(tmp / "w.mcap")
    recs = list(read_clouds(tmp / "w.mcap", idx))
    first = invert(recs[0].sensor_pose)
    return ([r.points for r in recs], np.array([first @ r.sensor_pose for r in recs]),
            np.array([r.stamp for r in recs]))


def _kitti_folder(folder: Path, clouds, poses, stamps) -> Path:
    folder.mkdir()
    for k, pts in enumerate(clouds):
        data = np.column_stack([pts, np.ones(len(pts))]).astype("<f4")
        (folder / f"{k:06d}.bin").write_bytes(data.tobytes())
    np.savetxt(folder / "times.txt", stamps - stamps[0] + 0.5)
    np.savetxt(folder / "poses.txt", poses[:, :3, :].reshape(len(poses), 12))
    return folder


def test_pcd_encodings_and_time_fields_read_back_as_written(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-20, 20, (500, 3))
    pts[100:150] = pts[100]  # a run of equal bytes for the compressed encoding
    times = np.sort(rng.uniform(0, 0.1, 500))
    for kind in ("ascii", "binary", "binary_compressed"):
        for field in ("t", "time", "timestamp", "offset_time"):
            p = tmp_path / f"{kind}_{field}.pcd"
            write_pcd(p, pts, times + (1.7e9 if field == "timestamp" else 0.0), kind, field)
            f = read_frame(p)
            assert np.abs(f.points - pts).max() < 1e-5
            assert np.abs(f.point_times - (times - times[0])).max() < 2e-6
            assert (f.absolute_start is not None) == (field == "timestamp")
    assert lzf_decompress(np.frombuffer(b"\x40\x00", np.uint8), 3) is None  # bad reference
    write_ply(tmp_path / "a.ply", pts)
    assert np.abs(read_frame(tmp_path / "a.ply").points - pts).max() < 1e-5


@pytest.mark.long
def test_a_kitti_folder_replays_without_odometry_onto_its_poses(frames, tmp_path, capsys):
    clouds, poses, stamps = frames
    folder = _kitti_folder(tmp_path / "seq", clouds, poses, stamps)
    assert main(["replay", str(folder), "--out", str(tmp_path / "slam")]) == 0
    m = json.loads((tmp_path / "slam" / "metrics.json").read_text())
    assert m["scans"] == len(clouds) and m["ate_rms_m"] < 0.05
    assert "stamps from times.txt" in capsys.readouterr().err
    t = np.loadtxt(tmp_path / "slam" / "trajectory.tum")[:, 0]
    assert np.allclose(t, stamps - stamps[0] + 0.5, atol=1e-6)
    assert main(["replay", str(folder), "--out", str(tmp_path / "given"), "--poses",
                 "given"]) == 0
    given = json.loads((tmp_path / "given" / "metrics.json").read_text())
    assert given["ate_rms_m"] < 1e-4 and given["training_auc"] > 0.95
    assert main(["convert", str(folder), "--out", str(tmp_path / "seq.mcap")]) == 0
    assert "/ground_truth" in capsys.readouterr().out


@pytest.mark.parametrize("fmt", ["pcd", "ply"])
def test_pcd_and_ply_folders_replay_with_stamps_from_their_names(frames, tmp_path, fmt):
    clouds, poses, stamps = frames
    folder = tmp_path / fmt
    folder.mkdir()
    for pts, t in zip(clouds, stamps, strict=True):
        name = folder / f"{round((t + EPOCH) * 1e9)}.{fmt}"  # nanosecond stamps as names
        if fmt == "pcd":
            write_pcd(name, pts, np.linspace(0.0, 0.05, len(pts)), "binary")
        else:
            write_ply(name, pts)
    np.savetxt(folder / "poses.txt", poses[:, :3, :].reshape(len(poses), 12))
    assert main(["replay", str(folder), "--out", str(tmp_path / "r")]) == 0
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert m["scans"] == len(clouds) and m["ate_rms_m"] < 0.05
    t = np.loadtxt(tmp_path / "r" / "trajectory.tum")[:, 0]
    assert np.allclose(t, stamps + EPOCH, atol=1e-6)


def test_mixed_empty_and_unposed_folders_are_one_line_errors(frames, tmp_path, capsys):
    clouds = frames[0]
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    (mixed / "a.bin").write_bytes(np.zeros((10, 4), "<f4").tobytes())
    write_ply(mixed / "b.ply", clouds[0])
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "readme.txt").write_text("nothing")
    bare = tmp_path / "bare"
    bare.mkdir()
    write_ply(bare / "0.ply", clouds[0])
    for folder, said, extra in ((mixed, "several formats (1 .bin, 1 .ply)", []),
                                (bare, "needs the frames' poses.txt", ["--poses", "given"])):
        assert main(["replay", str(folder), "--out", str(tmp_path / "r"), *extra]) == 1
        err = capsys.readouterr().err.strip()
        assert said in err and err.count("\n") == 0, err
    with pytest.raises(SlamHilbertError):
        from slam_hilbert.io.frame_folder import frame_files

        frame_files(empty)
