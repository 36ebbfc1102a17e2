"""DOUBLE_SPHERE: the double sphere model (Usenko, Demmel & Cremers, 3DV 2018; Basalt and
Kalibr "ds"). Not a COLMAP model: mvba's own name, for rigs imported from those tools.

Params fx, fy, cx, cy, xi, alpha (alpha in [0, 1], xi in [-1, 1]). For a ray (x, y, z):

    d1 = |(x, y, z)|,   zs = xi d1 + z,   d2 = |(x, y, zs)|
    pixel = [fx, fy] * [x, y] / (alpha d2 + (1 - alpha) zs) + [cx, cy]

Domain: z > -w2 d1 with w1 = alpha / (1 - alpha) if alpha <= 0.5 else (1 - alpha) / alpha and
w2 = (w1 + xi) / sqrt(2 w1 xi + xi^2 + 1), i.e. ray angles below acos(-w2).
Closed-form unprojection: m = (pixel - c) / f, r^2 = |m|^2,
    m_z = (1 - alpha^2 r^2) / (alpha sqrt(1 - (2 alpha - 1) r^2) + 1 - alpha),
    ray = N((m_z xi + sqrt(m_z^2 + (1 - xi^2) r^2)) / (m_z^2 + r^2) (m_x, m_y, m_z) - (0, 0, xi)),
defined for r^2 <= 1 / (2 alpha - 1) when alpha > 0.5 (the image circle). No division by the
radius anywhere: exact at the axis.
"""
from __future__ import annotations

import math

import numpy as np

from mvba.cameras._util import check_alpha, unified_alpha_weight, unified_jacobians
from mvba.cameras.base import CameraConfigError, CameraModel


class DoubleSphere(CameraModel):
    """Double sphere camera, params fx, fy, cx, cy, xi, alpha."""

    model_name = "DOUBLE_SPHERE"
    param_names = ("fx", "fy", "cx", "cy", "xi", "alpha")

    def _check_params(self, params):
        super()._check_params(params)
        xi, alpha = params[4], params[5]
        check_alpha("DOUBLE_SPHERE", alpha, CameraConfigError)
        if not -1.0 <= xi <= 1.0:
            raise CameraConfigError(f"DOUBLE_SPHERE: xi must lie in [-1, 1], got {xi!r}")

    def _model_angle_limit(self) -> float:
        xi, alpha = self._params[4], self._params[5]
        if alpha >= 1.0:
            return 0.0 if xi <= -1.0 else math.pi
        w1 = unified_alpha_weight(alpha)
        w2 = (w1 + xi) / math.sqrt(max(2.0 * w1 * xi + xi * xi + 1.0, 1e-300))
        return math.acos(max(-1.0, min(1.0, -w2)))

    def _project(self, rays, jacobians):
        fx, fy, cx, cy, xi, alpha = self._params
        x, y, z = rays[:, 0], rays[:, 1], rays[:, 2]
        d1 = np.sqrt(x * x + y * y + z * z)
        zs = xi * d1 + z
        d2 = np.sqrt(x * x + y * y + zs * zs)
        den = alpha * d2 + (1.0 - alpha) * zs
        inv = 1.0 / den
        pix = np.stack([fx * x * inv + cx, fy * y * inv + cy], axis=-1)
        if not jacobians:
            return pix, None, None
        n = len(rays)
        p = rays
        dzs = xi * p / d1[:, None]
        dzs[:, 2] += 1.0                                          # d zs / d ray
        dd2 = (np.stack([x, y, np.zeros(n)], -1) + zs[:, None] * dzs) / d2[:, None]
        dden = alpha * dd2 + (1.0 - alpha) * dzs                  # d den / d ray (n, 3)
        d_ray, d_par = unified_jacobians(
            fx, fy, x, y, inv, dden, (alpha * zs * d1 / d2 + (1.0 - alpha) * d1, d2 - zs))
        return pix, d_ray, d_par

    def _unproject(self, pixels):
        fx, fy, cx, cy, xi, alpha = self._params
        mx = (pixels[:, 0] - cx) / fx
        my = (pixels[:, 1] - cy) / fy
        r2 = mx * mx + my * my
        if alpha > 0.5:
            r2_max = 1.0 / (2.0 * alpha - 1.0)
            has = r2 <= r2_max
            shrink = np.where(has, 1.0, np.sqrt(r2_max / np.where(has, 1.0, r2)))
            mx, my, r2 = mx * shrink, my * shrink, np.minimum(r2, r2_max)
        else:
            has = np.ones(len(pixels), dtype=bool)
        mz = (1.0 - alpha * alpha * r2) / (
            alpha * np.sqrt(np.maximum(1.0 - (2.0 * alpha - 1.0) * r2, 0.0)) + 1.0 - alpha)
        k = (mz * xi + np.sqrt(np.maximum(mz * mz + (1.0 - xi * xi) * r2, 0.0))) \
            / (mz * mz + r2)
        rays = np.stack([k * mx, k * my, k * mz - xi], axis=-1)
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        return rays, has
