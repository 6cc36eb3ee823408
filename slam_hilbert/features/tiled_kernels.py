"""Compiled loops of the tiled Nyström features: rows, queries and Gaussian inputs.

One pass per point (or Gaussian input): the tiles of the stencil around its own tile that
lie within reach (``_reach_tiles``, cells of a ``LatticeIndex`` resolved as the sparse
lattice's are), then the values of all of them, with no (pairs × centres × D)
temporaries. Written with scalars over three axes (2D points have a zero third axis).
Helpers that take arrays are called once per point, not once per tile: each call costs
reference counting, which per tile made the loops 2.5× slower.

Points use that the RBF kernel factorises over the axes of a tile's centre grid,
exp(−γ‖x − c‖²) = Π_a exp(−γ (x_a − c_a)²): three exponentials per axis for the whole
stencil's span (``_axis_kernels``), not one per centre. With the symmetric whitening
P = K₁^{-1/2} ⊗ … factorises too, so the per-axis factors are whitened once per point
and a tile's features are their products. Gaussian inputs N(μ, Σ) use the closed form
of the RBF mean map, |I + 2γΣ|^{-1/2} exp(−γ (μ − c)ᵀ (I + 2γΣ)⁻¹ (μ − c)), two
exponentials per row of a tile's centres, then P (factorised along the axes for the
symmetric whitening).
"""

from __future__ import annotations

import numpy as np

from .._jit import jit
from .kernels import block_of_cell


@jit
def _axis_kernels(xa, oa, span, side, spacing, gamma, factor, scratch, out):
    """exp(−γ (x_a − c)²) into ``out`` ((2 span + 1) · tile,) for the centre coordinates c
    of the tiles oa − span … oa + span along one axis, whitened tile by tile with the
    one-axis ``factor`` (tile, tile) when it is not empty (``scratch`` (tile,)).

    The centres are ``spacing`` apart, so from the one nearest to x the values follow by
    products, E_{k±1} = E_k R_±, R_± ← R_± exp(−2γh²): three exponentials instead of
    one per centre (relative error ~1e-15), decreasing away from x."""
    n = out.shape[0]
    q = np.exp(-2.0 * gamma * spacing * spacing)
    first = (oa - span) * side + 0.5 * spacing  # the first centre's coordinate
    k = min(max(np.int64(np.floor((xa - first) / spacing + 0.5)), 0), n - 1)
    d = xa - first - k * spacing
    e = np.exp(-gamma * d * d)
    out[k] = e
    ratio = np.exp(gamma * spacing * (2.0 * d - spacing))  # E_{k+1} / E_k
    ev = e
    for u in range(k + 1, n):
        ev *= ratio
        ratio *= q
        out[u] = ev
    ratio = np.exp(-gamma * spacing * (2.0 * d + spacing))  # E_{k-1} / E_k
    ev = e
    for u in range(k - 1, -1, -1):
        ev *= ratio
        ratio *= q
        out[u] = ev
    tile = factor.shape[0]
    if tile == 0:
        return
    for t0 in range(0, n, tile):
        for i in range(tile):
            v = 0.0
            for g in range(tile):
                v += factor[i, g] * out[t0 + g]
            scratch[i] = v
        for i in range(tile):
            out[t0 + i] = scratch[i]


@jit
def _point_and_tile(X, i, dim, side):
    """Point i of ``X`` as three coordinates (a zero third in 2D) and its own tile's."""
    x0 = X[i, 0]
    x1 = X[i, 1]
    x2 = X[i, 2] if dim == 3 else 0.0
    o0 = np.int64(np.floor(x0 / side))
    o1 = np.int64(np.floor(x1 / side))
    o2 = np.int64(np.floor(x2 / side)) if dim == 3 else np.int64(0)
    return x0, x1, x2, o0, o1, o2


