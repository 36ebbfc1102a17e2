"""Residual blocks that mvba adds to the Ceres problem of pycolmap's bundle adjuster.

pycolmap builds the reprojection residuals of every observation in the reconstruction's tracks
(its C++ cost functions, COLMAP's camera models: x/z projection, so rays within
`HandoverOptions.max_ray_angle_deg` only). In the same `pyceres.Problem` mvba adds

- `WideRayCost`: one observation beyond that limit (up to and beyond 90 deg), projected with
  mvba's own camera model (which holds the whole field of view), on the same parameter blocks
  (point, frame's ``rig_from_world``, camera's ``sensor_from_rig``, camera parameters);
- `IntrinsicsPriorCost`, `SensorPriorCost`: the calibration prior (rig.yaml's ``sigma`` blocks)
  as a-priori observations ``s0 (x - x_calib) / sigma`` (pixel units, like the reprojections).

Parameter blocks are pycolmap's: a point ``xyz`` (3), a pose ``[qx qy qz qw tx ty tz]`` (7,
quaternion manifold: ``q' = exp(delta) q`` on the left), camera parameters in COLMAP's pixel
convention. Jacobians are analytic w.r.t. the ambient parameters: for a quaternion the left
rotation increment ``omega = G(q) dq`` (`quaternion_left_jacobian`) on the tangent space.
Python costs are evaluated per call (~10-30 us); only the few wide observations and the priors
use them.
"""
from __future__ import annotations

import math

import numpy as np
import pyceres

__all__ = ["quaternion_left_jacobian", "quat_matrix", "CameraCache", "WideRayCost",
           "HomogeneousRayCost",
           "IntrinsicsPriorCost", "SensorPriorCost", "fisheye_scalar", "double_sphere_scalar"]


def quat_matrix(q) -> np.ndarray:
    """Rotation matrix (3,3) of a unit quaternion ``[x, y, z, w]`` (COLMAP/Eigen order)."""
    x, y, z, w = (float(v) for v in q)
    n = 1.0 / (x * x + y * y + z * z + w * w)
    x2, y2, z2 = 2 * x * n, 2 * y * n, 2 * z * n
    return np.array([
        [1 - y * y2 - z * z2, x * y2 - w * z2, x * z2 + w * y2],
        [x * y2 + w * z2, 1 - x * x2 - z * z2, y * z2 - w * x2],
        [x * z2 - w * y2, y * z2 + w * x2, 1 - x * x2 - y * y2]])


def quaternion_left_jacobian(q) -> np.ndarray:
    """G (3,4): the left rotation increment ``omega`` (``R' = exp(omega) R``) of a change ``dq``
    of the unit quaternion ``q = [x, y, z, w]`` tangent to the unit sphere:
    ``omega = 2 vec(dq q*) = 2 (w I + [v]x) dq_v - 2 v dq_w`` (G q = 0)."""
    x, y, z, w = (2.0 * float(v) for v in q)
    return np.array([[w, -z, y, -x], [z, w, -x, -y], [-y, x, w, -z]])


def _skew(v) -> np.ndarray:
    x, y, z = (float(a) for a in v)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


class CameraCache:
    """mvba camera of one rig camera at the current COLMAP-convention parameters (rebuilt only
    when they change: all wide observations of a camera share one evaluation point)."""

    def __init__(self, camera):
        self.camera = camera
        self.key = camera.colmap_params().tobytes()

    def at(self, colmap_params: np.ndarray):
        key = colmap_params.tobytes()
        if key != self.key:
            self.camera = type(self.camera).from_colmap_params(
                self.camera.width, self.camera.height, np.array(colmap_params),
                self.camera.max_ray_angle)
            self.key = key
        return self.camera


