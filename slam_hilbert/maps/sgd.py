"""Stochastic gradient descent for elastic-net logistic regression on feature vectors.

Loss per sample: log(1 + exp(−y' f)), y' = ±1, f = wᵀφ (+ b); regulariser
α[(1 − ρ)/2 ‖w‖² + ρ‖w‖₁] (sklearn's alpha / l1_ratio form of the paper's eq. 21).
Learning rate η = 1 / (α (t₀ + t)) (Bottou 2012). The L1 part uses the cumulative penalty
of Tsuruoka et al. (2009), so weights become exactly zero; the regulariser is applied to
the weights a sample touches, which for dense features is the ordinary per-sample SGD step.

Two clocks for t:
* ``global``: t counts samples (the paper's schedule);
* ``local``: every weight has its own clock t_j, advanced by the feature value it sees
  (a diagonal preconditioner A_t in eq. 23). With compactly supported features this keeps
  a region mapped late in a long log learning as fast as the first room did.

Averaging (ASGD) keeps a running mean of each weight after ``average_start`` units of its
clock. Kernels are written once and compiled with numba when available (``_jit``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np
import scipy.sparse as sp

from .._jit import jit
from ..features import FeatureRows

log = logging.getLogger(__name__)


@dataclass
class SGDState:
    """Everything SGD learns, one entry per feature (arrays grow with lazy lattices):
    ``weights`` (current), ``average`` (ASGD running mean), ``clock`` (per-weight
    learning-rate clock), ``l1_total`` / ``l1_applied`` (cumulative L1 penalty), and
    ``counters`` = [global t, intercept, cumulative global L1]. The compiled passes update
    the arrays in place."""

    weights: np.ndarray
    average: np.ndarray
    clock: np.ndarray
    l1_total: np.ndarray
    l1_applied: np.ndarray
    counters: np.ndarray

    @classmethod
    def zeros(cls, n_features: int) -> SGDState:
        return cls(*(np.zeros(n_features) for _ in range(5)), np.zeros(3))

    @property
    def n_features(self) -> int:
        return len(self.weights)

    def grow(self, n_features: int) -> None:
        """Extend the per-feature arrays with zeros to ``n_features`` entries.

        The arrays are views of zero-filled buffers with room to spare (growing by a
        quarter at least), so a lattice that grows a block at a time, as online mapping
        does, copies its weights O(log n) times instead of at every new block (4 n entries
        copied in all) while holding at most a quarter more than it uses."""
        n = self.n_features
        if n_features <= n:
            return
        buffers = self.__dict__.setdefault("_buffers", {})
        for name in self.per_feature_names():
            current = getattr(self, name)
            buf = buffers.get(name)
            if buf is None or current.base is not buf or len(buf) < n_features:
                buf = np.zeros(max(n_features, n + n // 4, 1024))
                buf[:n] = current
                buffers[name] = buf
            setattr(self, name, buf[:n_features])

    @property
    def nbytes(self) -> int:
        """Bytes held, spare capacity included."""
        buffers = self.__dict__.get("_buffers", {})
        return sum(buffers[n].nbytes if n in buffers else getattr(self, n).nbytes
                   for n in self.per_feature_names())

    def copy(self) -> SGDState:
        return SGDState(*(getattr(self, f.name).copy() for f in fields(self)))

    def arrays(self) -> dict[str, np.ndarray]:
        """Name → array, for saving."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> SGDState:
        return cls(*(np.array(arrays[f.name], dtype=np.float64) for f in fields(cls)))

    @staticmethod
    def per_feature_names() -> tuple[str, ...]:
        return ("weights", "average", "clock", "l1_total", "l1_applied")


@jit
def _sigmoid_grad(f: float, y: float) -> float:
    """d/df of the logistic loss for a {0, 1} label: σ(f) − y, computed stably."""
    if f >= 0.0:
        p = 1.0 / (1.0 + np.exp(-f))
    else:
        e = np.exp(f)
        p = e / (1.0 + e)
    return p - y


