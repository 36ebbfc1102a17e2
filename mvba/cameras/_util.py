"""Numerical helpers shared by the camera models (numpy only, no mvba imports above errors).

Everything here is vectorised over a flat leading dimension; the public boundary in `base.py`
checks shapes and finiteness once, so these helpers assume clean float64 input.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

# Below this angle (rad) the smooth functions theta/sin(theta), sin(theta)/theta and
# (cos - theta/sin)/sin^2 are evaluated by their Taylor series: the truncation error there is
# < 1e-14 relative and the direct formulas lose digits to cancellation only below it.
SERIES_THRESHOLD = 0.05


def theta_over_sin(theta: np.ndarray, sin_theta: np.ndarray) -> np.ndarray:
    """theta / sin(theta), exact (series) near theta = 0; `sin_theta` is the caller's sin."""
    t2 = theta * theta
    series = 1.0 + t2 * (1.0 / 6.0 + t2 * (7.0 / 360.0 + t2 * (31.0 / 15120.0
                                                              + t2 * (127.0 / 604800.0))))
    small = theta < SERIES_THRESHOLD
    with np.errstate(divide="ignore", invalid="ignore"):
        direct = theta / np.where(small, 1.0, sin_theta)
    return np.where(small, series, direct)


def sin_over_theta(theta: np.ndarray) -> np.ndarray:
    """sin(theta) / theta, exact (series) near theta = 0."""
    t2 = theta * theta
    series = 1.0 - t2 * (1.0 / 6.0 - t2 * (1.0 / 120.0 - t2 * (1.0 / 5040.0
                                                              - t2 * (1.0 / 362880.0))))
    small = theta < SERIES_THRESHOLD
    with np.errstate(divide="ignore", invalid="ignore"):
        direct = np.sin(theta) / np.where(small, 1.0, theta)
    return np.where(small, series, direct)


def cos_minus_theta_over_sin_div_sin2(theta: np.ndarray, sin_theta: np.ndarray,
                                      cos_theta: np.ndarray) -> np.ndarray:
    """A(theta) = (cos - theta/sin) / sin^2 = (sin cos - theta) / sin^3, limit -2/3 at 0.

    Series: -2/3 - t^2/5 - 17 t^4/420 - 29 t^6/4200 - 1181 t^8/1108800 (derived with exact
    rational power-series arithmetic).
    """
    t2 = theta * theta
    series = -(2.0 / 3.0 + t2 * (1.0 / 5.0 + t2 * (17.0 / 420.0
                                                   + t2 * (29.0 / 4200.0
                                                           + t2 * (1181.0 / 1108800.0)))))
    small = theta < SERIES_THRESHOLD
    s = np.where(small, 1.0, sin_theta)
    with np.errstate(divide="ignore", invalid="ignore"):
        direct = (s * cos_theta - theta) / (s * s * s)
    return np.where(small, series, direct)


def solve_increasing(fun: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
                     target: np.ndarray, upper: float, t0: np.ndarray,
                     max_iter: int = 100) -> np.ndarray:
    """Solve fun(t)[0] = target for t in [0, upper], fun increasing there with fun(0) = 0.

    Safeguarded Newton: a bracket [lo, hi] is kept for every element; a Newton step that leaves
    it (or meets a non-positive derivative) is replaced by bisection. Converges quadratically
    from the usual initial guess and never diverges. `target` must lie in [0, fun(upper)].
    """
    lo = np.zeros_like(target)
    hi = np.full_like(target, upper)
    t = np.clip(t0, lo, hi)
    for _ in range(max_iter):
        g, dg = fun(t)
        f = g - target
        above = f > 0.0
        hi = np.where(above, t, hi)
        lo = np.where(above, lo, t)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_new = t - f / dg
        ok = (dg > 0.0) & (t_new >= lo) & (t_new <= hi)
        t_new = np.where(ok, t_new, 0.5 * (lo + hi))
        step = np.abs(t_new - t)
        t = t_new
        # a few ulps: Newton may alternate between neighbouring floats at the root
        if np.all(step <= 1e-15 * np.maximum(1.0, np.abs(t))):
            break
    return t


def first_nonpositive(dfun: Callable[[np.ndarray], np.ndarray], upper: float,
                      samples: int = 8193) -> float:
    """Smallest t in (0, upper] with dfun(t) <= 0, or `upper` if dfun stays positive.

    `dfun` is the derivative of a radial mapping (positive at 0); it is sampled on a fine grid
    and the first sign change is refined by bisection to machine precision.
    """
    grid = np.linspace(0.0, upper, samples)
    values = dfun(grid)
    bad = np.nonzero(~(values > 0.0))[0]
    if bad.size == 0:
        return float(upper)
    i = int(bad[0])
    if i == 0:
        return 0.0
    lo, hi = float(grid[i - 1]), float(grid[i])
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            break
        if dfun(np.array([mid]))[0] > 0.0:
            lo = mid
        else:
            hi = mid
    return lo


def unified_alpha_weight(alpha: float) -> float:
    """w = alpha / (1 - alpha) for alpha <= 0.5, else (1 - alpha) / alpha: the term of the
    unified models' projection domain (EUCM, double sphere; alpha in [0, 1))."""
    return alpha / (1.0 - alpha) if alpha <= 0.5 else (1.0 - alpha) / alpha


def check_alpha(model: str, alpha: float, error: type) -> None:
    """`error` (a CameraConfigError) unless the unified models' alpha lies in [0, 1]."""
    if not 0.0 <= alpha <= 1.0:
        raise error(f"{model}: alpha must lie in [0, 1], got {alpha!r}")


def unified_jacobians(fx: float, fy: float, x: np.ndarray, y: np.ndarray, inv: np.ndarray,
                      dden_dray: np.ndarray, dden_dparams: tuple[np.ndarray, np.ndarray]
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of the unified models' pixel ``(fx x / den + cx, fy y / den + cy)``: d pixel /
    d ray (n, 2, 3) and d pixel / d [fx, fy, cx, cy, p4, p5] (n, 2, 6), from ``inv = 1 / den``
    (n,), d den / d ray (n, 3) and d den / d (p4, p5) (two (n,) arrays)."""
    n = len(x)
    inv2 = inv * inv
    d_ray = np.empty((n, 2, 3))
    d_ray[:, 0, :] = -(fx * x * inv2)[:, None] * dden_dray
    d_ray[:, 1, :] = -(fy * y * inv2)[:, None] * dden_dray
    d_ray[:, 0, 0] += fx * inv
    d_ray[:, 1, 1] += fy * inv
    d_par = np.zeros((n, 2, 6))
    d_par[:, 0, 0] = x * inv
    d_par[:, 1, 1] = y * inv
    d_par[:, 0, 2] = 1.0
    d_par[:, 1, 3] = 1.0
    for j, dd in ((4, dden_dparams[0]), (5, dden_dparams[1])):
        d_par[:, 0, j] = -fx * x * inv2 * dd
        d_par[:, 1, j] = -fy * y * inv2 * dd
    return d_ray, d_par
