"""Intrinsics initialisation for every supported model, without any x/z step.

1. A one-parameter generic model with the principal point at the image centre: equidistant
   (r = f theta, OPENCV_FISHEYE with k = 0) for the fisheye models, perspective (r = f tan theta)
   for PINHOLE / OPENCV.
2. f by a 1-D search: for each candidate the views' corners are unprojected to rays, each view's
   board pose is found by the ray DLT (`planar_pose_from_rays`) and refined, and the median
   per-view reprojection RMS (pixels) is the score; a log-spaced grid, then golden section.
3. The generic model is converted to the requested one: exactly where the requested model
   contains it (OPENCV_FISHEYE, PINHOLE, OPENCV with zero distortion), else (EUCM) by fitting its
   parameters to the generic model's projection of rays over the observed field of view.

The calibrating bundle adjustment then refines everything (`mvba.calibration.bundle`).
"""
from __future__ import annotations

import logging
import math

import numpy as np

from mvba.calibration.poses import planar_pose_from_rays, refine_poses
from mvba.cameras import CameraModel, camera_from_colmap
from mvba.errors import EstimationError

logger = logging.getLogger(__name__)

FISHEYE_MODELS = ("OPENCV_FISHEYE", "EUCM")


def generic_camera(fisheye: bool, width: int, height: int, f: float, cx: float, cy: float
                   ) -> CameraModel:
    if fisheye:
        return camera_from_colmap("OPENCV_FISHEYE", width, height, [f, f, cx, cy, 0, 0, 0, 0])
    return camera_from_colmap("PINHOLE", width, height, [f, f, cx, cy])


def view_poses(cam: CameraModel, pixels: list[np.ndarray], objs: list[np.ndarray],
               iterations: int = 5):
    """cam_from_board per view from its corners: ray DLT, then batched refinement.

    Returns (R (V,3,3), t (V,3), ok (V,) bool, rms_rad (V,)); views whose DLT failed or whose
    board lies behind no ray get ok False (and identity poses).
    """
    V = len(pixels)
    R = np.tile(np.eye(3), (V, 1, 1))
    t = np.tile(np.array([0.0, 0.0, 1.0]), (V, 1))
    ok = np.zeros(V, bool)
    counts = np.cumsum([0] + [len(p) for p in pixels])
    rays_cat = cam.unproject(np.concatenate(pixels))
    rays_all = [rays_cat[counts[v]:counts[v + 1]] for v in range(V)]
    for v in range(V):
        pose = planar_pose_from_rays(rays_all[v], objs[v])
        if pose is not None:
            R[v], t[v] = pose
            ok[v] = True
    rms = np.full(V, np.inf)
    if not ok.any():
        return R, t, ok, rms
    use = np.flatnonzero(ok)
    rays = np.concatenate([rays_all[v] for v in use])
    obj = np.concatenate([objs[v] for v in use])
    view = np.concatenate([np.full(len(objs[v]), i) for i, v in enumerate(use)])
    Rr, tr, rr = refine_poses(rays, obj, view, R[use], t[use], iterations)
    R[use], t[use], rms[use] = Rr, tr, rr
    ok &= np.isfinite(rms)
    return R, t, ok, rms


def _score(cam: CameraModel, pixels, objs) -> float:
    R, t, ok, _ = view_poses(cam, pixels, objs, iterations=3)
    if not ok.any():
        return math.inf
    use = np.flatnonzero(ok)
    pts = np.concatenate([objs[v] @ R[v].T + t[v] for v in use])
    px, _ = cam.project(pts)
    meas = np.concatenate([pixels[v] for v in use])
    view = np.concatenate([np.full(len(pixels[v]), i) for i, v in enumerate(use)])
    ss = np.bincount(view, np.sum((px - meas) ** 2, axis=1), minlength=len(use))
    rms = np.sqrt(ss / np.bincount(view, minlength=len(use)))
    rms = rms[np.isfinite(rms)]
    return float(np.median(rms)) if len(rms) else math.inf


