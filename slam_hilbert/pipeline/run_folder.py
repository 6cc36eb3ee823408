"""Run folders: what a replay may write into, and the manifest that marks a folder as one.

A run folder carries ``manifest.json`` naming the files the run writes. ``--out`` onto a
folder with other files is refused unless ``overwrite``; a previous run's folder is
cleared of that run's files first, so no stale output sits beside new ones.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..io.files import write_text_atomic

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
RUN_FILES = ("config.toml", "map.npz", "map.png", "map.mcap", "trajectory.tum",
             "keyframes.tum", "ground_truth.tum", "graph.g2o", "keyframes.npz",
             "metrics.json")


def _previous_files(out: Path) -> list[str] | None:
    """The files a previous run recorded in ``out``'s manifest (None: not a run folder)."""
    try:
        data = json.loads((out / MANIFEST).read_text())
        files = data["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        return None
    return [f for f in files if Path(f).name == f]  # names inside the folder only


def prepare_run_folder(out: str | Path, overwrite: bool = False) -> Path:
    """Make ``out`` ready for a run: created if missing; a previous run's files removed;
    a folder holding anything else refused unless ``overwrite``."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    if not out.exists():
        out.mkdir(parents=True)
        return out
    previous = _previous_files(out)
    if previous is not None:
        for name in [*previous, MANIFEST]:
            (out / name).unlink(missing_ok=True)
        log.info("%s: removed the previous run's files", out)
        return out
    others = sorted(p.name for p in out.iterdir())
    if others and not overwrite:
        shown = ", ".join(others[:5]) + (", …" if len(others) > 5 else "")
        raise InputError(f"{out}: folder is not empty and holds no previous run ({shown}); "
                         "choose another --out or pass --overwrite")
    return out


def write_manifest(out: Path, status: str, extra: dict[str, Any] | None = None) -> None:
    """Record the run's files and its status (running, complete, interrupted, failed)."""
    files = list(RUN_FILES) if status == "running" else [f for f in RUN_FILES
                                                          if (out / f).exists()]
    write_text_atomic(out / MANIFEST, json.dumps(
        {"written_by": "slam_hilbert", "status": status, "files": files, **(extra or {})},
        indent=2))