@jit
def _reach_tiles(x0, x1, x2, o0, o1, o2, dim, side, reach, stencil3, shift, block_cache,
                 sorted_keys, sorted_ids, skip_unallocated, offsets, tiles, keys):
    """The tiles of the stencil around tile (o0, o1, o2) whose box lies within ``reach``
    metres of x: their offsets from the own tile into ``offsets`` (S, 3), their index
    into ``tiles`` (−1 − offset in block while the block is unallocated, unless
    ``skip_unallocated`` drops them) and their block's packed key into ``keys``;
    returns how many. ``block_cache`` (2, 8) holds the last (key, id) per
    block-coordinate parity, as in ``kernels._point_support``."""
    mask = (np.int64(1) << shift) - 1
    nk = sorted_keys.shape[0]
    reach2 = reach * reach
    n = 0
    for s in range(stencil3.shape[0]):
        c0 = o0 + stencil3[s, 0]
        c1 = o1 + stencil3[s, 1]
        c2 = o2 + stencil3[s, 2]
        lo = c0 * side
        g = max(max(lo - x0, x0 - lo - side), 0.0)
        gap2 = g * g
        lo = c1 * side
        g = max(max(lo - x1, x1 - lo - side), 0.0)
        gap2 += g * g
        if dim == 3:
            lo = c2 * side
            g = max(max(lo - x2, x2 - lo - side), 0.0)
            gap2 += g * g
        if not gap2 < reach2:
            continue
        # the cache lookup is written out here and in kernels._point_support: as a helper
        # taking the three arrays, once per tile, it doubled the query time
        key, lin, slot = block_of_cell(c0, c1, c2, dim, shift, mask)
        if block_cache[0, slot] != key:
            block_cache[0, slot] = key
            j = np.searchsorted(sorted_keys, key)
            block_cache[1, slot] = sorted_ids[j] if j < nk and sorted_keys[j] == key else -1
        block_id = block_cache[1, slot]
        if block_id < 0 and skip_unallocated:
            continue
        offsets[n, 0] = c0 - o0
        offsets[n, 1] = c1 - o1
        offsets[n, 2] = c2 - o2
        tiles[n] = (block_id << (shift * dim)) | lin if block_id >= 0 else -1 - lin
        keys[n] = key
        n += 1
    return n


@jit
def _point_values(ak0, ak1, ak2, dim, offsets, n_tiles, span, tile, proj, factorised, kvec,
                  out, k):
    """Feature values of a point at each of its ``n_tiles`` tiles (``offsets`` from its own
    tile) into ``out[k:]``: products of the per-axis factors ``ak0``, ``ak1``, ``ak2``
    (``_axis_kernels``; already whitened when ``factorised``, then written straight to
    ``out``), else P times them (the products go to ``kvec`` first)."""
    r = proj.shape[0]
    for p in range(n_tiles):
        u0 = (offsets[p, 0] + span) * tile
        u1 = (offsets[p, 1] + span) * tile
        u2 = (offsets[p, 2] + span) * tile
        target = out if factorised else kvec
        c = k if factorised else 0
        for g0 in range(tile):
            e0 = ak0[u0 + g0]
            for g1 in range(tile):
                e01 = e0 * ak1[u1 + g1]
                if dim == 2:
                    target[c] = e01
                    c += 1
                else:
                    for g2 in range(tile):
                        target[c] = e01 * ak2[u2 + g2]
                        c += 1
        if not factorised:
            _whiten(kvec, proj, out, k)
        k += r


@jit(inline=True)
def _gaussian_terms(cov, i, dim, gamma, ainv):
    """For input i of ``cov`` (N, D, D): M = (I + 2γΣ)⁻¹ into ``ainv`` (3, 3) (adjugate
    over determinant), and returns (|I + 2γΣ|^{-1/2}, λ_max(Σ)): the mean map's
    normaliser and the largest variance (closed form; in 3D the trigonometric solution
    of the characteristic cubic)."""
    s00 = cov[i, 0, 0]
    s01 = cov[i, 0, 1]
    s10 = cov[i, 1, 0]
    s11 = cov[i, 1, 1]
    c = 2.0 * gamma
    a00 = 1.0 + c * s00
    a01 = c * s01
    a10 = c * s10
    a11 = 1.0 + c * s11
    if dim == 2:
        det = a00 * a11 - a01 * a10
        ainv[0, 0] = a11 / det
        ainv[0, 1] = -a01 / det
        ainv[1, 0] = -a10 / det
        ainv[1, 1] = a00 / det
        half = 0.5 * (s00 - s11)
        lam = 0.5 * (s00 + s11) + np.sqrt(half * half + s01 * s10)
    else:
        s02 = cov[i, 0, 2]
        s12 = cov[i, 1, 2]
        s20 = cov[i, 2, 0]
        s21 = cov[i, 2, 1]
        s22 = cov[i, 2, 2]
        a02 = c * s02
        a12 = c * s12
        a20 = c * s20
        a21 = c * s21
        a22 = 1.0 + c * s22
        k00 = a11 * a22 - a12 * a21
        k01 = a02 * a21 - a01 * a22
        k02 = a01 * a12 - a02 * a11
        det = a00 * k00 + a10 * k01 + a20 * k02
        ainv[0, 0] = k00 / det
        ainv[0, 1] = k01 / det
        ainv[0, 2] = k02 / det
        ainv[1, 0] = (a12 * a20 - a10 * a22) / det
        ainv[1, 1] = (a00 * a22 - a02 * a20) / det
        ainv[1, 2] = (a02 * a10 - a00 * a12) / det
        ainv[2, 0] = (a10 * a21 - a11 * a20) / det
        ainv[2, 1] = (a01 * a20 - a00 * a21) / det
        ainv[2, 2] = (a00 * a11 - a01 * a10) / det
        b01 = 0.5 * (s01 + s10)  # the largest eigenvalue of Σ's symmetric part
        b02 = 0.5 * (s02 + s20)
        b12 = 0.5 * (s12 + s21)
        off = b01 * b01 + b02 * b02 + b12 * b12
        q = (s00 + s11 + s22) / 3.0
        if off == 0.0:
            lam = max(s00, max(s11, s22))
        else:
            d0 = s00 - q
            d1 = s11 - q
            d2 = s22 - q
            p = np.sqrt((d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * off) / 6.0)
            r = (d0 * (d1 * d2 - b12 * b12) - b01 * (b01 * d2 - b12 * b02)
                 + b02 * (b01 * b12 - d1 * b02)) / (2.0 * p * p * p)
            r = min(max(r, -1.0), 1.0)
            lam = q + 2.0 * p * np.cos(np.arccos(r) / 3.0)
    return 1.0 / np.sqrt(det), max(lam, 0.0)


