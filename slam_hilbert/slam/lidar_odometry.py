"""3D front end: each cloud registered to the local voxel map, from a motion prior.

The prior is the odometry increment since the last cloud when the log has odometry,
else constant velocity. The correspondence threshold adapts to how wrong the prior has
been: three standard deviations of the corrections seen so far (each measured as the
displacement of a point at ``max_range``), within [voxel, ``max_threshold``], and
``initial_threshold`` until a few moves have been seen (KISS-ICP's rule, with a tighter
start: a wide first threshold on a map of one or two sweeps tilts the whole map by a few
tenths of a degree for good, measured on the simulated aisles). A registration
that fails (too few inliers, or a result off the prior by more than the threshold and
``MISS_SLACK`` allow) keeps the prior and is counted in ``failures``; one that holds
poorly even after a heading search (its share of points within a voxel of the map under
``DOUBT_BELOW`` of the usual) is kept but not merged, and counted in ``doubtful``. The
cloud is
merged into the map at 0.5 voxels and registered at 1.5 voxels (drawn from the first set:
kiss-icp's double down-sampling), both first-per-voxel (``prepare``).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from functools import partial

import numpy as np

from ..geometry.se3 import apply, invert, orthonormalised, rotation_log
from .icp3d import Registration, VoxelHashMap, first_per_voxel, register

MIN_MOTION = 0.1  # m: corrections of smaller moves say little about the prior's error
MIN_INLIERS = 0.3  # share of the cloud within the threshold for a registration to count
MISS_SLACK = 0.9  # m a fit may land from its prior beyond the threshold before it fails
MIN_CLOUD_POINTS = 50  # points in range below which a cloud is not registered at all
SEARCH_BELOW = 0.85  # share of the usual fit (the last clouds') under which the
# headings are searched
DOUBT_BELOW = 0.7  # share of the usual fit under which the best fit is doubted: the cloud
# is posed by it but not merged into the map, and counted (``doubtful``)
SEARCH_STEP = np.radians(5.0)  # rad between the headings tried
SEARCH_POINTS = 400  # cloud points that score a heading
SEARCH_REACH = 1.0  # m: a point within this of the map scores, and coarse ICP's threshold
SWITCH_TURN = np.radians(10.0)  # rad: odometry and constant velocity this far apart in
# heading (a jump) are both tried, as a translation beyond the threshold is


@dataclass
class FrontEndCloud:
    """A cloud as the front end uses it (base_link frame): the points within range, the
    first per 1.5 voxels (registered) and the first per 0.5 voxels (merged into the map;
    the registration's set is drawn from it, as kiss-icp's double down-sampling)."""

    points: np.ndarray
    source: np.ndarray
    insert: np.ndarray


@dataclass
class LidarOdometryConfig:
    """Front-end settings (metres, radians)."""

    voxel: float = 0.3
    max_range: float = 30.0
    min_range: float = 0.5
    max_per_voxel: int = 20
    initial_threshold: float = 0.5
    max_threshold: float = 2.0
    prior_rot_sigma: float = 0.3  # the odometry prior's hold (rad, m)
    prior_trans_sigma: float = 1.0
    cv_rot_sigma: float = 0.3  # the constant-velocity prior's (rad, m)
    cv_trans_sigma: float = 1.0
    point_weight: float = 0.0  # point-to-point terms where planes are few (``register``)


class LidarOdometry:
    """Poses of base_link in the front end's frame (the first cloud's), one per ``step``."""

    def __init__(self, cfg: LidarOdometryConfig | None = None) -> None:
        self.cfg = cfg or LidarOdometryConfig()
        c = self.cfg
        self.map = VoxelHashMap(c.voxel, c.max_per_voxel, c.max_range)
        self.poses: list[np.ndarray] = []
        self._odom_prev: np.ndarray | None = None
        self._corrections: list[float] = []
        self.last: Registration | None = None
        self.failures = 0  # registrations that kept the prior
        self.prior_switches = 0  # registrations that started from constant velocity
        self.empty_clouds = 0  # clouds with too few points in range to register
        self.searches = 0  # poor fits that searched the headings
        self.doubtful = 0  # clouds whose best fit held poorly: posed, not merged
        self.first_doubtful: int | None = None  # the first such cloud's number (from 0)
        self._fits: deque[float] = deque(maxlen=20)  # fit shares of the last good fits
        self.last_cloud = np.zeros((0, 3))  # the last cloud in base_link, range-filtered

    def threshold(self) -> float:
        """The correspondence distance for the next registration (m)."""
        if len(self._corrections) < 3:
            return self.cfg.initial_threshold
        sigma = float(np.sqrt(np.mean(np.square(self._corrections))))
        return float(np.clip(3.0 * sigma, self.cfg.voxel, self.cfg.max_threshold))

    def predict(self, odom: np.ndarray | None) -> np.ndarray:
        """The motion prior: the last pose moved by the odometry increment (or by the last
        increment again, without odometry)."""
        if not self.poses:  # the front end's frame is the first cloud's own: coordinates
            return np.eye(4)  # stay small even where the odometry's are UTM's
        last = self.poses[-1]
        if odom is not None and self._odom_prev is not None:
            return orthonormalised(last @ (invert(self._odom_prev) @ odom))
        return self._constant_velocity()

    def _constant_velocity(self) -> np.ndarray:
        last = self.poses[-1]
        if len(self.poses) >= 2:
            return orthonormalised(last @ (invert(self.poses[-2]) @ last))
        return last.copy()

    def _register(self, source: np.ndarray, guess: np.ndarray, threshold: float
                  ) -> tuple[Registration, np.ndarray]:
        """Registration from the motion prior; when odometry gives the prior and constant
        velocity disagrees with it by more than the threshold (wheels that slipped, a
        jump in the log), from both; when the fit holds poorly (its fit share under
        ``SEARCH_BELOW`` of the last clouds': a turn the prior did not foresee, frames
        far apart, no odometry), from the best headings of a coarse search too
        (``_heading_search``). The fit that holds best is kept (then the lower rms).
        Returns the registration and the prior it started from.

        The fit share is the share of the cloud's points within one voxel of the map, not
        the inlier share within the adaptive threshold: after a few sharp turns that
        threshold is at its widest (2 m), and a fit 30° off kept 96 % of its points
        within it in a real building, but only half within a voxel."""
        c = self.cfg
        sigma = (c.prior_rot_sigma, c.prior_trans_sigma)
        # constant velocity is a guess, not a measurement: held far more loosely
        loose = (c.cv_rot_sigma, c.cv_trans_sigma)
        icp = partial(register, source, self.map, point_weight=c.point_weight)
        best = icp(guess, threshold, sigma if self._odom_prev is not None else loose), guess
        if self._odom_prev is not None and len(self.poses) >= 2:
            cv = self._constant_velocity()
            apart = invert(guess) @ cv  # a jump in the odometry's place or its heading
            if (np.linalg.norm(apart[:3, 3]) > threshold
                    or np.linalg.norm(rotation_log(apart[:3, :3])) > SWITCH_TURN):
                other = icp(cv, threshold, loose), cv
                if _better(other[0], best[0], c.voxel):
                    self.prior_switches += 1
                    best = other
        if best[0].share_within(c.voxel) >= SEARCH_BELOW * self.usual_fit():
            return best
        self.searches += 1
        for start in self._heading_search(source, best[1], SEARCH_REACH):
            coarse = icp(start, max(threshold, SEARCH_REACH), (np.inf, np.inf))
            fine = icp(coarse.pose, threshold, (np.inf, np.inf))
            if _better(fine, best[0], c.voxel):
                best = fine, start
        return best

    def usual_fit(self) -> float:
        """The median fit share of the last registrations that held (0.9 before three;
        until then no fit is doubted: a map of one or two sweeps fits the next one
        poorly within a voxel, 60 % on a 16-beam lidar)."""
        return float(np.median(self._fits)) if len(self._fits) >= 3 else 0.9

    def _heading_search(self, source: np.ndarray, guess: np.ndarray, reach: float,
                        keep: int = 3) -> list[np.ndarray]:
        """The ``keep`` headings about base_link's vertical axis (every ``SEARCH_STEP``
        all round, the guess's place kept) under which most of a subsample of the cloud
        lies within ``reach`` of the map: starts for ICP when the prior turned wrong."""
        pts = source[:: max(1, len(source) // SEARCH_POINTS)]
        starts, scores = [], []
        for yaw in np.arange(SEARCH_STEP, 2 * np.pi - 1e-9, SEARCH_STEP):
            cz, sz = np.cos(yaw), np.sin(yaw)
            turn = np.eye(4)
            turn[:2, :2] = [[cz, -sz], [sz, cz]]
            T = guess @ turn
            d, _ = self.map.nearest(apply(T, pts), distance_upper_bound=reach)
            starts.append(T)
            scores.append(np.isfinite(d).mean())
        order = np.argsort(scores, kind="stable")[::-1][:keep]
        return [starts[i] for i in order]

    def prepare(self, points: np.ndarray, mount: np.ndarray) -> FrontEndCloud:
        """A cloud (``points`` in the sensor frame, ``mount`` = T_base_sensor) made ready
        for ``step``: in base_link, within range, down-sampled for registration and for
        the map. Reads only the settings, so a reader thread may prepare the next cloud
        while this one is registered."""
        c = self.cfg
        rng = np.sqrt(np.einsum("ij,ij->i", points, points))
        pts = apply(mount, points[(rng >= c.min_range) & (rng <= c.max_range)])
        insert = first_per_voxel(pts, 0.5 * c.voxel)
        return FrontEndCloud(pts, first_per_voxel(insert, 1.5 * c.voxel), insert)

    def step(self, points: np.ndarray, mount: np.ndarray, odom: np.ndarray | None = None,
             prepared: FrontEndCloud | None = None) -> np.ndarray:
        """Register one cloud (``points`` in the sensor frame, ``mount`` = T_base_sensor,
        ``odom`` = T_odom_base from the log, or None; ``prepared``: the same cloud through
        ``prepare``, when done already) and add it to the map; returns base_link's pose
        (4×4) in the front end's frame (the first cloud's base_link). A cloud with fewer
        than ``MIN_CLOUD_POINTS`` points in range keeps the prior and counts as a
        failure."""
        c = self.cfg
        cloud = prepared if prepared is not None else self.prepare(points, mount)
        pts = cloud.points
        self.last_cloud = pts
        guess = self.predict(odom)
        if len(pts) < MIN_CLOUD_POINTS:  # nothing to register (all out of range): the prior
            self.failures += 1
            self.empty_clouds += 1
            self.last = None
            self.poses.append(guess)
            self._odom_prev = odom
            return guess
        merge = True
        if len(self.map) == 0:
            pose = guess
            self.last = None
        else:
            threshold = self.threshold()
            self.last, guess = self._register(cloud.source, guess, threshold)
            fit = self.last.share_within(c.voxel)
            pose = self.last.pose
            miss = invert(guess) @ pose
            if (not np.isfinite(pose).all() or self.last.inliers < MIN_INLIERS
                    or np.linalg.norm(miss[:3, 3]) > threshold + MISS_SLACK):
                self.failures += 1
                pose = guess
            elif len(self._fits) >= 3 and fit < DOUBT_BELOW * self.usual_fit():
                self.doubtful += 1
                if self.first_doubtful is None:
                    self.first_doubtful = len(self.poses)
                merge = False
            else:
                self._fits.append(fit)
            step = invert(self.poses[-1]) @ pose
            if len(self.poses) >= 2 and (np.linalg.norm(step[:3, 3]) > MIN_MOTION
                                         or len(self._corrections) < 3):
                self._corrections.append(
                    float(np.linalg.norm(miss[:3, 3]) + c.max_range
                          * np.linalg.norm(rotation_log(miss[:3, :3]))))
        if merge:
            self.map.add(apply(pose, cloud.insert), pose[:3, 3])
        self.poses.append(pose)
        self._odom_prev = odom
        return pose


def _better(a: Registration, b: Registration, reach: float) -> bool:
    """Whether fit ``a`` holds better than ``b``: a higher share of its points within
    ``reach`` of the map, then a lower rms."""
    return (a.share_within(reach), -a.rms) > (b.share_within(reach), -b.rms)
