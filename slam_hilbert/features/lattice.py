"""Unbounded integer lattice with lazy allocation: cell coordinates -> dense indices.

Space is tiled in blocks of ``block**D`` cells. A block gets a dense id the first time a
cell in it is allocated, so memory grows with the explored area only and no map extent is
needed in advance. Lookups are vectorised: block keys are packed into int64 and resolved
with a sorted-key search, never a Python loop over points.
"""

from __future__ import annotations

import numpy as np

from .._jit import jit

# bits of a packed block key per dimension: +-2**20 blocks (+-16.7 million cells, block 16)
KEY_BITS = 21
KEY_OFFSET = 1 << (KEY_BITS - 1)


@jit
def pack_block_key(bcoords: np.ndarray) -> np.int64:
    """One int64 key for a block's integer coordinates ``(D,)`` (D <= 3)."""
    key = np.int64(0)
    for d in range(bcoords.shape[0]):
        key = (key << np.int64(KEY_BITS)) | np.int64(bcoords[d] + KEY_OFFSET)
    return key


def unpack_block_keys(keys: np.ndarray, dim: int) -> np.ndarray:
    """Inverse of ``pack_block_key`` for an array of keys: ``(N, D)`` block coordinates."""
    out = np.empty((len(keys), dim), dtype=np.int64)
    mask = np.int64((1 << KEY_BITS) - 1)
    k = keys.copy()
    for d in range(dim - 1, -1, -1):
        out[:, d] = (k & mask) - KEY_OFFSET
        k = k >> KEY_BITS
    return out


class LatticeIndex:
    """Lazily allocated map from integer cells ``(N, D)`` to indices ``0 .. n_cells - 1``."""

    def __init__(self, dim: int, block: int = 16) -> None:
        self.dim = int(dim)
        self.block = int(block)
        self.cells_per_block = self.block**self.dim
        self._sorted_keys = np.empty(0, dtype=np.int64)
        self._sorted_ids = np.empty(0, dtype=np.int64)
        self.block_coords = np.empty((0, self.dim), dtype=np.int64)  # by block id

    @property
    def n_blocks(self) -> int:
        return self.block_coords.shape[0]

    @property
    def n_cells(self) -> int:
        return self.n_blocks * self.cells_per_block

    def search_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(sorted packed block keys, their block ids): what compiled lookups search."""
        return self._sorted_keys, self._sorted_ids

    def _pack(self, bcoords: np.ndarray) -> np.ndarray:
        key = np.zeros(bcoords.shape[0], dtype=np.int64)
        for d in range(self.dim):
            key = (key << KEY_BITS) | (bcoords[:, d] + KEY_OFFSET)
        return key

    def lookup_keys(self, keys: np.ndarray, lin: np.ndarray, allocate: bool) -> np.ndarray:
        """Indices of cells given as (packed block key, linear offset in block); -1 if absent."""
        ids = self._block_ids(keys)
        if allocate and (ids < 0).any():
            missing = np.unique(keys[ids < 0])
            self._allocate(missing, unpack_block_keys(missing, self.dim))
            ids = self._block_ids(keys)
        return np.where(ids >= 0, ids * self.cells_per_block + lin, -1)

    def _block_ids(self, keys: np.ndarray) -> np.ndarray:
        if len(self._sorted_keys) == 0:
            return np.full(len(keys), -1, dtype=np.int64)
        pos = np.minimum(np.searchsorted(self._sorted_keys, keys), len(self._sorted_keys) - 1)
        return np.where(self._sorted_keys[pos] == keys, self._sorted_ids[pos], -1)

    def lookup(self, cells: np.ndarray, allocate: bool = False) -> np.ndarray:
        """Indices of ``cells`` (int ``(N, D)``); -1 where unallocated and ``allocate`` is off."""
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, self.dim)
        if cells.shape[0] == 0:
            return np.empty(0, dtype=np.int64)
        bcoords = cells // self.block
        local = cells - bcoords * self.block
        lin = np.zeros(cells.shape[0], dtype=np.int64)
        for d in range(self.dim):
            lin = lin * self.block + local[:, d]
        return self.lookup_keys(self._pack(bcoords), lin, allocate)

    def _allocate(self, keys: np.ndarray, bcoords: np.ndarray) -> None:
        ukeys, first = np.unique(keys, return_index=True)
        if len(self._sorted_keys):
            pos = np.minimum(np.searchsorted(self._sorted_keys, ukeys), len(self._sorted_keys) - 1)
            new = self._sorted_keys[pos] != ukeys
        else:
            new = np.ones(len(ukeys), dtype=bool)
        if not new.any():
            return
        new_keys = ukeys[new]
        new_ids = np.arange(self.n_blocks, self.n_blocks + len(new_keys), dtype=np.int64)
        self.block_coords = np.vstack([self.block_coords, bcoords[first[new]]])
        all_keys = np.concatenate([self._sorted_keys, new_keys])
        all_ids = np.concatenate([self._sorted_ids, new_ids])
        order = np.argsort(all_keys, kind="stable")
        self._sorted_keys = all_keys[order]
        self._sorted_ids = all_ids[order]

    def cell_coords(self, indices: np.ndarray) -> np.ndarray:
        """Integer cell coordinates ``(N, D)`` of allocated indices (inverse of ``lookup``)."""
        indices = np.asarray(indices, dtype=np.int64)
        bid, lin = np.divmod(indices, self.cells_per_block)
        local = np.empty((len(indices), self.dim), dtype=np.int64)
        for d in range(self.dim - 1, -1, -1):
            lin, local[:, d] = np.divmod(lin, self.block)
        return self.block_coords[bid] * self.block + local

    def state(self) -> dict[str, np.ndarray]:
        """Arrays that reconstruct this index exactly (see ``from_state``)."""
        return {"block": np.array(self.block), "block_coords": self.block_coords.copy()}

    @classmethod
    def from_state(cls, dim: int, state: dict[str, np.ndarray]) -> LatticeIndex:
        index = cls(dim, int(state["block"]))
        coords = np.asarray(state["block_coords"], dtype=np.int64).reshape(-1, dim)
        index.block_coords = coords
        keys = index._pack(coords)
        order = np.argsort(keys, kind="stable")
        index._sorted_keys = keys[order]
        index._sorted_ids = np.arange(len(keys), dtype=np.int64)[order]
        return index
