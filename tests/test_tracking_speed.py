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


def test_essential_8pt_minimal_samples_qr_equals_svd():
    """The minimal-sample null vector (QR of A^T) gives the SVD's essential matrices."""
    from mvba.tracking.twoview import essential_8pt, sampson_sphere

    rng = np.random.default_rng(5)
    X = rng.normal(size=(64, 3)) + [0.0, 0.0, 6.0]
    a = 0.1
    R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    t = np.array([0.3, -0.1, 0.05])
    f1 = X / np.linalg.norm(X, axis=1, keepdims=True)
    x2 = X @ R.T + t
    f2 = x2 / np.linalg.norm(x2, axis=1, keepdims=True)
    f2n = f2 + 1e-3 * rng.normal(size=f2.shape)
    f2n /= np.linalg.norm(f2n, axis=1, keepdims=True)
    idx = rng.integers(0, 64, size=(200, 8))
    E = essential_8pt(f1[idx], f2n[idx])
    A = (f2n[idx][..., :, :, None] * f1[idx][..., :, None, :]).reshape(200, 8, 9)
    e = np.linalg.svd(A, full_matrices=True)[2][..., -1, :].reshape(200, 3, 3)
    U, _, Vt = np.linalg.svd(e)
    E_svd = (U * np.array([1.0, 1.0, 0.0])) @ Vt
    distinct = np.array([len(set(i)) == 8 for i in idx])
    sign = np.sign((E * E_svd).sum(axis=(1, 2)))[:, None, None]
    assert np.abs(E - sign * E_svd)[distinct].max() < 1e-8
    # exact correspondences: the true E explains every ray pair
    E0 = essential_8pt(f1[None, :8], f2[None, :8])[0]
    assert sampson_sphere(E0, f1, f2).max() < 1e-9
