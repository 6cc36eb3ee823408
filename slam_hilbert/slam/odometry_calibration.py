"""Online odometry calibration: the wheel-scale factor and the heading drift per metre,
estimated from keyframe matches that constrain every direction, applied to the odometry
increments before they enter the graph.

Why: odometry errors are not only the zero-mean noise its covariance describes. A worn or
under-inflated wheel scales every distance (2–4 % is common), a misaligned axle turns the
heading a little per metre. Where scan matching fixes the pose (a furnished room) that is
harmless; where it cannot (a bare corridor fixes nothing along it, a hall sees nothing)
the biased odometry alone moves the estimate, metres over a long stretch, and a later
return falls outside any search window the covariance allows. The matches made before
such a stretch measure the bias; correcting with it keeps the blind stretch honest.

Each matched step (increments in the previous keyframe's frame, metres and radians) says

    m·ô − |o| = (scale − 1)·|o| + ε        θ_o − θ_m = heading·|o| + η

with m, o the matched and odometry translations, ô = o / |o|, θ the rotations, and ε, η
the noise of the
match and of the odometry together (their covariances, as the graph has them). The biases
are their weighted least-squares fits with a zero-mean Gaussian prior (``prior_scale_sigma``,
``prior_heading_sigma``), so that a few matches cannot swing them; turns on the spot carry
the odometry's rotational noise and hardly any distance, so they weigh little. (Fitting a
turn scale beside the drift was tried: on Intel it doubled the relations error.) Older
steps fade with the distance observed since (``memory_m``), not with time, so a long blind
stretch keeps the calibration it started with.
"""

from __future__ import annotations

import math

import numpy as np

MIN_STEP = 0.05  # m: shorter odometry steps say nothing of the scale
MAX_SCALE_ERROR = 0.25  # a step whose match says more than this scale error is an outlier
MAX_HEADING_ERROR = 0.05  # rad per step, likewise


class OdometryCalibration:
    """Wheel scale and heading drift per metre from matched keyframe steps."""

    def __init__(self, prior_scale_sigma: float = 0.05, prior_heading_sigma: float = 0.005,
                 memory_m: float = 200.0) -> None:
        self.memory_m = memory_m
        self._prior = (1.0 / prior_scale_sigma**2, 1.0 / prior_heading_sigma**2)
        self._scale_info = self._prior[0]  # Σ d²/σ² + prior
        self._scale_sum = 0.0  # Σ (m·ô − d)·d/σ²
        self._heading_info = self._prior[1]
        self._heading_sum = 0.0  # Σ (θ_o − θ_m)·d/σ²
        self.observations = 0

    @property
    def scale(self) -> float:
        """Factor the odometry's translations are multiplied by (1 = unbiased wheels)."""
        return 1.0 + self._scale_sum / self._scale_info

    @property
    def heading_per_m(self) -> float:
        """rad per metre the odometry's heading gains over the truth."""
        return self._heading_sum / self._heading_info

    def correct(self, d: np.ndarray) -> np.ndarray:
        """The odometry increment ``d`` (x, y, θ; previous pose's frame) with the
        estimated bias removed."""
        dist = math.hypot(d[0], d[1])
        s = self.scale
        return np.array([s * d[0], s * d[1], d[2] - self.heading_per_m * dist])

    def observe(self, d_odom: np.ndarray, d_match: np.ndarray, cov_odom: np.ndarray,
                cov_match: np.ndarray) -> bool:
        """Add one keyframe increment: the raw odometry ``d_odom`` and what a match that
        constrains every direction measured, ``d_match``, with their covariances (body
        frame, x y θ); False (ignored) for steps too short to say anything and for matches
        that disagree beyond any plausible bias."""
        dist = math.hypot(d_odom[0], d_odom[1])
        if dist < MIN_STEP or not np.all(np.isfinite(d_match)):
            return False
        u = np.asarray(d_odom[:2]) / dist
        along = float(d_match[0] * u[0] + d_match[1] * u[1])
        turn = math.remainder(float(d_odom[2] - d_match[2]), math.tau)
        if abs(along / dist - 1.0) > MAX_SCALE_ERROR or abs(turn) > MAX_HEADING_ERROR:
            return False
        cov = np.asarray(cov_odom) + np.asarray(cov_match)
        var_along = float(u @ cov[:2, :2] @ u)
        var_turn = float(cov[2, 2])
        if not (var_along > 0 and var_turn > 0):
            return False
        fade = math.exp(-dist / self.memory_m)
        ps, ph = self._prior
        self._scale_info = ps + (self._scale_info - ps) * fade + dist * dist / var_along
        self._scale_sum = self._scale_sum * fade + (along - dist) * dist / var_along
        self._heading_info = ph + (self._heading_info - ph) * fade + dist * dist / var_turn
        self._heading_sum = self._heading_sum * fade + turn * dist / var_turn
        self.observations += 1
        return True
