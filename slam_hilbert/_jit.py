"""Optional compilation of hot loops with numba, with the interpreted function as fallback.

Every kernel in the package is written once, as plain Python over NumPy arrays. When numba
is installed (the ``fast`` extra) it is compiled; otherwise the same code runs interpreted,
so results are identical either way and only speed differs.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from typing import TypeVar

F = TypeVar("F", bound=Callable)

log = logging.getLogger(__name__)

try:  # pragma: no cover - depends on the environment
    if os.environ.get("SLAM_HILBERT_NO_NUMBA"):
        raise ImportError("disabled by SLAM_HILBERT_NO_NUMBA")
    import numba as _numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    _numba = None
    HAVE_NUMBA = False


def jit(func: F) -> F:
    """Compile ``func`` in nopython mode when numba is available; keep ``.py_func`` always."""
    if HAVE_NUMBA:
        compiled = _numba.njit(cache=True, nogil=True)(func)
        return compiled  # numba dispatchers expose the original as .py_func
    func.py_func = func  # type: ignore[attr-defined]
    return func


def warn_if_interpreted(what: str) -> None:
    """Log once per process that a hot loop runs interpreted (correct but slow)."""
    if not HAVE_NUMBA and not getattr(warn_if_interpreted, "_done", False):
        log.warning("numba not installed: %s runs interpreted (install the 'fast' extra)", what)
        warn_if_interpreted._done = True  # type: ignore[attr-defined]
