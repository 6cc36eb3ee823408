"""Print the current AUC of every regression case beside its stored baseline.

    python experiments/auc_report.py
"""

from __future__ import annotations

import json
from pathlib import Path

from slam_hilbert.evaluation.protocols import (
    grid_auc,
    hilbert_auc,
    intel_quick_auc,
    simulated_split,
)

TESTS = Path(__file__).resolve().parent.parent / "tests"


def main() -> None:
    base = json.loads((TESTS / "auc_baselines.json").read_text())
    sim = simulated_split(seed=0)
    now = {f"sim_{k}": hilbert_auc(*sim, k) for k in ("sparse", "fourier", "nystroem")}
    now["sim_count_grid_0.1m"] = grid_auc(*sim)
    now["intel_quick_sparse"] = intel_quick_auc()
    print(f"baselines measured at {base['measured_at_commit']}")
    print(f"{'case':<24}{'baseline':>10}{'threshold':>11}{'now':>10}")
    for case, b in base["cases"].items():
        v = now.get(case)
        cur = "skipped" if v is None else f"{v:.4f}"
        print(f"{case:<24}{b['measured']:>10.4f}{b['measured'] - b['tolerance']:>11.4f}"
              f"{cur:>10}")


if __name__ == "__main__":
    main()
