"""Optional compilation of hot loops with numba, with the interpreted function as fallback.

Every kernel in the package is written once, as plain Python over NumPy arrays. With numba
(a dependency; ``SLAM_HILBERT_NO_NUMBA=1`` turns it off) it is compiled; otherwise the
same code runs interpreted, so results are identical either way and only speed differs.
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

F = TypeVar("F", bound=Callable)

log = logging.getLogger(__name__)

def _writable(folder: Path) -> bool:
    """Whether files can be created in ``folder`` (tried, not inferred from permission
    bits, which do not tell for root, read-only mounts or ACLs)."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            return True
    except OSError:
        return False


def choose_cache_dir(home: Path | None) -> tuple[bool, str | None]:
    """Where compiled kernels are cached: (cache at all, folder to name in
    ``NUMBA_CACHE_DIR``, or None when the user named one already).

    Never inside the installed package: numba's default (``__pycache__`` beside the
    source) leaves folders in site-packages that outlive the install, and what is left of
    ``site-packages/slam_hilbert`` after ``pip install -e`` replaced a regular install
    then imports as a namespace package ahead of the editable one. The per-user cache
    (``$XDG_CACHE_HOME`` or ``~/.cache``) comes first, then a temporary folder of this
    user's; without either, compiled code is not cached."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return True, None
    xdg = os.environ.get("XDG_CACHE_HOME")
    roots = ([Path(xdg)] if xdg else []) + ([home / ".cache"] if home else [])
    candidates = [root / "slam_hilbert" / "numba" for root in roots] + [
        Path(tempfile.gettempdir()) / f"slam_hilbert-numba-{os.getuid()}"]
    for folder in candidates:
        if _writable(folder):
            return True, str(folder)
    return False, None


def _home() -> Path | None:
    try:
        return Path.home()
    except (RuntimeError, KeyError):
        return None


try:  # pragma: no cover - depends on the environment
    if os.environ.get("SLAM_HILBERT_NO_NUMBA"):
        raise ImportError("disabled by SLAM_HILBERT_NO_NUMBA")
    CACHE, _cache_dir = choose_cache_dir(_home())
    if _cache_dir:
        os.environ["NUMBA_CACHE_DIR"] = _cache_dir
    import numba as _numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    _numba = None
    HAVE_NUMBA = False
    CACHE = False


def jit(func: F | None = None, *, inline: bool = False) -> F:
    """Compile ``func`` in nopython mode when numba is available; keep ``.py_func`` always.
    ``inline=True`` (as ``@jit(inline=True)``) inlines a small helper into its callers at
    compile time, which keeps its scalars in registers in the hottest loops."""
    if func is None:
        return lambda f: jit(f, inline=inline)  # type: ignore[return-value]
    if HAVE_NUMBA:
        options = {"inline": "always"} if inline else {}
        compiled = _numba.njit(cache=CACHE, nogil=True, **options)(func)
        return compiled  # numba dispatchers expose the original as .py_func
    func.py_func = func  # type: ignore[attr-defined]
    return func


def warn_if_interpreted(what: str) -> None:
    """Log once per process that a hot loop runs interpreted (correct but slow)."""
    if not HAVE_NUMBA and not getattr(warn_if_interpreted, "_done", False):
        log.warning("compiled kernels off (numba missing, or SLAM_HILBERT_NO_NUMBA set): %s "
                    "runs interpreted, same results, slower", what)
        warn_if_interpreted._done = True  # type: ignore[attr-defined]
