"""OPENCV_FISHEYE: the Kannala-Brandt equidistant polynomial model (COLMAP / cv2.fisheye).

For a ray (x, y, z) with rho = sqrt(x^2 + y^2) and R = |ray|:

    theta   = atan2(rho, z)                        # angle from the axis, in [0, pi]
    theta_d = theta (1 + k1 t^2 + k2 t^4 + k3 t^6 + k4 t^8),   t = theta
    pixel   = [fx, fy] * theta_d * [x, y] / rho + [cx, cy]

Unlike cv2 / COLMAP (theta = atan(rho / z)) the angle comes from atan2, so rays beyond 90 degrees
project correctly. theta_d / rho is evaluated as P(theta^2) * (theta / sin theta) / R, which is
analytic at the axis; the ray Jacobian uses the limit of (cos - theta/sin)/sin^2 there.

The model is one-to-one while d theta_d / d theta > 0; `model_angle_limit` is the first angle
where that derivative reaches zero (capped at 179 degrees), and `max_ray_angle` defaults to it.
Unprojection solves theta_d(theta) = |m| by safeguarded Newton on [0, model_angle_limit]
(converges to machine precision, well below 1e-9 px).
"""
from __future__ import annotations

import numpy as np

from mvba.cameras._util import (cos_minus_theta_over_sin_div_sin2, first_nonpositive,
                                sin_over_theta, solve_increasing, theta_over_sin)
from mvba.cameras.base import CameraModel


class OpenCVFisheye(CameraModel):
    """Kannala-Brandt fisheye, params fx, fy, cx, cy, k1, k2, k3, k4 (valid past 90 degrees)."""

    model_name = "OPENCV_FISHEYE"
    param_names = ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")

    # -- the radial polynomial, in s = theta^2
    def _poly(self, t2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """P(t2) = 1 + k1 t2 + ... + k4 t2^4 and dP/dt2."""
        k1, k2, k3, k4 = self._params[4:8]
        P = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
        dP = k1 + t2 * (2.0 * k2 + t2 * (3.0 * k3 + t2 * (4.0 * k4)))
        return P, dP

    def _theta_d(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """theta_d(theta) and its derivative d theta_d / d theta."""
        t2 = theta * theta
        P, dP = self._poly(t2)
        return theta * P, P + 2.0 * t2 * dP

    def _model_angle_limit(self) -> float:
        return first_nonpositive(lambda t: self._theta_d(t)[1], self.hard_max_ray_angle)

    def _project(self, rays, jacobians):
        fx, fy, cx, cy = self._params[:4]
        x, y, z = rays[:, 0], rays[:, 1], rays[:, 2]
        rho = np.hypot(x, y)
        R = np.sqrt(rho * rho + z * z)
        theta = np.arctan2(rho, z)
        sin_t = rho / R
        t2 = theta * theta
        P, dP = self._poly(t2)
        S = theta_over_sin(theta, sin_t)          # theta / sin(theta)
        m = P * S / R                             # theta_d / rho, analytic at the axis
        pix = np.stack([fx * m * x + cx, fy * m * y + cy], axis=-1)
        if not jacobians:
            return pix, None, None
        cos_t = z / R
        A = cos_minus_theta_over_sin_div_sin2(theta, sin_t, cos_t)
        h = (P * A + 2.0 * dP * cos_t * S * S) / (R * R * R)   # (d m / d rho) / rho
        dtd = P + 2.0 * t2 * dP                                # d theta_d / d theta
        mz = -dtd / (R * R)                                    # d m / d z
        n = len(rays)
        d_ray = np.empty((n, 2, 3))
        d_ray[:, 0, 0] = fx * (m + h * x * x)
        d_ray[:, 0, 1] = fx * h * x * y
        d_ray[:, 0, 2] = fx * mz * x
        d_ray[:, 1, 0] = fy * h * x * y
        d_ray[:, 1, 1] = fy * (m + h * y * y)
        d_ray[:, 1, 2] = fy * mz * y
        d_par = np.zeros((n, 2, 8))
        d_par[:, 0, 0] = m * x
        d_par[:, 1, 1] = m * y
        d_par[:, 0, 2] = 1.0
        d_par[:, 1, 3] = 1.0
        base = S / R                                           # theta / rho
        tk = t2.copy()
        for j in range(4):                                     # d theta_d / d k_j = theta^(2j+3)
            d_par[:, 0, 4 + j] = fx * x * base * tk
            d_par[:, 1, 4 + j] = fy * y * base * tk
            tk = tk * t2
        return pix, d_ray, d_par

    def _unproject(self, pixels):
        fx, fy, cx, cy = self._params[:4]
        mx = (pixels[:, 0] - cx) / fx
        my = (pixels[:, 1] - cy) / fy
        td = np.hypot(mx, my)
        limit = self._model_limit
        td_max = float(self._theta_d(np.array([limit]))[0][0])
        has = td <= td_max
        # Outside the image circle: keep the image direction, put the ray on the boundary.
        shrink = np.where(has, 1.0, td_max / np.where(has, 1.0, td))
        mx, my, td = mx * shrink, my * shrink, np.minimum(td, td_max)
        theta = solve_increasing(self._theta_d, td, limit, td)
        P, _ = self._poly(theta * theta)
        scale = sin_over_theta(theta) / P                      # sin(theta) / theta_d
        rays = np.stack([scale * mx, scale * my, np.cos(theta)], axis=-1)
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        return rays, has
