"""OctoMap through its Python binding (``octomap-python``, the optional ``octomap`` extra):
the 3D baseline fed the same rays as a Hilbert map, and Hilbert maps written as OctoMap
trees that OctoMap's own tools and planners read.

A ``.bt`` stores each known leaf as occupied or free (maximum likelihood), an ``.ot``
the leaf's log-odds; cells where the Hilbert map has no evidence (log-odds within
``unknown_band`` of 0) stay unknown in both.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError
from ..io.octomap_tree import octomap_module


class OctoMapBaseline:
    """An OctoMap ``OcTree`` of ``resolution`` m with OctoMap's default sensor model;
    ``occupancy`` answers 0.5 for unknown space, like a Hilbert map without data."""

    def __init__(self, resolution: float, max_range: float = -1.0) -> None:
        if not resolution > 0:
            raise InputError("OctoMap resolution must be > 0")
        self.resolution = float(resolution)
        self.max_range = float(max_range)
        self.tree = octomap_module().OcTree(self.resolution)

    def insert(self, points: np.ndarray, origin: np.ndarray) -> None:
        """One cloud: returns ``(N, 3)`` and the sensor origin (3,), fixed frame."""
        self.tree.insertPointCloud(np.ascontiguousarray(points, dtype=np.float64),
                                   np.asarray(origin, dtype=np.float64), maxrange=self.max_range)

    def occupancy(self, X: np.ndarray) -> np.ndarray:
        """p(occupied) of each point ``(N, 3)``: its leaf's probability, 0.5 if unknown."""
        return tree_occupancy(self.tree, X)

    def write_bt(self, path: str | Path) -> int:
        """The tree as ``.bt``; returns the file size in bytes."""
        self.tree.writeBinary(str(path).encode())
        return Path(path).stat().st_size


MAX_EXPORT_CELLS = 50_000_000  # cells evaluated for one .bt (minutes, several GiB in OctoMap)


