"""Rasterise a map at any resolution, and draw it as a PNG with metric axes."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError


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


MAX_IMAGE_SIDE = 16384  # pixels: PNGs are drawn one map cell per pixel
MAX_IMAGE_CELLS = 25_000_000  # pixels in all (~200 MB of probabilities)
# a replay draws its own map.png within this (matplotlib needs ~0.5 KB and ~5 µs a pixel)
REPLAY_PICTURE_CELLS = 4_000_000


def raster_shape(bounds: tuple[float, float, float, float], resolution: float
                 ) -> tuple[int, int]:
    """(rows, cols) of a raster over ``bounds`` (xmin, xmax, ymin, ymax) at ``resolution``."""
    if not resolution > 0:
        raise InputError(f"resolution must be > 0 (metres per cell), not {resolution}")
    xmin, xmax, ymin, ymax = bounds
    nx = max(1, int(np.ceil((xmax - xmin) / resolution)))
    ny = max(1, int(np.ceil((ymax - ymin) / resolution)))
    return ny, nx


def finest_resolution(bounds: tuple[float, float, float, float],
                      max_cells: int | None = None) -> float:
    """The finest resolution (m per pixel) at which ``bounds`` fit the picture limits
    (``MAX_IMAGE_SIDE`` per side, ``max_cells`` — default ``MAX_IMAGE_CELLS`` — in all)."""
    cells = MAX_IMAGE_CELLS if max_cells is None else min(max_cells, MAX_IMAGE_CELLS)
    w, h = bounds[1] - bounds[0], bounds[3] - bounds[2]
    res = max(max(w, h) / MAX_IMAGE_SIDE, float(np.sqrt(w * h / cells)))
    while res > 0 and not _fits(bounds, res, cells):  # ceil() of the sides can add a pixel
        res *= 1.001
    return res


def replay_picture_resolution(bounds: tuple[float, float, float, float],
                              resolution: float) -> float:
    """The resolution of a replay's own ``map.png``: ``resolution``, or coarser for a map
    beyond ``REPLAY_PICTURE_CELLS`` (a picture, not the map: ``render`` draws finer)."""
    return max(resolution, finest_resolution(bounds, REPLAY_PICTURE_CELLS))


def _fits(bounds: tuple[float, float, float, float], resolution: float,
          max_cells: int) -> bool:
    ny, nx = raster_shape(bounds, resolution)
    return max(nx, ny) <= MAX_IMAGE_SIDE and nx * ny <= max_cells


def check_image_size(bounds: tuple[float, float, float, float], resolution: float) -> None:
    """Refuse, before any work, a picture beyond ``MAX_IMAGE_SIDE`` pixels per side or
    ``MAX_IMAGE_CELLS`` in all."""
    if not _fits(bounds, resolution, MAX_IMAGE_CELLS):
        ny, nx = raster_shape(bounds, resolution)
        w, h = bounds[1] - bounds[0], bounds[3] - bounds[2]
        raise InputError(f"a {w:.0f} m x {h:.0f} m map at {resolution} m per pixel is "
                         f"{nx} x {ny} pixels (at most {MAX_IMAGE_SIDE} per side, "
                         f"{MAX_IMAGE_CELLS:,} in all); use a resolution of at least "
                         f"{finest_resolution(bounds):.3g} m")


def rasterize(occupancy, bounds: tuple[float, float, float, float], resolution: float
              ) -> Raster:
    """Evaluate ``occupancy(points)`` at cell centres over ``bounds`` (xmin, xmax, ymin, ymax)."""
    check_image_size(bounds, resolution)
    ny, nx = raster_shape(bounds, resolution)
    xmin, _, ymin, _ = bounds
    xs = xmin + (np.arange(nx) + 0.5) * resolution
    prob = np.empty((ny, nx))
    for j in range(ny):  # row by row keeps memory flat for any size
        y = ymin + (j + 0.5) * resolution
        prob[j] = occupancy(np.column_stack([xs, np.full(nx, y)]))
    return Raster(prob, np.array([xmin, ymin]), resolution)


PICTURE_CMAP = "RdBu_r"  # occupancy 0 (free, blue) … 1 (occupied, red)
COLOUR_ROWS = 64  # raster rows colour-mapped (and composed) at a time


def coloured(prob: np.ndarray, cmap: str) -> np.ndarray:
    """Probabilities in [0, 1] ``(rows, cols)`` as RGBA bytes through ``cmap``, a band of
    rows at a time: 4 bytes a pixel, where handing matplotlib the floats costs ~100 (the
    picture of a large map would need half a gigabyte)."""
    import matplotlib

    lut = matplotlib.colormaps[cmap]
    out = np.empty((*prob.shape, 4), np.uint8)
    for r in range(0, len(prob), COLOUR_ROWS):
        out[r : r + COLOUR_ROWS] = lut(np.clip(prob[r : r + COLOUR_ROWS], 0.0, 1.0),
                                       bytes=True)
    return out


# margins around the map in pixels: left (axis labels), right (colour bar), bottom, top
_MARGINS = (75, 115, 55, 40)
_DPI = 100


def save_png(raster: Raster, path: str | Path, title: str = "",
             trajectory: np.ndarray | None = None) -> None:
    """A picture of the occupancy probability, one raster cell per pixel (so the render
    resolution is the pixel size), with a colour bar and axes in metres. The format
    follows the file's suffix (PNG for ``.png``); written atomically.

    Bitmap formats are composed by hand: matplotlib draws the frame (axes, labels, colour
    bar, trajectory) over a transparent map area, and the colour-mapped raster is laid
    under it band by band, so a picture costs ~10 bytes a pixel instead of the ~100 that
    matplotlib's own image path takes. Vector formats embed the image through matplotlib."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io.files import atomic_open

    h, w = raster.prob.shape
    if max(h, w) > MAX_IMAGE_SIDE:
        raise InputError(f"{w} x {h} pixels is too large (at most {MAX_IMAGE_SIDE})")
    fmt = check_picture_suffix(path)
    bitmap = fmt in BITMAP_FORMATS
    left, right, bottom, top = _MARGINS
    W, H = w + left + right, h + bottom + top
    fig = plt.figure(figsize=(W / _DPI, H / _DPI), dpi=_DPI)
    try:
        ax = fig.add_axes((left / W, bottom / H, w / W, h / H))
        cax = fig.add_axes(((left + w + 15) / W, bottom / H, 15 / W, h / H))
        if bitmap:
            fig.patch.set_alpha(0.0)
            ax.patch.set_alpha(0.0)
        else:
            ax.imshow(coloured(raster.prob, PICTURE_CMAP), origin="lower",
                      extent=raster.extent, interpolation="nearest", aspect="auto")
        ax.set_xlim(raster.extent[:2])
        ax.set_ylim(raster.extent[2:])
        if trajectory is not None and len(trajectory):
            ax.plot(trajectory[:, 0], trajectory[:, 1], "-", color="gold", lw=0.8,
                    label="trajectory")
            ax.legend(loc="upper right", fontsize=8)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        if title:
            ax.set_title(title, fontsize=10)
        scale = matplotlib.cm.ScalarMappable(matplotlib.colors.Normalize(0, 1), PICTURE_CMAP)
        fig.colorbar(scale, cax=cax, label="p(occupied)")
        if not bitmap:
            with atomic_open(path, "wb") as fh:
                fig.savefig(fh, dpi=_DPI, format=fmt)
            return
        fig.canvas.draw()
        picture = _under(np.asarray(fig.canvas.buffer_rgba()), raster.prob, top, left)
    finally:
        plt.close(fig)
    from PIL import Image

    with atomic_open(path, "wb") as fh:
        Image.fromarray(picture).save(fh, format=BITMAP_FORMATS[fmt])


