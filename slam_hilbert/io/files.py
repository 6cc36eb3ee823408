"""File access shared by readers and writers: clear errors naming the file, atomic writes.

Every file the commands write appears atomically: it is written under a temporary name in
the same folder and renamed into place when complete, so a reader never sees a half-written
file and a failed write never replaces a good file.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from ..errors import InputError, LogFormatError

MCAP_MAGIC = b"\x89MCAP0\r\n"


def read_magic(path: str | Path, n: int) -> bytes:
    """The first ``n`` bytes of a file; a ``LogFormatError`` naming it if it cannot be read."""
    try:
        with open(path, "rb") as fh:
            return fh.read(n)
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot open ({exc.strerror})") from exc


def check_output_file(path: str | Path) -> Path:
    """``path`` as a file to be written: an error naming it if it is a folder or its
    folder does not exist (checked before any work is done)."""
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{p}: is a folder; --out takes a file name")
    if not p.parent.is_dir():
        raise InputError(f"{p}: folder {p.parent} does not exist")
    return p


def temporary_name(path: str | Path) -> Path:
    """A hidden sibling of ``path`` to write to before renaming it into place."""
    p = Path(path)
    return p.with_name(f".{p.name}.{os.getpid()}.tmp")


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yields a temporary path to write; renamed to ``path`` if the block succeeds,
    removed if it fails."""
    tmp = temporary_name(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextmanager
def atomic_open(path: str | Path, mode: str = "w") -> Iterator[IO]:
    """``open(path, mode)`` that only replaces ``path`` once the block has succeeded."""
    with atomic_path(path) as tmp, open(tmp, mode) as fh:
        yield fh


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_open(path, "w") as fh:
        fh.write(text)


class McapFile:
    """An MCAP file being written (zstd chunks) under a temporary name: ``close()``
    renames it into place; leaving the ``with`` block on an error discards it."""

    def __init__(self, path: str | Path, profile: str, chunk_size: int,
                 compress: bool = True) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self._tmp = temporary_name(self.path)
        self._fh = open(self._tmp, "wb")
        self._w = Writer(self._fh, chunk_size=chunk_size,
                         compression=CompressionType.ZSTD if compress else CompressionType.NONE)
        self._w.start(profile=profile, library="slam_hilbert")

    def close(self) -> None:
        if not self._fh.closed:
            try:
                self._w.finish()
                self._fh.close()
                os.replace(self._tmp, self.path)
            finally:
                self.discard()

    def discard(self) -> None:
        """Abandon the file: nothing appears at ``path`` (an existing file stays)."""
        if not self._fh.closed:
            self._fh.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.discard()


def write_json(path: Path, data: dict[str, Any]) -> None:
    """JSON with non-finite numbers written as null (so the file stays valid JSON)."""
    write_text_atomic(path, json.dumps(_finite(data), indent=2))


def _finite(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