def _fisheye(p, x: float, y: float, z: float):
    """OPENCV_FISHEYE in plain floats (`p`: 8 floats, mvba convention) of a ray away from the
    axis: (u, v, d pixel / d ray rows (2 x 3), d pixel / d params rows (2 x 8)) or None where
    sin theta < 1e-3."""
    fx, fy, cx, cy, k1, k2, k3, k4 = p
    rho = math.hypot(x, y)
    R = math.sqrt(rho * rho + z * z)
    sin_t = rho / R
    if sin_t < 1e-3:
        return None
    cos_t = z / R
    th = math.atan2(rho, z)
    t2 = th * th
    P = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
    dP = k1 + t2 * (2.0 * k2 + t2 * (3.0 * k3 + t2 * (4.0 * k4)))
    S = th / sin_t
    m = P * S / R
    h = (P * (cos_t - S) / (sin_t * sin_t) + 2.0 * dP * cos_t * S * S) / (R * R * R)
    mz = -(P + 2.0 * t2 * dP) / (R * R)
    base = S / R
    a, b = fx * x * base, fy * y * base
    t4 = t2 * t2
    return (fx * m * x + cx, fy * m * y + cy,
            ((fx * (m + h * x * x), fx * h * x * y, fx * mz * x),
             (fy * h * x * y, fy * (m + h * y * y), fy * mz * y)),
            ((m * x, 0.0, 1.0, 0.0, a * t2, a * t4, a * t4 * t2, a * t4 * t4),
             (0.0, m * y, 0.0, 1.0, b * t2, b * t4, b * t4 * t2, b * t4 * t4)))


def fisheye_scalar(params, X):
    """`_fisheye` as arrays: (pixel (2,), d pixel / d ray (2,3), d pixel / d params (2,8)) of one
    ray `X` (3,), the same formulas as `mvba.cameras.OpenCVFisheye` (the tests compare them);
    None near the axis."""
    out = _fisheye([float(v) for v in params], *(float(v) for v in X))
    if out is None:
        return None
    return np.array(out[:2]), np.array(out[2]), np.array(out[3])


def _double_sphere(p, x: float, y: float, z: float):
    """DOUBLE_SPHERE in plain floats (`p`: fx fy cx cy xi alpha, mvba convention; formulas of
    `mvba.cameras.DoubleSphere`): (u, v, d pixel / d ray rows (2 x 3), d pixel / d params rows
    (2 x 6)), or None where the denominator is not positive (outside the model's domain)."""
    fx, fy, cx, cy, xi, alpha = p
    d1 = math.sqrt(x * x + y * y + z * z)
    zs = xi * d1 + z
    d2 = math.sqrt(x * x + y * y + zs * zs)
    den = alpha * d2 + (1.0 - alpha) * zs
    if not den > 0.0:
        return None
    inv = 1.0 / den
    mx, my = x * inv, y * inv
    k = xi / d1
    dzx, dzy, dzz = k * x, k * y, k * z + 1.0                 # d zs / d ray
    a1 = alpha / d2
    dx = a1 * (x + zs * dzx) + (1.0 - alpha) * dzx            # d den / d ray
    dy = a1 * (y + zs * dzy) + (1.0 - alpha) * dzy
    dz = a1 * zs * dzz + (1.0 - alpha) * dzz
    ux, vy = fx * inv, fy * inv
    d_xi = alpha * zs * d1 / d2 + (1.0 - alpha) * d1          # d den / d xi
    d_al = d2 - zs                                            # d den / d alpha
    return (fx * mx + cx, fy * my + cy,
            ((ux - fx * mx * inv * dx, -fx * mx * inv * dy, -fx * mx * inv * dz),
             (-fy * my * inv * dx, vy - fy * my * inv * dy, -fy * my * inv * dz)),
            ((mx, 0.0, 1.0, 0.0, -fx * mx * inv * d_xi, -fx * mx * inv * d_al),
             (0.0, my, 0.0, 1.0, -fy * my * inv * d_xi, -fy * my * inv * d_al)))


def double_sphere_scalar(params, X):
    """`_double_sphere` as arrays: (pixel (2,), d pixel / d ray (2,3), d pixel / d params (2,6))
    of one ray `X` (3,); None outside the domain (the tests compare it with the model)."""
    out = _double_sphere([float(v) for v in params], *(float(v) for v in X))
    if out is None:
        return None
    return np.array(out[:2]), np.array(out[2]), np.array(out[3])


