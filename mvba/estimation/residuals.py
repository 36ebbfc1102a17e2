"""The ray residual of a multi-camera rig (docs/formats.md §1) and its analytic Jacobians.

Shared by resection, forward intersection and bundle adjustment, so it is kept small and exact.

Model, for one observation of homogeneous world point ``X = [X0, Xh]`` (normalised) by camera c
of the rig at frame set t::

    Y = R X0 + t Xh                       # rig frame (R, t = rig_from_world)
    d = R_c Y + t_c Xh                    # camera frame (R_c, t_c = cam_from_rig), a direction
    r = J(m)^T N(d) / sigma               # (2,) whitened residual
    r = W J(m)^T N(d)                     # or: whitened by a 2x2 square-root information W

with ``m`` the observed unit ray (camera frame), ``J(m) = mvba.geometry.null_space(m)`` (3, 2) the
tangent basis of S^2 at ``m``, ``N`` the normalisation and ``sigma`` the ray's angular standard
deviation (rad). ``|r| * sigma = sin(angle(m, d))``. ``W`` (2, 2), ``W^T W = Sigma^-1``, whitens
with the full (anisotropic) tangent-plane covariance ``Sigma`` of the ray in the basis ``J(m)``
(`CameraModel.ray_sqrt_information`); ``sigma`` is the special case ``W = I / sigma``.
The residual is blind to the antipode (``d = -m`` also gives ``r = 0``): callers must check
``cos_angle > 0`` (point in front along the ray) — see `linearize_rays` — or score with
`angular_error`.

Perturbations (all first order at zero, consistent with ``Rigid3.retract`` and
``mvba.geometry.sphere.retract``):

- rig pose, left, in the rig frame: ``rig_from_world <- exp(xi) @ rig_from_world``,
  ``xi = [omega (rad), v (m)]``  ->  ``d_pose`` (N, 2, 6);
- point, reduced coordinates on S^3: ``X <- N(X + J4(X) dx)``, dx (3,) -> ``d_point`` (N, 2, 3);
  ``X`` is normalised first (the residual does not depend on its scale), J4 is taken at N(X);
- camera, left, in the camera frame: ``cam_from_rig <- exp(eta) @ cam_from_rig``  ->  ``d_cam``.

Array arguments broadcast: rotations (3, 3) or (N, 3, 3), translations (3,) or (N, 3), sigma a
scalar or (N,), sqrt_information (N, 2, 2) or (2, 2). Units: metres, radians.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mvba.geometry.sphere import null_space

__all__ = ["predict_directions", "ray_residuals", "linearize_rays", "RayLinearization",
           "angular_error"]


def _normalise_points(X) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim < 1 or X.shape[-1] != 4:
        raise ValueError(f"X: expected homogeneous points of shape (N, 4), got {X.shape}")
    n = np.linalg.norm(X, axis=-1, keepdims=True)
    if np.any(n == 0.0) or not np.isfinite(n).all():
        raise ValueError("X: homogeneous points must be finite and non-zero")
    return X / n


def _mv(M, v):
    """Broadcast matrix-vector product (..., 3, k) x (..., k) -> (..., 3)."""
    return (np.asarray(M, dtype=np.float64) @ np.asarray(v, dtype=np.float64)[..., None])[..., 0]


def _forward(X, R, t, Rc, tc):
    Xn = _normalise_points(X)
    X0, Xh = Xn[..., :3], Xn[..., 3:]
    Y = _mv(R, X0) + np.asarray(t, dtype=np.float64) * Xh          # rig frame
    d = _mv(Rc, Y) + np.asarray(tc, dtype=np.float64) * Xh         # camera frame
    return Xn, Y, d


def predict_directions(X, rig_from_world_R, rig_from_world_t, cam_from_rig_R, cam_from_rig_t):
    """Predicted (unnormalised) ray directions d (N, 3) in the camera frame of points X (N, 4).

    ``d = R_c (R X0 + t Xh) + t_c Xh`` with X spherically normalised first; |d| is the distance
    in units of |X| (not metres) and is 0 only for a finite point at the camera centre.
    """
    return _forward(X, rig_from_world_R, rig_from_world_t, cam_from_rig_R, cam_from_rig_t)[2]


def angular_error(rays, directions) -> np.ndarray:
    """Angle (N,) in [0, pi] rad between observed rays and predicted directions (any norms).

    Exact over the whole sphere (atan2 of |m x d| and m.d); pi for a point behind the camera.
    """
    m = np.asarray(rays, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    return np.arctan2(np.linalg.norm(np.cross(m, d), axis=-1), np.sum(m * d, axis=-1))


def _whiten(v: np.ndarray, sigma, sqrt_information) -> np.ndarray:
    """Rows (..., 2, k) whitened: W @ v with W = `sqrt_information` (..., 2, 2), or v / sigma
    (scalar or (...,)) when it is None (the scalar path keeps its exact arithmetic)."""
    if sqrt_information is None:
        return v / np.asarray(sigma, dtype=np.float64)[..., None, None]
    W = np.asarray(sqrt_information, dtype=np.float64)
    if W.shape[-2:] != (2, 2):
        raise ValueError(f"sqrt_information: expected shape (N, 2, 2), got {W.shape}")
    return W @ v


def ray_residuals(X, rig_from_world_R, rig_from_world_t, cam_from_rig_R, cam_from_rig_t,
                  rays, sigma=1.0, *, sqrt_information=None) -> np.ndarray:
    """Whitened ray residuals r (N, 2) = W J(m)^T N(d) (see the module docstring).

    X (N, 4) homogeneous world points; rays (N, 3) observed unit rays in the camera frame; sigma
    angular std (rad), scalar or (N,) (W = I / sigma); or sqrt_information W (N, 2, 2) in the
    basis J(m), which then replaces sigma. Rotations/translations broadcast ((3, 3) or
    (N, 3, 3)).
    """
    _, _, d = _forward(X, rig_from_world_R, rig_from_world_t, cam_from_rig_R, cam_from_rig_t)
    n = d / np.linalg.norm(d, axis=-1, keepdims=True)
    J = null_space(rays)
    r = (np.swapaxes(J, -1, -2) @ n[..., None])[..., 0]
    return _whiten(r[..., None], sigma, sqrt_information)[..., 0]


@dataclass(frozen=True)
class RayLinearization:
    """Residuals and Jacobians of N observations (all whitened by sigma or W).

    residual (N, 2); d_pose (N, 2, 6) w.r.t. the rig pose twist [omega, v]; d_point (N, 2, 3)
    w.r.t. the reduced coordinates of X on S^3 (None if not requested); d_cam (N, 2, 6) w.r.t. the
    cam_from_rig twist (None if not requested); cos_angle (N,) = m . N(d), negative when the
    point is behind along the observed ray.
    """
    residual: np.ndarray
    d_pose: np.ndarray
    d_point: np.ndarray | None
    d_cam: np.ndarray | None
    cos_angle: np.ndarray


def linearize_rays(X, rig_from_world_R, rig_from_world_t, cam_from_rig_R, cam_from_rig_t,
                   rays, sigma=1.0, *, with_point: bool = True,
                   with_cam: bool = False, sqrt_information=None) -> RayLinearization:
    """Residuals (N, 2) and analytic Jacobians of the ray model at the given values.

    Arguments as `ray_residuals`. Perturbation conventions in the module docstring; Jacobians are
    exact derivatives of `ray_residuals` (checked against central differences in the tests).
    """
    R = np.asarray(rig_from_world_R, dtype=np.float64)
    t = np.asarray(rig_from_world_t, dtype=np.float64)
    Rc = np.asarray(cam_from_rig_R, dtype=np.float64)
    tc = np.asarray(cam_from_rig_t, dtype=np.float64)
    Xn, Y, d = _forward(X, R, t, Rc, tc)
    Xh = Xn[..., 3:]
    nd = np.linalg.norm(d, axis=-1, keepdims=True)
    n = d / nd
    m = np.asarray(rays, dtype=np.float64)
    Jt = np.swapaxes(null_space(m), -1, -2)                            # (N, 2, 3)
    r = (Jt @ n[..., None])[..., 0]                                    # (N, 2), unwhitened
    # dr/dd = J^T (I - n n^T) / |d|, whitened
    if sqrt_information is None:
        s = np.asarray(sigma, dtype=np.float64)[..., None]
        A = (Jt - r[..., :, None] * n[..., None, :]) / (nd * s)[..., None]  # (N, 2, 3)
        r = r / s
    else:
        A = _whiten((Jt - r[..., :, None] * n[..., None, :]) / nd[..., None], 1.0,
                    sqrt_information)
        r = _whiten(r[..., None], 1.0, sqrt_information)[..., 0]
    B = A @ Rc                                                         # dr/dY (N, 2, 3)
    # dY = omega x Y + v Xh  ->  row b: b.(omega x Y) = omega.(Y x b)
    d_omega = np.cross(Y[..., None, :], B)
    d_v = B * Xh[..., None]
    d_pose = np.concatenate([d_omega, d_v], axis=-1)
    d_point = None
    if with_point:
        # dd/dX = [R_c R | R_c t + t_c] (N, 3, 4), then the S^3 tangent basis at N(X)
        M = np.concatenate([Rc @ R, (_mv(Rc, t) + tc)[..., None]], axis=-1)
        d_point = (A @ M) @ null_space(Xn)
    d_cam = None
    if with_cam:
        # dd = eta_omega x d + eta_v Xh
        d_cam = np.concatenate([np.cross(d[..., None, :], A), A * Xh[..., None]], axis=-1)
    cos_angle = np.sum(m * n, axis=-1) / np.linalg.norm(m, axis=-1)
    return RayLinearization(r, d_pose, d_point, d_cam, cos_angle)
