"""Feature maps against their defining kernels, brute force and Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from slam_hilbert import FourierFeatures, NystroemFeatures, SparseFeatures, TiledNystroemFeatures
from slam_hilbert.errors import InputError, NotFittedError
from slam_hilbert.features import SparseCentresFeatures, covariance_factors, rbf, sparse_kernel


def _dense(phi):
    return phi.toarray() if sp.issparse(phi) else phi


def test_fourier_inner_products_approximate_rbf():
    rng = np.random.default_rng(1)
    X = rng.uniform(-2, 2, (40, 2))
    f = FourierFeatures(n_components=20000, gamma=0.7, random_state=3).fit(X)  # float32
    phi = f.transform(X)
    err = np.abs(phi @ phi.T - rbf(X, X, 0.7))
    assert err.max() < 0.05  # O(1/sqrt(m)) with m = 20000


def test_nystroem_is_exact_on_inducing_points():
    rng = np.random.default_rng(2)
    C = rng.uniform(-3, 3, (60, 3))
    f = NystroemFeatures(gamma=0.5, centers=C).fit(C)
    phi = f.transform(C)
    np.testing.assert_allclose(phi @ phi.T, rbf(C, C, 0.5), atol=1e-6)


def test_nystroem_kmeans_centres_cover_the_data():
    rng = np.random.default_rng(3)
    X = rng.uniform(0, 10, (3000, 2))
    f = NystroemFeatures(n_components=100, gamma=1.0, random_state=0).fit(X)
    assert f.centers_.shape == (100, 2)
    # every data point has a centre within ~1.5 m (10 x 10 m / 100 centres)
    d = np.sqrt(((X[:, None, :] - f.centers_[None]) ** 2).sum(-1)).min(1)
    assert d.max() < 1.5


@pytest.mark.parametrize("dim", [2, 3])
def test_sparse_lattice_matches_brute_force_over_all_centres(dim):
    rng = np.random.default_rng(4)
    X = rng.uniform(-3, 3, (300, dim))
    f = SparseFeatures(radius=0.7, spacing=0.3)
    f.fit(X)
    phi = f.transform(X).toarray()
    centres = f.center_positions(np.arange(f.n_features_))
    r = np.sqrt(((X[:, None, :] - centres[None]) ** 2).sum(-1)) / 0.7
    np.testing.assert_allclose(phi, sparse_kernel(r), atol=1e-8)
    assert (phi > 0).sum(1).max() < 0.2 * f.n_features_  # genuinely sparse


def test_sparse_anisotropic_omega_and_given_centres_match_brute_force():
    rng = np.random.default_rng(5)
    omega = np.array([[4.0, 1.0], [1.0, 2.0]])
    C = rng.uniform(-3, 3, (400, 2))
    X = rng.uniform(-3, 3, (200, 2))
    f = SparseCentresFeatures(C, omega=omega).fit(X)
    phi = f.transform(X).toarray()
    d = X[:, None, :] - C[None]
    r = np.sqrt(np.einsum("nmi,ij,nmj->nm", d, omega, d))
    np.testing.assert_allclose(phi, sparse_kernel(r), atol=1e-8)
    lat = SparseFeatures(omega=omega, spacing=0.25).fit(X)
    cl = lat.center_positions(np.arange(lat.n_features_))
    d = X[:, None, :] - cl[None]
    r = np.sqrt(np.einsum("nmi,ij,nmj->nm", d, omega, d))
    np.testing.assert_allclose(lat.transform(X).toarray(), sparse_kernel(r), atol=1e-8)


def test_sparse_lattice_grows_with_explored_area_only():
    f = SparseFeatures(radius=0.5)
    f.transform_fit(np.array([[0.0, 0.0]]))
    small = f.n_features_
    f.transform_fit(np.array([[0.1, 0.1]]))
    assert f.n_features_ == small  # same neighbourhood: nothing new
    f.transform_fit(np.array([[1000.0, -2000.0]]))  # far away: a new block, no extent needed
    assert small < f.n_features_ <= 4 * small
    assert f.transform(np.array([[500.0, 500.0]])).nnz == 0  # unexplored: no features


def test_unfitted_and_bad_inputs():
    with pytest.raises(NotFittedError):
        FourierFeatures().transform(np.zeros((1, 2)))
    f = FourierFeatures(n_components=10).fit(np.zeros((1, 2)))
    with pytest.raises(InputError):
        f.transform(np.zeros((3, 3)))
    with pytest.raises(InputError):
        f.transform(np.array([[np.nan, 0.0]]))
    with pytest.raises(InputError):
        f.transform_gaussian(np.zeros((2, 2)), np.zeros((3, 2, 2)))
    with pytest.raises(InputError):
        SparseFeatures(radius=-1)


def _mc_expected(features, mean, cov, n=400_000, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.multivariate_normal(mean, cov, n)
    phi = features.transform(pts)
    return np.asarray(phi.mean(axis=0)).ravel()


@pytest.mark.parametrize(
    "make",
    [
        lambda: FourierFeatures(n_components=300, gamma=1.0, random_state=0, dtype="float64"),
        lambda: NystroemFeatures(n_components=80, gamma=1.0, random_state=0),
        lambda: SparseFeatures(radius=0.8, spacing=0.4),
        lambda: TiledNystroemFeatures(gamma=2.0, tile=3),
    ],
    ids=["fourier", "nystroem", "sparse", "nystroem_tiled"],
)
def test_gaussian_features_match_brute_force_monte_carlo(make):
    rng = np.random.default_rng(6)
    X = rng.uniform(-2, 2, (2000, 2))
    f = make().fit(X)
    mean = np.array([0.3, -0.2])
    cov = np.array([[0.09, 0.03], [0.03, 0.04]])
    truth = _mc_expected(f, mean, cov)
    mc_se = 3.0 / np.sqrt(400_000)  # features are bounded by ~1: 3 standard errors
    exact = _dense(f.transform_gaussian(mean[None], cov[None], method="exact")).ravel()
    quad = _dense(f.transform_gaussian(mean[None], cov[None], method="quadrature")).ravel()
    mc = _dense(
        f.transform_gaussian(
            mean[None], cov[None], method="monte_carlo", n_samples=20000, random_state=1
        )
    ).ravel()
    scale = max(np.abs(truth).max(), 1e-12)
    assert np.abs(exact - truth).max() < mc_se * scale + 2e-3 * scale
    assert np.abs(quad - truth).max() < mc_se * scale + 1e-2 * scale
    assert np.abs(mc - truth).max() < 0.05 * scale
    # zero covariance gives back the point features
    pt = _dense(f.transform(mean[None])).ravel()
    zero = _dense(f.transform_gaussian(mean[None], np.zeros((1, 2, 2)))).ravel()
    np.testing.assert_allclose(zero, pt, atol=1e-9)


def test_covariance_factors_reproduce_covariances():
    rng = np.random.default_rng(7)
    a = rng.normal(size=(5, 3, 3))
    covs = a @ np.swapaxes(a, 1, 2)
    L = covariance_factors(covs)
    np.testing.assert_allclose(L @ np.swapaxes(L, 1, 2), covs, atol=1e-10)


def test_hermite_rule_with_per_axis_orders_is_exact_for_polynomials():
    from slam_hilbert.features import gauss_hermite_rule

    z, w = gauss_hermite_rule((3, 5))  # exact to degree 5 along x, 9 along y
    assert len(w) == 15 and w.sum() == pytest.approx(1.0)
    assert w @ z[:, 0] ** 4 == pytest.approx(3.0)  # E[x^4] of N(0, 1)
    assert w @ z[:, 1] ** 8 == pytest.approx(105.0)  # E[y^8] = 7!!
    assert w @ (z[:, 0] ** 2 * z[:, 1] ** 2) == pytest.approx(1.0)
    assert w @ z[:, 0] ** 6 != pytest.approx(15.0)  # degree 6 is beyond 3 nodes


@pytest.mark.parametrize("method", ["quadrature", "monte_carlo"])
def test_sparse_compiled_expectations_match_the_generic_path(method):
    """The lattice kernel that accumulates node features per input window gives the same
    rows as averaging point features (the interpreted fallback), allocation included."""
    from slam_hilbert.features import Features

    rng = np.random.default_rng(9)
    means = rng.uniform(-3, 3, (9000, 2))  # more than one compiled chunk
    A = rng.normal(0, 0.15, (9000, 2, 2))
    covs = A @ np.swapaxes(A, 1, 2)
    covs[::7] = 0.0
    covs[::450] = np.diag([2.0**2, 1.0**2])  # metres wide: a huge window, smaller chunks
    fast_f = SparseFeatures(radius=0.5).fit(means[:10])
    slow_f = SparseFeatures(radius=0.5).fit(means[:10])
    fast = fast_f.transform_gaussian(means, covs, method=method, random_state=4, allocate=True)
    generic = Features._expected_rows.__get__(slow_f)
    slow_f._expected_rows = generic  # the interpreted path on an identical lattice
    slow = slow_f.transform_gaussian(means, covs, method=method, random_state=4, allocate=True)
    assert fast_f.n_features_ == slow_f.n_features_

    def by_cell(phi, f):  # {(row, cell x, cell y): value}: independent of allocation order
        coo = phi.tocoo()
        cells = f.lattice_.cell_coords(coo.col)
        return {(int(r), int(cx), int(cy)): v for r, (cx, cy), v in
                zip(coo.row, cells, coo.data, strict=True) if v != 0.0}

    a, b = by_cell(fast, fast_f), by_cell(slow, slow_f)
    assert a.keys() == b.keys()
    np.testing.assert_allclose([a[k] for k in a], [b[k] for k in a], atol=1e-12)
    # rows sum to the expected kernel mass, > 0 everywhere (nothing dropped)
    assert (np.asarray(fast.sum(axis=1)).ravel() > 0).all()


@pytest.mark.parametrize("dim, omega", [
    (2, None), (3, None), (2, np.array([[4.0, 1.0], [1.0, 2.0]])),
    (3, np.array([[5.0, 1.0, 0.3], [1.0, 3.0, -0.5], [0.3, -0.5, 4.0]]))])
def test_compiled_lattice_rows_and_dot_match_the_vectorised_path(dim, omega, monkeypatch):
    """The compiled neighbour search (training rows, query products without stored rows)
    gives the nonzeros of the NumPy path: same columns in the same order, values within
    the kernel table's interpolation, and Φ(x)ᵀw bit-identical to the CSR product."""
    import slam_hilbert.features.sparse as sparse_module

    if not sparse_module.HAVE_NUMBA:
        pytest.skip("numba not installed: only the vectorised path exists")
    rng = np.random.default_rng(11)
    X = rng.uniform(-4, 4, (40_000, dim))  # > one query chunk: threads share the query
    fast = SparseFeatures(omega=omega).fit(X[:100])
    slow = SparseFeatures(omega=omega).fit(X[:100])
    rows = fast.training_rows(X[:3000])
    monkeypatch.setattr(sparse_module, "HAVE_NUMBA", False)
    ref = slow.transform_fit(X[:3000])
    monkeypatch.undo()
    assert fast.n_features_ == slow.n_features_
    np.testing.assert_array_equal(rows.indptr, ref.indptr)
    np.testing.assert_array_equal(rows.indices, ref.indices)
    np.testing.assert_allclose(rows.data, ref.data, atol=1e-12)
    w = rng.normal(size=fast.n_features_ - 7)  # the last 7 features have no weight yet
    product = fast.transform(X)[:, : len(w)] @ w
    np.testing.assert_array_equal(fast.dot(X, w), product)


