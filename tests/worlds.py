"""Small synthetic labelled worlds for unit tests."""

from __future__ import annotations

import numpy as np


def disc_world(n: int, seed: int, radius: float = 2.0):
    """Points in a 10 m square labelled by a disc obstacle of ``radius`` at the origin."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-5, 5, (n, 2))
    y = (np.hypot(X[:, 0], X[:, 1]) < radius).astype(float)
    return X, y
