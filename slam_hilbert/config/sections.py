"""Run configuration: one dataclass per component, defaults that work, overridable from TOML.

Every value is checked for type, range and allowed choices when a file is read (and again
when a run starts, for configurations built in Python), so a bad value fails before the
first scan with one line naming the section, the key, the value and what is allowed.
Every run writes the configuration it used (``config.toml``); it reads back unchanged.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from ..errors import ConfigError
from .fields import (
    at_least,
    between,
    feature_kind,
    floors,
    non_negative,
    odom_offset,
    one_of,
    positive,
    ratio,
    setting,
    validate_fields,
)

ROBUST_KERNELS = ("cauchy", "huber")


@dataclass
class InputConfig:
    """Reading the log and conditioning its odometry."""

    scan_topic: str | None = None
    odom_topic: str | None = None
    reorder_window: int = setting(256, between(1, 100_000),
                                  "scans held to restore stamp order (3D clouds: at most "
                                  "64 MB of them)")
    max_odom_gap: float = setting(5.0, positive, "s: scans inside a longer odometry gap skipped")
    odom_time_offset: float | str = setting("auto", odom_offset, "s added to scan stamps, or auto")
    odom_repair_reversing: bool = setting(True, doc="re-sign forward steps with negative speed")
    max_odom_speed: float = setting(10.0, positive, "m/s: faster odometry steps are bridged")
    max_odom_turn_rate: float = setting(10.0, positive, "rad/s: ... and so are faster turns")
    max_range: float = setting(100.0, between(0.1, 1000.0),
                          "m: farther returns are no-returns; for clouds (which carry no "
                          "range limit) set the scanner's saturation range here")
    min_range: float = setting(0.05, between(0.0, 100.0),
                          "m: cloud points closer than this are dropped (the robot's own "
                          "body, drivers' (0, 0, 0)); scans use their range_min")
    max_beams: int = setting(20000, between(1, 1_000_000), "scans with more beams are skipped")
    max_points: int = setting(2_000_000, between(1, 20_000_000),
                         "clouds with more points are skipped")
    start: float = setting(0.0, between(0.0, 1e9), "s after the first scan where the replay "
                                                    "begins (replay --start)")
    duration: float | None = setting(None, between(1e-3, 1e9),
                                     "s of scans replayed from start (replay --duration)")
    max_scans: int | None = setting(None, between(1, 1_000_000_000),
                                    "scans replayed at most (replay --max-scans)")


@dataclass
class FeatureConfig:
    """Feature map of the Hilbert map (kind: sparse | fourier | nystroem | nystroem_tiled)."""

    kind: str = setting("sparse", feature_kind)
    radius: float = setting(0.5, between(0.02, 5.0, "finer kernels than 2 cm need more data than "
                                     "a lidar gives; wider ones blur walls away"),
                       "sparse: support radius (m)")
    spacing_ratio: float = setting(0.5, between(0.1, 2.0, "the kernels must overlap"),
                              "sparse: lattice spacing / radius")
    n_components: int | None = setting(None, between(1, 100_000, "dense features: memory grows "
                                                 "with the square (Nyström) or per sample"),
                                  "fourier (10000) / nystroem (1000)")
    gamma: float | None = setting(None, between(1e-3, 1e4, "kernel length scales of 1 cm to 30 m"),
                             "fourier (4) / nystroem (2) / nystroem_tiled (25): exp(-γ|x-x'|²)")
    tile: int = setting(4, between(1, 12, "a tile's kernel matrix has tile^(2·dim) entries"),
                   "nystroem_tiled: centres per tile and axis")
    whitening: str = setting("symmetric", one_of("symmetric", "eigen"),
                        "nystroem_tiled: K^-1/2 per tile (factorises, faster) or the "
                        "eigenbasis D^-1/2 V^T of earlier maps")


@dataclass
class MapConfig:
    """The SGD estimator (``HilbertMap``'s parameters)."""

    alpha: float | None = setting(None, between(1e-9, 1.0, "stronger regularisation leaves no "
                                            "weight"),
                             "elastic-net strength (1e-3 sparse, 1e-4 dense)")
    l1_ratio: float = setting(0.15, ratio)
    schedule: str = setting("auto", one_of("auto", "local", "global"))
    average: bool = True
    average_start: float = setting(0.0, non_negative)
    fit_intercept: bool = False
    t0: float | None = setting(None, positive, "learning-rate offset; unset = calibrated")
    calibration_samples: int = setting(2000, between(1, 1_000_000))
    query_batch: int = setting(65536, between(1, 4_194_304), "query points per feature batch")
    seed: int = setting(0, non_negative, "seeds the map, the features and the sampling")
    background: bool = setting(True, doc="train on a second thread while SLAM runs (same map)")


@dataclass
class SamplesConfig:
    """Training samples drawn from each keyframe's beams (metres)."""

    free_per_metre: float = setting(1.0, between(0.0, 20.0, "samples every 5 cm at the most"))
    hit_margin: float = setting(0.1, between(0.0, 10.0))
    no_return_length: float = setting(2.0, between(0.0, 1000.0))
    voxel: float = setting(0.0, between(0.0, 100.0),
                      "m: 3D clouds keep one return per voxel (0 = all)")
    cloud_budget: int = setting(50_000, at_least(1000),
                                "training samples one 3D cloud may give: more, and its "
                                "returns are thinned at random to fit")


@dataclass
class AdaptationConfig:
    """Loop-closure adaptation (re-presenting moved keyframes) and the final map."""

    mode: str = setting("passes", one_of("passes", "none"))
    passes: int = setting(1, at_least(1))
    distribution: bool | str = setting(
        "auto", lambda v: None if isinstance(v, bool) or v == "auto"
        else 'must be true, false or "auto"',
        "Gaussian inputs from the pose marginals; auto = where the features have a closed "
        "form (Fourier, Nyström, tiled Nyström), points for sparse features")
    min_shift: float = setting(0.05, non_negative, "m (or rad): keyframes that moved less stay")
    rewarm_clock: float = setting(20.0, non_negative, "touched weights restart their clock here")
    rewarm_scale: float = setting(0.0, non_negative,
                             "m: with > 0, a keyframe that moved by s restarts its weights' "
                             "clock at rewarm_clock x (1 + (rewarm_scale / s)^2), so small "
                             "corrections keep what was learnt; 0 = rewarm_clock for all")
    max_sigma: float = setting(0.3, positive, "m: wider Gaussian inputs are presented as points")
    budget: float = setting(1.0, non_negative,
                       "a pass re-presents at most this many times the samples mapped since "
                       "the last one (most-moved keyframes first); 0 = no limit")
    range_sigma: float = setting(0.01, non_negative, "m: sensor range noise")
    final_map: str = setting("rebuild", one_of("rebuild", "online"))


@dataclass
class KeyframeConfig:
    """When a scan becomes a keyframe (whichever comes first)."""

    distance: float = setting(0.5, positive, "m travelled")
    rotation: float = setting(0.35, positive, "rad turned")
    interval: float = setting(10.0, positive, "s elapsed")


@dataclass
class FrontendConfig:
    """Scan matching of keyframes and tracked scans against the local map; odometry noise."""

    local_window: int = setting(20, at_least(1), "keyframes in the local map")
    icp_max_distance: float = setting(0.5, positive)
    search_xy: float = setting(0.2, non_negative, "m: correlative search before ICP (0 = off)")
    search_theta: float = setting(0.3, non_negative, "rad")
    search_turn_share: float = setting(0.0, between(0.0, 2.0),
                                  "the rotational search also covers this share of the "
                                  "odometry's turn since the keyframe (slipping spins)")
    track_scans: bool = setting(True, doc="match scans between keyframes too")
    background: bool = setting(True, doc="match tracked scans on a second thread (same result)")
    good_fit_inliers: float = setting(0.85, ratio, "ICP fits below this get the search")
    good_fit_rms: float = setting(0.03, positive, "m: ... or above this")
    match_min_inliers: float = setting(0.5, ratio, "a converged match on more of the scan is used")
    odom_trans_noise: float = setting(0.1, non_negative, "sigma per metre travelled")
    odom_rot_noise: float = setting(0.1, non_negative, "sigma per radian turned")
    odom_min_sigma_xy: float = setting(0.02, positive)
    odom_min_sigma_theta: float = setting(0.01, positive)
    odometry_factor_with_match: bool = setting(True, doc="keep the odometry factor beside a match")
    information_radius: float = setting(0.25, between(0.0, 2.0),
                                   "m: a keyframe match's information from normals fitted "
                                   "over this span (0: its k-nearest normals, whose noise "
                                   "gives bare corridors a length they do not measure)")
    odometry_calibration: bool = setting(True, doc="estimate the wheel scale and heading drift "
                                              "from matches that constrain every direction "
                                              "and remove them from the odometry")
    calibration_scale_sigma: float = setting(0.05, between(1e-4, 1.0),
                                        "prior sigma of the wheel-scale error (fraction)")
    calibration_heading_sigma: float = setting(0.005, between(1e-5, 0.1),
                                          "rad per m: prior sigma of the heading drift")
    calibration_memory_m: float = setting(200.0, between(1.0, 1e6),
                                     "m of matched travel over which old evidence fades")
    calibration_reissue: float = setting(0.002, between(0.0, 1.0),
                                    "re-issue the odometry factors since the last loop "
                                    "closure once the wheel scale (or the heading drift "
                                    "per 10 m) has moved this much since they were issued "
                                    "(0: never)")


@dataclass
class LoopClosureConfig:
    """Loop-closure candidates, verification and consistency (metres, radians)."""

    enabled: bool = True
    min_separation: int = setting(30, at_least(1), "keyframes between a closure's ends")
    radius: float = setting(3.0, positive, "m: scans this close can overlap")
    gate_sigmas: float = setting(3.0, non_negative)
    min_score: float = setting(0.55, ratio)
    max_rms: float = setting(0.06, positive)
    min_inliers: float = setting(0.6, ratio)
    submap_half: int = setting(5, non_negative)
    consistency_chi2: float = setting(14.2, positive, "3-dof chi-square, 99.7 %")
    prior_floor: tuple[float, float, float] = setting((0.2, 0.2, 0.05), floors)
    max_candidates: int = setting(2, at_least(1), "keyframes (or submaps) verified per search")
    group_candidates: bool = setting(False, doc="verify one keyframe per distinct submap inside "
                                           "the gate instead of the nearest keyframes")
    hold_margin: float = setting(0.0, between(0.0, 0.5),
                            "a closure this close to min_score / min_inliers waits for "
                            "agreement_size that agree (0: never)")
    information_radius: float = setting(0.25, between(0.0, 2.0),
                                   "m: as [frontend] information_radius, for verification "
                                   "(a corridor closure then is degenerate: refused)")
    search_max_xy: float = setting(2.5, positive, "m: cap of the verification half-width")
    search_max_theta: float = setting(0.6, positive, "rad")
    cooldown: int = setting(3, non_negative, "keyframes after a closure before searching again")
    settled_closures: int = setting(8, at_least(1),
                               "a place closed this often before (closures within radius) "
                               "...")
    settled_correction: float = setting(0.01, non_negative,
                                   "m: ... by one more that moves its keyframe less ...")
    settled_spacing: float = setting(0.0, non_negative,
                                "m: ... is closed: the next search waits until the robot has "
                                "travelled this far (closures grow with the area revisited, "
                                "not with the time spent there; 0: off — see experiments/README)")
    wide_search: bool = setting(True, doc="search wide once unmodelled drift may exceed the "
                                     "gated window; such closures need agreement_size "
                                     "that agree")
    drift_per_metre: float = setting(0.02, between(0.0, 0.5),
                                "m of unmodelled drift per m travelled since the last closure")
    drift_theta_per_metre: float = setting(0.002, between(0.0, 0.1), "rad per m, likewise")
    wide_max_xy: float = setting(8.0, between(0.5, 50.0), "m: cap of the wide search's window")
    max_groups: int = setting(3, between(1, 50), "distinct submaps the wide search tries")
    agreement_window: int = setting(15, between(1, 1000),
                               "keyframes a held or wide closure waits for others that "
                               "agree")
    agreement_size: int = setting(3, between(2, 10), "closures that must agree pairwise before a "
                                                  "held or wide one is accepted")
    agreement_xy: float = setting(0.3, positive, "m: two agreeing loops differ by at most this")
    agreement_theta: float = setting(0.05, positive, "rad: ... and this")
    agreement_min_stretch: float = setting(2.0, non_negative,
                                      "m between the keyframes of two agreeing closures")


@dataclass
class Lidar3DConfig:
    """3D SLAM: the lidar front end, keyframes and loop closure (metres, radians)."""

    voxel: float = setting(0.3, positive, "m: local map voxel; clouds registered at 1.5×, "
                           "merged at 0.5× it")
    max_per_voxel: int = setting(20, at_least(1), "points a local map voxel keeps")
    map_radius: float = setting(40.0, positive, "m: local map kept around the sensor")
    min_range: float = setting(0.5, non_negative, "m: closer returns (the robot) not matched")
    initial_threshold: float = setting(0.5, positive, "m: correspondence distance before the "
                                       "adaptive one has data")
    max_threshold: float = setting(2.0, positive, "m: the adaptive distance's upper bound")
    odom_prior_rot: float = setting(0.3, positive, "rad: how firmly a registration is held "
                                    "to the odometry's turn where the geometry says little")
    odom_prior_trans: float = setting(1.0, positive, "m: ... and to its translation")
    point_to_point: float = setting(0.0, non_negative, "weight of point-to-point terms for "
                                    "correspondences on non-planar neighbourhoods, against "
                                    "the planar ones (GenZ-ICP's mix; 0: planes only)")
    keyframe_distance: float = setting(1.0, positive, "m travelled between keyframes")
    odometry_factors: bool = setting(False, None, "the log's odometry as graph factors on "
                                     "the axes where it beats the front end")
    keyframe_rotation: float = setting(0.35, positive, "rad turned between keyframes")
    loop_min_travel: float = setting(15.0, positive, "m of path before a place can close")
    loop_radius: float = setting(2.0, positive, "m: gate radius beyond 3 sigma")
    loop_min_inliers: float = setting(0.7, ratio, "share of a cloud on the submap to close")
    loop_max_rms: float = setting(0.06, positive, "m: fit a closure must reach")
    deskew: bool = setting(True, None, "undo the motion during a sweep of clouds whose "
                           "points carry a time (t, time, timestamp, offset_time)")


@dataclass
class GraphConfig:
    """The iSAM2 pose graph."""

    robust: str = setting("cauchy", one_of(*ROBUST_KERNELS), "robust kernel of loop factors")
    match_cov_scale: float = setting(4.0, positive, "inflation of ICP covariances (optimistic)")
    extra_iterations: int = setting(3, non_negative, "relinearisations after a closure")
    relinearize_skip: int = setting(1, between(1, 100),
                               "iSAM2 updates between relinearisations (updates that close "
                               "a loop or re-issue factors always relinearise)")


@dataclass
class OutputConfig:
    """What a run writes besides the map itself."""

    render_resolution: float = setting(0.05, positive, "m per pixel of map.png / Foxglove grid")
    voxel_resolution: float = setting(0.1, positive, "m: cells of a 3D map's Foxglove cloud")


@dataclass
class LocalizationConfig:
    """Runs against a prior map (``replay --prior``): placing the log in it."""

    place_min_score: float = setting(0.55, ratio, "likelihood score a scan needs to be "
                                     "placed in the prior map by the global search")
    place_scans: int = setting(300, at_least(1), "scans tried for a place in the prior "
                               "map before the run is refused")
    place_min_inliers: float = setting(0.9, ratio, "share of a placed scan's returns ICP "
                                       "must match (a corridor of another building fits "
                                       "at 0.8–0.87)")
    place_resolution: float = setting(0.1, positive, "m: cell of the global search")


@dataclass
class RunConfig:
    poses: str = setting("slam", one_of("slam", "given"))
    input: InputConfig = field(default_factory=InputConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)
    map: MapConfig = field(default_factory=MapConfig)
    sampling: SamplesConfig = field(default_factory=SamplesConfig)
    adaptation: AdaptationConfig = field(default_factory=AdaptationConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    loop_closure: LoopClosureConfig = field(default_factory=LoopClosureConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    lidar: Lidar3DConfig = field(default_factory=Lidar3DConfig)
    localization: LocalizationConfig = field(default_factory=LocalizationConfig)
    output: OutputConfig = field(default_factory=OutputConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def validate(self) -> RunConfig:
        """Check every value (type, range, choice) and what settings ask of memory together;
        raises ``ConfigError`` naming the first bad one. Returns ``self``."""
        validate_fields(self)
        f = self.features
        limit = DENSE_COMPONENT_LIMITS.get(f.kind)
        if limit is not None and f.n_components is not None and f.n_components > limit:
            raise ConfigError(f"config [features] n_components = {f.n_components}: at most "
                              f"{limit:,} for kind {f.kind} (memory)")
        return self


# dense kinds: Nyström holds an m × m kernel matrix, Fourier a row of m per sample
DENSE_COMPONENT_LIMITS = {"nystroem": 20_000, "fourier": 100_000}
