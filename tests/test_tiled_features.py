"""Tiled Nyström features: the compiled kernels against the vectorised NumPy path, and both
whitenings against the tile's exact Nyström kernel."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from slam_hilbert.features import TiledNystroemFeatures
from slam_hilbert.features import tiled as tiled_module
from slam_hilbert.features.dense import rbf

CASES = [(2, {}), (2, {"whitening": "eigen"}), (3, {"gamma": 2.0, "tile": 3}),
         (3, {"gamma": 2.0, "tile": 3, "whitening": "eigen"})]


def _both_paths(features, fn):
    """``fn`` of a copy of ``features`` through the compiled kernels, then of another copy
    through the NumPy path (which the package uses without numba)."""
    compiled, vectorised = copy.deepcopy(features), copy.deepcopy(features)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tiled_module, "HAVE_NUMBA", True)  # interpreted when numba is absent
        a = fn(compiled)
        mp.setattr(tiled_module, "HAVE_NUMBA", False)
        b = fn(vectorised)
    return a, b, compiled, vectorised


@pytest.mark.parametrize("dim, params", CASES)
def test_compiled_kernels_match_the_numpy_path(dim, params):
    """Rows, queries, transforms and Gaussian inputs: the same tiles allocated in the same
    order, the same columns, values within 1e-12, also 1 km from the origin where the
    per-axis recurrences start from large coordinates."""
    rng = np.random.default_rng(3)
    f = TiledNystroemFeatures(**params)
    f._setup(dim)
    offset = np.zeros(dim)
    offset[0] = 1000.0
    X = np.vstack([rng.uniform(-3, 3, (150, dim)), rng.uniform(-3, 3, (50, dim)) + offset])
    a, b, fa, fb = _both_paths(f, lambda g: g.training_rows(X))
    assert np.array_equal(fa.tiles_.block_coords, fb.tiles_.block_coords)
    assert np.array_equal(a.indptr, b.indptr) and np.array_equal(a.indices, b.indices)
    np.testing.assert_allclose(a.data, b.data, rtol=0, atol=1e-12)

    Q = np.vstack([rng.uniform(-4, 4, (300, dim)), rng.uniform(-4, 4, (100, dim)) + offset])
    w = rng.normal(size=fa.n_features_)
    qa, qb, _, _ = _both_paths(fa, lambda g: g.dot(Q, w))
    np.testing.assert_allclose(qa, qb, rtol=0, atol=1e-11)
    ta, tb, _, _ = _both_paths(fa, lambda g: g.transform(Q))
    assert ta.nnz == tb.nnz and abs(ta - tb).max() < 1e-12

    spread = rng.uniform(0.01, 0.3, (len(X), 1, 1))
    tilt = rng.normal(0.0, 0.02, (len(X), dim, dim))
    covs = spread**2 * np.eye(dim) + tilt @ np.swapaxes(tilt, 1, 2)
    ga, gb, ca, cb = _both_paths(fa, lambda g: g.transform_gaussian(X, covs, allocate=True))
    assert np.array_equal(ca.tiles_.block_coords, cb.tiles_.block_coords)
    assert np.array_equal(ga.indices, gb.indices) and np.array_equal(ga.indptr, gb.indptr)
    np.testing.assert_allclose(ga.data, gb.data, rtol=0, atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("whitening", ["symmetric", "eigen"])
def test_each_whitening_gives_the_tiles_exact_nystroem_kernel(dim, whitening):
    """Φ_t(x)ᵀΦ_t(x′) = k_t(x)ᵀ K⁻¹ k_t(x′) for one tile's centres (solved directly), and
    the symmetric whitening is K^{-1/2} itself."""
    f = TiledNystroemFeatures(gamma=2.0, tile=3, whitening=whitening)
    f._setup(dim)
    centres = f.offsets_
    K = rbf(centres, centres, f.gamma)
    rng = np.random.default_rng(1)
    x, x2 = rng.uniform(0, f.side_, (2, 5, dim))
    phi, phi2 = (rbf(p, centres, f.gamma) @ f.projection_.T for p in (x, x2))
    exact = rbf(x, centres, f.gamma) @ np.linalg.solve(K, rbf(x2, centres, f.gamma).T)
    np.testing.assert_allclose(phi @ phi2.T, exact, rtol=1e-8, atol=1e-10)
    if whitening == "symmetric":
        np.testing.assert_allclose(f.projection_ @ K @ f.projection_, np.eye(len(K)),
                                   atol=1e-9)
        np.testing.assert_allclose(f.projection_, f.projection_.T, atol=1e-12)


def test_maps_saved_before_the_whitening_option_read_back_with_the_eigen_basis():
    """A state without ``whitening`` (files written before it) keeps D^{-1/2}Vᵀ, so its
    weights still mean what they meant."""
    old = TiledNystroemFeatures(whitening="eigen")
    old.training_rows(np.random.default_rng(0).uniform(-2, 2, (100, 2)))
    state = old.state()
    del state["whitening"]
    back = TiledNystroemFeatures.from_state(state)
    assert back.whitening == "eigen"
    np.testing.assert_array_equal(back.projection_, old.projection_)
    assert TiledNystroemFeatures.from_state(TiledNystroemFeatures().state()).whitening == (
        "symmetric")
