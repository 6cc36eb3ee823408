"""Laser scans and the training samples drawn from them (paper, section 2).

Each return is an occupied sample at the beam end; free samples are drawn at uniformly
random positions along the beam, about ``free_per_metre`` per metre, never closer than
``hit_margin`` to the return. Beams without a return (NaN, inf, outside
[range_min, range_max]) are free-space evidence up to ``no_return_length`` only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError


@dataclass
class LaserScan:
    """One planar scan; beam i points at ``angle_min + i * angle_increment`` (laser frame)."""

    stamp: float
    ranges: np.ndarray
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    frame_id: str = "laser"

    @property
    def angles(self) -> np.ndarray:
        return self.angle_min + self.angle_increment * np.arange(len(self.ranges))

    def valid(self) -> np.ndarray:
        """Mask of beams with a usable return."""
        r = np.asarray(self.ranges, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            return np.isfinite(r) & (r >= self.range_min) & (r <= self.range_max)

    def endpoints(self) -> np.ndarray:
        """Returns as points ``(K, 2)`` in the laser frame (valid beams only)."""
        m = self.valid()
        r = np.asarray(self.ranges, dtype=np.float64)[m]
        a = self.angles[m]
        return np.column_stack([r * np.cos(a), r * np.sin(a)])


@dataclass
class ScanRecord:
    """One scan with the odometry pose of base_link at its stamp (odometry frame) and the
    laser's mounting on base_link, both ``(x, y, θ)``: what a reader hands the SLAM side."""

    scan: LaserScan
    odom_pose: np.ndarray
    mount: np.ndarray


@dataclass(frozen=True)
class SamplingConfig:
    """How training samples are drawn from a beam (lengths in metres)."""

    free_per_metre: float = 1.0
    hit_margin: float = 0.1
    no_return_length: float = 2.0

    def __post_init__(self) -> None:
        if self.free_per_metre < 0 or self.hit_margin < 0 or self.no_return_length < 0:
            raise InputError("sampling lengths and densities must be non-negative")


@dataclass
class BeamSamples:
    """Labelled samples of one scan, kept in the laser frame so they can be re-projected.

    ``range`` and ``bearing`` give each sample's position along its beam (polar, laser
    frame); ``points`` is the same in Cartesian laser coordinates ``(N, 2)``.
    """

    range: np.ndarray
    bearing: np.ndarray
    labels: np.ndarray
    beam: np.ndarray

    @property
    def points(self) -> np.ndarray:
        return np.column_stack(
            [self.range * np.cos(self.bearing), self.range * np.sin(self.bearing)]
        )

    def __len__(self) -> int:
        return len(self.labels)

    def select(self, mask: np.ndarray) -> BeamSamples:
        return BeamSamples(self.range[mask], self.bearing[mask], self.labels[mask], self.beam[mask])


def free_along_rays(lengths: np.ndarray, per_metre: float, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Free samples on rays of free ``lengths`` (m): about ``per_metre`` per metre each
    (the count rounded at random, so the mean is exact), uniform along the ray. Returns
    (ray index, distance from the ray origin) per sample. 2D beams and 3D rays share it."""
    n_free = np.floor(lengths * per_metre + rng.random(len(lengths))).astype(np.int64)
    ray = np.repeat(np.arange(len(lengths)), n_free)
    return ray, rng.random(len(ray)) * lengths[ray]


def sample_beams(
    scan: LaserScan,
    config: SamplingConfig | None = None,
    rng: np.random.Generator | None = None,
    beams: np.ndarray | None = None,
) -> BeamSamples:
    """Occupied and free samples of ``scan`` (optionally of a subset of beam indices)."""
    cfg = config or SamplingConfig()
    rng = rng if rng is not None else np.random.default_rng(0)
    r_all = np.asarray(scan.ranges, dtype=np.float64)
    idx = np.arange(len(r_all)) if beams is None else np.asarray(beams, dtype=np.int64)
    r = r_all[idx]
    ang = scan.angle_min + scan.angle_increment * idx
    with np.errstate(invalid="ignore"):
        hit = np.isfinite(r) & (r >= scan.range_min) & (r <= scan.range_max)
    free_len = np.where(
        hit,
        np.maximum(np.where(hit, r, 0.0) - cfg.hit_margin, 0.0),
        min(cfg.no_return_length, scan.range_max),
    )
    beam_free, dist_free = free_along_rays(free_len, cfg.free_per_metre, rng)
    hits = np.flatnonzero(hit)
    rng_all = np.concatenate([r[hits], dist_free])
    beam_all = np.concatenate([hits, beam_free])
    labels = np.concatenate([np.ones(len(hits)), np.zeros(len(beam_free))])
    return BeamSamples(rng_all, ang[beam_all], labels, idx[beam_all])
