"""2D maps for ROS navigation: the PGM image and YAML description that ``map_server``
(ROS 1) and nav2's ``map_server`` read.

Grey level v of a cell is 255 (1 − p), so ``negate: 0`` gives back p = (255 − v) / 255;
``mode: trinary`` with the thresholds below reads cells with p > ``occupied_thresh`` as
occupied, p < ``free_thresh`` as free and the rest (a Hilbert map answers 0.5 where it
has seen nothing) as unknown. Image row 0 is the top (largest y); ``origin`` is the
bottom-left corner of the bottom-left pixel, in the map frame.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from .files import atomic_open, write_text_atomic

OCCUPIED_THRESH = 0.65
FREE_THRESH = 0.25


def grey_levels(prob: np.ndarray) -> np.ndarray:
    """uint8 grey levels of occupancy probabilities (rows bottom-up as in ``Raster``),
    flipped so that the image's first row is the top of the map."""
    p = np.clip(np.nan_to_num(prob, nan=0.5), 0.0, 1.0)
    return np.rint(255.0 * (1.0 - p)).astype(np.uint8)[::-1]


def write_nav_map(prob: np.ndarray, origin: np.ndarray, resolution: float,
                  pgm_path: str | Path) -> Path:
    """Write ``pgm_path`` (binary PGM, 8 bits) and the YAML beside it (same name,
    ``.yaml``); returns the YAML's path. ``prob`` is ``(rows, cols)``, row 0 at the
    lowest y; ``origin`` the (x, y) of its bottom-left corner."""
    pgm_path = Path(pgm_path)
    if pgm_path.suffix.lower() != ".pgm":
        raise InputError(f"{pgm_path}: a map_server image is written as .pgm")
    img = grey_levels(prob)
    h, w = img.shape
    with atomic_open(pgm_path, "wb") as fh:
        fh.write(f"P5\n# slam_hilbert occupancy, {resolution} m/pixel\n{w} {h}\n255\n".encode())
        fh.write(np.ascontiguousarray(img).tobytes())
    yaml_path = pgm_path.with_suffix(".yaml")
    write_text_atomic(yaml_path, (
        f"image: {json.dumps(pgm_path.name)}\n"  # a YAML double-quoted string: any name
        "mode: trinary\n"
        f"resolution: {yaml_float(resolution)}\n"
        f"origin: [{yaml_float(origin[0])}, {yaml_float(origin[1])}, 0.0]\n"
        "negate: 0\n"
        f"occupied_thresh: {OCCUPIED_THRESH}\n"
        f"free_thresh: {FREE_THRESH}\n"))
    return yaml_path


def yaml_float(v: float) -> str:
    """A finite number as YAML 1.1 (ROS 1's yaml-cpp, PyYAML) and 1.2 both read as a float:
    1.1 wants a point in the mantissa, so ``1e+17`` (a string there) becomes ``1.0e+17``."""
    v = float(v)
    if not np.isfinite(v):
        raise InputError(f"{v} cannot be written to a map_server YAML")
    text = repr(v)
    mantissa, e, exp = text.partition("e")
    if "." not in mantissa:
        mantissa += ".0"
    return mantissa + (e + exp if e else "")


def band_occupancy(occupancy3d, z_lo: float, z_hi: float, step: float = 0.1):
    """A 2D occupancy ``f(points (N, 2))`` of a 3D map: the largest p(occupied) over
    heights from ``z_lo`` to ``z_hi`` (m, every ``step`` or finer): occupied where
    anything in the band is, free only where all of it is, unknown (0.5) where the band
    holds unobserved space and nothing occupied, as nav2's trinary map wants it."""
    if not (np.isfinite(z_lo) and np.isfinite(z_hi) and z_lo <= z_hi):
        raise InputError(f"height band {z_lo:g} … {z_hi:g} m: two finite heights, the "
                         "first not above the second")
    n = max(1, int(np.ceil((z_hi - z_lo) / step)) + 1)
    zs = np.linspace(z_lo, z_hi, n)

    def f(xy: np.ndarray) -> np.ndarray:
        out = np.zeros(len(xy))
        for z in zs:
            np.maximum(out, occupancy3d(np.column_stack([xy, np.full(len(xy), z)])), out=out)
        return out

    return f
