"""Rotations: unit quaternions, rotation matrices, the SO(3) exponential map and its Jacobians.

Conventions
-----------
- Quaternions are ``[w, x, y, z]`` (scalar first), Hamilton product, ``q1 * q2`` applies ``q2``
  first. ``quat_to_matrix(q)`` is the *active* rotation: ``v' = R v = q * [0, v] * conj(q)``.
- A rotation vector ``omega`` (..., 3) is axis times angle in radians; ``so3_exp(omega)`` is
  Rodrigues' formula, ``so3_log`` returns the vector with ``|omega| <= pi``.
- Jacobians of the exponential map (``theta = |omega|``, ``K = skew(omega)``):
  ``exp(omega + d) ~ exp(omega) exp(Jr(omega) d) ~ exp(Jl(omega) d) exp(omega)``.

Every function vectorises over leading dimensions and raises ValueError on inputs of the
wrong shape or with NaN/inf entries.
"""
from __future__ import annotations

import numpy as np

from mvba.geometry._checks import as_array, safe_unit

__all__ = [
    "quat_normalize", "quat_multiply", "quat_conjugate", "quat_to_matrix", "matrix_to_quat",
    "so3_exp", "so3_log", "quat_exp", "quat_log", "skew",
    "so3_right_jacobian", "so3_left_jacobian",
    "so3_right_jacobian_inverse", "so3_left_jacobian_inverse",
    "GON_PER_RAD", "rotation_angle", "orthonormalize",
]

#: gon per radian (400 gon = 360 deg): rotation errors are stated in gon as in the paper
GON_PER_RAD = 200.0 / np.pi

# Below these angles the closed forms lose digits (or divide by zero); the truncated Taylor
# series used instead are exact to double precision there (next term < 1e-16 relative).
_SMALL_A = 1e-4      # sin(t)/t, (1 - cos t)/t^2: closed forms have no cancellation above this
_SMALL_C = 0.5       # (t - sin t)/t^3 and the inverse-Jacobian coefficient: cancellation below

# (t - sin t)/t^3 = sum_k (-1)^k t^2k / (2k+3)!
_SERIES_C = (1 / 6, -1 / 120, 1 / 5040, -1 / 362880, 1 / 39916800, -1 / 6227020800,
             1 / 1307674368000)
# (1 - (t/2) cot(t/2))/t^2 = sum_n |B_2n| t^(2n-2) / (2n)!  (Bernoulli numbers)
_SERIES_D = (1 / 12, 1 / 720, 1 / 30240, 1 / 1209600, 1 / 47900160, 691 / 1307674368000,
             1 / 74724249600, 3617 / 10670622842880000)


def _horner(coefs, t2: np.ndarray) -> np.ndarray:
    out = np.full_like(t2, coefs[-1])
    for c in coefs[-2::-1]:
        out = out * t2 + c
    return out


# --------------------------------------------------------------------------- coefficients
def _coef_a(t: np.ndarray) -> np.ndarray:
    """sin(t) / t."""
    small = t < _SMALL_A
    ts = np.where(small, 1.0, t)
    t2 = t * t
    return np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(ts) / ts)


def _coef_b(t: np.ndarray) -> np.ndarray:
    """(1 - cos t) / t^2, computed as 2 sin^2(t/2) / t^2 (no cancellation)."""
    small = t < _SMALL_A
    ts = np.where(small, 1.0, t)
    t2 = t * t
    sh = np.sin(0.5 * ts)
    return np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, 2.0 * sh * sh / (ts * ts))


def _coef_c(t: np.ndarray) -> np.ndarray:
    """(t - sin t) / t^3."""
    small = t < _SMALL_C
    ts = np.where(small, 1.0, t)
    return np.where(small, _horner(_SERIES_C, t * t), (ts - np.sin(ts)) / (ts * ts * ts))


def _coef_d(t: np.ndarray) -> np.ndarray:
    """(1 - (t/2) cot(t/2)) / t^2 = 1/t^2 - (1 + cos t) / (2 t sin t); singular at t = 2 pi."""
    small = t < _SMALL_C
    ts = np.where(small, 1.0, t)
    h = 0.5 * ts
    with np.errstate(divide="ignore", invalid="ignore"):
        closed = (1.0 - h * np.cos(h) / np.sin(h)) / (ts * ts)
    return np.where(small, _horner(_SERIES_D, t * t), closed)


# --------------------------------------------------------------------------- quaternions
def quat_normalize(q) -> np.ndarray:
    """Unit quaternion(s) ``q / |q|`` (..., 4); the sign is kept.

    ValueError on a zero quaternion."""
    q = as_array(q, (4,), "quat_normalize(q)")
    return safe_unit(q, "quat_normalize(q)")[0]


