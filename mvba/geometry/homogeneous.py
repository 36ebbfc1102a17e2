"""Homogeneous 3D points ``X = [X0, Xh]`` (..., 4), spherically normalised (|X| = 1, Xh >= 0).

``Xh = 0`` is a point at infinity in direction X0. Euclidean coordinates are in metres.
"""
from __future__ import annotations

import numpy as np

from mvba.geometry._checks import as_array, safe_unit

__all__ = ["normalize_homogeneous", "from_euclidean", "to_euclidean", "from_direction",
           "is_at_infinity"]


def normalize_homogeneous(X) -> np.ndarray:
    """Spherically normalised X (..., 4): unit norm, sign chosen so that Xh >= 0.

    For Xh == 0 exactly (at infinity) the sign is left as given. ValueError on a zero vector.
    """
    X = as_array(X, (4,), "normalize_homogeneous(X)")
    u = safe_unit(X, "normalize_homogeneous(X)")[0]
    return np.where(u[..., 3:] < 0.0, -u, u)


def from_euclidean(P) -> np.ndarray:
    """Normalised homogeneous point(s) (..., 4) ``[P, 1] / |[P, 1]|`` of Euclidean P (..., 3), m."""
    P = as_array(P, (3,), "from_euclidean(P)")
    X = np.concatenate([P, np.ones(P.shape[:-1] + (1,))], axis=-1)
    return safe_unit(X, "from_euclidean(P)")[0]


def to_euclidean(X) -> np.ndarray:
    """Euclidean point(s) (..., 3) ``X0 / Xh`` (m); all three coordinates are +inf where Xh == 0.

    Very small |Xh| may overflow to +-inf without a warning; use `is_at_infinity` to decide
    whether a point should be treated as a direction.
    """
    X = as_array(X, (4,), "to_euclidean(X)")
    xh = X[..., 3:]
    at_inf = xh == 0.0
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        P = X[..., :3] / np.where(at_inf, 1.0, xh)
    return np.where(at_inf, np.inf, P)


def from_direction(d) -> np.ndarray:
    """Point(s) at infinity (..., 4) ``[d / |d|, 0]`` in direction d (..., 3).

    ValueError if d = 0."""
    d = as_array(d, (3,), "from_direction(d)")
    u = safe_unit(d, "from_direction(d)")[0]
    return np.concatenate([u, np.zeros(d.shape[:-1] + (1,))], axis=-1)


def is_at_infinity(X, tol: float = 1e-9) -> np.ndarray:
    """Boolean (...,): ``|Xh| <= tol * |X|`` (scale invariant; tol is |Xh| for a unit X)."""
    X = as_array(X, (4,), "is_at_infinity(X)")
    if not (np.isfinite(tol) and tol >= 0.0):
        raise ValueError(f"is_at_infinity: tol must be a finite number >= 0, got {tol!r}")
    _, norm = safe_unit(X, "is_at_infinity(X)")
    return np.abs(X[..., 3]) <= tol * norm
