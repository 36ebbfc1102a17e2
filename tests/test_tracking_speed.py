"""The tracker's fast replacements of general numpy routines give the same numbers."""
from __future__ import annotations

import numpy as np

from mvba.tracking.twoview import percentile_linear


def test_percentile_linear_equals_numpy_to_the_bit():
    rng = np.random.default_rng(3)
    for _ in range(3000):
        n = int(rng.integers(1, 400))
        x = rng.standard_exponential(n) * rng.uniform(0.01, 100)
        if rng.random() < 0.3:
            x = np.round(x, 1)                       # ties
        for q in (0, 10, 50, 80, 95, 100):
            assert percentile_linear(x, q) == float(np.percentile(x, q))
    x = np.array([1.0, np.nan, 3.0])
    assert np.isnan(percentile_linear(x, 80)) and np.isnan(np.percentile(x, 80))
