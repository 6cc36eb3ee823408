"""The map core in 3D: Gaussian inputs with 3×3 covariances against Monte Carlo, learning a
3D obstacle against its true geometry, gradients against finite differences, persistence,
and the per-dimension defaults."""

from __future__ import annotations

import numpy as np
import pytest

from slam_hilbert import (
    FourierFeatures,
    HilbertMap,
    NystroemFeatures,
    SparseFeatures,
    TiledNystroemFeatures,
    load_map,
)
from slam_hilbert.evaluation.metrics import roc_auc
from slam_hilbert.maps.hilbert_map import default_alpha

MAKERS = {
    "sparse": lambda: SparseFeatures(radius=0.8, spacing=0.4),
    "fourier": lambda: FourierFeatures(n_components=300, gamma=1.0, random_state=0,
                                       dtype="float64"),
    "nystroem": lambda: NystroemFeatures(n_components=80, gamma=1.0, random_state=0),
    "nystroem_tiled": lambda: TiledNystroemFeatures(gamma=2.0, tile=3),
}


def ball_world(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Points in a 6 m cube labelled by a ball of radius 1.2 m at the origin (truth)."""
    X = np.random.default_rng(seed).uniform(-3, 3, (n, 3))
    return X, (np.linalg.norm(X, axis=1) < 1.2).astype(float)


def _dense(a):
    return a.toarray() if hasattr(a, "toarray") else np.asarray(a)


@pytest.mark.parametrize("kind", sorted(MAKERS))
def test_gaussian_inputs_with_3x3_covariances_match_monte_carlo(kind):
    f = MAKERS[kind]().fit(np.random.default_rng(6).uniform(-2, 2, (2000, 3)))
    mean = np.array([0.3, -0.2, 0.1])
    cov = np.array([[0.09, 0.03, 0.01], [0.03, 0.04, -0.01], [0.01, -0.01, 0.05]])
    n = 400_000
    pts = np.random.default_rng(0).multivariate_normal(mean, cov, n)
    phi = f.transform(pts)
    truth = np.asarray(phi.mean(axis=0)).ravel()
    scale = np.abs(truth).max()
    se = 3.0 / np.sqrt(n) * scale
    exact = _dense(f.transform_gaussian(mean[None], cov[None], method="exact")).ravel()
    quad = _dense(f.transform_gaussian(mean[None], cov[None], method="quadrature")).ravel()
    assert np.abs(exact - truth).max() < se + 2e-3 * scale
    assert np.abs(quad - truth).max() < se + 1e-2 * scale
    zero = _dense(f.transform_gaussian(mean[None], np.zeros((1, 3, 3)))).ravel()
    np.testing.assert_allclose(zero, _dense(f.transform(mean[None])).ravel(), atol=1e-9)


@pytest.mark.parametrize("kind", sorted(MAKERS))
def test_learns_a_ball_against_its_true_geometry(kind):
    X, y = ball_world(30000, seed=1)
    m = HilbertMap(MAKERS[kind]())
    for s in range(0, len(X), 1000):
        m.partial_fit(X[s : s + 1000], y[s : s + 1000])
    Xt, yt = ball_world(5000, seed=2)
    assert roc_auc(yt, m.occupancy(Xt)) > 0.97


@pytest.mark.parametrize("kind", sorted(MAKERS))
def test_3d_gradient_matches_finite_differences(kind):
    X, y = ball_world(6000, seed=3)
    m = HilbertMap(MAKERS[kind]()).fit(X, y, epochs=1)
    q = np.random.default_rng(0).uniform(-2, 2, (40, 3))
    h = 1e-5
    fd = np.column_stack([(m.occupancy(q + h * e) - m.occupancy(q - h * e)) / (2 * h)
                          for e in np.eye(3)])
    np.testing.assert_allclose(m.gradient(q), fd, atol=1e-5 * max(1.0, np.abs(fd).max()))


@pytest.mark.parametrize("kind", sorted(MAKERS))
def test_3d_save_load_round_trip_is_bit_exact(kind, tmp_path):
    X, y = ball_world(3000, seed=4)
    m = HilbertMap(MAKERS[kind]()).fit(X, y, epochs=1)
    m.save(tmp_path / "m.npz")
    m2 = load_map(tmp_path / "m.npz")
    q = np.random.default_rng(1).uniform(-4, 4, (500, 3))
    assert np.array_equal(m.log_odds(q), m2.log_odds(q))
    m.partial_fit(X[:300], y[:300])
    m2.partial_fit(X[:300], y[:300])
    assert np.array_equal(m.log_odds(q), m2.log_odds(q))


def test_default_alpha_follows_the_dimension():
    X2, y2 = ball_world(500, seed=5)
    m2 = HilbertMap(SparseFeatures()).fit(X2[:, :2], y2, epochs=1)
    m3 = HilbertMap(SparseFeatures()).fit(X2, y2, epochs=1)
    assert m2.effective_alpha == default_alpha(True, 2) == 1e-3
    assert m3.effective_alpha == default_alpha(True, 3) == 1e-4
    assert HilbertMap(SparseFeatures(), alpha=5e-3).fit(X2, y2).effective_alpha == 5e-3


def test_the_3d_rebuild_presents_one_shuffle_of_every_keyframe_without_stacking_them():
    """The rebuild gathers each chunk from the keyframes' base-frame samples: the same
    rows, in the same order, at the same map-frame positions as the shuffle of all the
    keyframes' samples placed at their poses and stacked (which held them all at once)."""
    from slam_hilbert.config import RunConfig
    from slam_hilbert.geometry.se3 import apply, euler_to_quaternion, make_transform
    from slam_hilbert.maps.cloud_mapping import CloudMapUpdater

    rng = np.random.default_rng(0)
    mapper = CloudMapUpdater(RunConfig())
    poses = []
    for _ in range(7):
        n = int(rng.integers(1, 500))
        mapper.samples.append((rng.normal(size=(n, 3)).astype(np.float32),
                               rng.integers(0, 2, n).astype(np.uint8)))
        poses.append(make_transform(rng.normal(size=3),
                                    euler_to_quaternion(*rng.normal(size=3))))
    poses = np.array(poses)
    X = np.vstack([apply(poses[k], s[0]) for k, s in enumerate(mapper.samples)])
    y = np.concatenate([s[1] for s in mapper.samples])
    starts = np.cumsum([0] + [len(s[1]) for s in mapper.samples])
    order = rng.permutation(len(y))
    for chunk in (order[:700], order[700:]):
        X_chunk, y_chunk = mapper._gathered(chunk, starts, poses)
        assert np.array_equal(X_chunk, X[chunk]) and np.array_equal(y_chunk, y[chunk])
    mapper.close()
