"""Argument checks shared by the estimators: shapes, finiteness, labels."""

from __future__ import annotations

import numpy as np

from .errors import InputError


def as_points(X: object, dim: int | None = None, name: str = "X") -> np.ndarray:
    """Return ``X`` as a C-contiguous float64 ``(N, D)`` array with D in {2, 3}, all finite."""
    arr = np.asarray(X, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] not in (2, 3):
        raise InputError(f"{name} must have shape (N, 2) or (N, 3), got {arr.shape}")
    if dim is not None and arr.shape[1] != dim:
        raise InputError(f"{name} has {arr.shape[1]} columns but the model was built for {dim}")
    if not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr)).any(axis=1).sum())
        raise InputError(f"{name} contains {bad} rows with NaN or inf")
    return np.ascontiguousarray(arr)


def as_labels(y: object, n: int) -> np.ndarray:
    """Return occupancy labels as float64 in {0, 1}; anything else is an error."""
    arr = np.asarray(y)
    if arr.shape != (n,):
        raise InputError(f"y must have shape ({n},), got {arr.shape}")
    if arr.dtype == bool:
        return arr.astype(np.float64)
    arrf = arr.astype(np.float64)
    if not ((arrf == 0.0) | (arrf == 1.0)).all():  # np.isin: 20x slower on a scan
        raise InputError("y must contain only 0 (free) and 1 (occupied)")
    return arrf


def as_weights(w: object | None, n: int) -> np.ndarray:
    """Return per-sample weights (default ones), finite and non-negative."""
    if w is None:
        return np.ones(n)
    arr = np.asarray(w, dtype=np.float64)
    if arr.shape != (n,):
        raise InputError(f"sample_weight must have shape ({n},), got {arr.shape}")
    if not np.isfinite(arr).all() or (arr < 0).any():
        raise InputError("sample_weight must be finite and non-negative")
    return arr


def as_covariances(covs: object, n: int, dim: int) -> np.ndarray:
    """Return ``(N, D, D)`` symmetric PSD-looking covariances (a shared ``(D, D)`` is broadcast)."""
    arr = np.asarray(covs, dtype=np.float64)
    if arr.shape == (dim, dim):
        arr = np.broadcast_to(arr, (n, dim, dim))
    if arr.shape != (n, dim, dim):
        raise InputError(f"covariances must have shape ({n}, {dim}, {dim}), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise InputError("covariances contain NaN or inf")
    diag = np.diagonal(arr, axis1=1, axis2=2)
    # rotated rank-deficient covariances (R S Rᵀ) carry rounding of ~1e-21 below zero
    if (diag < -1e-12 * max(float(np.abs(diag).max(initial=0.0)), 1.0)).any():
        raise InputError("covariances have negative variances")
    return np.ascontiguousarray(arr)
