"""Query-only map files (``.hmap``): what queries need and nothing else, small.

A run's ``map.npz`` keeps the whole SGD state (five float64 arrays over every allocated
feature) so training can go on. A query needs far less:

* the non-zero weights only (queries use the averaged ones when the map averages),
  quantised to ``bits`` (8 or 16) with one float32 scale per group of ``GROUP``
  consecutive weights (the largest magnitude of the group maps to the largest code);
* their feature indices, delta-coded as LEB128 varints (one byte for most gaps);
* the intercept and the known-space mask (which features data touched, one bit each),
  only when the intercept is non-zero (without it, unknown space answers 0.5 anyway);
* for the sparse lattice, only the lattice blocks that hold a weight or a known feature,
  their packed keys delta-coded; indices are renumbered onto those blocks, so a query
  answers as the full map's does, up to the quantisation.

The container is the map file's ``.npz`` with ``layout = "query_only"`` in its metadata,
so ``load_map`` reads either; a loaded query-only map refuses to train.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, SlamHilbertError
from ..features.lattice import unpack_block_keys
from .map_file import write_map_file
from .sgd import SGDState

COMPACT_SUFFIX = ".hmap"
QUERY_ONLY = "query_only"
GROUP = 256  # weights per quantisation scale
BITS = (8, 16)


def encode_varints(values: np.ndarray) -> np.ndarray:
    """Non-negative integers as LEB128 (7 bits a byte, high bit: more follow): uint8."""
    v = np.asarray(values, dtype=np.uint64)
    if not len(v):
        return np.zeros(0, np.uint8)
    nbytes = np.ones(len(v), np.int64)
    for j in range(1, 10):  # one more byte for each further 7 bits in use
        nbytes += (v >> np.uint64(7 * j)) > 0
    start = np.concatenate([[0], np.cumsum(nbytes)[:-1]])
    out = np.zeros(int(nbytes.sum()), np.uint8)
    for j in range(int(nbytes.max())):
        has = nbytes > j
        byte = (v[has] >> np.uint64(7 * j)) & np.uint64(0x7F)
        more = (nbytes[has] - 1 > j).astype(np.uint64) << np.uint64(7)
        out[start[has] + j] = (byte | more).astype(np.uint8)
    return out


def decode_varints(buf: np.ndarray) -> np.ndarray:
    """Inverse of ``encode_varints``: int64."""
    b = np.asarray(buf, dtype=np.uint8)
    if not len(b):
        return np.zeros(0, np.int64)
    if b[-1] & 0x80:
        raise SlamHilbertError("truncated varint stream")
    last = (b & 0x80) == 0
    value_of = np.concatenate([[0], np.cumsum(last)[:-1]])
    first = np.concatenate([[0], np.flatnonzero(last)[:-1] + 1])
    shift = 7 * (np.arange(len(b)) - first[value_of])
    if shift.max() > 56:
        raise SlamHilbertError("varint longer than 64 bits")
    out = np.zeros(int(last.sum()), np.int64)
    np.add.at(out, value_of, (b & 0x7F).astype(np.int64) << shift)
    return out


def quantise(w: np.ndarray, bits: int) -> tuple[np.ndarray, np.ndarray]:
    """Codes (int8 / int16) and one float32 scale per ``GROUP`` weights."""
    qmax = (1 << (bits - 1)) - 1
    groups = -(-len(w) // GROUP)
    padded = np.zeros(groups * GROUP)
    padded[: len(w)] = w
    peak = np.abs(padded.reshape(groups, GROUP)).max(axis=1)
    scale = np.where(peak > 0, peak / qmax, 1.0).astype(np.float32)
    codes = np.rint(w / np.repeat(scale.astype(np.float64), GROUP)[: len(w)])
    return codes.astype(np.int8 if bits == 8 else np.int16), scale


def dequantise(codes: np.ndarray, scale: np.ndarray) -> np.ndarray:
    return codes.astype(np.float64) * np.repeat(scale.astype(np.float64), GROUP)[: len(codes)]


def _trimmed_lattice(features, keep: np.ndarray) -> tuple[dict[str, Any], np.ndarray]:
    """The sparse lattice cut to the blocks of feature indices ``keep``: the feature state
    without block coordinates, and each old block's new id (-1: dropped)."""
    lat = features.lattice_
    cpb = lat.cells_per_block
    blocks = np.unique(keep // cpb)
    keys = lat._pack(lat.block_coords[blocks])
    order = np.argsort(keys)
    new_id = np.full(lat.n_blocks, -1, np.int64)
    new_id[blocks[order]] = np.arange(len(blocks))
    state = {k: v for k, v in features.full_state().items() if k != "lattice_block_coords"}
    state["block_key_deltas"] = encode_varints(np.diff(keys[order], prepend=0))
    return state, new_id


def write_compact_map(hmap, path: str | Path, bits: int = 8) -> dict[str, Any]:
    """Write ``hmap``'s query-only form (see the module text); returns its counts and
    size. ``bits``: 8 or 16 per weight."""
    if bits not in BITS:
        raise InputError(f"bits must be one of {BITS}, not {bits}")
    if Path(path).suffix.lower() != COMPACT_SUFFIX:
        raise InputError(f"{path}: give the query-only map the suffix {COMPACT_SUFFIX}")
    w = np.asarray(hmap.coef_, dtype=np.float64)
    n = hmap.features.n_features_
    w = w[:n]
    nz = np.flatnonzero(w)
    b = hmap.intercept_
    known = np.flatnonzero(hmap.known_features_[:n]) if b != 0.0 else np.zeros(0, np.int64)
    if hasattr(hmap.features, "lattice_"):
        state, new_id = _trimmed_lattice(hmap.features, np.union1d(nz, known))
        cpb = hmap.features.lattice_.cells_per_block
        n_kept = int((new_id >= 0).sum()) * cpb

        def renumber(idx):
            return new_id[idx // cpb] * cpb + idx % cpb
    else:
        state, n_kept = hmap.features.full_state(), n

        def renumber(idx):
            return idx
    idx = renumber(nz)
    order = np.argsort(idx)
    idx, values = idx[order], w[nz][order]
    codes, scale = quantise(values, bits)
    arrays = {f"features.{k}": np.asarray(v) for k, v in state.items()}
    arrays.update(index_deltas=encode_varints(np.diff(idx, prepend=0)), codes=codes,
                  scales=scale)
    if b != 0.0:
        mask = np.zeros(n_kept, bool)
        mask[renumber(known)] = True
        arrays["known_bits"] = np.packbits(mask)
    meta = {"layout": QUERY_ONLY, "feature_kind": hmap.features.kind,
            "hyper_parameters": hmap.hyper_parameters(), "intercept": b,
            "n_updates": hmap.n_updates_, "n_features": n_kept, "bits": bits,
            "extra": getattr(hmap, "map_metadata_", {})}
    write_map_file(path, arrays, meta)
    return {"nonzero_weights": len(nz), "features": n_kept, "bits": bits,
            "bytes": Path(path).stat().st_size}


def read_compact_state(data: dict[str, np.ndarray], meta: dict[str, Any]
                       ) -> tuple[dict[str, Any], SGDState]:
    """The feature state and an SGD state (weights = averaged weights, the known mask as
    clocks) of a query-only file, for ``load_map``."""
    state = {k.split(".", 1)[1]: v for k, v in data.items() if k.startswith("features.")}
    if "block_key_deltas" in state:
        keys = np.cumsum(decode_varints(state.pop("block_key_deltas")))
        state["lattice_block_coords"] = unpack_block_keys(keys, int(state["dim"]))
    n = int(meta["n_features"])
    idx = np.cumsum(decode_varints(data["index_deltas"]))
    if len(idx) != len(data["codes"]) or (len(idx) and (idx[-1] >= n or idx.min() < 0)):
        raise SlamHilbertError("weight indices do not match the weights")
    if not (np.isfinite(data["scales"]).all() and np.isfinite(float(meta["intercept"]))):
        raise SlamHilbertError("weight scales or intercept that are not finite numbers")
    w = np.zeros(n)
    w[idx] = dequantise(data["codes"], data["scales"])
    clock = np.zeros(n)
    if "known_bits" in data:
        clock[np.unpackbits(data["known_bits"])[:n].astype(bool)] = 1.0
    counters = np.array([float(meta["n_updates"]), float(meta["intercept"]), 0.0])
    return state, SGDState(w, w.copy(), clock, np.zeros(n), np.zeros(n), counters)
