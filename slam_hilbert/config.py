"""Run configuration: plain dataclasses with working defaults, overridable from TOML.

Every run writes the configuration it used (``config.toml``) next to its outputs.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError


@dataclass
class FeatureConfig:
    """Feature map of the Hilbert map (kind: sparse | fourier | nystroem)."""

    kind: str = "sparse"
    radius: float = 0.5  # sparse: support radius (m)
    spacing_ratio: float = 0.5  # sparse: lattice spacing / radius
    n_components: int | None = None  # fourier (10000) / nystroem (1000)
    gamma: float | None = None  # fourier (4) / nystroem (2): RBF exp(-gamma |x - x'|^2)


@dataclass
class MapConfig:
    """SGD and sampling parameters of the map."""

    alpha: float | None = None
    l1_ratio: float = 0.15
    average: bool = True
    free_per_metre: float = 1.0
    hit_margin: float = 0.1
    no_return_length: float = 2.0
    render_resolution: float = 0.05  # m per pixel of map.png / the Foxglove grid
    seed: int = 0
    # loop-closure adaptation: re-present moved keyframes at their corrected poses
    adapt: str = "passes"  # passes | none
    adapt_passes: int = 1
    adapt_distribution: bool = True  # Gaussian inputs from the pose marginals
    adapt_min_shift: float = 0.05  # m (or rad): keyframes that moved less are left alone
    adapt_rewarm_clock: float = 20.0  # weights touched restart their clock at most here
    adapt_max_sigma: float = 0.3  # m: Gaussian inputs wider than this are scaled down to it
    range_sigma: float = 0.01  # m: sensor range noise in the point covariances


@dataclass
class KeyframeConfig:
    """When a scan becomes a keyframe (whichever comes first)."""

    distance: float = 0.5  # m travelled
    rotation: float = 0.35  # rad turned
    interval: float = 10.0  # s elapsed


@dataclass
class SlamConfig:
    """Front end, loop closure and pose-graph parameters (metres, radians)."""

    local_window: int = 20  # keyframes in the scan-matching local map
    icp_max_distance: float = 0.5
    front_search_xy: float = 0.2  # m: coarse correlative search before ICP (0 = off)
    front_search_theta: float = 0.3  # rad
    track_scans: bool = True  # match scans between keyframes too (trajectory.tum)
    front_min_inliers: float = 0.85  # ICP fits below this (or above the rms) get the search
    front_max_rms: float = 0.03
    match_min_inliers: float = 0.5  # a converged match on more of the scan is used
    odom_trans_noise: float = 0.1  # sigma per metre travelled
    odom_rot_noise: float = 0.1  # sigma per radian turned
    odom_min_sigma_xy: float = 0.02
    odom_min_sigma_theta: float = 0.01
    match_cov_scale: float = 4.0  # inflation of ICP covariances (they are optimistic)
    odometry_factor_with_match: bool = True  # keep the odometry factor beside a match
    loop_min_separation: int = 30  # keyframes between a closure's ends
    loop_radius: float = 3.0  # m: scans this close can overlap
    loop_gate_sigmas: float = 3.0
    loop_min_score: float = 0.55
    loop_max_rms: float = 0.06
    loop_min_inliers: float = 0.6
    loop_submap_half: int = 5
    loop_consistency_chi2: float = 14.2  # 3-dof chi-square, 99.7 %
    loop_prior_floor: tuple[float, float, float] = (0.2, 0.2, 0.05)
    loop_max_candidates: int = 2
    loop_search_max_xy: float = 2.5  # m: cap of the verification search half-width
    loop_search_max_theta: float = 0.6  # rad
    loop_cooldown: int = 3  # keyframes after a closure before searching again
    extra_iterations: int = 3
    robust: str = "cauchy"
    final_map: str = "rebuild"  # rebuild | online


@dataclass
class InputConfig:
    scan_topic: str | None = None
    odom_topic: str | None = None
    reorder_window: int = 256
    max_odom_gap: float = 5.0
    odom_time_offset: float | str = "auto"  # s added to scan stamps for odometry, or "auto"
    odom_repair_reversing: bool = True  # re-sign forward steps reported with negative speed


@dataclass
class RunConfig:
    features: FeatureConfig = field(default_factory=FeatureConfig)
    map: MapConfig = field(default_factory=MapConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    input: InputConfig = field(default_factory=InputConfig)
    slam: SlamConfig = field(default_factory=SlamConfig)
    poses: str = "slam"  # slam | given

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _apply(obj: Any, values: dict[str, Any], where: str) -> None:
    fields = {f.name: f for f in dataclasses.fields(obj)}
    for key, val in values.items():
        if key not in fields:
            raise ConfigError(f"{where}: unknown field {key!r} (known: {sorted(fields)})")
        cur = getattr(obj, key)
        if dataclasses.is_dataclass(cur):
            if not isinstance(val, dict):
                raise ConfigError(f"{where}.{key}: expected a table")
            _apply(cur, val, f"{where}.{key}")
            continue
        ftype = str(fields[key].type)
        if ftype.startswith("tuple"):
            if not isinstance(val, list) or len(val) != len(cur):
                raise ConfigError(f"{where}.{key}: expected a list of {len(cur)} numbers")
            setattr(obj, key, tuple(float(v) for v in val))
            continue
        allowed = {t.strip() for t in ftype.split("|")}
        kind = {bool: "bool", int: "int", float: "float", str: "str"}.get(type(val))
        if kind == "int" and "float" in allowed and "int" not in allowed:
            val, kind = float(val), "float"
        if kind not in allowed:
            raise ConfigError(f"{where}.{key}: expected {fields[key].type}, got {val!r}")
        setattr(obj, key, val)


def load_config(path: str | Path | None = None) -> RunConfig:
    """Defaults, overridden by the TOML file at ``path`` if given."""
    cfg = RunConfig()
    if path is None:
        return cfg
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML ({exc})") from exc
    _apply(cfg, data, str(path))
    return cfg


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
