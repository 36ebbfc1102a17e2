"""Numeric helpers shared by the tests."""
from __future__ import annotations

import numpy as np


def numeric_jacobian(f, k: int, h: float = 1e-6) -> np.ndarray:
    """Central differences of f (R^k -> (..., m)) at 0: (..., m, k)."""
    cols = []
    for i in range(k):
        e = np.zeros(k)
        e[i] = h
        cols.append((f(e) - f(-e)) / (2 * h))
    return np.stack(cols, axis=-1)
