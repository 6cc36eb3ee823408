"""File access shared by the readers: clear errors naming the file."""

from __future__ import annotations

from pathlib import Path

from ..errors import LogFormatError


def read_magic(path: str | Path, n: int) -> bytes:
    """The first ``n`` bytes of a file; a ``LogFormatError`` naming it if it cannot be read."""
    try:
        with open(path, "rb") as fh:
            return fh.read(n)
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot open ({exc.strerror})") from exc
