"""The sparse kernel and the compiled loops of the lattice features.

The Melkumyan–Ramos kernel (eq. 10) is evaluated from a 65,537-entry table in r² (error
~1e-9, ~10x cheaper than sin/cos). The loops are written once over NumPy arrays and
compiled with numba when it is installed (``_jit``); they run interpreted otherwise.
"""

from __future__ import annotations

import numpy as np

from .._jit import jit
from ..lattice import pack_block_key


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
def lattice_candidates(X, spacing, stencil, omega, shift, sorted_keys, sorted_ids, table):
    """Lattice nodes within the support of each point (the nearest node plus a precomputed
    stencil covers them all). Returns per candidate: row, packed block key, feature index
    (−1 − offset-in-block while its block is unallocated), x − c, r², kernel value.
    Blocks are 2**shift cells wide; consecutive candidates mostly share a block, so its id
    is cached."""
    n, dim = X.shape
    ns = stencil.shape[0]
    cap = n * ns
    rows = np.empty(cap, np.int64)
    keys = np.empty(cap, np.int64)
    cols = np.empty(cap, np.int64)
    diffs = np.empty((cap, dim))
    r2s = np.empty(cap)
    vals = np.empty(cap)
    base = np.empty(dim, np.int64)
    cell = np.empty(dim, np.int64)
    bc = np.empty(dim, np.int64)
    d = np.empty(dim)
    mask = (np.int64(1) << shift) - 1
    last_key = np.int64(-1)
    last_id = np.int64(-1)
    nk = sorted_keys.shape[0]
    k = 0
    for i in range(n):
        for a in range(dim):
            base[a] = np.int64(np.floor(X[i, a] / spacing + 0.5))
        for s in range(ns):
            r2 = 0.0
            for a in range(dim):
                cell[a] = base[a] + stencil[s, a]
                d[a] = X[i, a] - cell[a] * spacing
            for a in range(dim):
                for b in range(dim):
                    r2 += d[a] * omega[a, b] * d[b]
            if r2 >= 1.0:
                continue
            # the block lookup of lattice_column, written out: as a call it made this,
            # the hottest loop of training and queries, 1.7x slower (bench_core)
            lin = np.int64(0)
            for a in range(dim):
                bc[a] = cell[a] >> shift
                lin = (lin << shift) | (cell[a] & mask)
            key = pack_block_key(bc)
            if key != last_key:
                last_key = key
                j = np.searchsorted(sorted_keys, key)
                last_id = sorted_ids[j] if j < nk and sorted_keys[j] == key else -1
            rows[k] = i
            keys[k] = key
            cols[k] = (last_id << (shift * dim)) | lin if last_id >= 0 else -1 - lin
            for a in range(dim):
                diffs[k, a] = d[a]
            r2s[k] = r2
            vals[k] = sparse_kernel_of_r2(r2, table)
            k += 1
    return rows[:k], keys[:k], cols[:k], diffs[:k], r2s[:k], vals[:k]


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

