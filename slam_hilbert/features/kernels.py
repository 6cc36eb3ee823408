"""The sparse kernel and the compiled loops of the lattice features.

The Melkumyan–Ramos kernel (eq. 10) is evaluated from a 65,537-entry table in r² (error
~1e-9, ~10x cheaper than sin/cos). The loops are written once over NumPy arrays and
compiled with numba when it is installed (``_jit``); they run interpreted otherwise.
"""

from __future__ import annotations

import numpy as np

from .._jit import jit
from .lattice import KEY_BITS, KEY_OFFSET, pack_block_key


def sparse_kernel(r: np.ndarray) -> np.ndarray:
    """Melkumyan–Ramos kernel of normalised distance r (eq. 10); zero for r ≥ 1."""
    r = np.minimum(r, 1.0)
    t = 2.0 * np.pi * r
    return (2.0 + np.cos(t)) / 3.0 * (1.0 - r) + np.sin(t) / (2.0 * np.pi)


TABLE_SIZE = 1 << 16
KERNEL_TABLE = sparse_kernel(np.sqrt(np.linspace(0.0, 1.0, TABLE_SIZE + 1)))


@jit
def sparse_kernel_of_r2(r2: float, table: np.ndarray) -> float:
    """The sparse kernel as a function of r², by linear interpolation in a 65,537-entry
    table (max abs error ~1e-9 against ``sparse_kernel``; ~10x cheaper than sin/cos)."""
    if r2 >= 1.0:
        return 0.0
    u = r2 * (table.shape[0] - 1)
    i = int(u)
    f = u - i
    return table[i] + f * (table[i + 1] - table[i])


def sparse_kernel_dr_over_r(r: np.ndarray) -> np.ndarray:
    """(dk/dr) / r of the sparse kernel, finite at r = 0 (limit −4π²/3), zero for r ≥ 1."""
    r = np.minimum(r, 1.0)
    t = 2.0 * np.pi * r
    dk = (2.0 / 3.0) * (np.cos(t) - 1.0) - (2.0 * np.pi / 3.0) * np.sin(t) * (1.0 - r)
    small = r < 1e-6
    out = np.where(small, -4.0 * np.pi**2 / 3.0, dk / np.where(small, 1.0, r))
    return np.where(r >= 1.0, 0.0, out)




@jit
def lattice_column(cell, bc, shift, sorted_keys, sorted_ids, cache):
    """(packed block key, feature index) of lattice ``cell``; the index is −1 − offset in
    block while the block is unallocated. ``bc`` is scratch (D,); ``cache`` holds the
    last (key, block id) looked up, since consecutive cells mostly share a block."""
    dim = cell.shape[0]
    mask = (np.int64(1) << shift) - 1
    lin = np.int64(0)
    for a in range(dim):
        bc[a] = cell[a] >> shift
        lin = (lin << shift) | (cell[a] & mask)
    key = pack_block_key(bc)
    if key != cache[0]:
        cache[0] = key
        j = np.searchsorted(sorted_keys, key)
        cache[1] = sorted_ids[j] if j < sorted_keys.shape[0] and sorted_keys[j] == key else -1
    if cache[1] >= 0:
        return key, (cache[1] << (shift * dim)) | lin
    return key, -1 - lin


@jit
def block_of_cell(c0, c1, c2, dim, shift, mask):
    """(packed block key, offset in block, block-coordinate parity 0…7) of lattice cell
    (c0, c1[, c2]) with blocks of 2**shift cells per axis (``mask`` = 2**shift − 1).
    Scalars only: compiled into its callers' loops without reference counting."""
    q0 = c0 >> shift
    q1 = c1 >> shift
    key = ((q0 + KEY_OFFSET) << KEY_BITS) | (q1 + KEY_OFFSET)
    lin = ((c0 & mask) << shift) | (c1 & mask)
    slot = (q0 & 1) | ((q1 & 1) << 1)
    if dim == 3:
        q2 = c2 >> shift
        key = (key << KEY_BITS) | (q2 + KEY_OFFSET)
        lin = (lin << shift) | (c2 & mask)
        slot |= (q2 & 1) << 2
    return key, lin, slot


