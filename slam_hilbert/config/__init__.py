"""Run configuration: ``RunConfig`` and its sections (``sections``), reading TOML
(``loading``), and the checks and TOML output of fields (``fields``)."""

from .fields import to_toml
from .loading import config_from_dict, load_config
from .sections import (
    AdaptationConfig,
    FeatureConfig,
    FrontendConfig,
    GraphConfig,
    InputConfig,
    KeyframeConfig,
    Lidar3DConfig,
    LocalizationConfig,
    LoopClosureConfig,
    MapConfig,
    OutputConfig,
    RunConfig,
    SamplesConfig,
)

__all__ = [
    "AdaptationConfig", "FeatureConfig", "FrontendConfig", "GraphConfig", "InputConfig",
    "KeyframeConfig", "Lidar3DConfig", "LocalizationConfig", "LoopClosureConfig",
    "MapConfig", "OutputConfig", "RunConfig", "SamplesConfig", "config_from_dict",
    "load_config", "to_toml",
]
