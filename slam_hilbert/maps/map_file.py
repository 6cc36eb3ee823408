"""The map file (``map.npz``): named arrays plus one JSON metadata entry, written
atomically and read back with clear errors for anything that is not such a file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SlamHilbertError
from ..io.files import atomic_open

MAP_FORMAT_VERSION = 1
# names of the SGD state's arrays in map files (format 1)
SGD_FILE_KEYS = {"weights": "weights_", "average": "avg_", "clock": "clock_",
                 "l1_total": "l1_total_", "l1_applied": "l1_applied_", "counters": "state_"}


def write_map_file(path: str | Path, arrays: dict[str, Any], meta: dict[str, Any]) -> None:
    """``arrays`` and ``meta`` (JSON, the format version first) as a compressed ``.npz``."""
    meta = {"format_version": MAP_FORMAT_VERSION, **meta}
    with atomic_open(path, "wb") as fh:
        np.savez_compressed(fh, **arrays, meta=np.array(json.dumps(meta)))


def read_map_file(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The arrays and metadata of a map file; ``SlamHilbertError`` for anything else."""
    try:
        with open(path, "rb") as fh:
            magic = fh.read(4)
        if magic != b"PK\x03\x04":  # np.load would try a pickle or a bare .npy array
            raise SlamHilbertError(f"{path}: not a slam_hilbert map file (not an .npz "
                                   "archive; a run writes its map as map.npz)")
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        meta = json.loads(str(data["meta"]))
    except SlamHilbertError:
        raise
    except OSError as exc:
        raise SlamHilbertError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    except Exception as exc:  # a damaged zip surfaces as many types (BadZipFile, EOF, …)
        raise SlamHilbertError(f"{path}: not a slam_hilbert map file ({exc})") from exc
    if meta.get("format_version") != MAP_FORMAT_VERSION:
        raise SlamHilbertError(f"{path}: unsupported map format {meta.get('format_version')}")
    return data, meta
