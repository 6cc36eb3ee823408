"""File access shared by the readers: clear errors naming the file."""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError, LogFormatError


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


class McapFile:
    """An MCAP file being written (zstd chunks); closes cleanly as a context manager."""

    def __init__(self, path: str | Path, profile: str, chunk_size: int) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self._fh = open(self.path, "wb")
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile=profile, library="slam_hilbert")

    def close(self) -> None:
        if not self._fh.closed:
            self._w.finish()
            self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
