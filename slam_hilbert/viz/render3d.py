"""Pictures and voxel views of 3D maps: horizontal slices at a few heights and a 3D
overview of the occupied cells coloured by height (colour bars, axes in metres)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..errors import InputError

Bounds3D = tuple[float, float, float, float, float, float]  # xmin xmax ymin ymax zmin zmax
MAX_VOXELS = 4_000_000  # cells evaluated for an overview (chunks keep memory flat)
# p(occupied) above which a cell is drawn as occupied: 0.5 would include the cells with
# next to no evidence (p = 0.5 + rounding), as far as any positive weight reaches
OCCUPIED = 0.65


def voxel_resolution(bounds: Bounds3D, resolution: float, max_cells: int = MAX_VOXELS
                     ) -> float:
    """``resolution``, or coarser so that ``bounds`` hold at most ``max_cells`` cells."""
    size = np.maximum(np.array(bounds[1::2]) - np.array(bounds[0::2]), 1e-9)
    return max(resolution, float(np.cbrt(np.prod(size) / max_cells)))


def voxel_centres(bounds: Bounds3D, resolution: float) -> np.ndarray:
    """Centres ``(N, 3)`` of the cells of ``bounds`` at ``resolution`` (x fastest)."""
    axes = [lo + (np.arange(max(1, int(np.ceil((hi - lo) / resolution)))) + 0.5) * resolution
            for lo, hi in zip(bounds[0::2], bounds[1::2], strict=True)]
    g = np.meshgrid(*axes, indexing="ij")
    return np.stack([a.ravel() for a in g], axis=1)


def occupied_voxels(occupancy: Callable[[np.ndarray], np.ndarray], bounds: Bounds3D,
                    resolution: float, threshold: float = OCCUPIED, surface_only: bool = True,
                    chunk: int = 1 << 20) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``(K, 3)`` and probabilities ``(K,)`` of the cells whose occupancy exceeds
    ``threshold``; with ``surface_only`` just those with a face neighbour that leans free
    (p < 0.5): the surfaces seen from free space, not the inside of solids."""
    C = voxel_centres(bounds, resolution)
    p = np.concatenate([occupancy(C[s : s + chunk]) for s in range(0, len(C), chunk)])
    occ = p > threshold
    if surface_only:
        shape = tuple(max(1, int(np.ceil((hi - lo) / resolution)))
                      for lo, hi in zip(bounds[0::2], bounds[1::2], strict=True))
        grid = occ.reshape(shape)
        free = (p < 0.5).reshape(shape)
        near_free = np.zeros_like(grid)
        for axis in range(3):
            for step in (1, -1):
                shifted = np.roll(free, step, axis=axis)
                edge = [slice(None)] * 3
                edge[axis] = 0 if step == 1 else -1
                shifted[tuple(edge)] = False
                near_free |= shifted
        occ = (grid & near_free).ravel()
    return C[occ], p[occ]


def slice_heights(hits_z: np.ndarray, n: int = 4, inset: float = 0.25) -> list[float]:
    """``n`` heights evenly over the returns' 5–95 % height range, ``inset`` m inside it
    (so that no slice lies in a floor or ceiling)."""
    if not len(hits_z):
        return [0.5 * k for k in range(1, n + 1)]
    lo, hi = np.quantile(hits_z, [0.05, 0.95])
    lo, hi = (lo + inset, hi - inset) if hi - lo > 2 * inset else (0.5 * (lo + hi),) * 2
    return [float(np.round(h, 2)) for h in np.linspace(lo, hi, n)]


def slice_resolution(bounds: Bounds3D, resolution: float, max_pixels: int = 1_000_000
                     ) -> float:
    """The resolution a slice is drawn at: ``resolution``, or coarser when a slice over
    ``bounds`` would pass ``max_pixels``."""
    xmin, xmax, ymin, ymax = bounds[:4]
    return max(resolution, float(np.sqrt((xmax - xmin) * (ymax - ymin) / max_pixels)))