@jit
def _gaussian_values(mu0, mu1, mu2, dim, o0, o1, o2, offsets, n_tiles, side, spacing, tile,
                     gamma, ainv, norm, proj, factor, kvec, scratch, out, k):
    """E[Φ(x)] of x ~ N(μ, Σ) at each of the input's ``n_tiles`` tiles into ``out[k:]``:
    the mean map at every centre (``ainv`` = M = (I + 2γΣ)⁻¹, ``norm`` its normaliser),
    whitened by P, or in 3D by the one-axis ``factor`` along each axis when it is not
    empty (3 · 4⁴ products per tile instead of 4⁶).

    Along the last axis of a tile the quadratic form q = dᵀMd changes by
    Δq_g = −h (M + Mᵀ)_l · d_g + h² M_ll, which itself changes by 2h² M_ll per step, so
    each row of centres takes two exponentials and products (relative error ~1e-15)."""
    h = spacing
    last = dim - 1
    m_ll = ainv[last, last]
    step = np.exp(-gamma * 2.0 * h * h * m_ll)  # R_{g+1} / R_g
    r = proj.shape[0]
    for p in range(n_tiles):
        c0 = o0 + offsets[p, 0]
        c1 = o1 + offsets[p, 1]
        c2 = o2 + offsets[p, 2]
        c = 0
        for g0 in range(tile if dim == 3 else 1):
            for g1 in range(tile):
                # the row's first centre: (g0, g1, 0) in 3D, (g1, 0) in 2D
                if dim == 3:
                    d0 = mu0 - c0 * side - (g0 + 0.5) * spacing
                    d1 = mu1 - c1 * side - (g1 + 0.5) * spacing
                    d2 = mu2 - c2 * side - 0.5 * spacing
                    q = (d0 * ainv[0, 0] * d0 + d0 * ainv[0, 1] * d1 + d0 * ainv[0, 2] * d2
                         + d1 * ainv[1, 0] * d0 + d1 * ainv[1, 1] * d1 + d1 * ainv[1, 2] * d2
                         + d2 * ainv[2, 0] * d0 + d2 * ainv[2, 1] * d1 + d2 * ainv[2, 2] * d2)
                    grad = ((ainv[2, 0] + ainv[0, 2]) * d0 + (ainv[2, 1] + ainv[1, 2]) * d1
                            + 2.0 * ainv[2, 2] * d2)
                else:
                    d0 = mu0 - c0 * side - (g1 + 0.5) * spacing
                    d1 = mu1 - c1 * side - 0.5 * spacing
                    q = (d0 * ainv[0, 0] * d0 + d0 * ainv[0, 1] * d1
                         + d1 * ainv[1, 0] * d0 + d1 * ainv[1, 1] * d1)
                    grad = (ainv[1, 0] + ainv[0, 1]) * d0 + 2.0 * ainv[1, 1] * d1
                e = norm * np.exp(-gamma * q)
                ratio = np.exp(-gamma * (h * h * m_ll - h * grad))
                for _ in range(tile):
                    kvec[c] = e
                    c += 1
                    e *= ratio
                    ratio *= step
        if factor.shape[0] > 0 and dim == 3:  # in 2D the plain product is faster
            _whiten_factorised(kvec, factor, dim, out, k, scratch)
        else:
            _whiten(kvec, proj, out, k)
        k += r


