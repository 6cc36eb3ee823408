"""Map-quality metrics: ROC AUC and negative log-likelihood."""

from __future__ import annotations

import numpy as np
from scipy.stats import rankdata

from .errors import InputError
from .validation import as_labels


def roc_auc(y_true: np.ndarray, scores: np.ndarray) -> float:
    """Area under the ROC curve (Mann–Whitney U), ties counted half; O(N log N)."""
    s = np.asarray(scores, dtype=np.float64).ravel()
    y = as_labels(np.asarray(y_true).ravel(), len(s))
    if not np.isfinite(s).all():
        raise InputError("scores contain NaN or inf")
    n_pos = float(y.sum())
    n_neg = float(len(y) - n_pos)
    if n_pos == 0 or n_neg == 0:
        raise InputError("roc_auc needs both occupied (1) and free (0) samples")
    ranks = rankdata(s)
    return float((ranks[y == 1].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def mean_nll(y_true: np.ndarray, prob: np.ndarray, eps: float = 1e-12) -> float:
    """Mean negative log-likelihood of {0,1} labels under occupancy probabilities."""
    p = np.clip(np.asarray(prob, dtype=np.float64), eps, 1 - eps)
    y = as_labels(np.asarray(y_true).ravel(), len(p))
    return float(-(y * np.log(p) + (1 - y) * np.log(1 - p)).mean())