def test_tiled_nystroem_is_exact_on_a_tiles_centres_and_local():
    f = TiledNystroemFeatures(gamma=8.0, tile=4).fit(np.zeros((1, 2)))
    r = f.rank_
    tile = f.tiles_.lookup(np.zeros((1, 2), np.int64))  # the tile whose corner is the origin
    cols = slice(int(tile[0]) * r, int(tile[0]) * r + r)
    centres = f.tile_centres(tile)[0]
    phi = _dense(f.transform(centres))
    block = phi[:, cols]  # that tile's whitened kernel vectors
    np.testing.assert_allclose(block @ block.T, rbf(centres, centres, 8.0), atol=1e-8)
    # a point reaches only the tiles whose box lies within reach × length scale
    far = np.array([[f.side_ + f.reach * f.length_scale + 0.01, 0.5 * f.side_]])
    f.transform_fit(far)
    assert np.abs(_dense(f.transform(far))[0, cols]).max() == 0.0
    near = np.array([[f.side_ + 0.5 * f.reach * f.length_scale, 0.5 * f.side_]])
    assert np.abs(_dense(f.transform(near))[0, cols]).max() > 0.0
    # queries through the centre weights equal the feature rows times the weights
    w = np.random.default_rng(0).normal(size=f.n_features_)
    q = np.random.default_rng(1).uniform(-1.0, 3.0, (300, 2))
    np.testing.assert_allclose(f.dot(q, w), f.transform(q) @ w, atol=1e-10)
    # a feature's position is the middle of its tile
    np.testing.assert_allclose(f.center_positions(np.array([cols.start, cols.stop - 1])),
                               np.full((2, 2), 0.5 * f.side_))
    # tiles are allocated where data lands, nowhere else
    assert f.tiles_.n_cells == f.tiles_.n_blocks * f.block**2
    assert np.all(np.isfinite(phi))