@jit(inline=True)
def _whiten_factorised(kvec, factor, dim, out, k, scratch):
    """out[k : k + m] = (F ⊗ F [⊗ F]) kvec for the one-axis whitening F (tile, tile): F
    applied along each axis of the tile's centre grid in turn (``scratch`` (m,))."""
    tile = factor.shape[0]
    m = kvec.shape[0]
    for c in range(m):
        scratch[c] = kvec[c]
    stride = 1
    for _ in range(dim):  # last axis first; the order does not change the product
        outer = m // (stride * tile)
        for o in range(outer):
            for s in range(stride):
                base = o * stride * tile + s
                for i in range(tile):
                    v = 0.0
                    for g in range(tile):
                        v += factor[i, g] * scratch[base + g * stride]
                    out[k + base + i * stride] = v
        for c in range(m):
            scratch[c] = out[k + c]
        stride *= tile


@jit(inline=True)
def _whiten(kvec, proj, out, k):
    """out[k : k + r] = P kvec, with ``proj`` = P (r, m): four rows at a time, so four
    independent sums share each load of kvec (each sum in the same order as one row's)."""
    r = proj.shape[0]
    m = kvec.shape[0]
    i = 0
    while i + 4 <= r:
        v0 = 0.0
        v1 = 0.0
        v2 = 0.0
        v3 = 0.0
        for c in range(m):
            kc = kvec[c]
            v0 += proj[i, c] * kc
            v1 += proj[i + 1, c] * kc
            v2 += proj[i + 2, c] * kc
            v3 += proj[i + 3, c] * kc
        out[k + i] = v0
        out[k + i + 1] = v1
        out[k + i + 2] = v2
        out[k + i + 3] = v3
        i += 4
    for j in range(i, r):
        v = 0.0
        for c in range(m):
            v += proj[j, c] * kvec[c]
        out[k + j] = v


@jit
def tiled_rows(X, covs, side, spacing, tile, gamma, reach_m, stencil3, proj, axis_factor,
               shift, sorted_keys, sorted_ids, skip_unallocated):
    """Feature rows of points ``X`` (N, D), or of Gaussian inputs N(X, covs) when ``covs``
    (N, D, D) is not empty, in CSR form by tile
    pairs: (indptr over values ``(N + 1,)``, per pair its tile's packed block key and
    tile index (−1 − offset in block while the block is unallocated, unless
    ``skip_unallocated`` drops those), columns and values ``(pairs · r,)``; a pair's
    columns are tile · r … tile · r + r − 1, −1 while its block is unallocated).
    ``stencil3`` (S, 3) are tile offsets padded to three axes; a non-empty
    ``axis_factor`` (tile, tile) is the one-axis factor of the symmetric whitening."""
    n, dim = X.shape
    ns = stencil3.shape[0]
    m = proj.shape[1]
    r = proj.shape[0]
    gaussian = covs.shape[0] > 0
    point_factor = axis_factor[:0] if gaussian else axis_factor
    factorised = point_factor.shape[0] > 0
    span = np.int64(np.abs(stencil3[:, 0]).max())
    width = (2 * span + 1) * tile
    indptr = np.empty(n + 1, np.int64)
    keys = np.empty(n * ns, np.int64)
    tiles = np.empty(n * ns, np.int64)
    vals = np.empty(n * ns * r)
    cols = np.empty(n * ns * r, np.int64)
    ak0, ak1, ak2 = np.zeros(width), np.zeros(width), np.zeros(width)
    offsets = np.empty((ns, 3), np.int64)
    near_tiles = np.empty(ns, np.int64)
    near_keys = np.empty(ns, np.int64)
    kvec = np.empty(m)
    scratch = np.empty(m)
    ainv = np.zeros((3, 3))
    block_cache = np.full((2, 8), -1, np.int64)
    norm = 1.0
    reach = reach_m
    indptr[0] = 0
    p = 0
    for i in range(n):
        x0, x1, x2, o0, o1, o2 = _point_and_tile(X, i, dim, side)
        if gaussian:
            # the mean map of N(μ, Σ) is an RBF of variance ℓ² + σ² along each principal
            # axis, so the reach (``reach_m`` = reach × ℓ) grows to reach × √(ℓ² + λ_max)
            norm, lam = _gaussian_terms(covs, i, dim, gamma, ainv)
            reach = reach_m * np.sqrt(1.0 + 2.0 * gamma * lam)
        else:
            _axis_kernels(x0, o0, span, side, spacing, gamma, point_factor, scratch, ak0)
            _axis_kernels(x1, o1, span, side, spacing, gamma, point_factor, scratch, ak1)
            if dim == 3:
                _axis_kernels(x2, o2, span, side, spacing, gamma, point_factor, scratch, ak2)
        found = _reach_tiles(x0, x1, x2, o0, o1, o2, dim, side, reach, stencil3,
                             shift, block_cache, sorted_keys, sorted_ids, skip_unallocated,
                             offsets, near_tiles, near_keys)
        for t in range(found):
            keys[p + t] = near_keys[t]
            tile_id = near_tiles[t]
            tiles[p + t] = tile_id
            first = (p + t) * r
            for q in range(r):
                cols[first + q] = tile_id * r + q if tile_id >= 0 else -1
        if gaussian:
            _gaussian_values(x0, x1, x2, dim, o0, o1, o2, offsets, found, side, spacing,
                             tile, gamma, ainv, norm, proj, axis_factor, kvec, scratch, vals,
                             p * r)
        else:
            _point_values(ak0, ak1, ak2, dim, offsets, found, span, tile, proj, factorised,
                          kvec, vals, p * r)
        p += found
        indptr[i + 1] = p * r
    return (indptr, keys[:p].copy(), tiles[:p].copy(), cols[: p * r].copy(),
            vals[: p * r].copy())