def export_extent(bounds: tuple[float, ...], resolution: float,
                  max_cells: int = MAX_EXPORT_CELLS) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) corners of OctoMap's grid (keys centred on multiples of the resolution)
    covering ``bounds``; a resolution that gives more than ``max_cells`` cells, or that is
    coarser than the map itself, is refused before any work."""
    if not (np.isfinite(resolution) and resolution > 0):
        raise InputError(f"resolution must be a finite number > 0, not {resolution}")
    size = np.array(bounds[1::2], float) - np.array(bounds[0::2], float)
    if resolution > size.max():
        raise InputError(f"a resolution of {resolution:g} m is coarser than the whole map "
                         f"({' x '.join(f'{v:.1f}' for v in size)} m)")
    lo = np.floor(np.array(bounds[0::2]) / resolution) * resolution
    hi = np.ceil(np.array(bounds[1::2]) / resolution) * resolution
    cells = float(np.prod(np.maximum(1.0, np.round((hi - lo) / resolution))))
    if cells > max_cells:
        finest = float(np.cbrt(np.prod(size) / max_cells))
        raise InputError(f"{resolution:g} m cells over {' x '.join(f'{v:.1f}' for v in size)} "
                         f"m are {cells:.3g} cells (at most {max_cells:,}); use a resolution "
                         f"of at least {finest:.3g} m")
    return lo, hi


CELL_RULES = ("max", "centre")


def cell_log_odds(hmap, centres: np.ndarray, resolution: float, rule: str = "max",
                  samples: int = 3, reach: Reach | None = None) -> np.ndarray:
    """Each cell's log-odds for the export: the map at its centre (``"centre"``), or the
    largest of ``samples``³ points spread evenly through it (``"max"``): a thin surface
    crossing a cell off its centre still makes it occupied, and a cell is free only when
    all of it is (a wall 5 cm thick sits between two 0.2 m cell centres half the time).
    Cells no feature that matters can reach answer 0 without a query (see ``Reach``)."""
    if rule not in CELL_RULES:
        raise InputError(f"cell rule must be one of {CELL_RULES}, not {rule!r}")
    f = np.zeros(len(centres))
    live = (reach or Reach.of(hmap, resolution)).mask(centres)
    c = centres[live]
    if rule == "centre" or samples <= 1:
        f[live] = hmap.log_odds(c)
        return f
    steps = ((np.arange(samples) + 0.5) / samples - 0.5) * resolution
    offsets = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), -1).reshape(-1, 3)
    g = np.full(len(c), -np.inf)
    for off in offsets:  # an odd count includes the centre itself
        np.maximum(g, hmap.log_odds(c + off), out=g)
    f[live] = g
    return f


class Reach:
    """Which cells a map can say anything about: a sparse-kernel map is exactly 0 at
    points farther than the kernel's half-width from every centre whose weight is
    non-zero (or, with an intercept, that data touched), so a cell whose centre is
    farther than that plus its half-diagonal is 0 throughout. Most of an export's box is
    such space. Dense features reach everywhere (no mask)."""

    def __init__(self, tree, reach: float) -> None:
        self.tree, self.reach = tree, reach

    @classmethod
    def of(cls, hmap, resolution: float) -> Reach:
        feats = hmap.features
        if not hasattr(feats, "center_positions") or not hasattr(feats, "omega_"):
            return cls(None, np.inf)
        n = feats.n_features_
        matters = hmap.coef_[:n] != 0.0
        if hmap.intercept_ != 0.0:
            matters |= hmap.known_features_[:n]
        pos = feats.center_positions(np.flatnonzero(matters))
        # the support {d : dᵀΩd < 1} reaches sqrt(λ_max(Ω⁻¹)) from its centre
        support = float(np.sqrt(np.linalg.eigvalsh(np.linalg.inv(feats.omega_)).max()))
        reach = support + 0.5 * np.sqrt(3.0) * resolution
        return cls(cKDTree(pos) if len(pos) else None, reach * (1.0 + 1e-9))

    def mask(self, centres: np.ndarray) -> np.ndarray:
        if self.tree is None:
            return np.full(len(centres), np.isinf(self.reach))
        d, _ = self.tree.query(centres, distance_upper_bound=self.reach)
        return np.isfinite(d)


def export_octree(hmap, path: str | Path, resolution: float,
              bounds: tuple[float, ...] | None = None, unknown_band: float = 0.05,
              rule: str = "max", samples: int = 3, chunk: int = 1 << 18,
              progress=None) -> dict:
    """Write a 3D Hilbert map as an OctoMap tree at ``resolution`` m: every cell of
    ``bounds`` (xmin xmax ymin ymax zmin zmax; default the map's stored bounds, else
    the extent of its nonzero weights widened by the kernel's width, so a map trained
    only through ``partial_fit`` exports too) whose log-odds by ``rule`` (see
    ``cell_log_odds``) is beyond ±``unknown_band`` becomes a leaf: occupied (> 0) or
    free in a ``.bt`` (OctoMap's binary, maximum-likelihood form), with that log-odds
    (within OctoMap's clamping thresholds, −2 and 3.5 by default, which a reader of the
    file applies: the file does not store them) in an ``.ot`` (its full form: planners
    that read probabilities see the map's). Returns the cells set and, in OctoMap's
    terms, the leaf nodes of the written tree as OctoMap reads it back (``leaves``,
    ``occupied_leaves``, ``free_leaves``; a ``.bt`` is pruned as it is written) and the
    size. ``progress(i, n)``: cells of the box done."""
    from .render2d import bounds_problem, weights_extent
    from .render3d import voxel_centres

    full = Path(path).suffix.lower() == ".ot"
    if Path(path).suffix.lower() not in (".bt", ".ot"):
        raise InputError(f"{path}: give the OctoMap tree the suffix .bt (or .ot)")
    if rule not in CELL_RULES:
        raise InputError(f"cell rule must be one of {CELL_RULES}, not {rule!r}")
    if getattr(hmap.features, "dim_", None) != 3:
        raise InputError("only 3D maps can be written as OctoMap trees")
    if bounds is None:  # the kernel's width (the sparse radius, ℓ for RBF kinds) as margin
        stored = getattr(hmap, "map_metadata_", {}).get("bounds")
        bounds = (tuple(float(v) for v in stored)
                  if stored is not None and bounds_problem(stored, 3) is None
                  else weights_extent(hmap, pad=1.0 / hmap.features._kernel_scale()))
    if bounds is None:
        raise InputError("the map has no nonzero weights to take its extent from; pass "
                         "bounds")
    if len(bounds) != 6:
        raise InputError(f"bounds must be 6 numbers (xmin xmax ymin ymax zmin zmax), got "
                         f"{len(bounds)}")
    lo, hi = export_extent(bounds, resolution)
    tree = octomap_module().OcTree(float(resolution))
    clamp = (tree.getClampingThresMinLog(), tree.getClampingThresMaxLog())
    C = voxel_centres(tuple(v for pair in zip(lo, hi, strict=True) for v in pair), resolution)
    n_occ = n_free = 0
    reach = Reach.of(hmap, resolution)
    for s in range(0, len(C), chunk):
        c = C[s : s + chunk]
        f = cell_log_odds(hmap, c, resolution, rule, samples, reach)
        occ, free = c[f > unknown_band], c[f < -unknown_band]
        if full:
            known = np.abs(f) > unknown_band
            update = tree.updateNode
            for x, v in zip(c[known], np.clip(f[known], *clamp), strict=True):
                update(x, float(v), lazy_eval=True)
        else:
            if len(occ):
                tree.updateNodes(occ, True, lazy_eval=True)
            if len(free):
                tree.updateNodes(free, False, lazy_eval=True)
        n_occ += len(occ)
        n_free += len(free)
        if progress:
            progress(s + len(c), len(C))
    if n_occ + n_free == 0:
        raise InputError(f"no cell of the map is known at {resolution} m (every cell's "
                         f"log-odds is within ±{unknown_band}); nothing written")
    tree.updateInnerOccupancy()
    if full:
        tree.write(str(path).encode())
    else:
        tree.writeBinary(str(path).encode())  # OctoMap prunes the tree as it writes it
    occupied_leaves, free_leaves = count_leaves(read_octree(path))
    return {"occupied_cells": n_occ, "free_cells": n_free, "resolution": float(resolution),
            "rule": rule, "leaves": occupied_leaves + free_leaves,
            "occupied_leaves": occupied_leaves, "free_leaves": free_leaves,
            "bytes": Path(path).stat().st_size}


def count_leaves(tree) -> tuple[int, int]:
    """(occupied, free) leaf nodes of a tree, each pruned leaf once whatever its size, as
    OctoMap's ``getNumLeafNodes`` counts them (``extractPointCloud`` would expand pruned
    leaves to the finest cells)."""
    occupied = free = 0
    occupied_at = tree.getOccupancyThres()
    for leaf in tree.begin_leafs():
        if leaf.getOccupancy() > occupied_at:
            occupied += 1
        else:
            free += 1
    return occupied, free


def tree_occupancy(tree, X: np.ndarray) -> np.ndarray:
    """p(occupied) of each point ``(N, 3)`` in an OctoMap tree (one built here or read
    from ``.bt``): its leaf's probability, 0.5 where the tree knows nothing."""
    null = octomap_module().NullPointerException
    out = np.full(len(X), 0.5)
    search = tree.search
    for i, x in enumerate(np.asarray(X, dtype=np.float64)):
        try:
            out[i] = search(x).getOccupancy()
        except null:
            pass
    return out


def read_octree(path: str | Path):
    """An OctoMap tree read from ``.bt`` or ``.ot`` (for checks and tools)."""
    if not Path(path).exists():
        raise InputError(f"{path}: no such file")
    if Path(path).suffix.lower() == ".ot":
        return octomap_module().OcTree.read(str(path).encode())
    return octomap_module().OcTree(str(path).encode())