def _qmat(q):
    """Rotation matrix rows of a quaternion ``(x, y, z, w)`` (floats, normalised here)."""
    x, y, z, w = q
    n = 1.0 / (x * x + y * y + z * z + w * w)
    x2, y2, z2 = 2 * x * n, 2 * y * n, 2 * z * n
    return ((1 - y * y2 - z * z2, x * y2 - w * z2, x * z2 + w * y2),
            (x * y2 + w * z2, 1 - x * x2 - z * z2, y * z2 - w * x2),
            (x * z2 - w * y2, y * z2 + w * x2, 1 - x * x2 - y * y2))


def _mv(R, v):
    return (R[0][0] * v[0] + R[0][1] * v[1] + R[0][2] * v[2],
            R[1][0] * v[0] + R[1][1] * v[1] + R[1][2] * v[2],
            R[2][0] * v[0] + R[2][1] * v[1] + R[2][2] * v[2])


def _vm(a, R):
    """Row vector a (3) times R (3x3 rows)."""
    return (a[0] * R[0][0] + a[1] * R[1][0] + a[2] * R[2][0],
            a[0] * R[0][1] + a[1] * R[1][1] + a[2] * R[2][1],
            a[0] * R[0][2] + a[1] * R[1][2] + a[2] * R[2][2])


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _times_G(a, q):
    """Row a (3) times `quaternion_left_jacobian(q)` (3x4)."""
    x, y, z, w = q
    return (2 * (a[0] * w + a[1] * z - a[2] * y), 2 * (-a[0] * z + a[1] * w + a[2] * x),
            2 * (a[0] * y - a[1] * x + a[2] * w), -2 * (a[0] * x + a[1] * y + a[2] * z))


_I3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


