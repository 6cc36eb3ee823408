"""scikit-learn's parameter protocol (``get_params`` / ``set_params``) for estimators and
feature maps whose ``__init__`` stores each argument under its own name, so that
``sklearn.base.clone`` and parameter searches work on them without scikit-learn here."""

from __future__ import annotations

import inspect
from typing import Any

from .errors import InputError


class ParamsMixin:
    """Parameters are the ``__init__`` arguments, read back from attributes of the same name."""

    @classmethod
    def _param_names(cls) -> list[str]:
        sig = inspect.signature(cls.__init__)
        return sorted(p.name for p in sig.parameters.values()
                      if p.name != "self" and p.kind == p.POSITIONAL_OR_KEYWORD)

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """Constructor parameters; with ``deep``, nested ones as ``name__param`` too."""
        out: dict[str, Any] = {}
        for name in self._param_names():
            value = getattr(self, name)
            out[name] = value
            if deep and hasattr(value, "get_params") and not isinstance(value, type):
                out.update({f"{name}__{k}": v for k, v in value.get_params().items()})
        return out

    def set_params(self, **params: Any) -> ParamsMixin:
        """Set constructor parameters (``name__param`` reaches into nested objects)."""
        valid = self._param_names()
        nested: dict[str, dict[str, Any]] = {}
        for key, value in params.items():
            name, _, sub = key.partition("__")
            if name not in valid:
                raise InputError(f"{type(self).__name__} has no parameter {name!r} "
                                 f"(parameters: {', '.join(valid)})")
            if sub:
                nested.setdefault(name, {})[sub] = value
            else:
                setattr(self, name, value)
        for name, sub_params in nested.items():
            getattr(self, name).set_params(**sub_params)
        return self