# the bitmap suffixes save_png composes itself, and their Pillow format names
BITMAP_FORMATS = {"png": "PNG", "jpg": "JPEG", "jpeg": "JPEG", "tif": "TIFF",
                  "tiff": "TIFF", "webp": "WEBP"}


def _under(overlay: np.ndarray, prob: np.ndarray, top: int, left: int) -> np.ndarray:
    """RGB bytes of the drawn frame ``overlay`` (RGBA, straight alpha, top row first)
    over a white page with the colour-mapped ``prob`` (row 0 at the bottom) in the map
    area whose top-left pixel is (``top``, ``left``); composed a band of rows at a time."""
    H, W = overlay.shape[:2]
    h, w = prob.shape
    out = np.empty((H, W, 3), np.uint8)
    for r in range(0, H, COLOUR_ROWS):
        band = overlay[r : r + COLOUR_ROWS]
        page = np.full((len(band), W, 3), 255.0)
        lo, hi = max(r, top), min(r + len(band), top + h)
        if lo < hi:  # rows of the map area in this band (the raster is stored upside down)
            rows = prob[::-1][lo - top : hi - top]
            rgba = coloured(rows, PICTURE_CMAP)  # NaN cells are transparent: white
            alpha = rgba[..., 3:4] / 255.0
            page[lo - r : hi - r, left : left + w] = rgba[..., :3] * alpha + 255.0 * (1 - alpha)
        a = band[..., 3:4] / 255.0
        out[r : r + len(band)] = np.rint(band[..., :3] * a + page * (1.0 - a))
    return out


