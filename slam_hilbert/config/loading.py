"""Reading a run configuration: TOML files and nested dicts into a validated ``RunConfig``,
with the keys of the old flat layout moved to their sections (and a warning)."""

from __future__ import annotations

import dataclasses
import logging
import tomllib
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from .sections import FrontendConfig, RunConfig

log = logging.getLogger(__name__)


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
