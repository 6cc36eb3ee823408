"""2D maps for ROS navigation: the PGM image and YAML description that ``map_server``
(ROS 1) and nav2's ``map_server`` read.

Grey level v of a cell is 255 (1 − p), so ``negate: 0`` gives back p = (255 − v) / 255;
``mode: trinary`` with the thresholds below reads cells with p > ``occupied_thresh`` as
occupied, p < ``free_thresh`` as free and the rest (a Hilbert map answers 0.5 where it
has seen nothing) as unknown. Image row 0 is the top (largest y); ``origin`` is the
bottom-left corner of the bottom-left pixel, in the map frame.
"""

from __future__ import annotations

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
        f"image: {pgm_path.name}\n"
        "mode: trinary\n"
        f"resolution: {float(resolution)!r}\n"
        f"origin: [{float(origin[0])!r}, {float(origin[1])!r}, 0.0]\n"
        "negate: 0\n"
        f"occupied_thresh: {OCCUPIED_THRESH}\n"
        f"free_thresh: {FREE_THRESH}\n"))
    return yaml_path
