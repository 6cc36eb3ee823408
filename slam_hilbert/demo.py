"""The bundled demo log: a simulated office run shipped as package data."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from .errors import SlamHilbertError


def demo_log() -> Path:
    """Path of the demo MCAP log inside the installed package (works from a wheel or a
    source checkout alike)."""
    path = Path(str(resources.files("slam_hilbert") / "data" / "demo.mcap"))
    if not path.is_file():
        raise SlamHilbertError(f"demo log {path} is missing from the installation")
    return path