def save_slices_png(occupancy: Callable[[np.ndarray], np.ndarray], bounds: Bounds3D,
                    heights: list[float], resolution: float, path: str | Path,
                    title: str = "", trajectory: np.ndarray | None = None,
                    max_pixels: int = 1_000_000, progress=None) -> float:
    """Slices z = h of the map (one panel per height) beside a 3D overview of the occupied
    cells coloured by height; returns the slice resolution used (coarser than asked when a
    slice would pass ``max_pixels``, see ``slice_resolution``). ``{res}`` in ``title``
    becomes that resolution. ``progress(i, n)`` after each panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io.files import atomic_open

    if not heights:
        raise InputError("no slice heights")
    xmin, xmax, ymin, ymax, zmin, zmax = bounds
    res = slice_resolution(bounds, resolution, max_pixels)
    nx, ny = max(1, int(np.ceil((xmax - xmin) / res))), max(1, int(np.ceil((ymax - ymin) / res)))
    xs, ys = xmin + (np.arange(nx) + 0.5) * res, ymin + (np.arange(ny) + 0.5) * res
    gx, gy = np.meshgrid(xs, ys)
    aspect = min(max((ymax - ymin) / max(xmax - xmin, 1e-9), 0.4), 2.5)
    n = len(heights)
    cols = 2 if n > 1 else 1  # slices in a grid of two columns, the 3D view beside them
    rows = int(np.ceil(n / cols))
    panel = 3.6  # inches per slice panel's width: ~1,300 x 900 pixels for four slices
    fig = plt.figure(figsize=(panel * (cols + 1.6), panel * aspect * rows + 1.2),
                     layout="constrained")
    try:
        grid = fig.add_gridspec(rows, cols + 1, width_ratios=[1.0] * cols + [1.6])
        im = None
        slice_axes = []
        for k, h in enumerate(heights):
            ax = fig.add_subplot(grid[k // cols, k % cols])
            slice_axes.append(ax)
            P = occupancy(np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, h)]))
            im = ax.imshow(P.reshape(ny, nx), origin="lower", extent=(xmin, xmax, ymin, ymax),
                           cmap="RdBu_r", vmin=0, vmax=1, interpolation="nearest")
            if trajectory is not None and len(trajectory):
                ax.plot(trajectory[:, 0], trajectory[:, 1], "-", color="gold", lw=0.8)
            ax.set_title(f"z = {h:.2f} m", fontsize=9)
            if progress:
                progress(k + 1, n + 2)
            if k // cols == rows - 1:
                ax.set_xlabel("x [m]")
            if k % cols == 0:
                ax.set_ylabel("y [m]")
        fig.colorbar(im, ax=slice_axes, label="p(occupied)", shrink=0.8)
        ax3 = fig.add_subplot(grid[:, cols], projection="3d")
        vres = voxel_resolution(bounds, 2 * res, 400_000)
        pts, _p = occupied_voxels(occupancy, bounds, vres)
        if progress:
            progress(n + 1, n + 2)
        top = max(heights)
        pts = pts[pts[:, 2] <= top]  # a ceiling would hide the rest
        if len(pts) > 60_000:
            pts = pts[np.random.default_rng(0).choice(len(pts), 60_000, replace=False)]
        sc = ax3.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=pts[:, 2], s=0.5, cmap="viridis",
                         vmin=zmin, vmax=min(zmax, top))  # the colours span what is drawn
        if trajectory is not None and len(trajectory):
            ax3.plot(trajectory[:, 0], trajectory[:, 1], trajectory[:, 2], color="red", lw=1)
        ax3.set_xlabel("x [m]")
        ax3.set_ylabel("y [m]")
        ax3.set_zlabel("z [m]")
        ax3.set_title(f"surface cells, p > {OCCUPIED} ({vres:.2g} m), z ≤ {top:.2f} m",
                      fontsize=9)
        fig.colorbar(sc, ax=ax3, label="height z [m]", shrink=0.6, pad=0.1)
        if title:
            fig.suptitle(title.replace("{res}", f"{res:.3g}"), fontsize=10)
        fmt = Path(path).suffix.lstrip(".").lower() or "png"
        with atomic_open(path, "wb") as fh:
            fig.savefig(fh, dpi=100, format=fmt)
        if progress:
            progress(n + 2, n + 2)
    finally:
        plt.close(fig)
    return res
