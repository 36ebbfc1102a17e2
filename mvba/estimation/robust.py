"""Robust weight functions, MSAC scoring and the adaptive RANSAC iteration count.

All functions take *normalised* residuals ``u`` (residual / sigma; for a 2-vector ray residual
the norm of the whitened vector), any shape, and work elementwise. Kernels follow the usual
M-estimator convention: ``rho(u) ~ u^2 / 2`` near zero, weight ``w(u) = rho'(u) / u`` for IRLS
(``w = 1`` near zero). Default tuning constants give 95% efficiency under Gaussian noise.

`squared_loss` is the same family in Ceres' convention, on *squared* residual norms
``s = |r|^2`` (the calibrating BA and the Ceres batch): ``rho(s) ~ s`` near zero and
``rho'(s)`` is the IRLS weight, so ``2 robust_rho(u) = rho(u^2)`` and
``robust_weight(u) = rho'(u^2)`` (tests/test_estimation.py checks both to 1e-14).
"""
from __future__ import annotations

import numpy as np

__all__ = ["huber_weight", "cauchy_weight", "tukey_weight", "huber_rho", "cauchy_rho",
           "tukey_rho", "robust_weight", "robust_rho", "KERNELS", "msac_cost", "inlier_mask",
           "ransac_iterations", "mad_sigma", "squared_loss", "SQUARED_LOSSES"]

HUBER_K = 1.345
CAUCHY_C = 2.3849
TUKEY_C = 4.6851


def huber_weight(u, k: float = HUBER_K) -> np.ndarray:
    """Huber IRLS weight: 1 for |u| <= k, k/|u| beyond."""
    a = np.abs(np.asarray(u, dtype=np.float64))
    return np.where(a <= k, 1.0, k / np.maximum(a, k))


def huber_rho(u, k: float = HUBER_K) -> np.ndarray:
    """Huber loss: u^2/2 for |u| <= k, k|u| - k^2/2 beyond."""
    a = np.abs(np.asarray(u, dtype=np.float64))
    return np.where(a <= k, 0.5 * a * a, k * a - 0.5 * k * k)


def cauchy_weight(u, c: float = CAUCHY_C) -> np.ndarray:
    """Cauchy (Lorentzian) IRLS weight 1 / (1 + (u/c)^2)."""
    z = np.asarray(u, dtype=np.float64) / c
    return 1.0 / (1.0 + z * z)


def cauchy_rho(u, c: float = CAUCHY_C) -> np.ndarray:
    """Cauchy loss (c^2/2) log(1 + (u/c)^2)."""
    z = np.asarray(u, dtype=np.float64) / c
    return 0.5 * c * c * np.log1p(z * z)


def tukey_weight(u, c: float = TUKEY_C) -> np.ndarray:
    """Tukey biweight IRLS weight (1 - (u/c)^2)^2 for |u| < c, 0 beyond (redescending)."""
    z = np.asarray(u, dtype=np.float64) / c
    return np.where(np.abs(z) < 1.0, (1.0 - z * z) ** 2, 0.0)


def tukey_rho(u, c: float = TUKEY_C) -> np.ndarray:
    """Tukey biweight loss (c^2/6)(1 - (1 - (u/c)^2)^3), constant c^2/6 beyond c."""
    z2 = np.minimum((np.asarray(u, dtype=np.float64) / c) ** 2, 1.0)
    return c * c / 6.0 * (1.0 - (1.0 - z2) ** 3)


def _l2_weight(u, k=None):
    return np.ones(np.shape(u))


def _l2_rho(u, k=None):
    u = np.asarray(u, dtype=np.float64)
    return 0.5 * u * u


#: name -> (weight, rho, default constant)
KERNELS = {
    "huber": (huber_weight, huber_rho, HUBER_K),
    "cauchy": (cauchy_weight, cauchy_rho, CAUCHY_C),
    "tukey": (tukey_weight, tukey_rho, TUKEY_C),
    "none": (_l2_weight, _l2_rho, None),
}