class WideRayCost(pyceres.CostFunction):
    """Reprojection residual (2,) of one observation with mvba's camera model.

    Parameter blocks: point ``xyz`` (3), frame ``rig_from_world`` (7), [``sensor_from_rig`` (7)
    unless `sensor` is None (camera 0, the reference sensor: identity) or constant (`sensor` a
    (R, t) tuple: the held scale camera)], camera parameters (P, COLMAP convention).
    Residual = projection - keypoint (both in COLMAP's pixel convention). Returns False (the
    step is rejected) where the model's formula gives no finite pixel. The geometry is plain
    float arithmetic (a call costs ~40 us; with numpy 3x3 algebra it was ~200 us)."""

    POINT_SIZE = 3                                  # the point block's size

    def __init__(self, cache: CameraCache, keypoint: np.ndarray, sensor):
        pyceres.CostFunction.__init__(self)
        self.cache = cache
        self.kp = tuple(float(v) for v in keypoint)
        self.sensor_const = None
        if isinstance(sensor, tuple):
            R, t = sensor
            self.sensor_const = (tuple(tuple(float(v) for v in r) for r in R),
                                 tuple(float(v) for v in t))
        self.has_sensor = sensor is not None and self.sensor_const is None
        self.fisheye = cache.camera.model_name == "OPENCV_FISHEYE"
        self.double_sphere = cache.camera.model_name == "DOUBLE_SPHERE"
        P = len(cache.camera.params)
        self.set_num_residuals(2)
        self.set_parameter_block_sizes([self.POINT_SIZE, 7] + ([7] if self.has_sensor else [])
                                       + [P])

    def _project(self, cam_p, Xc):
        """(u, v, d pixel / d Xc rows, d pixel / d params rows) in mvba's pixel convention."""
        if self.fisheye:
            p = cam_p.tolist()
            p[2] -= 0.5                            # COLMAP -> mvba principal point
            p[3] -= 0.5
            out = _fisheye(p, *Xc)
            if out is not None:
                return out
        if self.double_sphere:                     # (no COLMAP model: every observation here)
            p = cam_p.tolist()
            p[2] -= 0.5
            p[3] -= 0.5
            out = _double_sphere(p, *Xc)
            return out if out is not None else (math.nan, math.nan, None, None)
        pix, Jray, Jpar = self.cache.at(cam_p)._project(np.array([Xc]), True)
        return pix[0, 0], pix[0, 1], Jray[0].tolist(), Jpar[0].tolist()

    def Evaluate(self, parameters, residuals, jacobians):
        if self.fisheye:
            out = self._evaluate_fisheye(parameters, residuals, jacobians)
            if out is not None:
                return out
        return self._evaluate_any(parameters, residuals, jacobians)

    def _camera_point(self, parameters):
        """Flat-float frame and sensor transforms of the point: (Xc, RX = Rf X, Rf rows,
        RsXr = Rs Xr, Rs rows, frame quaternion, sensor quaternion or None)."""
        x0, x1, x2 = parameters[0].tolist()
        qx, qy, qz, qw, tx, ty, tz = parameters[1].tolist()
        n = 1.0 / (qx * qx + qy * qy + qz * qz + qw * qw)
        a2, b2, c2 = 2 * qx * n, 2 * qy * n, 2 * qz * n
        Rf = ((1 - qy * b2 - qz * c2, qx * b2 - qw * c2, qx * c2 + qw * b2),
              (qx * b2 + qw * c2, 1 - qx * a2 - qz * c2, qy * c2 - qw * a2),
              (qx * c2 - qw * b2, qy * c2 + qw * a2, 1 - qx * a2 - qy * b2))
        (f00, f01, f02), (f10, f11, f12), (f20, f21, f22) = Rf
        R0 = f00 * x0 + f01 * x1 + f02 * x2            # RX = Rf X
        R1 = f10 * x0 + f11 * x1 + f12 * x2
        R2 = f20 * x0 + f21 * x1 + f22 * x2
        y0, y1, y2 = R0 + tx, R1 + ty, R2 + tz          # Xr
        qs = None
        if self.has_sensor:
            sx, sy, sz, sw, u0, u1, u2 = parameters[2].tolist()
            n = 1.0 / (sx * sx + sy * sy + sz * sz + sw * sw)
            a2, b2, c2 = 2 * sx * n, 2 * sy * n, 2 * sz * n
            Rs = ((1 - sy * b2 - sz * c2, sx * b2 - sw * c2, sx * c2 + sw * b2),
                  (sx * b2 + sw * c2, 1 - sx * a2 - sz * c2, sy * c2 - sw * a2),
                  (sx * c2 - sw * b2, sy * c2 + sw * a2, 1 - sx * a2 - sy * b2))
            qs = (sx, sy, sz, sw)
        elif self.sensor_const is not None:
            Rs, (u0, u1, u2) = self.sensor_const
        else:
            Rs, u0, u1, u2 = _I3, 0.0, 0.0, 0.0
        (s00, s01, s02), (s10, s11, s12), (s20, s21, s22) = Rs
        z0 = s00 * y0 + s01 * y1 + s02 * y2              # Rs Xr
        z1 = s10 * y0 + s11 * y1 + s12 * y2
        z2 = s20 * y0 + s21 * y1 + s22 * y2
        return ((z0 + u0, z1 + u1, z2 + u2), (R0, R1, R2), Rf, (z0, z1, z2), Rs,
                (qx, qy, qz, qw), qs)

    def _evaluate_fisheye(self, parameters, residuals, jacobians):
        """`_evaluate_any` for OPENCV_FISHEYE in flat floats (the same formulas: frame and
        sensor in `_camera_point`, `_fisheye` and `_times_G` inlined; ~25 % less CPU per
        call). None near the axis."""
        (x, y, z), (R0, R1, R2), Rf, (z0, z1, z2), Rs, qf, qs = self._camera_point(parameters)
        fx, fy, cx, cy, k1, k2, k3, k4 = parameters[-1].tolist()
        rho = math.hypot(x, y)
        Rn = math.sqrt(rho * rho + z * z)
        sin_t = rho / Rn
        if sin_t < 1e-3:
            return None
        cos_t = z / Rn
        th = math.atan2(rho, z)
        t2 = th * th
        P = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
        S = th / sin_t
        m = P * S / Rn
        u = fx * m * x + cx                              # COLMAP pixel (cx in COLMAP's)
        v = fy * m * y + cy
        if not (math.isfinite(u) and math.isfinite(v)):
            return False
        residuals[0] = u - self.kp[0]
        residuals[1] = v - self.kp[1]
        if jacobians is None:
            return True
        dP = k1 + t2 * (2.0 * k2 + t2 * (3.0 * k3 + t2 * (4.0 * k4)))
        h = (P * (cos_t - S) / (sin_t * sin_t) + 2.0 * dP * cos_t * S * S) / (Rn * Rn * Rn)
        mz = -(P + 2.0 * t2 * dP) / (Rn * Rn)
        hxy = h * x * y
        j00, j01, j02 = fx * (m + h * x * x), fx * hxy, fx * mz * x     # d pixel / d Xc
        j10, j11, j12 = fy * hxy, fy * (m + h * y * y), fy * mz * y
        (s00, s01, s02), (s10, s11, s12), (s20, s21, s22) = Rs
        (f00, f01, f02), (f10, f11, f12), (f20, f21, f22) = Rf
        # d pixel / d Xr = J Rs (rows)
        a0 = j00 * s00 + j01 * s10 + j02 * s20
        a1 = j00 * s01 + j01 * s11 + j02 * s21
        a2_ = j00 * s02 + j01 * s12 + j02 * s22
        b0 = j10 * s00 + j11 * s10 + j12 * s20
        b1 = j10 * s01 + j11 * s11 + j12 * s21
        b2_ = j10 * s02 + j11 * s12 + j12 * s22
        if jacobians[0] is not None:
            jacobians[0][:] = (a0 * f00 + a1 * f10 + a2_ * f20, a0 * f01 + a1 * f11 + a2_ * f21,
                               a0 * f02 + a1 * f12 + a2_ * f22, b0 * f00 + b1 * f10 + b2_ * f20,
                               b0 * f01 + b1 * f11 + b2_ * f21, b0 * f02 + b1 * f12 + b2_ * f22)
        if jacobians[1] is not None:
            jacobians[1][:] = (_times_G((R1 * a2_ - R2 * a1, R2 * a0 - R0 * a2_,
                                         R0 * a1 - R1 * a0), qf) + (a0, a1, a2_) +
                               _times_G((R1 * b2_ - R2 * b1, R2 * b0 - R0 * b2_,
                                         R0 * b1 - R1 * b0), qf) + (b0, b1, b2_))
        if qs is not None and jacobians[2] is not None:
            jacobians[2][:] = (_times_G((z1 * j02 - z2 * j01, z2 * j00 - z0 * j02,
                                         z0 * j01 - z1 * j00), qs) + (j00, j01, j02) +
                               _times_G((z1 * j12 - z2 * j11, z2 * j10 - z0 * j12,
                                         z0 * j11 - z1 * j10), qs) + (j10, j11, j12))
        if jacobians[-1] is not None:
            base = S / Rn
            ax, by = fx * x * base, fy * y * base
            t4 = t2 * t2
            jacobians[-1][:] = (m * x, 0.0, 1.0, 0.0, ax * t2, ax * t4, ax * t4 * t2, ax * t4 * t4,
                                0.0, m * y, 0.0, 1.0, by * t2, by * t4, by * t4 * t2, by * t4 * t4)
        return True

    def _sensor_pose(self, parameters):
        """(quaternion or None, R, t) of cam_from_rig: the variable block, the constant one, or
        the identity (the reference camera). Tuples (the general path; `_camera_point` inlines
        this for the fisheye fast path)."""
        if self.has_sensor:
            s = parameters[2].tolist()
            return s[:4], _qmat(s[:4]), s[4:]
        if self.sensor_const is not None:
            return (None,) + tuple(self.sensor_const)
        return None, _I3, (0.0, 0.0, 0.0)

    def _evaluate_any(self, parameters, residuals, jacobians):
        X, pose = parameters[0].tolist(), parameters[1].tolist()
        qf, tf = pose[:4], pose[4:]
        Rf = _qmat(qf)
        RX = _mv(Rf, X)
        Xr = (RX[0] + tf[0], RX[1] + tf[1], RX[2] + tf[2])
        qs, Rs, ts = self._sensor_pose(parameters)
        RsXr = _mv(Rs, Xr)
        Xc = (RsXr[0] + ts[0], RsXr[1] + ts[1], RsXr[2] + ts[2])
        # the model's formula, also slightly past its range (a step may carry a point there;
        # its observation lies within it): continuous, unlike COLMAP's zero residual
        u, v, J, Jp = self._project(parameters[-1], Xc)
        if not (math.isfinite(u) and math.isfinite(v)):
            return False
        residuals[0] = u + 0.5 - self.kp[0]        # mvba pixel + 0.5 = COLMAP pixel
        residuals[1] = v + 0.5 - self.kp[1]
        if jacobians is None:
            return True
        JRs = (_vm(J[0], Rs), _vm(J[1], Rs))       # d pixel / d Xr
        jacobians[0][:] = _vm(JRs[0], Rf) + _vm(JRs[1], Rf)
        jacobians[1][:] = (_times_G(_cross(RX, JRs[0]), qf) + JRs[0] +
                           _times_G(_cross(RX, JRs[1]), qf) + JRs[1])
        if self.has_sensor:
            jacobians[2][:] = (_times_G(_cross(RsXr, J[0]), qs) + tuple(J[0]) +
                               _times_G(_cross(RsXr, J[1]), qs) + tuple(J[1]))
        jacobians[-1][:] = tuple(Jp[0]) + tuple(Jp[1])
        return True