@jit
def tiled_log_odds(X, centre_w, side, spacing, tile, gamma, reach_m, stencil3, shift,
                   sorted_keys, sorted_ids, out):
    """Φ(x)ᵀw = Σ_t k_t(x)ᵀ u_t for each point of ``X`` into ``out`` (N,), with the weights
    on each tile's centres ``centre_w`` (tiles, m) (u_t = Pᵀ w_t): no whitening per
    point. Tiles past the end of ``centre_w`` or unallocated count as zero."""
    n, dim = X.shape
    ns = stencil3.shape[0]
    n_tiles = centre_w.shape[0]
    span = np.int64(np.abs(stencil3[:, 0]).max())
    width = (2 * span + 1) * tile
    ak0, ak1, ak2 = np.zeros(width), np.zeros(width), np.zeros(width)
    offsets = np.empty((ns, 3), np.int64)
    near_tiles = np.empty(ns, np.int64)
    near_keys = np.empty(ns, np.int64)
    no_factor = np.empty((0, 0))
    scratch = np.empty(0)
    block_cache = np.full((2, 8), -1, np.int64)
    for i in range(n):
        x0, x1, x2, o0, o1, o2 = _point_and_tile(X, i, dim, side)
        _axis_kernels(x0, o0, span, side, spacing, gamma, no_factor, scratch, ak0)
        _axis_kernels(x1, o1, span, side, spacing, gamma, no_factor, scratch, ak1)
        if dim == 3:
            _axis_kernels(x2, o2, span, side, spacing, gamma, no_factor, scratch, ak2)
        found = _reach_tiles(x0, x1, x2, o0, o1, o2, dim, side, reach_m, stencil3, shift,
                             block_cache, sorted_keys, sorted_ids, True, offsets, near_tiles,
                             near_keys)
        # the products of _point_values, summed against the centre weights as they come:
        # through _point_values and a buffer the query took 1.6x as long
        f = 0.0
        for t in range(found):
            col = near_tiles[t]
            if col >= n_tiles:
                continue
            u0 = (offsets[t, 0] + span) * tile
            u1 = (offsets[t, 1] + span) * tile
            u2 = (offsets[t, 2] + span) * tile
            c = 0
            for g0 in range(tile):
                e0 = ak0[u0 + g0]
                for g1 in range(tile):
                    e01 = e0 * ak1[u1 + g1]
                    if dim == 2:
                        f += e01 * centre_w[col, c]
                        c += 1
                    else:
                        for g2 in range(tile):
                            f += e01 * ak2[u2 + g2] * centre_w[col, c]
                            c += 1
        out[i] = f
