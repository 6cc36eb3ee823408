"""Laser scans and the training samples drawn from them (paper, section 2).

Each return is an occupied sample at the beam end; free samples are drawn at uniformly
random positions along the beam, about ``free_per_metre`` per metre, never closer than
``hit_margin`` to the return. Beams without a return (NaN, inf, outside
[range_min, range_max]) are free-space evidence up to ``no_return_length`` only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError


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
        cos, sin = _beam_directions(self.angle_min, self.angle_increment, len(self.ranges))
        out = np.empty((len(r), 2))
        out[:, 0] = r * cos[m]
        out[:, 1] = r * sin[m]
        return out


_DIRECTIONS: dict[tuple[float, float, int], tuple[np.ndarray, np.ndarray]] = {}


def _beam_directions(angle_min: float, angle_increment: float, n: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of a scan's beam angles, kept per beam layout (a log has one or a few:
    every scan would otherwise take 2n transcendentals)."""
    key = (angle_min, angle_increment, n)
    found = _DIRECTIONS.get(key)
    if found is None:
        if len(_DIRECTIONS) >= 64:  # layouts that change every scan: keep the cache small
            _DIRECTIONS.clear()
        a = angle_min + angle_increment * np.arange(n)
        found = _DIRECTIONS[key] = (np.cos(a), np.sin(a))
    return found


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


class BeamSamples:
    """Labelled samples of one scan, kept in the laser frame so they can be re-projected.

    ``range`` and ``bearing`` give each sample's position along its beam (polar, laser
    frame); ``points`` is the same in Cartesian laser coordinates ``(N, 2)``; ``labels``
    are 1 (the return) or 0 (free). A keyframe keeps its samples for the whole log, so
    they are stored compactly (13 bytes a sample: float64 range, int32 beam, a bool): the
    bearings of a scan's samples are its beams' angles (``from_beams``), recomputed
    exactly when asked for. Arbitrary polar samples keep their bearings.
    """

    __slots__ = ("_angles", "_bearing", "_hit", "beam", "range")

    def __init__(self, range: np.ndarray, bearing: np.ndarray, labels: np.ndarray,
                 beam: np.ndarray) -> None:
        self.range = np.asarray(range, dtype=np.float64)
        self.beam = np.asarray(beam, dtype=np.int32)
        self._hit = _binary(labels)
        self._bearing: np.ndarray | None = np.asarray(bearing, dtype=np.float64)
        self._angles: tuple[float, float] = (0.0, 0.0)

    @property
    def nbytes(self) -> int:
        """Bytes the samples hold (their bearings too, when they keep their own)."""
        own = self._bearing.nbytes if self._bearing is not None else 0
        return self.range.nbytes + self.beam.nbytes + self._hit.nbytes + own

    @classmethod
    def from_beams(cls, range: np.ndarray, beam: np.ndarray, hit: np.ndarray,
                   angle_min: float, angle_increment: float) -> BeamSamples:
        """Samples on the beams of one scan: beam ``i`` points at
        ``angle_min + i * angle_increment``."""
        out = cls.__new__(cls)
        out.range = np.asarray(range, dtype=np.float64)
        out.beam = np.asarray(beam, dtype=np.int32)
        out._hit = np.asarray(hit, dtype=bool)
        out._bearing = None
        out._angles = (float(angle_min), float(angle_increment))
        return out

    @property
    def bearing(self) -> np.ndarray:
        if self._bearing is not None:
            return self._bearing
        angle_min, increment = self._angles
        return angle_min + increment * self.beam.astype(np.int64)

    @property
    def labels(self) -> np.ndarray:
        return self._hit.astype(np.float64)

    @property
    def points(self) -> np.ndarray:
        b = self.bearing
        return np.column_stack([self.range * np.cos(b), self.range * np.sin(b)])

    def __len__(self) -> int:
        return len(self._hit)

    def select(self, mask: np.ndarray) -> BeamSamples:
        out = BeamSamples.from_beams(self.range[mask], self.beam[mask], self._hit[mask],
                                     *self._angles)
        if self._bearing is not None:
            out._bearing = self._bearing[mask]
        return out


def _binary(labels: np.ndarray) -> np.ndarray:
    """Labels 0 / 1 as booleans (anything else is refused: it would be lost)."""
    y = np.asarray(labels)
    if not np.all((y == 0) | (y == 1)):
        raise InputError("sample labels must be 0 (free) or 1 (occupied)")
    return y == 1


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
    hit_all = np.concatenate([np.ones(len(hits), bool), np.zeros(len(beam_free), bool)])
    return BeamSamples.from_beams(rng_all, idx[beam_all], hit_all, scan.angle_min,
                                  scan.angle_increment)
