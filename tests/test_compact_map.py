"""Query-only map files (.hmap): exact varints, queries that answer like the full map's
within the quantisation's own bound, held-out AUC kept, a fraction of the size."""

from __future__ import annotations

import numpy as np
import pytest

from slam_hilbert import HilbertMap, SparseFeatures
from slam_hilbert.cli.main import main
from slam_hilbert.errors import InputError, SlamHilbertError
from slam_hilbert.evaluation.metrics import roc_auc
from slam_hilbert.features import make_features
from slam_hilbert.maps.compact import decode_varints, encode_varints, write_compact_map
from slam_hilbert.maps.hilbert_map import load_map
from slam_hilbert.sensors.cloud import ray_samples


def room_scan(n: int = 6000, seed: int = 0) -> np.ndarray:
    """Returns of a sensor at the origin inside a 6 × 4 × 3 m box (walls, floor, ceiling)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    half = np.array([3.0, 2.0, 1.5])
    t = np.min(np.where(np.abs(d) > 1e-9, half / np.abs(d), np.inf), axis=1)
    return d * t[:, None]


@pytest.fixture(scope="module")
def room():
    X, y, _ = ray_samples(room_scan(), np.eye(4), rng=np.random.default_rng(1))
    Xt, yt, _ = ray_samples(room_scan(2000, seed=5), np.eye(4), rng=np.random.default_rng(6))
    return X, y, Xt, yt


def test_varints_round_trip_at_every_byte_boundary():
    edges = [0, 1, 127, 128, 16383, 16384, 2**21 - 1, 2**21, 2**35, 2**56 - 1, 2**62]
    rng = np.random.default_rng(0)
    v = np.concatenate([edges, rng.integers(0, 2**40, 500)])
    buf = encode_varints(v)
    assert np.array_equal(decode_varints(buf), v)
    assert len(encode_varints(np.arange(128))) == 128  # one byte below 2⁷
    assert len(encode_varints([2**14])) == 3
    with pytest.raises(SlamHilbertError, match="truncated"):
        decode_varints(np.array([0x81, 0x80], np.uint8))  # a last byte saying more


@pytest.mark.parametrize("bits", [8, 16])
def test_query_only_map_answers_like_the_full_map(tmp_path, room, bits):
    X, y, Xt, yt = room
    hm = HilbertMap(SparseFeatures(radius=0.4), fit_intercept=True).fit(X, y, epochs=1)
    hm.save(tmp_path / "m.npz")
    info = write_compact_map(hm, tmp_path / "m.hmap", bits=bits)
    small = load_map(tmp_path / "m.hmap")
    # the quantisation's own bound: each weight off by at most half its group's step
    w = hm.coef_[np.flatnonzero(hm.coef_)]
    step = np.abs(w).max() / ((1 << (bits - 1)) - 1)
    phi = hm.features.transform(Xt)
    bound = 0.5 * step * np.asarray(abs(phi).sum(axis=1)).ravel()
    diff = np.abs(small.log_odds(Xt) - hm.log_odds(Xt))
    assert (diff <= bound + 1e-9).all()
    assert roc_auc(yt, small.occupancy(Xt)) == pytest.approx(roc_auc(yt, hm.occupancy(Xt)),
                                                              abs=0.002 if bits == 8 else 1e-4)
    # space no data reached answers 0.5 exactly, as in the full map (intercept ≠ 0)
    far = np.array([[30.0, 30.0, 30.0], [-20.0, 5.0, 0.0]])
    assert np.array_equal(small.occupancy(far), [0.5, 0.5])
    full_size = (tmp_path / "m.npz").stat().st_size
    assert info["bytes"] < full_size / (12 if bits == 8 else 6), (info, full_size)
    assert info["nonzero_weights"] == len(w)


def test_query_only_dense_features_and_2d(tmp_path, room):
    X, y, Xt, _ = room
    feats = make_features("fourier", n_components=400, gamma=2.0, random_state=0)
    hm = HilbertMap(feats).fit(X, y, epochs=1)
    write_compact_map(hm, tmp_path / "f.hmap", bits=16)
    assert np.abs(load_map(tmp_path / "f.hmap").log_odds(Xt) - hm.log_odds(Xt)).max() < 0.01
    X2 = np.random.default_rng(0).uniform(-2, 2, (3000, 2))
    y2 = (np.hypot(*X2.T) > 1.5).astype(float)
    hm2 = HilbertMap(SparseFeatures(radius=0.5)).fit(X2, y2, epochs=2)
    write_compact_map(hm2, tmp_path / "two.hmap")
    q = np.random.default_rng(1).uniform(-2, 2, (500, 2))
    got = load_map(tmp_path / "two.hmap").occupancy(q) > 0.5
    assert (got == (hm2.occupancy(q) > 0.5)).mean() > 0.99


def test_query_only_map_refuses_training_and_bad_files(tmp_path, room):
    X, y, _, _ = room
    hm = HilbertMap(SparseFeatures(radius=0.4)).fit(X[:5000], y[:5000], epochs=1)
    write_compact_map(hm, tmp_path / "m.hmap")
    small = load_map(tmp_path / "m.hmap")
    with pytest.raises(InputError, match="query-only"):
        small.partial_fit(X[:100], y[:100])
    with pytest.raises(InputError, match=r"\.hmap"):
        write_compact_map(hm, tmp_path / "m.npz")
    with pytest.raises(InputError, match="bits"):
        write_compact_map(hm, tmp_path / "x.hmap", bits=4)
    raw = (tmp_path / "m.hmap").read_bytes()
    (tmp_path / "cut.hmap").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(SlamHilbertError, match=r"cut\.hmap"):
        load_map(tmp_path / "cut.hmap")


def test_export_compact_from_the_command_line(tmp_path, room, capsys):
    X, y, Xt, _ = room
    hm = HilbertMap(SparseFeatures(radius=0.4)).fit(X, y, epochs=1)
    hm.save(tmp_path / "m.npz", extra={"bounds": [-3, 3, -2, 2, -1.5, 1.5]})
    assert main(["export", str(tmp_path / "m.npz"), "--compact", str(tmp_path / "m.hmap"),
                 "--bits", "16"]) == 0
    assert "non-zero weights at 16 bits" in capsys.readouterr().out
    small = load_map(tmp_path / "m.hmap")
    assert small.map_metadata_["bounds"] == [-3, 3, -2, 2, -1.5, 1.5]
    assert np.abs(small.log_odds(Xt) - hm.log_odds(Xt)).max() < 0.01
    assert main(["export", str(tmp_path / "m.npz"), "--compact", str(tmp_path / "m.bin")]) == 1