@jit
def sgd_csr_pass(
    indptr,
    indices,
    data,
    y,
    sw,
    order,
    w,
    avg,
    clock,
    l1_total,
    l1_applied,
    state,
    alpha,
    l1_ratio,
    t0,
    local_clock,
    average,
    average_start,
    fit_intercept,
):  # pragma: no cover - compiled
    """One pass over CSR rows in ``order``; updates ``w``, ``avg``, ``clock`` … in place.

    ``state`` = [global t, intercept, cumulative global L1 penalty].
    """
    lam2 = alpha * (1.0 - l1_ratio)
    lam1 = alpha * l1_ratio
    for i in order:
        s = indptr[i]
        e = indptr[i + 1]
        f = state[1]
        for k in range(s, e):
            f += w[indices[k]] * data[k]
        g = _sigmoid_grad(f, y[i]) * sw[i]
        t = state[0]
        for k in range(s, e):
            j = indices[k]
            phi = data[k]
            if local_clock:
                eta = 1.0 / (alpha * (t0 + clock[j]))
                clock[j] += abs(phi)
            else:
                eta = 1.0 / (alpha * (t0 + t))
                clock[j] += 1.0
            wj = w[j] * (1.0 - eta * lam2) - eta * g * phi
            l1_total[j] += eta * lam1
            z = wj
            if wj > 0.0:
                wj = max(0.0, wj - (l1_total[j] + l1_applied[j]))
            elif wj < 0.0:
                wj = min(0.0, wj + (l1_total[j] - l1_applied[j]))
            l1_applied[j] += wj - z
            w[j] = wj
            if average:
                n = clock[j] - average_start
                if n <= 0.0:
                    avg[j] = wj
                else:
                    step = abs(phi) if local_clock else 1.0
                    avg[j] += min(1.0, step / n) * (wj - avg[j])
        if fit_intercept:
            state[1] -= g / (alpha * (t0 + t))
        state[0] = t + 1.0


@jit
def sgd_dense_pass(
    phi_rows,
    y,
    sw,
    order,
    w,
    avg,
    l1_applied,
    state,
    alpha,
    l1_ratio,
    t0,
    average,
    average_start,
    fit_intercept,
):  # pragma: no cover - compiled
    """One pass over dense feature rows (global clock); ``state`` as in ``sgd_csr_pass``."""
    lam2 = alpha * (1.0 - l1_ratio)
    lam1 = alpha * l1_ratio
    m = w.shape[0]
    nf = phi_rows.shape[1]
    for i in order:
        row = phi_rows[i]
        f = state[1]
        for j in range(nf):
            f += w[j] * row[j]
        g = _sigmoid_grad(f, y[i]) * sw[i]
        t = state[0]
        eta = 1.0 / (alpha * (t0 + t))
        state[2] += eta * lam1
        u = state[2]
        decay = 1.0 - eta * lam2
        n = t + 1.0 - average_start
        for j in range(m):
            wj = w[j] * decay - eta * g * row[j]
            z = wj
            if wj > 0.0:
                wj = max(0.0, wj - (u + l1_applied[j]))
            elif wj < 0.0:
                wj = min(0.0, wj + (u - l1_applied[j]))
            l1_applied[j] += wj - z
            w[j] = wj
            if average:
                if n <= 0.0:
                    avg[j] = wj
                else:
                    avg[j] += (wj - avg[j]) / n
        if fit_intercept:
            state[1] -= eta * g
        state[0] = t + 1.0


