"""OPENCV: perspective camera with radial-tangential (Brown-Conrady) distortion.

Params fx, fy, cx, cy, k1, k2, p1, p2 (COLMAP order; OpenCV's model with k3 = 0). With
(a, b) = (x / z, y / z), r^2 = a^2 + b^2:

    a_d = a (1 + k1 r^2 + k2 r^4) + 2 p1 a b + p2 (r^2 + 2 a^2)
    b_d = b (1 + k1 r^2 + k2 r^4) + p1 (r^2 + 2 b^2) + 2 p2 a b
    pixel = [fx a_d + cx, fy b_d + cy]

Domain: z > 0 and the radial mapping r -> r (1 + k1 r^2 + k2 r^4) increasing, i.e. angles up to
the first root of 1 + 3 k1 r^2 + 5 k2 r^4 (r = tan theta), capped at 89 degrees. (Tangential
terms are assumed small enough not to fold the image inside that cone.)
Unprojection: the radial part is inverted by safeguarded Newton in r, then full 2-D Newton on
(a, b) with the analytic 2x2 Jacobian polishes to machine precision.
"""
from __future__ import annotations

import math

import numpy as np

from mvba.cameras._util import first_nonpositive, solve_increasing
from mvba.cameras.base import CameraModel


class OpenCV(CameraModel):
    """Radial-tangential perspective camera, params fx, fy, cx, cy, k1, k2, p1, p2."""

    model_name = "OPENCV"
    param_names = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")
    hard_max_ray_angle = math.radians(89.0)

    def _radial(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """r_d(r) = r (1 + k1 r^2 + k2 r^4) and d r_d / d r."""
        k1, k2 = self._params[4:6]
        r2 = r * r
        return r * (1.0 + r2 * (k1 + r2 * k2)), 1.0 + r2 * (3.0 * k1 + r2 * (5.0 * k2))

    def _model_angle_limit(self) -> float:
        return first_nonpositive(lambda t: self._radial(np.tan(t))[1], self.hard_max_ray_angle)

    def _distort(self, a, b, jacobian: bool):
        k1, k2, p1, p2 = self._params[4:8]
        a2, b2, ab = a * a, b * b, a * b
        r2 = a2 + b2
        rad = 1.0 + r2 * (k1 + r2 * k2)
        ad = a * rad + 2.0 * p1 * ab + p2 * (r2 + 2.0 * a2)
        bd = b * rad + p1 * (r2 + 2.0 * b2) + 2.0 * p2 * ab
        if not jacobian:
            return ad, bd, None
        g = 2.0 * (k1 + 2.0 * k2 * r2)                      # d rad / d r2 * 2
        J = np.empty(a.shape + (2, 2))
        J[..., 0, 0] = rad + g * a2 + 2.0 * p1 * b + 6.0 * p2 * a
        J[..., 0, 1] = g * ab + 2.0 * p1 * a + 2.0 * p2 * b
        J[..., 1, 0] = J[..., 0, 1]
        J[..., 1, 1] = rad + g * b2 + 6.0 * p1 * b + 2.0 * p2 * a
        return ad, bd, J

    def _project(self, rays, jacobians):
        fx, fy, cx, cy = self._params[:4]
        x, y, z = rays[:, 0], rays[:, 1], rays[:, 2]
        iz = 1.0 / z
        a, b = x * iz, y * iz
        ad, bd, Jd = self._distort(a, b, jacobians)
        pix = np.stack([fx * ad + cx, fy * bd + cy], axis=-1)
        if not jacobians:
            return pix, None, None
        n = len(rays)
        d_ab = np.zeros((n, 2, 3))                           # d (a, b) / d ray
        d_ab[:, 0, 0] = iz
        d_ab[:, 0, 2] = -a * iz
        d_ab[:, 1, 1] = iz
        d_ab[:, 1, 2] = -b * iz
        F = np.array([fx, fy])[None, :, None]
        d_ray = F * (Jd @ d_ab)
        a2, b2, ab = a * a, b * b, a * b
        r2 = a2 + b2
        d_par = np.zeros((n, 2, 8))
        d_par[:, 0, 0] = ad
        d_par[:, 1, 1] = bd
        d_par[:, 0, 2] = 1.0
        d_par[:, 1, 3] = 1.0
        d_par[:, 0, 4] = fx * a * r2
        d_par[:, 1, 4] = fy * b * r2
        d_par[:, 0, 5] = fx * a * r2 * r2
        d_par[:, 1, 5] = fy * b * r2 * r2
        d_par[:, 0, 6] = fx * 2.0 * ab
        d_par[:, 1, 6] = fy * (r2 + 2.0 * b2)
        d_par[:, 0, 7] = fx * (r2 + 2.0 * a2)
        d_par[:, 1, 7] = fy * 2.0 * ab
        return pix, d_ray, d_par

    def _unproject(self, pixels):
        fx, fy, cx, cy = self._params[:4]
        ad = (pixels[:, 0] - cx) / fx
        bd = (pixels[:, 1] - cy) / fy
        rd = np.hypot(ad, bd)
        r_max = math.tan(self._model_limit)
        rd_max = float(self._radial(np.array([r_max]))[0][0])
        has = rd <= rd_max
        # 1) invert the radial part (exact when p1 = p2 = 0) -> initial guess
        rdc = np.minimum(rd, rd_max)
        r = solve_increasing(self._radial, rdc, r_max, rdc)
        k1, k2 = self._params[4:6]
        r2 = r * r
        scale = 1.0 / (1.0 + r2 * (k1 + r2 * k2))           # r / r_d, analytic at 0
        a, b = ad * scale, bd * scale
        if np.any(self._params[6:8] != 0.0):
            # 2) Newton on the full distortion; steps are accepted only where they reduce the
            #    residual, so a point never moves away from its radial estimate.
            ta, tb = ad, bd
            idx = np.arange(len(a))                     # points still being refined
            for _ in range(30):
                ca, cb = a[idx], b[idx]
                da, db, J = self._distort(ca, cb, True)
                fa, fb = da - ta[idx], db - tb[idx]
                res = np.hypot(fa, fb)
                det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
                ok = det > 0.0
                sdet = np.where(ok, det, 1.0)
                sa = (J[:, 1, 1] * fa - J[:, 0, 1] * fb) / sdet
                sb = (-J[:, 1, 0] * fa + J[:, 0, 0] * fb) / sdet
                na, nb = ca - sa, cb - sb
                nda, ndb, _ = self._distort(na, nb, False)
                better = ok & (np.hypot(nda - ta[idx], ndb - tb[idx]) < res)
                a[idx] = np.where(better, na, ca)
                b[idx] = np.where(better, nb, cb)
                # keep iterating where the step was taken and still larger than a few ulps
                idx = idx[better & (np.hypot(sa, sb) > 1e-15 * (1.0 + np.hypot(ca, cb)))]
                if idx.size == 0:
                    break
            da, db, _ = self._distort(a, b, False)
            # a pixel the rays cannot reach (to 1e-6 px) has no preimage
            has = has & (np.hypot((da - ta) * fx, (db - tb) * fy) <= 1e-6)
        rays = np.stack([a, b, np.ones(len(pixels))], axis=-1)
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        return rays, has