def search_focal(fisheye: bool, width: int, height: int, pixels: list[np.ndarray],
                 objs: list[np.ndarray], principal_point: tuple[float, float] | None = None
                 ) -> tuple[float, float]:
    """(f, median view RMS in px) of the generic model that explains the views best."""
    cx, cy = principal_point or ((width - 1) / 2.0, (height - 1) / 2.0)
    D = 0.5 * max(width, height)
    lo, hi = (0.1 * D, 3.0 * D) if fisheye else (0.2 * D, 30.0 * D)
    grid = np.exp(np.linspace(math.log(lo), math.log(hi), 20))

    def score(f):
        return _score(generic_camera(fisheye, width, height, float(f), cx, cy), pixels, objs)

    vals = np.array([score(f) for f in grid])
    if not np.any(np.isfinite(vals)):
        raise EstimationError("no focal length explains the detected corners")
    k = int(np.nanargmin(np.where(np.isfinite(vals), vals, np.nan)))
    a, b = math.log(grid[max(k - 1, 0)]), math.log(grid[min(k + 1, len(grid) - 1)])
    g = (math.sqrt(5) - 1) / 2
    x1, x2 = b - g * (b - a), a + g * (b - a)
    f1, f2 = score(math.exp(x1)), score(math.exp(x2))
    for _ in range(14):
        if f1 < f2:
            b, x2, f2 = x2, x1, f1
            x1 = b - g * (b - a)
            f1 = score(math.exp(x1))
        else:
            a, x1, f1 = x1, x2, f2
            x2 = a + g * (b - a)
            f2 = score(math.exp(x2))
    x = 0.5 * (a + b)
    return math.exp(x), min(f1, f2)


def fit_model(model: str, reference: CameraModel, max_angle: float, start: np.ndarray,
              iterations: int = 50) -> CameraModel:
    """Parameters of `model` whose projection matches `reference` on rays up to `max_angle`
    (least squares in pixels, Levenberg-Marquardt on the model's analytic d_pixel_d_params)."""
    th = np.linspace(0.0, max_angle, 40)[1:]
    ph = np.linspace(0.0, 2 * math.pi, 12, endpoint=False)
    T, P = np.meshgrid(th, ph)
    rays = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    target, _ = reference.project(rays)
    cam = camera_from_colmap(model, reference.width, reference.height, start)
    lam = 1e-3

    def err(c):
        px, _ = c.project(rays)
        return (px - target).ravel()

    e = err(cam)
    cost = float(e @ e)
    for _ in range(iterations):
        _, _, _, Jp = cam.project_with_jacobians(rays)
        J = Jp.reshape(-1, cam.num_params)
        H = J.T @ J
        g = J.T @ e
        improved = False
        for _ in range(20):
            step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g)
            try:
                new = cam.with_params(cam.params + step)
            except ValueError:
                lam *= 10
                continue
            en = err(new)
            cn = float(en @ en)
            if np.isfinite(cn) and cn < cost:
                cam, e, lam, improved = new, en, lam * 0.3, True
                rel = (cost - cn) / max(cost, 1e-300)
                cost = cn
                break
            lam *= 10
        if not improved or rel < 1e-12:
            break
    return cam


def initial_intrinsics(model: str, width: int, height: int, pixels: list[np.ndarray],
                       objs: list[np.ndarray], max_views: int = 8) -> tuple[CameraModel, float]:
    """A first guess of camera `model` from its views' corners (see the module docstring).

    Returns the camera and the generic model's median view RMS (px) as a plausibility check.
    """
    order = np.argsort([-len(p) for p in pixels])[:max_views]
    pix = [pixels[i] for i in order]
    obj = [objs[i] for i in order]
    fisheye = model in FISHEYE_MODELS
    f, rms = search_focal(fisheye, width, height, pix, obj)
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    generic = generic_camera(fisheye, width, height, f, cx, cy)
    logger.info("initial %s: f = %.2f px (generic model, median view RMS %.2f px)",
                model, f, rms)
    if model in ("OPENCV_FISHEYE", "OPENCV"):
        return camera_from_colmap(model, width, height, [f, f, cx, cy, 0, 0, 0, 0]), rms
    if model == "PINHOLE":
        return generic, rms
    # models without the generic one inside: fit over the observed field of view
    angles = np.concatenate([np.arccos(np.clip(generic.unproject(p)[:, 2], -1, 1)) for p in pix])
    max_angle = float(min(np.max(angles) + math.radians(5), math.radians(175)))
    if model == "EUCM":
        start = np.array([f, f, cx, cy, 0.5, 1.0]) if fisheye else np.array([f, f, cx, cy, 0, 1])
    else:
        raise EstimationError(f"no intrinsics initialisation for camera model {model}")
    return fit_model(model, generic, max_angle, start), rms
