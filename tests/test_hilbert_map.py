"""The Hilbert-map estimator: learning, queries, gradients, persistence, errors."""

from __future__ import annotations

import numpy as np
import pytest
from worlds import disc_world

from slam_hilbert import (
    FourierFeatures,
    HilbertMap,
    InputError,
    NotFittedError,
    NystroemFeatures,
    SparseFeatures,
    TiledNystroemFeatures,
    load_map,
    roc_auc,
)
from slam_hilbert.maps.sgd import sgd_csr_pass

MAKERS = {
    "sparse": lambda: SparseFeatures(radius=1.0),
    "fourier": lambda: FourierFeatures(n_components=500, gamma=1.0, random_state=0,
                                       dtype="float64"),
    "nystroem": lambda: NystroemFeatures(n_components=200, gamma=1.0, random_state=0),
    "nystroem_tiled": lambda: TiledNystroemFeatures(gamma=4.0),
}


@pytest.mark.parametrize("kind", sorted(MAKERS))
def test_learns_a_disc_obstacle_against_ground_truth(kind):
    X, y = disc_world(20000, seed=1)
    m = HilbertMap(MAKERS[kind]())
    for s in range(0, len(X), 500):  # one pass, scan-sized batches
        m.partial_fit(X[s : s + 500], y[s : s + 500])
    Xt, yt = disc_world(5000, seed=2)
    assert roc_auc(yt, m.occupancy(Xt)) > 0.97


def test_multi_pass_fit_lowers_the_objective():
    X, y = disc_world(5000, seed=3)
    one = HilbertMap(SparseFeatures(radius=1.0)).fit(X, y, epochs=1)
    five = HilbertMap(SparseFeatures(radius=1.0)).fit(X, y, epochs=5)
    assert five.objective(X, y) < one.objective(X, y)


def test_unexplored_space_answers_one_half():
    X, y = disc_world(2000, seed=4)
    for kind in ("sparse", "nystroem", "nystroem_tiled"):
        m = HilbertMap(MAKERS[kind]()).fit(X, y, epochs=1)
        far = np.array([[200.0, 200.0], [-150.0, 80.0]])
        np.testing.assert_allclose(m.occupancy(far), 0.5, atol=1e-9)


@pytest.mark.parametrize("kind", ["sparse", "nystroem_tiled"])
def test_with_an_intercept_unexplored_space_still_answers_one_half(kind, tmp_path):
    """The learnt bias is the prior of mapped space only: 10 m outside the data the map
    reads 0.5 (directly, as a Gaussian query, and after a save / load), while inside
    it the bias applies."""
    X, y = disc_world(8000, seed=4)
    m = HilbertMap(MAKERS[kind](), fit_intercept=True)
    for s in range(0, len(X), 500):
        m.partial_fit(X[s : s + 500], y[s : s + 500])
    assert m.intercept_ < -0.5  # most samples are free: the prior leans free
    edge = np.abs(X).max()
    outside = np.array([[edge + 10.0, 0.0], [0.0, -edge - 10.0]])
    np.testing.assert_allclose(m.occupancy(outside), 0.5, atol=1e-12)
    np.testing.assert_allclose(m.occupancy(outside, covariances=0.01 * np.eye(2)), 0.5,
                               atol=1e-12)
    free_inside = X[y == 0][:200]
    assert m.features.known(free_inside, m.known_features_).all()
    assert np.all(m.occupancy(free_inside) < 0.5)
    m.save(tmp_path / "m.npz")
    back = load_map(tmp_path / "m.npz")
    np.testing.assert_array_equal(back.occupancy(outside), m.occupancy(outside))
    np.testing.assert_array_equal(back.log_odds(free_inside), m.log_odds(free_inside))


def test_l1_makes_weights_exactly_zero():
    X, y = disc_world(5000, seed=5)
    dense_l2 = HilbertMap(SparseFeatures(radius=1.0), l1_ratio=0.0).fit(X, y, epochs=2)
    sparse_l1 = HilbertMap(SparseFeatures(radius=1.0), l1_ratio=0.9, alpha=1e-2).fit(X, y, epochs=2)
    assert (sparse_l1.coef_ == 0).sum() > (dense_l2.coef_ == 0).sum() + 10


