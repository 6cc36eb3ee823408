"""AUC regression guards: fixed seeds, thresholds from tests/auc_baselines.json.

Simulated cases score maps against the simulator's true geometry; the Intel case uses
the paper's held-out protocol (skipped without the public logs). A deliberately broken
model (shuffled labels) must fail the same check.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from slam_hilbert.evaluation.protocols import (
    campus_quick_aucs,
    grid_auc,
    hilbert_auc,
    intel_quick_auc,
    noisy_input_aucs,
    simulated_split,
)

BASELINES = json.loads((Path(__file__).parent / "auc_baselines.json").read_text())["cases"]


def passes(case: str, auc: float) -> bool:
    b = BASELINES[case]
    return auc >= b["measured"] - b["tolerance"]


@pytest.fixture(scope="module")
def sim():
    return simulated_split(seed=0)


@pytest.mark.parametrize("kind", ["sparse", "fourier", "nystroem", "nystroem_tiled"])
def test_hilbert_maps_on_the_simulated_world(sim, kind):
    auc = hilbert_auc(*sim, kind)
    assert passes(f"sim_{kind}", auc), f"{kind}: AUC {auc:.4f} below its baseline"


def test_count_grid_on_the_simulated_world(sim):
    assert passes("sim_count_grid_0.1m", grid_auc(*sim))


def test_a_broken_model_fails_the_guard(sim):
    broken = hilbert_auc(*sim, "sparse", shuffle_labels=True)
    assert not passes("sim_sparse", broken)
    assert broken < 0.6


@pytest.mark.realdata
def test_intel_quick(shared_data):
    auc = intel_quick_auc()
    assert auc is not None and passes("intel_quick_sparse", auc), auc


@pytest.mark.realdata
def test_campus_sparse_outdoor_setting_beats_every_count_grid(shared_data):
    """75% of every scan removed: the learnt intercept (prior occupancy) keeps the map
    ahead of the best sample-count grid by at least 0.01 AUC on the held-out beams."""
    aucs = campus_quick_aucs()
    assert aucs is not None
    hilbert = aucs.pop("sparse_intercept")
    assert passes("campus_quick_sparse_intercept", hilbert), hilbert
    assert hilbert >= max(aucs.values()) + 0.01, (hilbert, aucs)


def test_gaussian_inputs_pay_under_large_position_noise():
    """σ = 0.4 m position noise, tiled Nyström: Gaussian inputs N(x, σ² I) beat the same
    noisy points (the winning configuration of experiments/uncertainty.py)."""
    aucs = noisy_input_aucs(sigma=0.4, seed=0)
    assert passes("sim_noisy_0.4_nystroem_tiled_gaussian", aucs["gaussian"]), aucs
    assert aucs["gaussian"] >= aucs["points"] + 0.005, aucs