def quat_conjugate(q) -> np.ndarray:
    """Conjugate ``[w, -x, -y, -z]`` (..., 4); the inverse rotation for a unit quaternion."""
    q = as_array(q, (4,), "quat_conjugate(q)")
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_multiply(q1, q2) -> np.ndarray:
    """Hamilton product ``q1 * q2`` (..., 4), broadcasting; rotation ``q2`` then ``q1``."""
    q1 = as_array(q1, (4,), "quat_multiply(q1)")
    q2 = as_array(q2, (4,), "quat_multiply(q2)")
    w1, x1, y1, z1 = np.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(q2, -1, 0)
    return np.stack([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ], axis=-1)


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix (..., 3, 3) of quaternion(s) ``[w, x, y, z]`` (..., 4).

    The quaternion need not be exactly unit: it is normalised implicitly (``s = 2 / |q|^2``).
    ValueError on a zero quaternion.
    """
    q = as_array(q, (4,), "quat_to_matrix(q)")
    n2 = np.sum(q * q, axis=-1)
    if np.any(n2 == 0.0):
        raise ValueError("quat_to_matrix(q): cannot convert a zero quaternion")
    s = 2.0 / n2
    w, x, y, z = np.moveaxis(q, -1, 0)
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    r = np.stack([
        1.0 - yy - zz, xy - wz, xz + wy,
        xy + wz, 1.0 - xx - zz, yz - wx,
        xz - wy, yz + wx, 1.0 - xx - yy,
    ], axis=-1)
    return r.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R) -> np.ndarray:
    """Unit quaternion(s) ``[w, x, y, z]`` (..., 4) with ``w >= 0`` of rotation matrices
    (..., 3, 3).

    Shepperd/Markley: of the four candidate columns ``4 q_i q`` (i = w, x, y, z) the one with the
    largest diagonal entry is normalised, so accuracy is uniform (near identity and near pi).
    For a slightly non-orthonormal R the result is the quaternion of a nearby rotation.
    """
    R = as_array(R, (3, 3), "matrix_to_quat(R)")
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    cand = np.stack([
        np.stack([1.0 + tr, r21 - r12, r02 - r20, r10 - r01], axis=-1),
        np.stack([r21 - r12, 1.0 + r00 - r11 - r22, r01 + r10, r02 + r20], axis=-1),
        np.stack([r02 - r20, r01 + r10, 1.0 - r00 + r11 - r22, r12 + r21], axis=-1),
        np.stack([r10 - r01, r02 + r20, r12 + r21, 1.0 - r00 - r11 + r22], axis=-1),
    ], axis=-2)                                                   # (..., 4 candidates, 4)
    pick = np.argmax(np.stack([tr, r00, r11, r22], axis=-1), axis=-1)
    q = np.take_along_axis(cand, pick[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


def rotation_angle(R) -> np.ndarray:
    """Rotation angle(s) (...,) in [0, pi] rad of rotation matrices (..., 3, 3).

    ``atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2)``: accurate to ~1e-16 rad at every angle, where
    ``arccos((tr R - 1) / 2)`` loses ~1e-8 rad near 0. NaN entries give NaN (no ValueError).
    For the angle between two rotations: ``rotation_angle(Ra @ Rb^T)``.
    """
    R = as_array(R, (3, 3), "rotation_angle(R)", finite=False)
    s = 0.5 * np.sqrt((R[..., 2, 1] - R[..., 1, 2]) ** 2 + (R[..., 0, 2] - R[..., 2, 0]) ** 2
                      + (R[..., 1, 0] - R[..., 0, 1]) ** 2)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(s, c)


def orthonormalize(R) -> np.ndarray:
    """Nearest rotation(s) (..., 3, 3) of (..., 3, 3) matrices (SVD projection, det +1).

    Products of rotations accumulate rounding errors (chains of relative motions, repeated
    re-linearisation): project them back. NaN entries give NaN (no ValueError)."""
    R = as_array(R, (3, 3), "orthonormalize(R)", finite=False)
    U, _, Vt = np.linalg.svd(R)
    D = np.ones(R.shape[:-1])
    D[..., -1] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


# --------------------------------------------------------------------------- exp / log
def skew(v) -> np.ndarray:
    """Cross-product matrix (..., 3, 3) of v (..., 3): ``skew(v) @ u == cross(v, u)``."""
    v = as_array(v, (3,), "skew(v)")
    x, y, z = np.moveaxis(v, -1, 0)
    o = np.zeros_like(x)
    return np.stack([o, -z, y, z, o, -x, -y, x, o], axis=-1).reshape(v.shape[:-1] + (3, 3))


def _angle(omega: np.ndarray) -> np.ndarray:
    return np.sqrt(np.sum(omega * omega, axis=-1))


def _poly(omega: np.ndarray, c0: float, c1: np.ndarray, c2: np.ndarray) -> np.ndarray:
    """c0 I + c1 K + c2 K^2 with K = skew(omega), coefficients broadcast over leading dims."""
    k = skew(omega)
    t2 = np.sum(omega * omega, axis=-1)
    # K^2 = omega omega^T - |omega|^2 I (cheaper than a batched matmul)
    out = (c1[..., None, None] * k
           + c2[..., None, None] * (omega[..., :, None] * omega[..., None, :]))
    diag = c0 - c2 * t2
    out[..., 0, 0] += diag
    out[..., 1, 1] += diag
    out[..., 2, 2] += diag
    return out


def so3_exp(omega) -> np.ndarray:
    """Rotation matrix (..., 3, 3) ``exp(skew(omega))`` of rotation vector(s) omega (..., 3), rad.

    Rodrigues' formula ``I + sin(t)/t K + (1 - cos t)/t^2 K^2`` with Taylor series below 1e-4 rad.
    """
    omega = as_array(omega, (3,), "so3_exp(omega)")
    t = _angle(omega)
    return _poly(omega, 1.0, _coef_a(t), _coef_b(t))


def quat_exp(omega) -> np.ndarray:
    """Unit quaternion (..., 4) ``[cos(t/2), sin(t/2) omega / t]`` of rotation vector(s)
    (..., 3)."""
    omega = as_array(omega, (3,), "quat_exp(omega)")
    t = _angle(omega)
    half_sinc = 0.5 * _coef_a(0.5 * t)                            # sin(t/2) / t
    return np.concatenate([np.cos(0.5 * t)[..., None], half_sinc[..., None] * omega], axis=-1)


def quat_log(q) -> np.ndarray:
    """Rotation vector (..., 3), ``|omega| <= pi``, of quaternion(s) (..., 4).

    ``q`` and ``-q`` give the same result (the shortest rotation); q need not be unit.
    Uses ``2 atan2(|v|, |w|)`` (accurate at every angle) and a Taylor series near the identity.
    ValueError on a zero quaternion.
    """
    q = as_array(q, (4,), "quat_log(q)")
    if np.any(np.all(q == 0.0, axis=-1)):
        raise ValueError("quat_log(q): cannot take the log of a zero quaternion")
    q = np.where(q[..., :1] < 0.0, -q, q)
    w = q[..., 0]
    v = q[..., 1:]
    s = np.sqrt(np.sum(v * v, axis=-1))
    small = s < 1e-4 * w                                          # implies w > 0
    ss = np.where(small, 1.0, s)
    ws = np.where(small, w, 1.0)
    r2 = (s / ws) ** 2
    factor = np.where(small, (2.0 / ws) * (1.0 - r2 / 3.0 + r2 * r2 / 5.0),
                      2.0 * np.arctan2(s, w) / ss)
    return factor[..., None] * v


def so3_log(R) -> np.ndarray:
    """Rotation vector(s) (..., 3), ``|omega| <= pi``, of rotation matrices (..., 3, 3).

    Goes through ``matrix_to_quat`` (Shepperd/Markley) and ``quat_log`` (atan2), which stays
    accurate near the identity (Taylor branch) and near pi, where ``arccos((tr R - 1) / 2)`` and
    ``R - R^T`` both lose the axis. At exactly pi either of ``+-omega`` may be returned.
    """
    R = as_array(R, (3, 3), "so3_log(R)")
    return quat_log(matrix_to_quat(R))


# --------------------------------------------------------------------------- Jacobians
def so3_right_jacobian(omega) -> np.ndarray:
    """Right Jacobian Jr (..., 3, 3): ``exp(omega + d) ~ exp(omega) exp(Jr d)``.

    ``Jr = I - (1 - cos t)/t^2 K + (t - sin t)/t^3 K^2``; ``Jr(omega) = Jl(-omega) = Jl(omega)^T``.
    """
    omega = as_array(omega, (3,), "so3_right_jacobian(omega)")
    t = _angle(omega)
    return _poly(omega, 1.0, -_coef_b(t), _coef_c(t))


def so3_left_jacobian(omega) -> np.ndarray:
    """Left Jacobian Jl (..., 3, 3): ``exp(omega + d) ~ exp(Jl d) exp(omega)``.

    ``Jl = I + (1 - cos t)/t^2 K + (t - sin t)/t^3 K^2``; also the ``V`` matrix of the SE(3) exp.
    """
    omega = as_array(omega, (3,), "so3_left_jacobian(omega)")
    t = _angle(omega)
    return _poly(omega, 1.0, _coef_b(t), _coef_c(t))


def so3_right_jacobian_inverse(omega) -> np.ndarray:
    """Inverse of the right Jacobian (..., 3, 3): ``I + K/2 + (1/t^2 - (1+cos t)/(2 t sin t)) K^2``.

    Valid for ``|omega| < 2 pi`` (singular at 2 pi).
    """
    omega = as_array(omega, (3,), "so3_right_jacobian_inverse(omega)")
    t = _angle(omega)
    return _poly(omega, 1.0, np.full_like(t, 0.5), _coef_d(t))


def so3_left_jacobian_inverse(omega) -> np.ndarray:
    """Inverse of the left Jacobian (..., 3, 3): ``I - K/2 + (1/t^2 - (1+cos t)/(2 t sin t)) K^2``.

    Valid for ``|omega| < 2 pi`` (singular at 2 pi).
    """
    omega = as_array(omega, (3,), "so3_left_jacobian_inverse(omega)")
    t = _angle(omega)
    return _poly(omega, 1.0, np.full_like(t, -0.5), _coef_d(t))