@pytest.mark.parametrize("kind", sorted(MAKERS))
def test_gradient_matches_finite_differences(kind):
    X, y = disc_world(4000, seed=6)
    m = HilbertMap(MAKERS[kind]()).fit(X, y, epochs=1)
    q = np.random.default_rng(0).uniform(-3, 3, (50, 2))
    g = m.gradient(q)
    h = 1e-5
    fd = np.column_stack(
        [(m.occupancy(q + h * e) - m.occupancy(q - h * e)) / (2 * h) for e in np.eye(2)]
    )
    np.testing.assert_allclose(g, fd, atol=1e-5 * max(1.0, np.abs(fd).max()))


@pytest.mark.parametrize("kind", sorted(MAKERS))
def test_save_load_round_trip_is_bit_exact(kind, tmp_path):
    X, y = disc_world(3000, seed=7)
    m = HilbertMap(MAKERS[kind](), average=True).fit(X, y, epochs=1)
    m.save(tmp_path / "m.npz")
    m2 = load_map(tmp_path / "m.npz")
    q = np.random.default_rng(1).uniform(-6, 6, (500, 2))
    assert np.array_equal(m.log_odds(q), m2.log_odds(q))
    # training continues identically after loading
    m.partial_fit(X[:300], y[:300])
    m2.partial_fit(X[:300], y[:300])
    assert np.array_equal(m.log_odds(q), m2.log_odds(q))


def test_large_query_grid_is_batched():
    X, y = disc_world(2000, seed=8)
    m = HilbertMap(SparseFeatures(radius=1.0), query_batch=10000).fit(X, y, epochs=1)
    g = np.stack(np.meshgrid(np.linspace(-5, 5, 300), np.linspace(-5, 5, 300)), -1)
    p = m.occupancy(g.reshape(-1, 2))
    assert p.shape == (90000,) and np.isfinite(p).all()


def test_bad_input_raises_clear_errors():
    m = HilbertMap(SparseFeatures())
    with pytest.raises(NotFittedError):
        m.occupancy(np.zeros((1, 2)))
    with pytest.raises(InputError, match="NaN"):
        m.partial_fit(np.array([[np.nan, 1.0]]), np.array([1]))
    with pytest.raises(InputError, match="shape"):
        m.partial_fit(np.zeros((3, 4)), np.zeros(3))
    with pytest.raises(InputError, match="only 0"):
        m.partial_fit(np.zeros((2, 2)), np.array([0, 2]))
    with pytest.raises(InputError, match="empty"):
        m.partial_fit(np.zeros((0, 2)), np.zeros(0))
    with pytest.raises(InputError, match="sample_weight"):
        m.partial_fit(np.zeros((2, 2)), np.zeros(2), sample_weight=[-1, 1])
    with pytest.raises(InputError, match="alpha"):
        HilbertMap(SparseFeatures(), alpha=0).partial_fit(np.zeros((2, 2)), np.zeros(2))
    with pytest.raises(NotFittedError):
        m.save("never.npz")


def test_compiled_and_interpreted_sgd_agree():
    X, y = disc_world(1000, seed=9)
    m = HilbertMap(SparseFeatures(radius=1.0), average=True)
    phi = m.featurize(X)
    results = []
    for fn in (sgd_csr_pass, sgd_csr_pass.py_func):
        n = phi.shape[1]
        arrays = [np.zeros(n) for _ in range(5)] + [np.zeros(3)]
        fn(
            phi.indptr.astype(np.int64),
            phi.indices.astype(np.int64),
            phi.data,
            y,
            np.ones(len(y)),
            np.arange(len(y), dtype=np.int64),
            *arrays,
            1e-3,
            0.15,
            100.0,
            True,
            True,
            0.0,
            False,
        )
        results.append(arrays[0])
    np.testing.assert_allclose(results[0], results[1], rtol=1e-12, atol=1e-14)


def test_per_scan_path_learns_exactly_what_the_feature_matrix_path_learns():
    """``partial_fit`` of points (rows straight from the compiled search, no SciPy matrix)
    ends with the weights of ``featurize`` + ``partial_fit_features``, bit for bit."""
    X, y = disc_world(6000, seed=12)
    direct, via_matrix = HilbertMap(SparseFeatures()), HilbertMap(SparseFeatures())
    for s in range(0, len(X), 600):
        direct.partial_fit(X[s : s + 600], y[s : s + 600])
        phi = via_matrix.featurize(X[s : s + 600])
        via_matrix.partial_fit_features(phi, y[s : s + 600], np.ones(len(phi.indptr) - 1))
    assert direct.features.n_features_ == via_matrix.features.n_features_
    np.testing.assert_array_equal(direct.coef_, via_matrix.coef_)
    Xt, yt = disc_world(3000, seed=13)
    np.testing.assert_array_equal(direct.occupancy(Xt), via_matrix.occupancy(Xt))
    assert roc_auc(yt, direct.occupancy(Xt)) > 0.97


