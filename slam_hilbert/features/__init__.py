"""Kernel feature maps Φ(x) for Hilbert maps (Ramos & Ott 2016, section 2).

All take points ``(N, D)`` in metres (D = 2 or 3) and map Gaussian inputs to expected
features (``transform_gaussian``):

* ``FourierFeatures``  random Fourier features of the RBF kernel (eq. 7), ``dense``;
* ``NystroemFeatures`` Nyström features on k-means++ inducing points (eq. 8), ``dense``;
* ``TiledNystroemFeatures`` Nyström features whitened per tile of lattice centres, for
  as many centres as the mapped area needs, ``nystroem_tiled``;
* ``SparseFeatures``   the Melkumyan–Ramos kernel (eqs. 10–11) on a lazily allocated
  lattice; ``SparseCentresFeatures`` the same kernel on given centres, ``sparse``.

``FEATURE_CLASSES`` maps each ``kind`` (as written in map files and ``[features] kind``)
to its class; ``make_features`` builds one from keyword parameters.
"""

from __future__ import annotations

from typing import Any

from ..errors import ConfigError
from .base import (
    GAUSSIAN_METHODS,
    FeatureRows,
    Features,
    covariance_factors,
    gauss_hermite_rule,
    stack_rows,
)
from .dense import FourierFeatures, NystroemFeatures, RBFFeatures, rbf
from .kernels import sparse_kernel, sparse_kernel_dr_over_r
from .sparse import SparseCentresFeatures, SparseFeatures
from .tiled import TiledNystroemFeatures

FEATURE_CLASSES: dict[str, type[Features]] = {
    cls.kind: cls
    for cls in (FourierFeatures, NystroemFeatures, SparseFeatures, SparseCentresFeatures,
                TiledNystroemFeatures)
}

#: kinds a run configuration can name (given centres need arrays, not TOML)
CONFIGURABLE_KINDS = ("sparse", "fourier", "nystroem", "nystroem_tiled")


def make_features(kind: str, random_state: int | None = 0, **params: Any) -> Features:
    """A feature map of ``kind`` with ``params`` (``None`` values keep the class default);
    dense kinds take ``random_state``."""
    if kind not in CONFIGURABLE_KINDS:
        raise ConfigError(f"features kind must be one of {', '.join(CONFIGURABLE_KINDS)}, "
                          f"not {kind!r}")
    kw = {k: v for k, v in params.items() if v is not None}
    if kind in ("fourier", "nystroem"):
        kw["random_state"] = random_state
    return FEATURE_CLASSES[kind](**kw)


__all__ = [
    "CONFIGURABLE_KINDS",
    "FEATURE_CLASSES",
    "GAUSSIAN_METHODS",
    "FeatureRows",
    "Features",
    "FourierFeatures",
    "NystroemFeatures",
    "RBFFeatures",
    "SparseCentresFeatures",
    "SparseFeatures",
    "TiledNystroemFeatures",
    "covariance_factors",
    "gauss_hermite_rule",
    "make_features",
    "rbf",
    "sparse_kernel",
    "sparse_kernel_dr_over_r",
    "stack_rows",
]