def check_picture_suffix(path: str | Path) -> str:
    """The picture format of ``path`` from its suffix, refused before any work when
    matplotlib cannot write it."""
    fmt = Path(path).suffix.lstrip(".").lower()
    if fmt not in PICTURE_FORMATS:
        what = f".{fmt}" if fmt else "a file without a suffix"
        raise InputError(f"{path}: cannot write a picture as {what}; use one of "
                         + ", ".join("." + f for f in PICTURE_FORMATS))
    return fmt


# what matplotlib's Agg, PDF, PS and SVG backends write
PICTURE_FORMATS = ("png", "pdf", "svg", "jpg", "jpeg", "tif", "tiff", "webp", "eps", "ps")


def weights_extent(hmap, pad: float = 0.0) -> tuple[float, ...] | None:
    """(min, max) per axis of the centres of a map's nonzero weights, widened by ``pad``
    metres: where the map can say anything. None when it has none (or no centres)."""
    if not hasattr(hmap.features, "center_positions"):
        return None
    nonzero = np.flatnonzero(hmap.coef_[: hmap.features.n_features_])
    if not len(nonzero):
        return None
    pos = hmap.features.center_positions(nonzero)
    return tuple(float(v) for d in range(pos.shape[1])
                 for v in (pos[:, d].min() - pad, pos[:, d].max() + pad))


def saved_map_bounds(hmap, map_path: str | Path) -> tuple[float, ...]:
    """A saved map's bounds (xmin, xmax, ymin, ymax[, zmin, zmax]): the stored ones when
    they are 2 × D finite numbers with min ≤ max, else (with a warning naming what is
    wrong) the extent of its nonzero features; an error when there is neither."""
    import logging

    from ..errors import SlamHilbertError

    dim = getattr(hmap.features, "dim_", None)
    stored = hmap.map_metadata_.get("bounds")
    b = None
    if stored is not None:
        problem = bounds_problem(stored, dim)
        if problem is None:
            b = tuple(float(v) for v in stored)
        else:
            logging.getLogger(__name__).warning(
                "%s: the stored bounds %s (%s); using the extent of the map's weights",
                map_path, _short(stored), problem)
    if b is None:
        b = weights_extent(hmap)
        if b is None:
            raise SlamHilbertError(f"{map_path}: cannot infer the map's extent (no valid "
                                   "stored bounds and no nonzero weights)")
    return b


def stored_slice_heights(hmap) -> list[float] | None:
    """The slice heights a replay drew its ``map.png`` at, when the map file says."""
    h = hmap.map_metadata_.get("slice_heights")
    try:
        v = [float(x) for x in h] if h is not None else None
    except (TypeError, ValueError):
        return None
    return v if v and all(np.isfinite(v)) else None


def trajectory_beside(map_path: str | Path) -> np.ndarray | None:
    """Positions ``(N, 3)`` of the ``trajectory.tum`` in the map's folder, if readable."""
    from ..errors import SlamHilbertError
    from ..io.tum import read_tum_positions

    path = Path(map_path).with_name("trajectory.tum")
    try:
        return read_tum_positions(path) if path.is_file() else None
    except (SlamHilbertError, OSError, ValueError):
        return None