def run_pass(phi: FeatureRows | np.ndarray, y: np.ndarray, sw: np.ndarray, order: np.ndarray,
             state: SGDState, alpha: float, l1_ratio: float, t0: float, local_clock: bool,
             average: bool, average_start: float, fit_intercept: bool) -> None:
    """One SGD pass over ``phi`` (sparse ``FeatureRows`` or dense ``(N, F)`` rows) in
    ``order``, updating ``state`` in place."""
    if isinstance(phi, FeatureRows):
        sgd_csr_pass(phi.indptr, phi.indices, phi.data, y, sw, order, state.weights,
                     state.average, state.clock, state.l1_total, state.l1_applied,
                     state.counters, alpha, l1_ratio, t0, local_clock, average,
                     average_start, fit_intercept)
    else:
        sgd_dense_pass(np.ascontiguousarray(phi, dtype=np.float64), y, sw, order,
                       state.weights, state.average, state.l1_applied, state.counters,
                       alpha, l1_ratio, t0, average, average_start, fit_intercept)


def logistic_objective(
    f: np.ndarray,
    y: np.ndarray,
    w: np.ndarray,
    alpha: float,
    l1_ratio: float,
    touch: np.ndarray | None = None,
) -> float:
    """Mean logistic loss of scores ``f`` for {0,1} labels plus the elastic-net penalty,
    each weight's penalty scaled by ``touch`` (fraction of samples that update it)."""
    ys = 2.0 * y - 1.0
    loss = np.logaddexp(0.0, -ys * f).mean()
    t = np.ones_like(w) if touch is None else touch
    pen = 0.5 * (1 - l1_ratio) * (t * w * w).sum() + l1_ratio * (t * np.abs(w)).sum()
    return float(loss + alpha * pen)


ETA0_GRID = (0.03, 0.1, 0.3, 1.0, 3.0, 10.0)


def calibrate_t0(phi: FeatureRows | sp.csr_matrix | np.ndarray, y: np.ndarray, sw: np.ndarray,
                 state: SGDState, rng: np.random.Generator, samples: int, alpha: float,
                 average: bool, run: Callable[..., None]) -> float:
    """t₀ = 1/(α η₀) with η₀ picked from a grid (Bottou 2012) on a small random sample of
    the first batch: one pass (``run(rows, y, sw, order, trial_state, t0)``) over half of
    it per trial, scored by the mean logistic loss on the other half. Scoring on held-out
    samples matters: scored on the samples it was trained on, the largest step always
    looks best, which on sparse outdoor data (or with an intercept) costs up to 0.02 AUC."""
    if isinstance(phi, FeatureRows):
        phi = phi.to_csr()
    n = phi.shape[0]
    k = min(n, samples)
    idx = rng.permutation(np.sort(rng.choice(n, k, replace=False)))
    half = k // 2 if k >= 2 else k
    train, held = idx[:half], (idx[half:] if k >= 2 else idx)
    sub = phi[train]
    rows = FeatureRows.of_csr(sub) if sp.issparse(sub) else sub  # as SGD reads them
    held_phi, held_y = phi[held], 2.0 * y[held] - 1.0
    best = (np.inf, ETA0_GRID[0])
    for eta0 in ETA0_GRID:
        trial = state.copy()
        run(rows, y[train], sw[train], np.arange(half, dtype=np.int64), trial,
            1.0 / (alpha * eta0))
        wq = trial.average if average else trial.weights
        f = np.asarray(held_phi @ wq[: held_phi.shape[1]]).ravel() + trial.counters[1]
        losses = np.logaddexp(0.0, -held_y * f)
        weights = sw[held]
        loss = float(losses @ weights / weights.sum() if weights.sum() > 0 else losses.mean())
        if loss < best[0]:
            best = (loss, eta0)
    log.debug("calibrated eta0=%g (t0=%g) on %d + %d samples", best[1],
              1.0 / (alpha * best[1]), half, len(held))
    return 1.0 / (alpha * best[1])


def sigmoid(f: np.ndarray) -> np.ndarray:
    """The logistic function, without overflow for large |f|."""
    out = np.empty_like(f)
    pos = f >= 0
    out[pos] = 1.0 / (1.0 + np.exp(-f[pos]))
    e = np.exp(f[~pos])
    out[~pos] = e / (1.0 + e)
    return out
