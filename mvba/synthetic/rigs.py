"""Rig presets of the simulator (as `mvba.rig.Rig`).

Rig frame: x forward, y left, z up (metres); camera frames: x right, y down, z optical axis.

- ``uav4``: the UAV rig of Schneider, Läbe & Förstner (2013): four fisheye cameras (752 x 480,
  OPENCV_FISHEYE / Kannala-Brandt, f = 152 px, ~190 degree field of view, max_ray_angle 95 deg) in
  two stereo pairs, one looking forward, one backward, each tilted 10 deg down, with a vertical
  20 cm baseline inside each pair. Small deliberate deviations (focal length, principal point,
  a few tenths of a degree of mounting rotation) make the cameras distinct, as in a real rig.
- ``uav4_eucm``: the same rig with EUCM cameras fitted to the same lens (max error 0.3 px).
- ``stereo2``: the forward pair of ``uav4`` (2 cameras, 20 cm vertical baseline).
- ``mono1``: cam0 of ``uav4`` alone.
"""
from __future__ import annotations

import math

import numpy as np

from mvba.cameras import camera_from_colmap
from mvba.errors import ConfigError
from mvba.geometry import Rigid3, matrix_to_quat, so3_exp
from mvba.rig import Rig, RigCamera

PRESETS = ("uav4", "uav4_eucm", "stereo2", "mono1")

WIDTH, HEIGHT = 752, 480
FOCAL = 152.0
KB = (-0.015, 0.002, -0.0006, 0.00005)          # k1..k4 of the lens (monotonic up to 130 deg)
EUCM_AB = (0.61531924, 1.14246511)              # EUCM alpha, beta fitted to the KB lens
MAX_RAY_ANGLE_DEG = 95.0
TILT_DEG = 10.0
BASELINE = 0.20

# per camera: (position in rig (m), looks backward, focal scale, principal-point offset (px),
#              extra mounting rotation (rad, axis-angle in the camera frame))
_CAMS = [
    ((0.10, 0.0, 0.10), False, 1.000, (0.8, -0.6), (0.002, -0.003, 0.001)),
    ((0.10, 0.0, -0.10), False, 0.994, (-1.1, 0.9), (-0.003, 0.002, -0.002)),
    ((-0.10, 0.0, 0.10), True, 1.004, (1.4, 0.4), (0.001, 0.004, 0.002)),
    ((-0.10, 0.0, -0.10), True, 0.997, (-0.5, -1.2), (-0.002, -0.001, -0.003)),
]


def _rig_from_cam_rotation(backward: bool, tilt_deg: float) -> np.ndarray:
    """Columns = camera x (right), y (down), z (optical axis) expressed in the rig frame."""
    a = math.radians(tilt_deg)
    s = -1.0 if backward else 1.0
    z = np.array([s * math.cos(a), 0.0, -math.sin(a)])
    x = np.array([0.0, -s, 0.0])
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def _camera(model: str, focal_scale: float, pp_offset, width: int, height: int):
    sx, sy = width / WIDTH, height / HEIGHT
    f = FOCAL * focal_scale
    cx = (WIDTH - 1) / 2 + pp_offset[0]
    cy = (HEIGHT - 1) / 2 + pp_offset[1]
    # scale about the pixel-corner origin (mvba convention: pixel centre 0 at coordinate 0)
    fx, fy = f * sx, f * sy
    cx, cy = (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5
    if model == "OPENCV_FISHEYE":
        params = [fx, fy, cx, cy, *KB]
    elif model == "EUCM":
        params = [fx, fy, cx, cy, *EUCM_AB]
    else:
        raise ConfigError(f"unsupported preset camera model {model!r}")
    return camera_from_colmap(model, width, height, params,
                              max_ray_angle=math.radians(MAX_RAY_ANGLE_DEG))


def rig_preset(name: str, width: int | None = None, height: int | None = None,
               pixel_sigma: float = 0.5) -> Rig:
    """The preset rig `name` (see module doc); `width`/`height` rescale the images (intrinsics
    scaled accordingly, field of view unchanged)."""
    if name not in PRESETS:
        raise ConfigError(f"unknown rig preset {name!r}; choose one of {', '.join(PRESETS)}")
    width = WIDTH if width is None else int(width)
    height = HEIGHT if height is None else int(height)
    if width <= 0 or height <= 0:
        raise ConfigError(f"image size must be positive, found {width} x {height}")
    model = "EUCM" if name == "uav4_eucm" else "OPENCV_FISHEYE"
    idx = {"uav4": [0, 1, 2, 3], "uav4_eucm": [0, 1, 2, 3], "stereo2": [0, 1], "mono1": [0]}[name]
    cams = []
    for k, i in enumerate(idx):
        pos, back, fs, pp, extra = _CAMS[i]
        R_rig_cam = _rig_from_cam_rotation(back, TILT_DEG) @ so3_exp(np.array(extra))
        R_cam_rig = R_rig_cam.T
        t_cam_rig = -R_cam_rig @ np.array(pos)
        pose = Rigid3(matrix_to_quat(R_cam_rig), t_cam_rig)
        cams.append(RigCamera(name=f"cam{k}", camera=_camera(model, fs, pp, width, height),
                              cam_from_rig=pose, pixel_sigma=pixel_sigma))
    pairs = [(0, 1), (2, 3)] if len(cams) == 4 else ([(0, 1)] if len(cams) == 2 else [])
    return Rig(cams, pairs)


def scale_rig(rig: Rig, width: int, height: int) -> Rig:
    """`rig` with every camera resampled to width x height (focal lengths and principal points
    scaled; distortion and field of view unchanged)."""
    if width <= 0 or height <= 0:
        raise ConfigError(f"image size must be positive, found {width} x {height}")
    cams = []
    for c in rig.cameras:
        cam = c.camera
        sx, sy = width / cam.width, height / cam.height
        p = np.array(cam.params, dtype=float)
        p[0] *= sx
        p[1] *= sy
        p[2] = (p[2] + 0.5) * sx - 0.5
        p[3] = (p[3] + 0.5) * sy - 0.5
        new = camera_from_colmap(cam.model_name, width, height, p, max_ray_angle=cam.max_ray_angle)
        cams.append(RigCamera(c.name, new, c.cam_from_rig, c.pixel_sigma))
    return Rig(cams, list(rig.stereo_pairs))