def bounds_problem(b, dim: int | None) -> str | None:
    """Why ``b`` is not a map's bounds, or None."""
    try:
        v = np.asarray(b, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        return "are not numbers"
    if np.ndim(b) != 1 or len(v) not in (4, 6) or (dim and len(v) != 2 * dim):
        return f"are not {2 * (dim or 2)} numbers"
    if not np.isfinite(v).all():
        return "are not all finite"
    if (v[1::2] < v[0::2]).any():
        return "have a minimum above its maximum"
    return None


def _short(b) -> str:
    text = repr(b)
    return text if len(text) <= 60 else text[:57] + "..."


def blurred_raster(hmap, bounds: tuple[float, float, float, float], resolution: float,
                   sigma: float) -> Raster:
    """Predictive occupancy σ(E[f(x + u)]), u ~ N(0, σ² I), of every pixel: the expected
    log-odds is the log-odds field convolved with the Gaussian (f = wᵀΦ + b is linear in
    the features), so the map's log-odds is rasterised with a 4σ margin and filtered.
    Exact up to the raster's sampling of f (a pixel is far finer than the kernels), and
    its cost does not grow with σ as the per-point quadrature does."""
    from scipy.ndimage import gaussian_filter
    from scipy.special import expit

    k = int(np.ceil(4.0 * sigma / resolution))  # margin in pixels
    pad = k * resolution
    wide = (bounds[0] - pad, bounds[1] + pad, bounds[2] - pad, bounds[3] + pad)
    try:
        check_image_size(wide, resolution)
    except InputError:
        raise InputError(f"a position σ of {sigma:g} m at {resolution} m per pixel needs a "
                         f"{pad:.0f} m margin around the map, beyond the picture limits; "
                         "use a coarser resolution") from None
    f = rasterize(hmap.log_odds, wide, resolution).prob
    f = gaussian_filter(f, sigma / resolution, mode="nearest", truncate=4.0)
    ny, nx = raster_shape(bounds, resolution)
    return Raster(expit(f[k : k + ny, k : k + nx]), np.array([bounds[0], bounds[2]]),
                  resolution)


def render_map_file(map_path: str | Path, out: str | Path, resolution: float,
                    position_sigma: float = 0.0, heights: list[float] | None = None,
                    notify=None, progress=None) -> Raster | None:
    """Render a saved map (``map.npz``) over its stored bounds (or, for maps saved without
    them, the extent of its nonzero features) into a picture at ``resolution`` m per
    pixel. With ``position_sigma`` > 0 (m) every pixel is the predictive occupancy of a
    position known to N(x, σ² I): the map as a robot with that much position uncertainty
    should read it. A 3D map is drawn as slices at ``heights`` (default: those of the
    replay's own picture) and a 3D overview (``render3d``), with the run's trajectory
    when ``trajectory.tum`` lies beside the map; the raster is returned for 2D maps.
    ``notify(text)`` hears of a coarser resolution than asked; ``progress(i, n)`` of the
    3D panels drawn."""
    from ..maps.hilbert_map import load_map

    check_picture_suffix(out)
    hmap = load_map(map_path)
    b = saved_map_bounds(hmap, map_path)
    dim = len(b) // 2
    cov = np.eye(dim) * position_sigma**2 if position_sigma > 0 else None
    suffix = f", position σ {position_sigma} m" if cov is not None else ""
    if dim == 3:
        from .render3d import save_slices_png, slice_heights, slice_resolution

        if cov is not None:
            raise InputError("--position-sigma draws 2D maps; a 3D map is drawn without it")
        if not heights:
            heights = stored_slice_heights(hmap)
        if not heights:
            pos = hmap.features.center_positions(np.flatnonzero(hmap.coef_ > 0)) if hasattr(
                hmap.features, "center_positions") else np.zeros((0, 3))
            heights = slice_heights(pos[:, 2])
        res = slice_resolution(b, resolution)
        if res > resolution and notify:
            notify(f"slices drawn at {res:.3g} m, not {resolution:g} m: at most 1,000,000 "
                   "pixels a slice")
        save_slices_png(lambda X: hmap.occupancy(X, covariances=cov), b, heights,
                        resolution, out, "3D Hilbert map at {res} m" + suffix,
                        trajectory_beside(map_path), progress=progress)
        return None
    check_image_size(b, resolution)
    if position_sigma >= resolution:
        raster = blurred_raster(hmap, b, resolution, position_sigma)
    else:  # narrower than a pixel: the exact expectation is cheap and a filter too coarse
        raster = rasterize(lambda X: hmap.occupancy(X, covariances=cov), b, resolution)
    save_png(raster, out, f"Hilbert map at {resolution} m{suffix}")
    return raster
