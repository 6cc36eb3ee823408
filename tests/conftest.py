"""Shared fixtures: the public-data location and small synthetic worlds."""

from __future__ import annotations

import pytest

from slam_hilbert.evaluation.protocols import data_root


@pytest.fixture(scope="session")
def shared_data():
    """Root of the public logs; skips the test cleanly when they are absent."""
    root = data_root()
    if not (root / "intel" / "intel.gfs.log").exists():
        pytest.skip(f"public logs not found under {root} (set SLAM_HILBERT_DATA)")
    return root
