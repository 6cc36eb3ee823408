"""slam_hilbert: continuous occupancy maps (Hilbert maps) on a GTSAM pose graph.

The public names below are loaded on first use, so ``slam-hilbert --help`` and the light
modules (errors, config) do not pay for numba, scipy or GTSAM.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "ConfigError": "errors", "InputError": "errors", "LogFormatError": "errors",
    "NotFittedError": "errors", "SlamHilbertError": "errors", "TopicError": "errors",
    "RunConfig": "config", "load_config": "config",
    "FourierFeatures": "features", "NystroemFeatures": "features",
    "SparseCentresFeatures": "features", "SparseFeatures": "features",
    "TiledNystroemFeatures": "features",
    "OccupancyGrid": "maps.grid_map",
    "HilbertMap": "maps.hilbert_map", "load_map": "maps.hilbert_map",
    "mean_nll": "evaluation.metrics", "roc_auc": "evaluation.metrics",
    "LaserScan": "sensors.scan", "SamplingConfig": "sensors.scan", "sample_beams": "sensors.scan",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value  # later lookups skip this function
        return value
    try:  # submodules, e.g. ``slam_hilbert.features`` after ``import slam_hilbert``
        return importlib.import_module(f".{name}", __name__)
    except ModuleNotFoundError:
        raise AttributeError(f"module 'slam_hilbert' has no attribute {name!r}") from None


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
