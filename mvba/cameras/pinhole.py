"""PINHOLE: the ideal perspective camera, params fx, fy, cx, cy.

    pixel = [fx x / z + cx, fy y / z + cy]

Only rays in front of the camera (z > 0) are defined; `max_ray_angle` is capped at 89 degrees
(a perspective image cannot reach 90 degrees; 89 degrees already maps to 57 f from the centre).
"""
from __future__ import annotations

import math

import numpy as np

from mvba.cameras.base import CameraModel


class Pinhole(CameraModel):
    """Perspective camera without distortion, params fx, fy, cx, cy."""

    model_name = "PINHOLE"
    param_names = ("fx", "fy", "cx", "cy")
    hard_max_ray_angle = math.radians(89.0)

    def _model_angle_limit(self) -> float:
        return self.hard_max_ray_angle

    def _project(self, rays, jacobians):
        fx, fy, cx, cy = self._params
        x, y, z = rays[:, 0], rays[:, 1], rays[:, 2]
        iz = 1.0 / z
        a, b = x * iz, y * iz
        pix = np.stack([fx * a + cx, fy * b + cy], axis=-1)
        if not jacobians:
            return pix, None, None
        n = len(rays)
        d_ray = np.zeros((n, 2, 3))
        d_ray[:, 0, 0] = fx * iz
        d_ray[:, 0, 2] = -fx * a * iz
        d_ray[:, 1, 1] = fy * iz
        d_ray[:, 1, 2] = -fy * b * iz
        d_par = np.zeros((n, 2, 4))
        d_par[:, 0, 0] = a
        d_par[:, 1, 1] = b
        d_par[:, 0, 2] = 1.0
        d_par[:, 1, 3] = 1.0
        return pix, d_ray, d_par

    def _unproject(self, pixels):
        fx, fy, cx, cy = self._params
        rays = np.stack([(pixels[:, 0] - cx) / fx, (pixels[:, 1] - cy) / fy,
                         np.ones(len(pixels))], axis=-1)
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        return rays, np.ones(len(pixels), dtype=bool)