def test_sample_weights_scale_the_update():
    X, y = disc_world(200, seed=10)
    a = HilbertMap(SparseFeatures(radius=1.0), t0=1e4).partial_fit(X, y, sample_weight=0 * y)
    assert np.all(a.coef_ == 0)


def test_parameters_follow_the_scikit_learn_protocol():
    """get_params / set_params reach nested feature parameters; ``clone`` gives an
    unfitted copy that learns the same map from the same data."""
    sklearn_base = pytest.importorskip("sklearn.base")
    rng = np.random.default_rng(0)
    X = rng.uniform(-2, 2, (400, 2))
    y = (np.hypot(X[:, 0], X[:, 1]) < 1.0).astype(float)
    m = HilbertMap(SparseFeatures(radius=0.6), alpha=2e-3, random_state=3)
    params = m.get_params()
    assert params["alpha"] == 2e-3 and params["features__radius"] == 0.6
    m.set_params(l1_ratio=0.3, features__radius=0.7)
    assert m.l1_ratio == 0.3 and m.features.radius == 0.7
    with pytest.raises(InputError, match="no parameter 'gamma'"):
        m.set_params(gamma=1.0)
    m.set_params(features__radius=0.6).fit(X, y, epochs=2)
    c = sklearn_base.clone(m)
    assert not c.is_fitted and not c.features.is_fitted and c.features is not m.features
    c.fit(X, y, epochs=2)
    np.testing.assert_array_equal(c.occupancy(X), m.occupancy(X))
    bad = HilbertMap(SparseFeatures()).set_params(l1_ratio=3.0)
    with pytest.raises(InputError, match="l1_ratio"):
        bad.fit(X, y)  # parameters are checked at fit, whenever they were set


def test_gaussian_training_inputs_reach_new_tiles_and_lattice_cells():
    """Training on Gaussian inputs allocates the features they reach (closed form for
    tiled Nyström, quadrature for the sparse lattice), so a map learnt only from
    distributions answers like one learnt from points."""
    X, y = disc_world(20000, seed=11)
    order = np.argsort(X[:, 0])  # batches sweep across the world, as a robot's scans do
    X, y = X[order], y[order]
    covs = np.broadcast_to(np.eye(2) * 0.05**2, (len(X), 2, 2))
    Xt, yt = disc_world(5000, seed=12)
    for kind in ("sparse", "nystroem_tiled"):
        m = HilbertMap(MAKERS[kind]())
        for s in range(0, len(X), 500):
            m.partial_fit(X[s : s + 500], y[s : s + 500], covariances=covs[s : s + 500])
        assert roc_auc(yt, m.occupancy(Xt)) > 0.97, kind


@pytest.mark.parametrize("kind", ["sparse", "nystroem", "nystroem_tiled"])
def test_predictive_occupancy_is_the_expected_log_odds_of_gaussian_queries(kind):
    """occupancy(X, covariances) = σ(E[wᵀΦ(x)] + b) for x ~ N(μ, Σ), checked against a
    Monte Carlo average of point queries; zero covariance gives the point answer."""
    X, y = disc_world(8000, seed=13)
    m = HilbertMap(MAKERS[kind](), fit_intercept=True).fit(X, y, epochs=1)
    mu = np.array([[1.0, 0.2], [-0.4, 0.9], [2.5, -1.0]])
    cov = np.array([[0.04, 0.01], [0.01, 0.02]])
    draws = np.random.default_rng(3).multivariate_normal(np.zeros(2), cov, 100_000)
    mc = np.array([m.log_odds(p + draws).mean() for p in mu])
    got = m.log_odds(mu, covariances=cov)
    np.testing.assert_allclose(got, mc, atol=0.02 * max(1.0, np.abs(mc).max()))
    assert np.abs(got - m.log_odds(mu)).max() > 0.01  # the blur changes the answer
    np.testing.assert_allclose(m.occupancy(mu, covariances=np.zeros((3, 2, 2))),
                               m.occupancy(mu), atol=1e-9)
    with pytest.raises(InputError):
        m.occupancy(mu, covariances=np.ones((2, 2, 2)))
