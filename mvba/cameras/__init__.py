"""Camera models: pixel <-> unit ray in the camera frame, with analytic Jacobians.

    from mvba.cameras import camera_from_colmap
    cam = camera_from_colmap("OPENCV_FISHEYE", 752, 480, [fx, fy, cx, cy, k1, k2, k3, k4],
                             max_ray_angle=np.radians(97.5))
    pixels, valid = cam.project(rays)          # rays (..., 3), any norm
    rays = cam.unproject(pixels)               # unit rays, valid past 90 degrees for fisheyes

Models use COLMAP names and parameter order, but the **mvba pixel convention** (centre of the
top-left pixel is (0, 0)); `colmap_params()` / `from_colmap_params()` convert (+/- 0.5 on cx, cy).
See `base.CameraModel` for the full interface and docs/architecture.md for the contract.
"""
from __future__ import annotations

from typing import Any

from mvba.cameras.base import (CameraConfigError, CameraModel, camera_from_dict, model_class,
                               ray_angle)
from mvba.cameras.eucm import EUCM
from mvba.cameras.opencv import OpenCV
from mvba.cameras.opencv_fisheye import OpenCVFisheye
from mvba.cameras.pinhole import Pinhole
from mvba.cameras.double_sphere import DoubleSphere  # registered after the COLMAP models

#: COLMAP names of the supported models (DOUBLE_SPHERE, mvba's own name for the double sphere
#: model of rigs imported from Basalt or Kalibr, is registered too but not a COLMAP model).
MODEL_NAMES: tuple[str, ...] = (OpenCVFisheye.model_name, EUCM.model_name, Pinhole.model_name,
                                OpenCV.model_name)


def camera_from_colmap(model: str, width: int, height: int, params: Any,
                       max_ray_angle: float | None = None, *,
                       pixel_convention: str = "mvba") -> CameraModel:
    """Build a camera from a COLMAP model name, image size and parameters in COLMAP order.

    `params` are in the **mvba pixel convention** (as in rig.yaml) by default; pass
    pixel_convention="colmap" for parameters read from COLMAP / pycolmap (principal point with
    the top-left pixel centre at (0.5, 0.5)), which subtracts 0.5 from cx, cy.
    `max_ray_angle` (rad) caps the model's valid field of view (None: the model's own limit).
    An unknown model or a wrong number of parameters raises `CameraConfigError` (a ValueError)
    naming the model, the expected count and the parameter names.
    """
    cls = model_class(model)
    if pixel_convention == "mvba":
        return cls(width, height, params, max_ray_angle)
    if pixel_convention == "colmap":
        return cls.from_colmap_params(width, height, params, max_ray_angle)
    raise ValueError(f"pixel_convention must be 'mvba' or 'colmap', got {pixel_convention!r}")


__all__ = [
    "CameraConfigError", "CameraModel", "DoubleSphere", "EUCM", "MODEL_NAMES", "OpenCV",
    "OpenCVFisheye",
    "Pinhole", "camera_from_colmap", "camera_from_dict", "ray_angle",
]
