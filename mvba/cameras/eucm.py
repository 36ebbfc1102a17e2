"""EUCM: the Enhanced Unified Camera Model (Khomutenko, Garcia & Martinet, RA-L 2016).

Params fx, fy, cx, cy, alpha, beta (COLMAP order), alpha in [0, 1], beta > 0:

    d     = sqrt(beta (x^2 + y^2) + z^2)
    pixel = [fx, fy] * [x, y] / (alpha d + (1 - alpha) z) + [cx, cy]

Domain (Usenko et al., "The Double Sphere Camera Model", 3DV 2018, EUCM section): rays with
z > -w d, w = alpha / (1 - alpha) if alpha <= 0.5 else (1 - alpha) / alpha. Its boundary is the
cone theta_lim = pi - atan(sqrt(1 - w^2) / (w sqrt(beta))) (90 deg for alpha = 0, pinhole; past
90 deg for every alpha > 0), where the radial mapping stops being one-to-one (alpha > 0.5) or the
denominator vanishes (alpha <= 0.5).

Closed-form unprojection: m = (pixel - c) / f, r^2 = |m|^2,
    m_z = (1 - beta alpha^2 r^2) / (alpha sqrt(1 - (2 alpha - 1) beta r^2) + 1 - alpha),
    ray = N(m_x, m_y, m_z),
defined for r^2 <= 1 / (beta (2 alpha - 1)) when alpha > 0.5 (the image circle).
The projection is a rational function without a division by the radius, hence exact at the axis.
"""
from __future__ import annotations

import math

import numpy as np

from mvba.cameras._util import check_alpha, unified_alpha_weight, unified_jacobians
from mvba.cameras.base import CameraConfigError, CameraModel


class EUCM(CameraModel):
    """Enhanced unified camera model, params fx, fy, cx, cy, alpha, beta."""

    model_name = "EUCM"
    param_names = ("fx", "fy", "cx", "cy", "alpha", "beta")

    def _check_params(self, params):
        super()._check_params(params)
        alpha, beta = params[4], params[5]
        check_alpha("EUCM", alpha, CameraConfigError)
        if not beta > 0.0:
            raise CameraConfigError(f"EUCM: beta must be positive, got {beta!r}")

    def _model_angle_limit(self) -> float:
        alpha, beta = self._params[4], self._params[5]
        w = unified_alpha_weight(alpha)
        if w <= 0.0:
            return math.pi / 2.0
        return math.pi - math.atan(math.sqrt(max(1.0 - w * w, 0.0)) / (w * math.sqrt(beta)))

    def _project(self, rays, jacobians):
        fx, fy, cx, cy, alpha, beta = self._params
        x, y, z = rays[:, 0], rays[:, 1], rays[:, 2]
        r2 = x * x + y * y
        d = np.sqrt(beta * r2 + z * z)
        D = alpha * d + (1.0 - alpha) * z
        inv = 1.0 / D
        pix = np.stack([fx * x * inv + cx, fy * y * inv + cy], axis=-1)
        if not jacobians:
            return pix, None, None
        dD = np.stack([alpha * beta * x / d, alpha * beta * y / d,
                       alpha * z / d + (1.0 - alpha)], axis=-1)       # (n, 3)
        d_ray, d_par = unified_jacobians(fx, fy, x, y, inv, dD,
                                         (d - z, alpha * r2 / (2.0 * d)))   # d D / d alpha, beta
        return pix, d_ray, d_par

    def _unproject(self, pixels):
        fx, fy, cx, cy, alpha, beta = self._params
        mx = (pixels[:, 0] - cx) / fx
        my = (pixels[:, 1] - cy) / fy
        r2 = mx * mx + my * my
        if alpha > 0.5:
            r2_max = 1.0 / (beta * (2.0 * alpha - 1.0))
            has = r2 <= r2_max
            shrink = np.where(has, 1.0, np.sqrt(r2_max / np.where(has, 1.0, r2)))
            mx, my, r2 = mx * shrink, my * shrink, np.minimum(r2, r2_max)
        else:
            has = np.ones(len(pixels), dtype=bool)
        arg = np.maximum(1.0 - (2.0 * alpha - 1.0) * beta * r2, 0.0)
        num = 1.0 - beta * alpha * alpha * r2
        den = alpha * np.sqrt(arg) + (1.0 - alpha)
        mz = np.where(den > 0.0, num / np.where(den > 0.0, den, 1.0), 0.0)
        rays = np.stack([mx, my, mz], axis=-1)
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        return rays, has
