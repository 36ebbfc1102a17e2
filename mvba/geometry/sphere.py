"""Reduced coordinates on the unit sphere S^(n-1) (rays: n = 3, homogeneous points: n = 4).

``J(x) = null_space(x)`` (..., n, n-1) is an orthonormal basis of the tangent space at x (the
null space of x^T), taken as the first n-1 columns of the Householder reflection H that maps
x to -s e_n. Its sign is ``s = +1`` for ``x_n >= -1/2`` and ``s = -1`` below, so that

- J is exact (``J^T x = 0``, ``J^T J = I`` to rounding) everywhere, including x = +-e_n
  (``1 + s x_n >= 1/2``: no cancellation);
- J is smooth (C^inf) on ``x_n > -1/2``, a neighbourhood of the closed upper hemisphere:
  every normalised homogeneous point (Xh >= 0, points at infinity Xh = 0 included) and every
  ray within 120 deg of the optical axis. The basis jumps only across the circle x_n = -1/2
  (no continuous tangent frame exists on S^2, so some seam is unavoidable).

Closed form: ``J(x) = [[I - x0 x0^T / (1 + s x_n)], [-s x0^T]]`` with ``x = [x0, x_n]`` unit.
"""
from __future__ import annotations

import numpy as np

from mvba.geometry._checks import as_vectors, safe_unit

__all__ = ["null_space", "retract", "reduce", "normalize"]

_SEAM = -0.5   # x_n below which the reflection towards +e_n is used (s = -1)


def normalize(x) -> np.ndarray:
    """Unit vectors ``x / |x|`` (..., n); the sign is kept. ValueError on a zero vector."""
    x = as_vectors(x, "sphere.normalize(x)")
    return safe_unit(x, "sphere.normalize(x)")[0]


def _null_space_unit(u: np.ndarray) -> np.ndarray:
    n = u.shape[-1]
    xn = u[..., -1]
    s = np.where(xn >= _SEAM, 1.0, -1.0)
    u0 = u[..., :-1]
    top = np.eye(n - 1) - u0[..., :, None] * u0[..., None, :] / (1.0 + s * xn)[..., None, None]
    bottom = -(s[..., None] * u0)[..., None, :]
    return np.concatenate([top, bottom], axis=-2)


def null_space(x) -> np.ndarray:
    """Orthonormal basis J (..., n, n-1) of the null space of x^T for x (..., n), n >= 2.

    x need not be unit (it is normalised first). See the module docstring for the construction,
    its exactness and where it is smooth. ValueError on a zero vector.
    """
    x = as_vectors(x, "sphere.null_space(x)", min_dim=2)
    return _null_space_unit(safe_unit(x, "sphere.null_space(x)")[0])


def retract(x, dx) -> np.ndarray:
    """Unit vector(s) ``N(N(x) + J(x) dx)`` (..., n) for x (..., n) and reduced dx (..., n-1).

    x and dx broadcast. No sign convention is applied to the result (for homogeneous points
    call `normalize_homogeneous` if Xh >= 0 is required).
    """
    x = as_vectors(x, "sphere.retract(x)", min_dim=2)
    dx = as_vectors(dx, "sphere.retract(dx)")
    if dx.shape[-1] != x.shape[-1] - 1:
        raise ValueError(f"sphere.retract: dx must have shape (..., {x.shape[-1] - 1}) for x of "
                         f"shape (..., {x.shape[-1]}), got {dx.shape}")
    u = safe_unit(x, "sphere.retract(x)")[0]
    y = u + (_null_space_unit(u) @ dx[..., None])[..., 0]
    return safe_unit(y, "sphere.retract")[0]


def reduce(x_ref, y) -> np.ndarray:
    """Reduced coordinates (..., n-1) ``J(x_ref)^T N(y)`` of y in the tangent space at x_ref.

    x_ref and y (..., n) broadcast. ``reduce(x, retract(x, dx)) = dx / sqrt(1 + |dx|^2)``
    (so ~dx for small dx); ``reduce(x, x) = 0``. For a ray residual pass the observed ray as
    x_ref and the predicted ray as y.
    """
    x_ref = as_vectors(x_ref, "sphere.reduce(x_ref)", min_dim=2)
    y = as_vectors(y, "sphere.reduce(y)", min_dim=2)
    if y.shape[-1] != x_ref.shape[-1]:
        raise ValueError(f"sphere.reduce: x_ref and y must have the same last dimension, "
                         f"got {x_ref.shape} and {y.shape}")
    J = _null_space_unit(safe_unit(x_ref, "sphere.reduce(x_ref)")[0])
    yu = safe_unit(y, "sphere.reduce(y)")[0]
    return (np.swapaxes(J, -1, -2) @ yu[..., None])[..., 0]
