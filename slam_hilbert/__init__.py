"""slam_hilbert: continuous occupancy maps (Hilbert maps) on a GTSAM pose graph."""

from .errors import (
    ConfigError,
    InputError,
    LogFormatError,
    NotFittedError,
    SlamHilbertError,
    TopicError,
)
from .features import FourierFeatures, NystroemFeatures, SparseFeatures
from .grid_map import OccupancyGrid
from .hilbert_map import HilbertMap, load_map
from .metrics import mean_nll, roc_auc
from .scan import LaserScan, SamplingConfig, sample_beams

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "FourierFeatures",
    "HilbertMap",
    "InputError",
    "LaserScan",
    "LogFormatError",
    "NotFittedError",
    "NystroemFeatures",
    "OccupancyGrid",
    "SamplingConfig",
    "SlamHilbertError",
    "SparseFeatures",
    "TopicError",
    "load_map",
    "mean_nll",
    "roc_auc",
    "sample_beams",
]
