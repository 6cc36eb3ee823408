"""Rasterise a map at any resolution, and draw it as a PNG with metric axes."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError


@dataclass
class Raster:
    """Occupancy probabilities ``(rows, cols)``; row 0 is the bottom (lowest y)."""

    prob: np.ndarray
    origin: np.ndarray  # (x, y) of the bottom-left corner of cell (0, 0), metres
    resolution: float

    @property
    def extent(self) -> tuple[float, float, float, float]:
        h, w = self.prob.shape
        x0, y0 = self.origin
        return (x0, x0 + w * self.resolution, y0, y0 + h * self.resolution)


def rasterize(occupancy, bounds: tuple[float, float, float, float], resolution: float,
              max_cells: int = 25_000_000) -> Raster:
    """Evaluate ``occupancy(points)`` at cell centres over ``bounds`` (xmin, xmax, ymin, ymax)."""
    if resolution <= 0:
        raise InputError("resolution must be > 0")
    xmin, xmax, ymin, ymax = bounds
    nx = max(1, int(np.ceil((xmax - xmin) / resolution)))
    ny = max(1, int(np.ceil((ymax - ymin) / resolution)))
    if nx * ny > max_cells:
        raise InputError(f"{nx} x {ny} cells is too many; use a coarser resolution")
    xs = xmin + (np.arange(nx) + 0.5) * resolution
    prob = np.empty((ny, nx))
    for j in range(ny):  # row by row keeps memory flat for any size
        y = ymin + (j + 0.5) * resolution
        prob[j] = occupancy(np.column_stack([xs, np.full(nx, y)]))
    return Raster(prob, np.array([xmin, ymin]), resolution)


def save_png(raster: Raster, path: str | Path, title: str = "",
             trajectory: np.ndarray | None = None) -> None:
    """A PNG of the occupancy probability with a colour bar and axes in metres."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = raster.prob.shape
    aspect = h / max(w, 1)
    fig, ax = plt.subplots(figsize=(8, max(3.0, min(12.0, 8 * aspect)) + 0.5))
    im = ax.imshow(raster.prob, origin="lower", extent=raster.extent, cmap="RdBu_r",
                   vmin=0, vmax=1, interpolation="nearest")
    if trajectory is not None and len(trajectory):
        ax.plot(trajectory[:, 0], trajectory[:, 1], "-", color="gold", lw=0.8, label="trajectory")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    if title:
        ax.set_title(title)
    fig.colorbar(im, ax=ax, label="p(occupied)", shrink=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def render_map_file(map_path: str | Path, out: str | Path, resolution: float) -> Raster:
    """Render a saved map (``map.npz``) over its stored bounds (or, for maps saved without
    them, the extent of its nonzero sparse features) into a PNG at ``resolution`` m."""
    from .errors import SlamHilbertError
    from .hilbert_map import load_map

    hmap = load_map(map_path)
    b = hmap.map_metadata_.get("bounds")
    if b is None:
        pos = (hmap.features.center_positions(hmap.coef_.nonzero()[0])
               if hasattr(hmap.features, "center_positions") else None)
        if pos is None or not len(pos):
            raise SlamHilbertError(f"{map_path}: cannot infer the map's extent")
        b = (pos[:, 0].min(), pos[:, 0].max(), pos[:, 1].min(), pos[:, 1].max())
    raster = rasterize(hmap.occupancy, tuple(b), resolution)
    save_png(raster, out, f"Hilbert map at {resolution} m")
    return raster