def padded_to_3d(stencil: np.ndarray, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The stencil ``(S, D)`` and metric ``(D, D)`` padded with zeros to three axes, the
    form ``lattice_rows`` and ``lattice_log_odds`` take for D = 2 and 3 alike."""
    dim = omega.shape[0]
    stencil3 = np.zeros((len(stencil), 3), np.int64)
    stencil3[:, :dim] = stencil
    omega3 = np.zeros((3, 3))
    omega3[:dim, :dim] = omega
    return stencil3, omega3


@jit(inline=True)
def _point_support(X, i, spacing, stencil3, omega3, shift, sorted_keys, sorted_ids,
                   block_cache, table, skip_unallocated, keys, cols, vals, k):
    """Write the lattice nodes within the support of point ``X[i]`` at ``keys`` / ``cols``
    / ``vals[k:]`` (packed block key, feature index or −1 − offset in block while the block
    is unallocated, kernel value), in stencil order; returns the new end ``k``.

    Written with scalars over three axes (2D points have a zero third axis), r² summed in
    the order of the D × D form: kept in registers this is ~3x faster than loops over
    small arrays. The block of a node is one of the 2**D around the point, so
    ``block_cache`` (2, 8) holds the last (key, id) seen per block-coordinate parity."""
    dim = X.shape[1]
    mask = (np.int64(1) << shift) - 1
    nk = sorted_keys.shape[0]
    o00, o01, o02 = omega3[0, 0], omega3[0, 1], omega3[0, 2]
    o10, o11, o12 = omega3[1, 0], omega3[1, 1], omega3[1, 2]
    o20, o21, o22 = omega3[2, 0], omega3[2, 1], omega3[2, 2]
    x0 = X[i, 0]
    x1 = X[i, 1]
    x2 = X[i, 2] if dim == 3 else 0.0
    b0 = np.int64(np.floor(x0 / spacing + 0.5))
    b1 = np.int64(np.floor(x1 / spacing + 0.5))
    b2 = np.int64(np.floor(x2 / spacing + 0.5))
    for s in range(stencil3.shape[0]):
        c0 = b0 + stencil3[s, 0]
        c1 = b1 + stencil3[s, 1]
        c2 = b2 + stencil3[s, 2]
        d0 = x0 - c0 * spacing
        d1 = x1 - c1 * spacing
        if dim == 3:
            d2 = x2 - c2 * spacing
            r2 = (d0 * o00 * d0 + d0 * o01 * d1 + d0 * o02 * d2
                  + d1 * o10 * d0 + d1 * o11 * d1 + d1 * o12 * d2
                  + d2 * o20 * d0 + d2 * o21 * d1 + d2 * o22 * d2)
        else:
            r2 = d0 * o00 * d0 + d0 * o01 * d1 + d1 * o10 * d0 + d1 * o11 * d1
        if r2 >= 1.0:
            continue
        key, lin, slot = block_of_cell(c0, c1, c2, dim, shift, mask)
        if block_cache[0, slot] != key:
            block_cache[0, slot] = key
            j = np.searchsorted(sorted_keys, key)
            block_cache[1, slot] = sorted_ids[j] if j < nk and sorted_keys[j] == key else -1
        block_id = block_cache[1, slot]
        if block_id < 0 and skip_unallocated:
            continue
        keys[k] = key
        cols[k] = (block_id << (shift * dim)) | lin if block_id >= 0 else -1 - lin
        vals[k] = sparse_kernel_of_r2(r2, table)
        k += 1
    return k


@jit
def lattice_rows(X, spacing, stencil3, omega3, shift, sorted_keys, sorted_ids, table,
                 skip_unallocated):
    """Lattice feature rows of points ``X`` ``(N, D)`` in CSR form: (indptr ``(N + 1,)``,
    packed block key, feature index (−1 − offset in block while its block is
    unallocated, unless ``skip_unallocated`` drops those), kernel value). A nearest node
    plus the precomputed stencil covers every node within the support."""
    n = X.shape[0]
    cap = n * stencil3.shape[0]
    indptr = np.empty(n + 1, np.int64)
    keys = np.empty(cap, np.int64)
    cols = np.empty(cap, np.int64)
    vals = np.empty(cap)
    block_cache = np.full((2, 8), -1, np.int64)
    indptr[0] = 0
    k = 0
    for i in range(n):
        k = _point_support(X, i, spacing, stencil3, omega3, shift, sorted_keys, sorted_ids,
                           block_cache, table, skip_unallocated, keys, cols, vals, k)
        indptr[i + 1] = k
    return indptr, keys[:k].copy(), cols[:k].copy(), vals[:k].copy()


@jit
def lattice_log_odds(X, w, spacing, stencil3, omega3, shift, sorted_keys, sorted_ids,
                     table, out):
    """wᵀΦ(x) for each point of ``X`` into ``out`` ``(N,)``, the feature rows never
    stored; summed in stencil order (as the CSR product of ``lattice_rows``). Weights
    past the end of ``w`` count as zero."""
    ns = stencil3.shape[0]
    keys = np.empty(ns, np.int64)
    cols = np.empty(ns, np.int64)
    vals = np.empty(ns)
    block_cache = np.full((2, 8), -1, np.int64)
    nw = w.shape[0]
    for i in range(X.shape[0]):
        k = _point_support(X, i, spacing, stencil3, omega3, shift, sorted_keys, sorted_ids,
                           block_cache, table, True, keys, cols, vals, 0)
        f = 0.0
        for t in range(k):
            if cols[t] < nw:
                f += w[cols[t]] * vals[t]
        out[i] = f


@jit
def lattice_expected_rows(means, factors, rule_of, rule_start, nodes, weights, spacing,
                           stencil, omega, shift, sorted_keys, sorted_ids, table, reach):
    """Expected lattice features of Gaussian inputs by quadrature (see
    ``Features._expected_rows``): row i is Σ_q w_q Φ(μ_i + L_i z_q). Contributions are
    accumulated in a dense window of (2 reach + 1)**D cells around the mean's nearest node,
    so each cell is looked up once per input rather than once per node. Returns per
    nonzero: row, packed block key, feature index (−1 − offset-in-block while
    unallocated), value."""
    n, dim = means.shape
    ns = stencil.shape[0]
    side = 2 * reach + 1
    size = side**dim
    acc = np.zeros(size)
    seen = np.zeros(size, np.bool_)  # cells of the window this input has reached
    touched = np.empty(size, np.int64)
    cap = 0
    for i in range(n):
        r = rule_of[i]
        cap += min(size, (rule_start[r + 1] - rule_start[r]) * ns)
    rows = np.empty(cap, np.int64)
    keys = np.empty(cap, np.int64)
    cols = np.empty(cap, np.int64)
    vals = np.empty(cap)
    mean_cell = np.empty(dim, np.int64)
    base = np.empty(dim, np.int64)
    cell = np.empty(dim, np.int64)
    bc = np.empty(dim, np.int64)
    d = np.empty(dim)
    x = np.empty(dim)
    cache = np.full(2, -1, np.int64)  # last block key looked up, its id
    k = 0
    for i in range(n):
        for a in range(dim):
            mean_cell[a] = np.int64(np.floor(means[i, a] / spacing + 0.5))
        nt = 0
        r = rule_of[i]
        for q in range(rule_start[r], rule_start[r + 1]):
            for a in range(dim):
                x[a] = means[i, a]
                for b in range(dim):
                    x[a] += factors[i, a, b] * nodes[q, b]
                base[a] = np.int64(np.floor(x[a] / spacing + 0.5))
            for s in range(ns):
                for a in range(dim):
                    cell[a] = base[a] + stencil[s, a]
                    d[a] = x[a] - cell[a] * spacing
                r2 = 0.0
                for a in range(dim):
                    for b in range(dim):
                        r2 += d[a] * omega[a, b] * d[b]
                if r2 >= 1.0:
                    continue
                w = 0
                for a in range(dim):
                    w = w * side + (cell[a] - mean_cell[a] + reach)
                if not seen[w]:
                    seen[w] = True
                    touched[nt] = w
                    nt += 1
                acc[w] += weights[q] * sparse_kernel_of_r2(r2, table)
        for t in range(nt):
            w = touched[t]
            rest = w
            for a in range(dim - 1, -1, -1):
                cell[a] = mean_cell[a] + rest % side - reach
                rest //= side
            key, col = lattice_column(cell, bc, shift, sorted_keys, sorted_ids, cache)
            rows[k] = i
            keys[k] = key
            cols[k] = col
            vals[k] = acc[w]
            acc[w] = 0.0
            seen[w] = False
            k += 1
    return rows[:k].copy(), keys[:k].copy(), cols[:k].copy(), vals[:k].copy()

