"""A previous run a replay starts from (``replay --prior``): its keyframes, optimised
graph and scan track, as ``pipeline.prior`` reads them from its run folder."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from ..sensors.scan import ScanRecord


@dataclass
class PriorSession:
    """The prior's keyframe scans (sensor frame) with their optimised map-frame poses
    ``(K, 3)``, the graph's factors, every scan's place on the keyframes (stamp,
    keyframe, increment) and the logs it was made of (``parts``)."""

    records: list[ScanRecord]
    poses: np.ndarray
    factors: gtsam.NonlinearFactorGraph
    track_stamps: np.ndarray
    track_keyframes: np.ndarray
    track_deltas: np.ndarray
    parts: list[dict[str, Any]] = field(default_factory=list)

    @property
    def size(self) -> int:
        return len(self.records)
