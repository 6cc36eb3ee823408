"""Keyframes: the scans the graph, the loop closer and the map keep, in the sensor frame."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from ..geometry.se2 import compose, transform_points
from .scan import BeamSamples, ScanRecord


@dataclass
class Keyframe:
    """A stored scan: sensor-frame data plus the odometry pose it was taken at, so it can
    be re-projected at any later pose estimate."""

    stamp: float
    odom_pose: np.ndarray
    mount: np.ndarray
    points: np.ndarray  # returns in the base_link frame (N, 2)
    samples: BeamSamples  # training samples in the laser frame
    record: ScanRecord

    def samples_in_map(self, pose: np.ndarray) -> np.ndarray:
        """The training sample points ``(N, 2)`` in the map frame with the base at
        ``pose`` (labels: ``samples.labels``)."""
        return transform_points(compose(pose, self.mount), self.samples.points)


def points_in_map(keyframes: list[Keyframe], ids: Iterable[int],
                  poses: np.ndarray) -> np.ndarray:
    """The returns of keyframes ``ids`` at map-frame ``poses`` (indexed by keyframe), ``(N, 2)``."""
    parts = [transform_points(poses[i], keyframes[i].points) for i in ids
             if len(keyframes[i].points)]
    return np.vstack(parts) if parts else np.zeros((0, 2))
