"""OctoMap trees through their Python binding (``octomap-python``, the optional
``octomap`` extra): the module itself, and the occupied leaves of a ``.bt`` file."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError


def octomap_module():
    """The ``octomap`` module, or a clear error naming the extra that installs it."""
    try:
        import octomap
    except ImportError as exc:  # pragma: no cover - depends on the installation
        raise InputError("OctoMap support needs octomap-python: pip install "
                         "'slam_hilbert[octomap]'") from exc
    return octomap


def have_octomap() -> bool:
    """Whether ``octomap-python`` is installed."""
    try:
        octomap_module()
    except InputError:
        return False
    return True


def occupied_leaves(path: str | Path) -> tuple[np.ndarray, float]:
    """The occupied leaves of an OctoMap ``.bt`` as ``(N, 4)`` rows (centre x y z, side,
    m) and the tree's finest resolution (m); a clear error for a missing, unreadable or
    empty tree."""
    octomap = octomap_module()
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such OctoMap file")
    tree = octomap.OcTree(0.1)
    if not tree.readBinary(str(path).encode()):
        raise InputError(f"{path}: not a readable OctoMap binary tree (.bt)")
    cubes = [(*it.getCoordinate(), it.getSize()) for it in tree.begin_leafs()
             if tree.isNodeOccupied(it)]
    if not cubes:
        raise InputError(f"{path}: the tree has no occupied leaf")
    return np.asarray(cubes, float), float(tree.getResolution())
