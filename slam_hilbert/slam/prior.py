"""A previous run a replay starts from (``replay --prior``): its saved session with the
optimised graph, as ``pipeline.prior`` reads them from its run folder."""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from ..io.session_file import Session


@dataclass
class PriorSession:
    """The prior's ``saved`` session (keyframe scans, scan track, logs) with its
    keyframes' optimised map-frame poses ``(K, 3)`` and the graph's factors."""

    saved: Session
    poses: np.ndarray
    factors: gtsam.NonlinearFactorGraph

    @property
    def size(self) -> int:
        return len(self.saved.records)
