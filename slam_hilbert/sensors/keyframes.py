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
    """The returns of keyframes ``ids`` at map-frame ``poses`` (indexed by keyframe), ``(N, 2)``.

    One transform over all of them (each point by its keyframe's pose), not one call per
    keyframe."""
    ids = [i for i in ids if len(keyframes[i].points)]
    if not ids:
        return np.zeros((0, 2))
    counts = [len(keyframes[i].points) for i in ids]
    return transform_points(np.repeat(np.asarray(poses)[ids], counts, axis=0),
                            np.vstack([keyframes[i].points for i in ids]))
