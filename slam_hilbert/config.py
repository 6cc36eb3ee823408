"""Run configuration: one dataclass per component, defaults that work, overridable from TOML.

Every value is checked for type, range and allowed choices when a file is read (and again
when a run starts, for configurations built in Python), so a bad value fails before the
first scan with one line naming the section, the key, the value and what is allowed.
Every run writes the configuration it used (``config.toml``); it reads back unchanged.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError

log = logging.getLogger(__name__)

ROBUST_KERNELS = ("cauchy", "huber")


# ---- value checks: each returns what is allowed when the value is not ------------------
def _positive(v: Any) -> str | None:
    return None if v > 0 else "must be > 0"


def _non_negative(v: Any) -> str | None:
    return None if v >= 0 else "must be >= 0"


def _ratio(v: Any) -> str | None:
    return None if 0.0 <= v <= 1.0 else "must be in [0, 1]"


def _at_least(n: int) -> Callable[[Any], str | None]:
    return lambda v: None if v >= n else f"must be >= {n}"


def _between(lo: float, hi: float, why: str = "") -> Callable[[Any], str | None]:
    """Within [lo, hi]: the range where the setting gives a map at all and a bounded
    memory; ``why`` says what lies outside."""
    note = f" ({why})" if why else ""
    return lambda v: None if lo <= v <= hi else f"must be in [{lo:g}, {hi:g}]{note}"


def _one_of(*choices: str) -> Callable[[Any], str | None]:
    return lambda v: None if v in choices else "must be one of " + ", ".join(choices)


def _floors(v: Any) -> str | None:
    return None if all(x >= 0 for x in v) else "must be three numbers >= 0"


def _offset(v: Any) -> str | None:
    return None if not isinstance(v, str) or v == "auto" else 'must be seconds or "auto"'


def _kind(v: Any) -> str | None:
    from .features import CONFIGURABLE_KINDS

    return _one_of(*CONFIGURABLE_KINDS)(v)


def _f(default: Any, check: Callable[[Any], str | None] | None = None, doc: str = "") -> Any:
    """A config field with its value check and a short note (units, meaning); ``None``
    values are not range-checked (they select the class default)."""
    return field(default=default, metadata={"check": check, "doc": doc})


@dataclass
class InputConfig:
    """Reading the log and conditioning its odometry."""

    scan_topic: str | None = None
    odom_topic: str | None = None
    reorder_window: int = _f(256, _between(1, 100_000), "scans held to restore stamp order")
    max_odom_gap: float = _f(5.0, _positive, "s: scans inside a longer odometry gap skipped")
    odom_time_offset: float | str = _f("auto", _offset, "s added to scan stamps, or auto")
    odom_repair_reversing: bool = _f(True, doc="re-sign forward steps with negative speed")
    max_odom_speed: float = _f(10.0, _positive, "m/s: faster odometry steps are bridged")
    max_odom_turn_rate: float = _f(10.0, _positive, "rad/s: ... and so are faster turns")
    max_range: float = _f(100.0, _between(0.1, 1000.0),
                          "m: farther returns are no-returns; for clouds (which carry no "
                          "range limit) set the scanner's saturation range here")
    min_range: float = _f(0.05, _between(0.0, 100.0),
                          "m: cloud points closer than this are dropped (the robot's own "
                          "body, drivers' (0, 0, 0)); scans use their range_min")
    max_beams: int = _f(20000, _between(1, 1_000_000), "scans with more beams are skipped")
    max_points: int = _f(2_000_000, _between(1, 20_000_000),
                         "clouds with more points are skipped")


@dataclass
class FeatureConfig:
    """Feature map of the Hilbert map (kind: sparse | fourier | nystroem | nystroem_tiled)."""

    kind: str = _f("sparse", _kind)
    radius: float = _f(0.5, _between(0.02, 5.0, "finer kernels than 2 cm need more data than "
                                     "a lidar gives; wider ones blur walls away"),
                       "sparse: support radius (m)")
    spacing_ratio: float = _f(0.5, _between(0.1, 2.0, "the kernels must overlap"),
                              "sparse: lattice spacing / radius")
    n_components: int | None = _f(None, _between(1, 100_000, "dense features: memory grows "
                                                 "with the square (Nyström) or per sample"),
                                  "fourier (10000) / nystroem (1000)")
    gamma: float | None = _f(None, _between(1e-3, 1e4, "kernel length scales of 1 cm to 30 m"),
                             "fourier (4) / nystroem (2) / nystroem_tiled (25): exp(-γ|x-x'|²)")
    tile: int = _f(4, _between(1, 12, "a tile's kernel matrix has tile^(2·dim) entries"),
                   "nystroem_tiled: centres per tile and axis")
    whitening: str = _f("symmetric", _one_of("symmetric", "eigen"),
                        "nystroem_tiled: K^-1/2 per tile (factorises, faster) or the "
                        "eigenbasis D^-1/2 V^T of earlier maps")


@dataclass
class MapConfig:
    """The SGD estimator (``HilbertMap``'s parameters)."""

    alpha: float | None = _f(None, _between(1e-9, 1.0, "stronger regularisation leaves no "
                                            "weight"),
                             "elastic-net strength (1e-3 sparse, 1e-4 dense)")
    l1_ratio: float = _f(0.15, _ratio)
    schedule: str = _f("auto", _one_of("auto", "local", "global"))
    average: bool = True
    average_start: float = _f(0.0, _non_negative)
    fit_intercept: bool = False
    t0: float | None = _f(None, _positive, "learning-rate offset; unset = calibrated")
    calibration_samples: int = _f(2000, _between(1, 1_000_000))
    query_batch: int = _f(65536, _between(1, 4_194_304), "query points per feature batch")
    seed: int = _f(0, _non_negative, "seeds the map, the features and the sampling")
    background: bool = _f(True, doc="train on a second thread while SLAM runs (same map)")


@dataclass
class SamplesConfig:
    """Training samples drawn from each keyframe's beams (metres)."""

    free_per_metre: float = _f(1.0, _between(0.0, 20.0, "samples every 5 cm at the most"))
    hit_margin: float = _f(0.1, _between(0.0, 10.0))
    no_return_length: float = _f(2.0, _between(0.0, 1000.0))
    voxel: float = _f(0.0, _between(0.0, 100.0),
                      "m: 3D clouds keep one return per voxel (0 = all)")


@dataclass
class AdaptationConfig:
    """Loop-closure adaptation (re-presenting moved keyframes) and the final map."""

    mode: str = _f("passes", _one_of("passes", "none"))
    passes: int = _f(1, _at_least(1))
    distribution: bool | str = _f(
        "auto", lambda v: None if isinstance(v, bool) or v == "auto"
        else 'must be true, false or "auto"',
        "Gaussian inputs from the pose marginals; auto = where the features have a closed "
        "form (Fourier, Nyström, tiled Nyström), points for sparse features")
    min_shift: float = _f(0.05, _non_negative, "m (or rad): keyframes that moved less stay")
    rewarm_clock: float = _f(20.0, _non_negative, "touched weights restart their clock here")
    max_sigma: float = _f(0.3, _positive, "m: wider Gaussian inputs are presented as points")
    budget: float = _f(1.0, _non_negative,
                       "a pass re-presents at most this many times the samples mapped since "
                       "the last one (most-moved keyframes first); 0 = no limit")
    range_sigma: float = _f(0.01, _non_negative, "m: sensor range noise")
    final_map: str = _f("rebuild", _one_of("rebuild", "online"))


@dataclass
class KeyframeConfig:
    """When a scan becomes a keyframe (whichever comes first)."""

    distance: float = _f(0.5, _positive, "m travelled")
    rotation: float = _f(0.35, _positive, "rad turned")
    interval: float = _f(10.0, _positive, "s elapsed")


@dataclass
class FrontendConfig:
    """Scan matching of keyframes and tracked scans against the local map; odometry noise."""

    local_window: int = _f(20, _at_least(1), "keyframes in the local map")
    icp_max_distance: float = _f(0.5, _positive)
    search_xy: float = _f(0.2, _non_negative, "m: correlative search before ICP (0 = off)")
    search_theta: float = _f(0.3, _non_negative, "rad")
    search_turn_share: float = _f(0.0, _between(0.0, 2.0),
                                  "the rotational search also covers this share of the "
                                  "odometry's turn since the keyframe (slipping spins)")
    track_scans: bool = _f(True, doc="match scans between keyframes too")
    background: bool = _f(True, doc="match tracked scans on a second thread (same result)")
    good_fit_inliers: float = _f(0.85, _ratio, "ICP fits below this get the search")
    good_fit_rms: float = _f(0.03, _positive, "m: ... or above this")
    match_min_inliers: float = _f(0.5, _ratio, "a converged match on more of the scan is used")
    odom_trans_noise: float = _f(0.1, _non_negative, "sigma per metre travelled")
    odom_rot_noise: float = _f(0.1, _non_negative, "sigma per radian turned")
    odom_min_sigma_xy: float = _f(0.02, _positive)
    odom_min_sigma_theta: float = _f(0.01, _positive)
    odometry_factor_with_match: bool = _f(True, doc="keep the odometry factor beside a match")
    information_radius: float = _f(0.25, _between(0.0, 2.0),
                                   "m: a keyframe match's information from normals fitted "
                                   "over this span (0: its k-nearest normals, whose noise "
                                   "gives bare corridors a length they do not measure)")
    odometry_calibration: bool = _f(True, doc="estimate the wheel scale and heading drift "
                                              "from matches that constrain every direction "
                                              "and remove them from the odometry")
    calibration_scale_sigma: float = _f(0.05, _between(1e-4, 1.0),
                                        "prior sigma of the wheel-scale error (fraction)")
    calibration_heading_sigma: float = _f(0.005, _between(1e-5, 0.1),
                                          "rad per m: prior sigma of the heading drift")
    calibration_memory_m: float = _f(200.0, _between(1.0, 1e6),
                                     "m of matched travel over which old evidence fades")
    calibration_reissue: float = _f(0.002, _between(0.0, 1.0),
                                    "re-issue the odometry factors since the last loop "
                                    "closure once the wheel scale (or the heading drift "
                                    "per 10 m) has moved this much since they were issued "
                                    "(0: never)")


@dataclass
class LoopClosureConfig:
    """Loop-closure candidates, verification and consistency (metres, radians)."""

    enabled: bool = True
    min_separation: int = _f(30, _at_least(1), "keyframes between a closure's ends")
    radius: float = _f(3.0, _positive, "m: scans this close can overlap")
    gate_sigmas: float = _f(3.0, _non_negative)
    min_score: float = _f(0.55, _ratio)
    max_rms: float = _f(0.06, _positive)
    min_inliers: float = _f(0.6, _ratio)
    submap_half: int = _f(5, _non_negative)
    consistency_chi2: float = _f(14.2, _positive, "3-dof chi-square, 99.7 %")
    prior_floor: tuple[float, float, float] = _f((0.2, 0.2, 0.05), _floors)
    max_candidates: int = _f(2, _at_least(1), "keyframes (or submaps) verified per search")
    group_candidates: bool = _f(False, doc="verify one keyframe per distinct submap inside "
                                           "the gate instead of the nearest keyframes")
    hold_margin: float = _f(0.0, _between(0.0, 0.5),
                            "a closure this close to min_score / min_inliers waits for "
                            "agreement_size that agree (0: never)")
    information_radius: float = _f(0.25, _between(0.0, 2.0),
                                   "m: as [frontend] information_radius, for verification "
                                   "(a corridor closure then is degenerate: refused)")
    search_max_xy: float = _f(2.5, _positive, "m: cap of the verification half-width")
    search_max_theta: float = _f(0.6, _positive, "rad")
    cooldown: int = _f(3, _non_negative, "keyframes after a closure before searching again")
    settled_closures: int = _f(8, _at_least(1),
                               "a place closed this often before (closures within radius) "
                               "...")
    settled_correction: float = _f(0.01, _non_negative,
                                   "m: ... by one more that moves its keyframe less ...")
    settled_spacing: float = _f(0.0, _non_negative,
                                "m: ... is closed: the next search waits until the robot has "
                                "travelled this far (closures grow with the area revisited, "
                                "not with the time spent there; 0: off — see experiments/README)")
    wide_search: bool = _f(True, doc="search wide once unmodelled drift may exceed the "
                                     "gated window; such closures need agreement_size "
                                     "that agree")
    drift_per_metre: float = _f(0.02, _between(0.0, 0.5),
                                "m of unmodelled drift per m travelled since the last closure")
    drift_theta_per_metre: float = _f(0.002, _between(0.0, 0.1), "rad per m, likewise")
    wide_max_xy: float = _f(8.0, _between(0.5, 50.0), "m: cap of the wide search's window")
    max_groups: int = _f(3, _between(1, 50), "distinct submaps the wide search tries")
    agreement_window: int = _f(15, _between(1, 1000),
                               "keyframes a held or wide closure waits for others that "
                               "agree")
    agreement_size: int = _f(3, _between(2, 10), "closures that must agree pairwise before a "
                                                  "held or wide one is accepted")
    agreement_xy: float = _f(0.3, _positive, "m: two agreeing loops differ by at most this")
    agreement_theta: float = _f(0.05, _positive, "rad: ... and this")
    agreement_min_stretch: float = _f(2.0, _non_negative,
                                      "m between the keyframes of two agreeing closures")


@dataclass
class GraphConfig:
    """The iSAM2 pose graph."""

    robust: str = _f("cauchy", _one_of(*ROBUST_KERNELS), "robust kernel of loop factors")
    match_cov_scale: float = _f(4.0, _positive, "inflation of ICP covariances (optimistic)")
    extra_iterations: int = _f(3, _non_negative, "relinearisations after a closure")
    relinearize_skip: int = _f(1, _between(1, 100),
                               "iSAM2 updates between relinearisations (updates that close "
                               "a loop or re-issue factors always relinearise)")


@dataclass
class OutputConfig:
    """What a run writes besides the map itself."""

    render_resolution: float = _f(0.05, _positive, "m per pixel of map.png / Foxglove grid")
    voxel_resolution: float = _f(0.1, _positive, "m: cells of a 3D map's Foxglove cloud")


@dataclass
class RunConfig:
    poses: str = _f("slam", _one_of("slam", "given"))
    input: InputConfig = field(default_factory=InputConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)
    map: MapConfig = field(default_factory=MapConfig)
    sampling: SamplesConfig = field(default_factory=SamplesConfig)
    adaptation: AdaptationConfig = field(default_factory=AdaptationConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    loop_closure: LoopClosureConfig = field(default_factory=LoopClosureConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    output: OutputConfig = field(default_factory=OutputConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def validate(self) -> RunConfig:
        """Check every value (type, range, choice) and what settings ask of memory together;
        raises ``ConfigError`` naming the first bad one. Returns ``self``."""
        _validate(self, "")
        f = self.features
        limit = DENSE_COMPONENT_LIMITS.get(f.kind)
        if limit is not None and f.n_components is not None and f.n_components > limit:
            raise ConfigError(f"config [features] n_components = {f.n_components}: at most "
                              f"{limit:,} for kind {f.kind} (memory)")
        return self


# dense kinds: Nyström holds an m × m kernel matrix, Fourier a row of m per sample
DENSE_COMPONENT_LIMITS = {"nystroem": 20_000, "fourier": 100_000}


def _validate(obj: Any, where: str) -> None:
    for f in dataclasses.fields(obj):
        val = getattr(obj, f.name)
        key = f"{where}{f.name}"
        if dataclasses.is_dataclass(val):
            _validate(val, f"[{f.name}] ")
            continue
        _check_type(f, val, key)
        check = f.metadata.get("check")
        if check is not None and val is not None:
            problem = check(val)
            if problem:
                raise ConfigError(f"config {key} = {_toml_value(val)}: {problem}")


def _check_type(f: dataclasses.Field, val: Any, key: str) -> None:
    ftype = str(f.type)
    if val is None:
        if "None" not in ftype:
            raise ConfigError(f"config {key}: a value is required ({ftype})")
        return
    if ftype.startswith("tuple"):
        if not (isinstance(val, tuple) and all(_is_number(v) for v in val)):
            raise ConfigError(f"config {key} = {val!r}: expected {ftype}")
        return
    allowed = {t.strip() for t in ftype.split("|")}
    kind = {bool: "bool", int: "int", float: "float", str: "str"}.get(type(val))
    if kind not in allowed:
        raise ConfigError(f"config {key} = {_toml_value(val)}: expected {ftype}")
    if kind == "float" and not math.isfinite(val):
        raise ConfigError(f"config {key} = {val!r}: must be finite")


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


# Keys of the layout before components had their own sections: read with a warning.
_LEGACY = {
    ("map", "free_per_metre"): ("sampling", "free_per_metre"),
    ("map", "hit_margin"): ("sampling", "hit_margin"),
    ("map", "no_return_length"): ("sampling", "no_return_length"),
    ("map", "render_resolution"): ("output", "render_resolution"),
    ("map", "adapt"): ("adaptation", "mode"),
    ("map", "adapt_passes"): ("adaptation", "passes"),
    ("map", "adapt_distribution"): ("adaptation", "distribution"),
    ("map", "adapt_min_shift"): ("adaptation", "min_shift"),
    ("map", "adapt_rewarm_clock"): ("adaptation", "rewarm_clock"),
    ("map", "adapt_max_sigma"): ("adaptation", "max_sigma"),
    ("map", "range_sigma"): ("adaptation", "range_sigma"),
    ("slam", "final_map"): ("adaptation", "final_map"),
    ("slam", "front_search_xy"): ("frontend", "search_xy"),
    ("slam", "front_search_theta"): ("frontend", "search_theta"),
    ("slam", "front_min_inliers"): ("frontend", "good_fit_inliers"),
    ("slam", "front_max_rms"): ("frontend", "good_fit_rms"),
    ("slam", "robust"): ("graph", "robust"),
    ("slam", "match_cov_scale"): ("graph", "match_cov_scale"),
    ("slam", "extra_iterations"): ("graph", "extra_iterations"),
}
_FRONTEND_KEYS = {f.name for f in dataclasses.fields(FrontendConfig)}


def _legacy_key(section: str, key: str) -> tuple[str, str] | None:
    if (section, key) in _LEGACY:
        return _LEGACY[(section, key)]
    if section == "slam" and key in _FRONTEND_KEYS:
        return "frontend", key
    if section == "slam" and key.startswith("loop_"):
        return "loop_closure", key[len("loop_"):]
    return None


def _migrate(data: dict[str, Any], path: str) -> dict[str, Any]:
    """Move keys of the old flat layout (``[slam]``, adaptation under ``[map]``) to their
    sections, logging each; anything else is left for the unknown-key check."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    for section in ("slam", "map"):
        table = out.get(section)
        if not isinstance(table, dict):
            continue
        for key in list(table):
            new = _legacy_key(section, key)
            if new is None:
                continue
            log.warning("%s: [%s] %s is now [%s] %s", path, section, key, *new)
            target = out.setdefault(new[0], {})
            if not isinstance(target, dict):
                raise ConfigError(f"config {new[0]}: expected a table [{new[0]}]")
            target[new[1]] = table.pop(key)
        if section == "slam" and not table:
            del out["slam"]
    return out


def _apply(obj: Any, values: dict[str, Any], where: str) -> None:
    fields = {f.name: f for f in dataclasses.fields(obj)}
    for key, val in values.items():
        name = f"{where}{key}"
        if key not in fields:
            raise ConfigError(f"config {name}: unknown key (known: {', '.join(sorted(fields))})")
        cur = getattr(obj, key)
        if dataclasses.is_dataclass(cur):
            if not isinstance(val, dict):
                raise ConfigError(f"config {key}: expected a table [{key}]")
            _apply(cur, val, f"[{key}] ")
            continue
        ftype = str(fields[key].type)
        if ftype.startswith("tuple"):
            if not isinstance(val, (list, tuple)) or len(val) != len(cur):
                raise ConfigError(f"config {name} = {val!r}: expected a list of {len(cur)} "
                                  "numbers")
            val = tuple(val)
        elif isinstance(val, int) and not isinstance(val, bool) and "float" in ftype \
                and "int" not in ftype:
            val = float(val)
        setattr(obj, key, val)


def config_from_dict(data: dict[str, Any], where: str = "config") -> RunConfig:
    """A validated ``RunConfig`` from a nested dict (a parsed TOML file)."""
    cfg = RunConfig()
    _apply(cfg, _migrate(data, where), "")
    return cfg.validate()


def load_config(path: str | Path | None = None) -> RunConfig:
    """Defaults, overridden by the TOML file at ``path`` if given; validated."""
    if path is None:
        return RunConfig()
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML ({exc})") from exc
    try:
        return config_from_dict(data, str(path))
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def to_toml(data: dict[str, Any]) -> str:
    """Serialise a nested dict of scalars as TOML (``None`` values are omitted)."""
    lines: list[str] = []
    tables: list[tuple[str, dict]] = []
    for k, v in data.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif v is not None:
            lines.append(f"{k} = {_toml_value(v)}")
    for name, table in tables:
        lines.append(f"\n[{name}]")
        for k, v in table.items():
            if v is not None:
                lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def _toml_value(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'
