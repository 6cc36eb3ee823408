"""Config fields: each value's check (what is allowed when the value is not), the type and
range validation of whole config dataclasses, and TOML output."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import field
from typing import Any

from ..errors import ConfigError


# ---- value checks: each returns what is allowed when the value is not ------------------
def positive(v: Any) -> str | None:
    return None if v > 0 else "must be > 0"


def non_negative(v: Any) -> str | None:
    return None if v >= 0 else "must be >= 0"


def ratio(v: Any) -> str | None:
    return None if 0.0 <= v <= 1.0 else "must be in [0, 1]"


def at_least(n: int) -> Callable[[Any], str | None]:
    return lambda v: None if v >= n else f"must be >= {n}"


def between(lo: float, hi: float, why: str = "") -> Callable[[Any], str | None]:
    """Within [lo, hi]: the range where the setting gives a map at all and a bounded
    memory; ``why`` says what lies outside."""
    note = f" ({why})" if why else ""
    return lambda v: None if lo <= v <= hi else f"must be in [{lo:g}, {hi:g}]{note}"


def one_of(*choices: str) -> Callable[[Any], str | None]:
    return lambda v: None if v in choices else "must be one of " + ", ".join(choices)


def floors(v: Any) -> str | None:
    return None if all(x >= 0 for x in v) else "must be three numbers >= 0"


def odom_offset(v: Any) -> str | None:
    return None if not isinstance(v, str) or v == "auto" else 'must be seconds or "auto"'


def feature_kind(v: Any) -> str | None:
    from ..features import CONFIGURABLE_KINDS

    return one_of(*CONFIGURABLE_KINDS)(v)


def setting(default: Any, check: Callable[[Any], str | None] | None = None, doc: str = "") -> Any:
    """A config field with its value check and a short note (units, meaning); ``None``
    values are not range-checked (they select the class default)."""
    return field(default=default, metadata={"check": check, "doc": doc})


def validate_fields(obj: Any, where: str = "") -> None:
    """Check the type and range of every field of a (nested) config dataclass; raises
    ``ConfigError`` naming the first bad value."""
    for f in dataclasses.fields(obj):
        val = getattr(obj, f.name)
        key = f"{where}{f.name}"
        if dataclasses.is_dataclass(val):
            validate_fields(val, f"[{f.name}] ")
            continue
        _check_type(f, val, key)
        check = f.metadata.get("check")
        if check is not None and val is not None:
            problem = check(val)
            if problem:
                raise ConfigError(f"config {key} = {toml_value(val)}: {problem}")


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
        raise ConfigError(f"config {key} = {toml_value(val)}: expected {ftype}")
    if kind == "float" and not math.isfinite(val):
        raise ConfigError(f"config {key} = {val!r}: must be finite")


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def to_toml(data: dict[str, Any]) -> str:
    """Serialise a nested dict of scalars as TOML (``None`` values are omitted)."""
    lines: list[str] = []
    tables: list[tuple[str, dict]] = []
    for k, v in data.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif v is not None:
            lines.append(f"{k} = {toml_value(v)}")
    for name, table in tables:
        lines.append(f"\n[{name}]")
        for k, v in table.items():
            if v is not None:
                lines.append(f"{k} = {toml_value(v)}")
    return "\n".join(lines) + "\n"


def toml_value(v: Any) -> str:
    """One TOML value: a number, a bool, a quoted string or an array of them."""
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'