class IntrinsicsPriorCost(pyceres.CostFunction):
    """A-priori observations of a camera's parameters: ``w_i (p_i - p_calib_i)`` (k,) for the
    k parameters `idx` with a prior; ``w_i = s0 / sigma_i`` (pixel units). Block: the camera
    parameters (P, COLMAP convention; differences do not depend on it)."""

    def __init__(self, centre: np.ndarray, idx: np.ndarray, weight: np.ndarray):
        pyceres.CostFunction.__init__(self)
        self.centre = np.asarray(centre, float)
        self.idx = np.asarray(idx, int)
        self.w = np.asarray(weight, float)
        self.set_num_residuals(len(self.idx))
        self.set_parameter_block_sizes([len(self.centre)])

    def Evaluate(self, parameters, residuals, jacobians):
        p = parameters[0]
        residuals[:] = self.w * (p[self.idx] - self.centre[self.idx])
        if jacobians is not None:
            J = np.zeros((len(self.idx), len(self.centre)))
            J[np.arange(len(self.idx)), self.idx] = self.w
            jacobians[0][:] = J.ravel()
        return True


class SensorPriorCost(pyceres.CostFunction):
    """A-priori observation of a camera's ``cam_from_rig`` (mvba's rig frame) through the
    ``sensor_from_rig`` block S (7) of COLMAP's rig (camera 0's frame):
    ``cam_from_rig = S @ A`` with ``A = cam0_from_rig`` held. Residuals (6,), pixel units:
    ``w_rot * log(R R_calib^T)`` (rad, camera frame) and ``w_t * (t - t_calib)`` (m) of
    cam_from_rig ``(R, t) = (R_S R_A, R_S t_A + t_S)``; rows with weight 0 have no prior."""

    def __init__(self, A_R: np.ndarray, A_t: np.ndarray, calib_R: np.ndarray,
                 calib_t: np.ndarray, weight: np.ndarray):
        pyceres.CostFunction.__init__(self)
        self.A_R, self.A_t = np.asarray(A_R, float), np.asarray(A_t, float)
        self.cR, self.ct = np.asarray(calib_R, float), np.asarray(calib_t, float)
        self.w = np.asarray(weight, float)
        self.set_num_residuals(6)
        self.set_parameter_block_sizes([7])

    def Evaluate(self, parameters, residuals, jacobians):
        from mvba.geometry import so3_left_jacobian_inverse, so3_log

        s = parameters[0]
        Rs = quat_matrix(s[:4])
        R = Rs @ self.A_R
        RtA = Rs @ self.A_t
        e = so3_log(R @ self.cR.T)
        residuals[:3] = self.w[:3] * e
        residuals[3:] = self.w[3:] * (RtA + s[4:] - self.ct)
        if jacobians is not None:
            G = quaternion_left_jacobian(s[:4])
            J = np.zeros((6, 7))
            J[:3, :4] = self.w[:3, None] * (so3_left_jacobian_inverse(e) @ G)
            J[3:, :4] = self.w[3:, None] * (-_skew(RtA) @ G)
            J[3:, 4:] = np.diag(self.w[3:])
            jacobians[0][:] = J.ravel()
        return True


