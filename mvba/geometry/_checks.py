"""Input validation shared by the geometry modules (raises ValueError, never asserts)."""
from __future__ import annotations

import numpy as np


def as_array(x, trailing: tuple[int, ...], name: str, *, finite: bool = True) -> np.ndarray:
    """Return `x` as a float64 array whose last dimensions are `trailing`.

    Raises ValueError naming `name` when the shape does not end in `trailing` or (with
    `finite=True`) when any entry is NaN or infinite.
    """
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a numeric array, got {type(x).__name__} "
                         f"({exc})") from None
    k = len(trailing)
    if a.ndim < k or a.shape[a.ndim - k:] != tuple(trailing):
        want = "(..., " + ", ".join(str(t) for t in trailing) + ")"
        raise ValueError(f"{name}: expected an array of shape {want}, got shape {a.shape}")
    if finite and not np.isfinite(a).all():
        raise ValueError(f"{name}: expected finite values, found NaN or infinity")
    return a


def as_vectors(x, name: str, *, finite: bool = True, min_dim: int = 1) -> np.ndarray:
    """Return `x` as a float64 array of shape (..., n) with n >= `min_dim` (any n)."""
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a numeric array, got {type(x).__name__} "
                         f"({exc})") from None
    if a.ndim < 1 or a.shape[-1] < min_dim:
        raise ValueError(f"{name}: expected an array of shape (..., n) with n >= {min_dim}, "
                         f"got shape {a.shape}")
    if finite and not np.isfinite(a).all():
        raise ValueError(f"{name}: expected finite values, found NaN or infinity")
    return a


def safe_unit(a: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Return (a / |a|, |a|) along the last axis; ValueError if any vector has zero length.

    Scales by the largest component first so that neither huge nor tiny vectors over/underflow.
    """
    scale = np.max(np.abs(a), axis=-1, keepdims=True)
    if np.any(scale == 0.0):
        raise ValueError(f"{name}: cannot normalise a zero-length vector")
    b = a / scale
    nb = np.sqrt(np.sum(b * b, axis=-1, keepdims=True))
    return b / nb, (nb * scale)[..., 0]
