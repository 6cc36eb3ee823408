"""The Hilbert map estimator: p(occupied | x) = σ(wᵀΦ(x) + b), trained by SGD.

Follows the scikit-learn estimator contract: ``__init__`` stores hyper-parameters, learned
state ends in ``_``, ``fit`` / ``partial_fit`` return ``self``. Points are metres in the
map frame, ``(N, 2)`` or ``(N, 3)``; labels are 1 (occupied) and 0 (free).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from .._jit import warn_if_interpreted
from ..errors import InputError, NotFittedError, SlamHilbertError
from ..features import FEATURE_CLASSES, FeatureRows, Features, SparseFeatures
from ..params import ParamsMixin
from ..validation import as_covariances, as_labels, as_points, as_weights
from .compact import QUERY_ONLY, read_compact_state
from .map_file import SGD_FILE_KEYS, read_map_file, write_map_file
from .sgd import SGDState, calibrate_t0, logistic_objective, run_pass, sigmoid

log = logging.getLogger(__name__)



def default_alpha(sparse: bool, dim: int) -> float:
    """Elastic-net strength when none is given: the paper's 1e-3 for sparse features in 2D,
    1e-4 for sparse features in 3D (held-out AUC on the OctoMap scan 0.983 at 1e-3, 0.988
    at 1e-4: a 3D surface is seen by far fewer samples per lattice node, so the prior
    must pull less; experiments/table5_3d.py), 1e-4 for dense features."""
    return 1e-3 if sparse and dim == 2 else 1e-4


class HilbertMap(ParamsMixin):
    """Continuous occupancy map: logistic regression on kernel features, learned by SGD.

    Parameters
    ----------
    features:
        A ``Features`` instance (default: ``SparseFeatures()``, an unbounded lattice).
    alpha, l1_ratio:
        Elastic-net strength and mix: λ₁ = α(1 − ρ) on ½‖w‖², λ₂ = αρ on ‖w‖₁. ``alpha``
        defaults to the paper's 1e-3 for sparse features in 2D, 1e-4 for sparse features
        in 3D and for dense ones (``default_alpha``).
    schedule:
        ``"local"`` (a learning-rate clock per weight), ``"global"`` (the paper's shared
        clock) or ``"auto"`` (local for sparse features, global for dense ones).
    average:
        Averaged SGD (default); queries then use the averaged weights. On the Intel
        protocol it adds 0.01–0.02 AUC for dense features and 0.001 for sparse ones.
    fit_intercept:
        Learn a bias b (the prior log-odds of mapped space). It applies only where a point
        reaches a feature that data touched (``known_features_``), so space with no data
        nearby still answers 0.5 rather than σ(b).
    t0:
        Learning-rate offset; ``None`` calibrates it on a small sample of the first batch
        (Bottou 2012).
    """

    def __init__(
        self,
        features: Features | None = None,
        alpha: float | None = None,
        l1_ratio: float = 0.15,
        schedule: str = "auto",
        average: bool = True,
        average_start: float = 0.0,
        fit_intercept: bool = False,
        t0: float | None = None,
        calibration_samples: int = 2000,
        random_state: int | None = 0,
        query_batch: int = 65536,
    ) -> None:
        self.features = features if features is not None else SparseFeatures()
        self.alpha = alpha
        self.l1_ratio = l1_ratio
        self.schedule = schedule
        self.average = average
        self.average_start = average_start
        self.fit_intercept = fit_intercept
        self.t0 = t0
        self.calibration_samples = calibration_samples
        self.random_state = random_state
        self.query_batch = query_batch

    # ---- hyper-parameters resolved ---------------------------------------------------------
    @property
    def effective_alpha(self) -> float:
        """``alpha``, or its default for the feature kind and dimension when unset (see
        ``default_alpha``)."""
        if self.alpha is not None:
            return float(self.alpha)
        return default_alpha(self.features.sparse_output, getattr(self.features, "dim_", 2))

    @property
    def uses_local_clock(self) -> bool:
        """Whether each weight has its own learning-rate clock (``schedule``)."""
        if self.schedule == "auto":
            return bool(self.features.sparse_output)
        return self.schedule == "local"

    def _validate_params(self) -> None:
        """Checked at every fit, so parameters set after construction are checked too."""
        if not isinstance(self.features, Features):
            raise InputError("features must be a Features instance (e.g. SparseFeatures())")
        if not self.effective_alpha > 0:
            raise InputError("alpha must be > 0 (it sets the learning rate 1/(alpha(t0+t)))")
        if not 0.0 <= self.l1_ratio <= 1.0:
            raise InputError("l1_ratio must be in [0, 1]")
        if self.schedule not in ("auto", "local", "global"):
            raise InputError("schedule must be 'auto', 'local' or 'global'")
        if self.schedule == "local" and not self.features.sparse_output:
            raise InputError("schedule='local' needs sparse features")
        if self.t0 is not None and not self.t0 > 0:
            raise InputError("t0 must be > 0 (or None to calibrate it)")
        if self.average_start < 0 or self.calibration_samples < 1 or self.query_batch < 1:
            raise InputError("average_start must be >= 0, calibration_samples and "
                             "query_batch >= 1")

    # ---- state ---------------------------------------------------------------------------
    query_only_ = False  # loaded from a query-only file (.hmap): queries, no training

    @property
    def is_fitted(self) -> bool:
        return hasattr(self, "sgd_")

    def reset(self) -> HilbertMap:
        """Forget all learned weights (keeps the features and t0)."""
        self.__dict__.pop("sgd_", None)
        return self

    def _ensure_state(self, n_features: int) -> None:
        if not self.is_fitted:
            self.sgd_ = SGDState.zeros(n_features)
            self._rng = np.random.default_rng(self.random_state)
        else:
            self.sgd_.grow(n_features)

    @property
    def coef_(self) -> np.ndarray:
        """The weights queries use (averaged when ``average``)."""
        if not self.is_fitted:
            raise NotFittedError("HilbertMap is not fitted; call partial_fit or fit first")
        return self.sgd_.average if self.average else self.sgd_.weights

    @property
    def intercept_(self) -> float:
        return float(self.sgd_.counters[1]) if self.is_fitted else 0.0

    @property
    def n_updates_(self) -> int:
        """Number of SGD steps taken (samples processed, all passes)."""
        return int(self.sgd_.counters[0]) if self.is_fitted else 0

    # ---- training ------------------------------------------------------------------------
    def featurize(
        self,
        X: np.ndarray,
        covariances: np.ndarray | None = None,
        gaussian_method: str = "exact",
        allocate: bool = True,
    ) -> np.ndarray | sp.csr_matrix:
        """Features of training points (or of Gaussian inputs when ``covariances`` given)."""
        X = self._local(as_points(X, self.features.dim_ if self.features.is_fitted
                                  else None))
        if covariances is not None:
            covs = as_covariances(covariances, len(X), X.shape[1])
            return self.features.transform_gaussian(
                X,
                covs,
                method=gaussian_method,
                allocate=allocate,
                random_state=self._feature_rng(),
            )
        return self.features.transform_fit(X) if allocate else self.features.transform(X)

    def _local(self, X: np.ndarray) -> np.ndarray:
        """Validated points in the features' local frame (``Features.local``)."""
        return self.features.local(X)

    def _feature_rng(self) -> np.random.Generator:
        if not hasattr(self, "_frng"):
            self._frng = np.random.default_rng(
                None if self.random_state is None else self.random_state + 1
            )
        return self._frng

    def partial_fit(
        self,
        X: np.ndarray,
        y: np.ndarray,
        sample_weight: np.ndarray | None = None,
        covariances: np.ndarray | None = None,
        gaussian_method: str = "exact",
    ) -> HilbertMap:
        """One SGD pass over this batch (e.g. one scan's samples), in a shuffled order.

        With ``covariances`` ``(N, D, D)`` each point is a Gaussian and its expected features
        are used (``gaussian_method``: exact | quadrature | monte_carlo).
        """
        X = as_points(X, self.features.dim_ if self.features.is_fitted else None)
        y = as_labels(y, len(X))
        sw = as_weights(sample_weight, len(X))
        if len(X) == 0:
            raise InputError("partial_fit got an empty batch")
        if covariances is not None:
            phi = self.featurize(X, covariances, gaussian_method)
        else:  # the per-scan hot path: points validated once, no SciPy matrix per call
            phi = self.features.training_rows(self._local(X))
        return self.partial_fit_features(phi, y, sw)

    def partial_fit_features(
        self,
        phi: np.ndarray | sp.csr_matrix | FeatureRows,
        y: np.ndarray,
        sample_weight: np.ndarray,
        passes: int = 1,
    ) -> HilbertMap:
        """SGD passes over precomputed feature rows (``featurize`` output) — the hot loop."""
        self._validate_params()
        if self.query_only_:
            raise InputError("a query-only map (.hmap) cannot be trained: its SGD state "
                             "was left out; keep training the run's map.npz")
        warn_if_interpreted("Hilbert map SGD")
        if sp.issparse(phi):
            phi = FeatureRows.of_csr(phi)
        n, n_features = ((phi.n_rows, phi.n_features) if isinstance(phi, FeatureRows)
                         else phi.shape)
        if n == 0:
            raise InputError("partial_fit got an empty batch")
        self._ensure_state(n_features)
        if self._t0 is None:
            self._calibrate_t0(phi, y, sample_weight)
        for _ in range(passes):
            order = self._rng.permutation(n).astype(np.int64)
            self._run(phi, y, sample_weight, order)
        return self

    def rewarm(self, phi: np.ndarray | sp.csr_matrix, clock: float | np.ndarray) -> None:
        """Restart the learning-rate clock of the weights ``phi`` touches at most at
        ``clock`` (local schedule; one per row of ``phi`` or one for all: a weight takes
        the smallest of the rows that touch it), so corrected data can move weights
        learnt long ago; with the global schedule the shared clock is wound back to the
        smallest the same way."""
        if not self.is_fitted:
            return
        self._ensure_state(phi.shape[1])  # corrected data may reach new lattice cells
        st = self.sgd_
        if self.uses_local_clock and sp.issparse(phi):
            clock = np.asarray(clock, np.float64)
            if clock.ndim:  # each stored entry takes its row's clock
                clock = clock[np.repeat(np.arange(phi.shape[0]), np.diff(phi.indptr))]
            np.minimum.at(st.clock, phi.indices, clock)
        else:
            st.counters[0] = min(st.counters[0], float(np.min(clock)))

    @property
    def _t0(self) -> float | None:
        """``t0``, or the calibrated value once the first batch has set it."""
        return self.t0 if self.t0 is not None else getattr(self, "_t0_calibrated", None)

    def _run(self, phi, y, sw, order, state: SGDState | None = None,
             t0: float | None = None) -> None:
        """One SGD pass over ``phi`` (``FeatureRows`` or dense rows) in ``order``."""
        run_pass(phi, y, sw, order, state if state is not None else self.sgd_,
                 self.effective_alpha, float(self.l1_ratio),
                 float(t0 if t0 is not None else self._t0), self.uses_local_clock,
                 bool(self.average), float(self.average_start), bool(self.fit_intercept))

    def _calibrate_t0(self, phi, y, sw) -> None:
        """t₀ from the first batch (``sgd.calibrate_t0``)."""
        self._t0_calibrated = calibrate_t0(
            phi, y, sw, self.sgd_, self._rng, self.calibration_samples,
            self.effective_alpha, bool(self.average), self._run)

    def fit(
        self,
        X: np.ndarray,
        y: np.ndarray,
        epochs: int = 5,
        sample_weight: np.ndarray | None = None,
        covariances: np.ndarray | None = None,
        gaussian_method: str = "exact",
    ) -> HilbertMap:
        """Multi-pass ("batch") SGD from scratch: ``epochs`` shuffled passes over all data."""
        if epochs < 1:
            raise InputError("epochs must be >= 1")
        X = as_points(X)
        y = as_labels(y, len(X))
        sw = as_weights(sample_weight, len(X))
        if len(X) == 0:
            raise InputError("fit got an empty batch")
        self.reset()
        phi = self.featurize(X, covariances, gaussian_method)
        return self.partial_fit_features(phi, y, sw, passes=epochs)

    # ---- queries -------------------------------------------------------------------------
    def log_odds(self, X: np.ndarray, covariances: np.ndarray | None = None,
                 gaussian_method: str = "exact") -> np.ndarray:
        """wᵀΦ(x) + b for each query point: ``(N,)``. Zero (p = 0.5) far from any data.

        With ``covariances`` ``(N, D, D)`` (or one ``(D, D)`` for all) each query is a
        Gaussian N(x, Σ) and the answer is wᵀE[Φ(x)] + b, the expected log-odds (closed
        form for Fourier / Nyström / tiled Nyström, quadrature for the sparse lattice):
        the map as seen from an uncertain position, blurred by the same kernel mean map
        that distribution inputs train with.
        """
        w = self.coef_
        X = self._local(as_points(X, self.features.dim_))
        if covariances is not None:
            covariances = as_covariances(covariances, len(X), X.shape[1])
        b = self.intercept_
        touched = self.known_features_ if b != 0.0 else None
        out = np.empty(len(X))
        step = self._batch_rows()
        for s in range(0, len(X), step):
            xs = X[s : s + step]
            if covariances is None:
                out[s : s + step] = self.features.dot(xs, w)
                if touched is not None:
                    out[s : s + step] += b * self.features.known(xs, touched)
                else:
                    out[s : s + step] += b
                continue
            phi = self.features.transform_gaussian(xs, covariances[s : s + step],
                                                   method=gaussian_method,
                                                   random_state=self._feature_rng())
            n = min(phi.shape[1], len(w))  # weights past either end count as zero
            out[s : s + step] = np.asarray(phi[:, :n] @ w[:n]).ravel()
            if touched is not None and sp.issparse(phi):
                reach = abs(phi[:, :n]) @ touched[:n].astype(np.float64) > 0.0
                out[s : s + step] += b * np.asarray(reach).ravel()
            else:  # dense features reach every point
                out[s : s + step] += b
        return out

    @property
    def known_features_(self) -> np.ndarray:
        """Which features training data has touched (``(n_features,)`` bool): SGD advances a
        feature's clock whenever a sample reaches it. The intercept b applies only where a
        point reaches one of them, so unexplored space answers 0.5, not σ(b)."""
        return self.sgd_.clock > 0.0

    def _batch_rows(self) -> int:
        """Query rows per batch: ``query_batch``, fewer for dense features (~128 MB each)."""
        if self.features.sparse_output:
            return self.query_batch
        return max(64, min(self.query_batch, (1 << 24) // max(self.features.n_features_, 1)))

    decision_function = log_odds

    def occupancy(self, X: np.ndarray, covariances: np.ndarray | None = None,
                  gaussian_method: str = "exact") -> np.ndarray:
        """Probability that each point is occupied: ``(N,)``; with ``covariances``, the
        predictive occupancy σ(wᵀE[Φ(x)] + b) of Gaussian queries (see ``log_odds``)."""
        return sigmoid(self.log_odds(X, covariances, gaussian_method))

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """Columns (free, occupied), as scikit-learn classifiers: ``(N, 2)``."""
        p = self.occupancy(X)
        return np.column_stack([1.0 - p, p])

    def gradient(self, X: np.ndarray) -> np.ndarray:
        """∂p/∂x, the spatial gradient of the occupancy probability: ``(N, D)`` per metre."""
        p = self.occupancy(X)
        return (p * (1 - p))[:, None] * self.log_odds_gradient(X)

    def log_odds_gradient(self, X: np.ndarray) -> np.ndarray:
        """∂f/∂x, the spatial gradient of the log-odds: ``(N, D)`` per metre (the
        intercept is constant, so it does not enter)."""
        X = as_points(X, self.features.dim_)
        ww = self.coef_[: self.features.n_features_]
        out = np.empty_like(X)
        step = self._batch_rows()
        for s in range(0, len(X), step):
            out[s : s + step] = self.features.gradient_dot(self._local(X[s : s + step]), ww)
        return out

    def objective(self, X: np.ndarray, y: np.ndarray) -> float:
        """The objective SGD minimises, per sample, on the given data (eq. 20 / N).

        The regulariser is charged once per sample that touches a weight, as the SGD step
        applies it: for dense features that is the usual α R(w); for sparse features each
        weight's penalty is weighted by the fraction of samples in its support.
        """
        X = as_points(X, self.features.dim_)
        y = as_labels(y, len(X))
        w = self.coef_
        phi = self.features.transform(self._local(X))
        f = np.asarray(phi @ w[: phi.shape[1]]).ravel() + self.intercept_
        if sp.issparse(phi):
            touch = np.bincount(phi.indices, minlength=phi.shape[1]) / len(X)
        else:
            touch = np.ones(phi.shape[1])
        return logistic_objective(f, y, w[: phi.shape[1]], self.effective_alpha, self.l1_ratio,
                                  touch)

    # ---- persistence ---------------------------------------------------------------------
    def hyper_parameters(self) -> dict[str, Any]:
        """The constructor parameters other than ``features`` (as map files store them)."""
        return {k: v for k, v in self.get_params(deep=False).items() if k != "features"}

    def save(self, path: str | Path, extra: dict[str, Any] | None = None) -> None:
        """Write everything needed to query (and keep training) the map to an ``.npz``."""
        if not self.is_fitted:
            raise NotFittedError("cannot save an unfitted HilbertMap")
        arrays: dict[str, Any] = {
            f"features.{k}": np.asarray(v) for k, v in self.features.full_state().items()
        }
        for name, value in self.sgd_.arrays().items():
            arrays[f"sgd.{SGD_FILE_KEYS[name]}"] = value
        meta = {
                        "feature_kind": self.features.kind,
            "hyper_parameters": self.hyper_parameters(),
            "t0": self._t0,
            "rng_state": self._rng.bit_generator.state,
            "extra": extra or {},
        }
        write_map_file(path, arrays, meta)


def load_map(path: str | Path) -> HilbertMap:
    """Read a map written by ``HilbertMap.save``; queries answer bit-identically."""
    data, meta = read_map_file(path)
    try:
        return _map_from_arrays(data, meta)
    except SlamHilbertError:
        raise
    except Exception as exc:  # arrays missing or of the wrong shape
        raise SlamHilbertError(f"{path}: damaged map file ({type(exc).__name__}: {exc})"
                               ) from exc


def _map_from_arrays(data: dict[str, np.ndarray], meta: dict[str, Any]) -> HilbertMap:
    if meta.get("layout") == QUERY_ONLY:
        fstate, sgd = read_compact_state(data, meta)
        hmap = HilbertMap(FEATURE_CLASSES[meta["feature_kind"]].restored(fstate),
                          **meta["hyper_parameters"])
        hmap.sgd_, hmap.query_only_ = sgd, True
        hmap.map_metadata_ = meta.get("extra", {})
        return hmap
    fstate = {k.split(".", 1)[1]: v for k, v in data.items() if k.startswith("features.")}
    features = FEATURE_CLASSES[meta["feature_kind"]].restored(fstate)
    hmap = HilbertMap(features, **meta["hyper_parameters"])
    hmap.sgd_ = SGDState.from_arrays({name: data[f"sgd.{key}"]
                                      for name, key in SGD_FILE_KEYS.items()})
    hmap._rng = np.random.default_rng(hmap.random_state)
    if "rng_state" in meta:
        hmap._rng.bit_generator.state = meta["rng_state"]
    if meta.get("t0") is not None:
        hmap._t0_calibrated = float(meta["t0"])
    hmap.map_metadata_ = meta.get("extra", {})
    return hmap