class HomogeneousRayCost(WideRayCost):
    """Reprojection residual (2,) of one observation of a homogeneous point ``(x, w)`` (4,) on
    the unit sphere S^3 (`pyceres.SphereManifold(4)`), projected with mvba's camera model.

    The camera-frame ray is ``v = R_s (R_f x + t_f w) + t_s w`` (frame ``rig_from_world``
    (R_f, t_f), sensor ``sensor_from_rig`` (R_s, t_s)): continuous through ``w = 0`` (a point
    at infinity, direction x), so a point "beyond infinity" (``w < 0``: a small negative
    parallax) is representable, as in mvba's own solver. Parameter blocks as `WideRayCost`
    with the point block of size 4. Residual = projection - keypoint (COLMAP pixels)."""

    POINT_SIZE = 4

    def Evaluate(self, parameters, residuals, jacobians):
        x0, x1, x2, w = parameters[0].tolist()
        pose = parameters[1].tolist()
        qf, tf = pose[:4], pose[4:]
        Rf = _qmat(qf)
        RX = _mv(Rf, (x0, x1, x2))
        Xr = (RX[0] + tf[0] * w, RX[1] + tf[1] * w, RX[2] + tf[2] * w)
        qs, Rs, ts = self._sensor_pose(parameters)
        RsXr = _mv(Rs, Xr)
        Xc = (RsXr[0] + ts[0] * w, RsXr[1] + ts[1] * w, RsXr[2] + ts[2] * w)
        u, v, J, Jp = self._project(parameters[-1], Xc)
        if not (math.isfinite(u) and math.isfinite(v)):
            return False
        residuals[0] = u + 0.5 - self.kp[0]        # mvba pixel + 0.5 = COLMAP pixel
        residuals[1] = v + 0.5 - self.kp[1]
        if jacobians is None:
            return True
        JRs = (_vm(J[0], Rs), _vm(J[1], Rs))       # d pixel / d Xr
        if jacobians[0] is not None:               # d Xc / d (x, w) = [R_s R_f | R_s t_f + t_s]
            a, b = _vm(JRs[0], Rf), _vm(JRs[1], Rf)
            da = sum(JRs[0][i] * tf[i] + J[0][i] * ts[i] for i in range(3))
            db = sum(JRs[1][i] * tf[i] + J[1][i] * ts[i] for i in range(3))
            jacobians[0][:] = a + (da,) + b + (db,)
        if jacobians[1] is not None:
            jacobians[1][:] = (_times_G(_cross(RX, JRs[0]), qf) +
                               tuple(w * j for j in JRs[0]) +
                               _times_G(_cross(RX, JRs[1]), qf) + tuple(w * j for j in JRs[1]))
        if qs is not None and jacobians[2] is not None:
            jacobians[2][:] = (_times_G(_cross(RsXr, J[0]), qs) + tuple(w * j for j in J[0]) +
                               _times_G(_cross(RsXr, J[1]), qs) + tuple(w * j for j in J[1]))
        if jacobians[-1] is not None:
            jacobians[-1][:] = tuple(Jp[0]) + tuple(Jp[1])
        return True