def _kernel(name: str):
    try:
        return KERNELS[name]
    except KeyError:
        raise ValueError(f"robust kernel must be one of {sorted(KERNELS)}, got {name!r}") from None


def robust_weight(u, kernel: str = "huber", k: float | None = None) -> np.ndarray:
    """IRLS weight of normalised residuals u with the named kernel ('huber', 'cauchy', 'tukey',
    'none'); k overrides the kernel's tuning constant."""
    w, _, k0 = _kernel(kernel)
    return w(u) if k0 is None else w(u, k0 if k is None else k)


def robust_rho(u, kernel: str = "huber", k: float | None = None) -> np.ndarray:
    """Loss rho(u) of the named kernel (see `robust_weight`)."""
    _, rho, k0 = _kernel(kernel)
    return rho(u) if k0 is None else rho(u, k0 if k is None else k)


#: the names `squared_loss` knows ("none" and "trivial" are the same: no robust loss)
SQUARED_LOSSES = ("none", "trivial", "huber", "cauchy", "soft_l1")


def squared_loss(s: np.ndarray, loss: str, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Ceres' robust loss of squared residual norms `s` (any shape), width `scale` in the
    residual's unit: ``(rho(s), rho'(s))`` with ``rho(s) ~ s`` near 0 (Ceres' HuberLoss,
    CauchyLoss, SoftLOneLoss; "none" / "trivial" or an infinite `scale`: ``(s, 1)``)."""
    if loss in ("none", "trivial") or not np.isfinite(scale):
        return s, np.ones_like(s)
    c = float(scale)
    c2 = c * c
    if loss == "huber":
        root = np.sqrt(np.maximum(s, 1e-300))
        big = s > c2
        return np.where(big, 2.0 * c * root - c2, s), np.where(big, c / root, 1.0)
    if loss == "cauchy":
        return c2 * np.log1p(s / c2), 1.0 / (1.0 + s / c2)
    if loss == "soft_l1":
        root = np.sqrt(1.0 + s / c2)
        return 2.0 * c2 * (root - 1.0), 1.0 / root
    raise ValueError(f"robust loss must be one of {list(SQUARED_LOSSES)}, got {loss!r}")


def msac_cost(err2, threshold2) -> np.ndarray:
    """MSAC cost: sum over the last axis of min(err^2, threshold^2). err2 (..., N) squared errors
    (same units as threshold2); returns (...,). Lower is better."""
    e = np.asarray(err2, dtype=np.float64)
    return np.sum(np.minimum(e, threshold2), axis=-1)


def inlier_mask(err2, threshold2) -> np.ndarray:
    """Boolean mask err^2 < threshold^2 (NaN counts as outlier)."""
    return np.asarray(err2, dtype=np.float64) < threshold2


def ransac_iterations(inlier_ratio: float, sample_size: int, confidence: float = 0.999,
                      min_iterations: int = 1, max_iterations: int = 10_000) -> int:
    """Iterations needed to draw one all-inlier sample with probability `confidence`:
    ``log(1 - confidence) / log(1 - w^s)``, clipped to [min_iterations, max_iterations]."""
    w = float(np.clip(inlier_ratio, 0.0, 1.0))
    p = w ** sample_size
    if p >= 1.0:
        return int(min_iterations)
    if p <= 0.0:
        return int(max_iterations)
    n = np.log(max(1.0 - confidence, 1e-300)) / np.log1p(-p)
    return int(np.clip(np.ceil(n), min_iterations, max_iterations))


def mad_sigma(u, axis=None) -> np.ndarray:
    """Robust scale 1.4826 * median(|u|) (for zero-centred residuals); NaNs ignored."""
    return 1.4826 * np.nanmedian(np.abs(np.asarray(u, dtype=np.float64)), axis=axis)
