"""A world of solid cubes on a grid: the occupied cells of a real map (an OctoMap ``.bt``
of a surveyed building) turned into something a simulated lidar can be driven through.

Real buildings have what box worlds lack: clutter, furniture, door frames, open doors,
unmapped holes. A lidar ray-cast into their occupied cells gives clouds of real geometry
with an exact truth (the cells themselves), so registration and mapping can be judged
where nobody tuned them. Same interface as ``World3D`` for the simulator and the truth
tests: ``raycast``, ``signed_distance``, ``occupied``.
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .._jit import jit
from ..errors import InputError


@jit
def _march(grid, lo, cell, origin, dirs, max_range):  # pragma: no cover - compiled
    """Range along each unit direction from ``origin`` to the first occupied cell's face
    (Amanatides–Woo traversal of ``grid`` from where the ray enters it; inf without a hit
    within ``max_range``)."""
    shape = grid.shape
    out = np.full(len(dirs), np.inf)
    pos = np.empty(3, np.int64)
    step = np.empty(3, np.int64)
    t_next = np.empty(3)
    t_delta = np.empty(3)
    for r in range(len(dirs)):
        t_in, t_out = 0.0, max_range  # the ray's span inside the grid's box
        for a in range(3):
            d = dirs[r, a]
            top = lo[a] + shape[a] * cell
            if d == 0.0:
                if origin[a] < lo[a] or origin[a] >= top:
                    t_in = np.inf
            else:
                t0, t1 = (lo[a] - origin[a]) / d, (top - origin[a]) / d
                t_in = max(t_in, min(t0, t1))
                t_out = min(t_out, max(t0, t1))
        if t_in > t_out:
            continue
        for a in range(3):
            d = dirs[r, a]
            f = (origin[a] + t_in * d - lo[a]) / cell
            pos[a] = min(max(int(np.floor(f)), 0), shape[a] - 1)
            if d > 0:
                step[a] = 1
                t_next[a] = t_in + (pos[a] + 1 - f) * cell / d
                t_delta[a] = cell / d
            elif d < 0:
                step[a] = -1
                t_next[a] = t_in + (f - pos[a]) * cell / -d
                t_delta[a] = cell / -d
            else:
                step[a] = 0
                t_next[a] = np.inf
                t_delta[a] = np.inf
        t = t_in
        while t <= t_out:
            if not (0 <= pos[0] < shape[0] and 0 <= pos[1] < shape[1]
                    and 0 <= pos[2] < shape[2]):
                break  # a ray that left the grid never comes back
            if grid[pos[0], pos[1], pos[2]]:
                if t > 0.0:  # (the cell the origin is in does not stop its own rays)
                    out[r] = t
                break
            a = 0
            if t_next[1] < t_next[a]:
                a = 1
            if t_next[2] < t_next[a]:
                a = 2
            t = t_next[a]
            t_next[a] += t_delta[a]
            pos[a] += step[a]
    return out


class VoxelWorld:
    """Occupied cubes of side ``cell`` (m) centred at ``centres`` ``(N, 3)``, on a grid
    whose cell ``(0, 0, 0)`` starts at the smallest centre − ``cell`` / 2."""

    def __init__(self, centres: np.ndarray, cell: float, name: str = "voxels") -> None:
        centres = np.asarray(centres, float).reshape(-1, 3)
        if not len(centres) or not cell > 0:
            raise InputError("a voxel world needs occupied cells and a cell size > 0")
        self.name, self.cell = name, float(cell)
        self.lo = centres.min(0) - 0.5 * cell
        idx = np.floor((centres - self.lo) / cell).astype(np.int64)
        self.grid = np.zeros(idx.max(0) + 1, np.bool_)
        self.grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
        self.centres = self.lo + (np.argwhere(self.grid) + 0.5) * cell
        self._tree = cKDTree(self.centres)

    @classmethod
    def from_octomap(cls, path: str | Path) -> VoxelWorld:
        """The occupied leaves of an OctoMap ``.bt`` (needs octomap-python), leaves larger
        than the finest split into cells of the finest size."""
        from ..io.octomap_tree import occupied_leaves

        cubes, cell = occupied_leaves(path)
        parts = []
        for size in np.unique(cubes[:, 3]):
            rows = cubes[np.isclose(cubes[:, 3], size), :3]
            k = max(1, round(size / cell))
            offs = (np.stack(np.meshgrid(*[np.arange(k)] * 3, indexing="ij"), -1)
                    .reshape(-1, 3) + 0.5) * cell - 0.5 * size
            parts.append((rows[:, None, :] + offs[None]).reshape(-1, 3))
        return cls(np.vstack(parts), cell, name=Path(path).stem)

    def to_bytes(self) -> bytes:
        """The world as a compressed ``.npz`` (cell indices, corner, cell size, name): the
        log attachment ``VOXEL_WORLD_ATTACHMENT`` that the replay's truth tests read."""
        buf = io.BytesIO()
        np.savez_compressed(buf, cells=np.argwhere(self.grid).astype(np.int32), lo=self.lo,
                            cell=self.cell, name=self.name)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> VoxelWorld:
        """The world written by ``to_bytes``; a clear error for anything else."""
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                cell = float(z["cell"])
                centres = z["lo"] + (z["cells"] + 0.5) * cell
                return cls(centres, cell, name=str(z["name"]))
        except (OSError, KeyError, ValueError, TypeError, zipfile.BadZipFile) as exc:
            raise InputError(f"not a voxel world ({exc})") from exc

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The grid's lower and upper corners (m)."""
        return self.lo, self.lo + np.array(self.grid.shape) * self.cell

    def raycast(self, origin: np.ndarray, dirs: np.ndarray, max_range: float) -> np.ndarray:
        """Range along unit directions ``(R, 3)`` from ``origin`` to the first occupied
        cube (inf beyond ``max_range`` or without a hit)."""
        r = _march(self.grid, self.lo, self.cell, np.asarray(origin, float),
                   np.ascontiguousarray(dirs, float), float(max_range))
        return np.where(r <= max_range, r, np.inf)

    def signed_distance(self, pts: np.ndarray) -> np.ndarray:
        """Distance (m) from points ``(N, 3)`` to the nearest occupied cube, exact over
        the 8 nearest cubes by centre; negative (−distance to the cube's face) inside."""
        pts = np.asarray(pts, float)
        k = min(8, len(self.centres))
        _, j = self._tree.query(pts, k=k)
        j = j.reshape(len(pts), k)
        q = np.abs(pts[:, None, :] - self.centres[j]) - 0.5 * self.cell
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        return (outside + np.minimum(q.max(-1), 0.0)).min(1)

    def occupied(self, pts: np.ndarray, within: float = 0.05) -> np.ndarray:
        """True occupancy: inside a cube or within ``within`` m of one."""
        return self.signed_distance(pts) <= within
