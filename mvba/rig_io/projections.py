"""Other tools' camera models as plain projections, and fitting mvba's models to them.

A `ForeignCamera` is a camera model of Kalibr, Basalt, COLMAP or ROS written out from that
tool's definition: ``project(rays (N,3)) -> (pixels (N,2), valid (N,))`` in the **mvba pixel
convention** (centre of the top-left pixel at (0, 0); readers shift COLMAP's 0.5 first).
`convert_camera` turns one into an mvba `CameraModel`: by the exact parameter mapping where the
models agree, else by a least-squares fit of an mvba model over the field of view, and measures
the conversion error in pixels on rays of the field of view in both cases.

Models here (r, theta: radius and angle of the ray; m = (x, y) / z):

- ``pinhole``: m; ``radtan`` (Kalibr, ROS plumb_bob with k3 = 0, COLMAP OPENCV): OpenCV's
  k1, k2, p1, p2; ``rational`` (ROS rational_polynomial, COLMAP FULL_OPENCV, Basalt
  pinhole-radtan8): k1 k2 p1 p2 k3 k4 k5 k6 with radial (1 + k1 r^2 + k2 r^4 + k3 r^6) /
  (1 + k4 r^2 + k5 r^4 + k6 r^6).
- ``equidistant`` (Kalibr pinhole-equi, ROS equidistant = cv2.fisheye, COLMAP OPENCV_FISHEYE):
  theta = atan(|m|) (z > 0 only); ``kb4`` (Basalt): theta = atan2(r, z), past 90 degrees.
- ``fov`` (Devernay-Faugeras; Kalibr fov, COLMAP FOV, Basalt fov): r_d = atan2(2 r tan(w/2), z) / w.
- ``omni`` (Mei's unified model, Kalibr omni with radtan): m = (x, y) / (z + xi |X|).
- ``ds`` (double sphere, Usenko et al. 3DV 2018): d1 = |X|, d2 = |(x, y, xi d1 + z)|,
  m = (x, y) / (alpha d2 + (1 - alpha)(xi d1 + z)); mvba's DOUBLE_SPHERE exactly, used when
  asked for (``--model DOUBLE_SPHERE``), else fitted with a COLMAP model.
- ``eucm``: mvba's EUCM; ``ucm`` (Basalt) = EUCM with beta = 1.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from mvba.cameras import CameraModel, camera_from_colmap
from mvba.cameras.base import model_class
from mvba.errors import ConfigError

Projector = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]

PINHOLE_DOMAIN = math.radians(89.0)       # perspective models: rays with z > 0, as mvba caps
ATAN_DOMAIN = math.radians(89.9)          # models of theta = atan(r / z): z > 0
_FIT_GRID = (40, 48)                      # (angles, azimuths) of the rays a fit uses
_EVAL_GRID = (91, 120)                    # (angles, azimuths) of the rays an error is measured on


@dataclass(frozen=True)
class ForeignCamera:
    """One camera as another tool defines it (mvba pixel convention)."""
    label: str                 # e.g. "kalibr ds", "ros plumb_bob": named in reports
    width: int
    height: int
    focal: tuple[float, float, float, float]   # fx, fy, cx, cy: the start of a fit
    project: Projector
    domain: float              # rad: largest ray angle the model's formula is defined for
    exact: tuple[str, tuple[float, ...]] | None = None   # (mvba model, params) if identical
    fit_models: tuple[str, ...] = ()           # mvba models to fit, best one kept


@dataclass(frozen=True)
class Conversion:
    """How one camera was converted and how far the result is from its source."""
    camera: str                # camera name in the rig
    source: str                # ForeignCamera.label, or the mvba model on export
    target: str                # mvba model (import) or the format's model (export)
    exact: bool                # parameters mapped one to one (the error is rounding only)
    max_px: float              # largest pixel distance over the measured rays
    rms_px: float
    fov_deg: float             # half field of view measured over (deg from the axis)
    rays: int                  # rays the error was measured on
    notes: tuple[str, ...] = field(default_factory=tuple)

    def line(self) -> str:
        how = "exact mapping" if self.exact else "fitted"
        text = (f"{self.camera}: {self.source} -> {self.target} ({how}): error max "
                f"{self.max_px:.3g} px, RMS {self.rms_px:.3g} px over {self.rays} rays within "
                f"{self.fov_deg:.1f} deg")
        return text + "".join(f"; {n}" for n in self.notes)

    def to_dict(self) -> dict:
        return {"camera": self.camera, "source": self.source, "target": self.target,
                "exact": self.exact, "max_px": self.max_px, "rms_px": self.rms_px,
                "fov_deg": self.fov_deg, "rays": self.rays, "notes": list(self.notes)}


# ----------------------------------------------------------------------------- projections
def _split(rays: np.ndarray):
    rays = np.asarray(rays, dtype=float)
    return rays[:, 0], rays[:, 1], rays[:, 2]


def _apply_k(fx, fy, cx, cy, mx, my) -> np.ndarray:
    return np.stack([fx * mx + cx, fy * my + cy], axis=-1)


def rational_distort(mx, my, k: tuple[float, ...]):
    """OpenCV's distortion of normalised points with k = (k1, k2, p1, p2[, k3, k4, k5, k6])."""
    k1, k2, p1, p2, k3, k4, k5, k6 = (tuple(k) + (0.0,) * 8)[:8]
    r2 = mx * mx + my * my
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = mx * radial + 2 * p1 * mx * my + p2 * (r2 + 2 * mx * mx)
    yd = my * radial + p1 * (r2 + 2 * my * my) + 2 * p2 * mx * my
    return xd, yd


def perspective(fx, fy, cx, cy, k: tuple[float, ...] = ()) -> Projector:
    """Pinhole with OpenCV's radtan / rational distortion `k` (empty: none)."""
    def project(rays):
        x, y, z = _split(rays)
        with np.errstate(divide="ignore", invalid="ignore"):
            mx, my = rational_distort(x / z, y / z, k) if len(k) else (x / z, y / z)
        return _apply_k(fx, fy, cx, cy, mx, my), z > 0
    return project


def equidistant(fx, fy, cx, cy, k: tuple[float, ...], past_90: bool) -> Projector:
    """Kannala-Brandt theta_d = theta (1 + k1 t^2 + ... + k4 t^8) (fewer k: the rest 0).
    `past_90`: theta = atan2(r, z) (Basalt kb4), else atan(r / z) (cv2.fisheye, Kalibr)."""
    kk = (tuple(k) + (0.0,) * 4)[:4]

    def project(rays):
        x, y, z = _split(rays)
        r = np.hypot(x, y)
        with np.errstate(divide="ignore", invalid="ignore"):
            theta = np.arctan2(r, z) if past_90 else np.arctan(r / z)
            t2 = theta * theta
            td = theta * (1 + t2 * (kk[0] + t2 * (kk[1] + t2 * (kk[2] + t2 * kk[3]))))
            s = np.where(r > 0, td / np.where(r > 0, r, 1.0), 1.0 / np.where(z != 0, z, 1.0))
        valid = np.ones(len(x), bool) if past_90 else z > 0
        return _apply_k(fx, fy, cx, cy, x * s, y * s), valid
    return project


def fov_model(fx, fy, cx, cy, w: float) -> Projector:
    """The FOV model r_d = atan2(2 r tan(w / 2), z) / w (normalised radius)."""
    def project(rays):
        x, y, z = _split(rays)
        r = np.hypot(x, y)
        with np.errstate(divide="ignore", invalid="ignore"):
            rd = np.arctan2(2 * r * math.tan(w / 2), z) / w
            s = np.where(r > 0, rd / np.where(r > 0, r, 1.0), 1.0 / z)
        return _apply_k(fx, fy, cx, cy, x * s, y * s), np.ones(len(x), bool)
    return project


def omni(fx, fy, cx, cy, xi: float, k: tuple[float, ...] = ()) -> Projector:
    """Mei's unified model with radtan distortion (Kalibr omni)."""
    def project(rays):
        x, y, z = _split(rays)
        d = np.sqrt(x * x + y * y + z * z)
        den = z + xi * d
        with np.errstate(divide="ignore", invalid="ignore"):
            mx, my = x / den, y / den
            if len(k):
                mx, my = rational_distort(mx, my, k)
        lim = -min(xi, 1.0 / xi) if xi > 0 else 0.0
        return _apply_k(fx, fy, cx, cy, mx, my), z > lim * d
    return project


def double_sphere(fx, fy, cx, cy, xi: float, alpha: float) -> Projector:
    """The double sphere model (Basalt ds, Kalibr ds)."""
    w1 = alpha / (1 - alpha) if alpha <= 0.5 else (1 - alpha) / alpha
    w2 = (w1 + xi) / math.sqrt(max(2 * w1 * xi + xi * xi + 1, 1e-300))

    def project(rays):
        x, y, z = _split(rays)
        d1 = np.sqrt(x * x + y * y + z * z)
        zs = xi * d1 + z
        d2 = np.sqrt(x * x + y * y + zs * zs)
        den = alpha * d2 + (1 - alpha) * zs
        with np.errstate(divide="ignore", invalid="ignore"):
            pix = _apply_k(fx, fy, cx, cy, x / den, y / den)
        return pix, z > -w2 * d1
    return project


def double_sphere_domain(xi: float, alpha: float) -> float:
    w1 = alpha / (1 - alpha) if alpha <= 0.5 else (1 - alpha) / alpha
    w2 = (w1 + xi) / math.sqrt(max(2 * w1 * xi + xi * xi + 1, 1e-300))
    return math.acos(max(-1.0, min(1.0, -w2)))


def mvba_projector(camera: CameraModel) -> Projector:
    """An mvba camera's projection as a `Projector` (valid: within its model's domain)."""
    limit = camera.model_angle_limit

    def project(rays):
        pix, _ = camera.project(rays)
        return pix, np.arctan2(np.hypot(rays[:, 0], rays[:, 1]), rays[:, 2]) <= limit
    return project


def foreign_from_mvba(camera: CameraModel, label: str) -> ForeignCamera:
    """An mvba camera as a source (for an export whose format lacks its model)."""
    fx, fy, cx, cy = (float(v) for v in camera.params[:4])
    return ForeignCamera(label, camera.width, camera.height, (fx, fy, cx, cy),
                         mvba_projector(camera), camera.model_angle_limit,
                         exact=(camera.model_name, tuple(float(v) for v in camera.params)))


# ----------------------------------------------------------------------------- rays and FOV
def _rays(theta_max: float, n_theta: int, n_phi: int) -> np.ndarray:
    theta = np.linspace(0.0, theta_max, n_theta)
    phi = np.linspace(0.0, 2 * np.pi, n_phi, endpoint=False)
    t, p = np.meshgrid(theta[1:], phi, indexing="ij")
    rays = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    return np.concatenate([[[0.0, 0.0, 1.0]], rays])


def _in_image(pix: np.ndarray, width: int, height: int) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return (np.all(np.isfinite(pix), axis=1) & (pix[:, 0] >= -0.5) & (pix[:, 1] >= -0.5)
                & (pix[:, 0] <= width - 0.5) & (pix[:, 1] <= height - 0.5))


def one_to_one_limit(cam: ForeignCamera, samples: int = 2000, azimuths: int = 16) -> float:
    """Largest angle (rad, <= cam.domain) up to which the radius of the projected point from
    the principal point (in focal units) grows with the ray angle along every azimuth."""
    fx, fy, cx, cy = cam.focal
    theta = np.linspace(0.0, cam.domain, samples)
    limit = cam.domain
    for phi in np.linspace(0.0, np.pi, azimuths, endpoint=False):
        rays = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                         np.cos(theta)], -1)
        pix, valid = cam.project(rays)
        r = np.hypot((pix[:, 0] - cx) / fx, (pix[:, 1] - cy) / fy)
        with np.errstate(invalid="ignore"):
            bad = ~(valid[1:] & (np.diff(r) > 0))
        if np.any(bad):
            limit = min(limit, float(theta[int(np.argmax(bad))]))
    return limit


def field_of_view(cam: ForeignCamera, limit: float) -> float:
    """Half field of view (rad): the largest ray angle <= `limit` whose projection lands in the
    image (along any of 360 azimuths)."""
    rays = _rays(limit, 721, 360)
    pix, valid = cam.project(rays)
    inside = valid & _in_image(pix, cam.width, cam.height)
    angles = np.arctan2(np.hypot(rays[:, 0], rays[:, 1]), rays[:, 2])
    return float(angles[inside].max()) if np.any(inside) else 0.0


def image_rays(cam: ForeignCamera, fov: float, grid: tuple[int, int]) -> np.ndarray:
    """Rays within `fov` of the axis whose source projection is valid and in the image."""
    rays = _rays(fov, *grid)
    pix, valid = cam.project(rays)
    return rays[valid & _in_image(pix, cam.width, cam.height)]


def pixel_rays(camera: CameraModel, fov: float) -> np.ndarray:
    """Rays of `camera` through a grid of its pixels (every ~1/160 of the image side) and
    along the image border (pixel edges, 1 px apart), within `fov` of the axis."""
    w, h = camera.width, camera.height
    step = max(w, h) / 160.0
    gx, gy = np.meshgrid(np.arange(0.0, w, step), np.arange(0.0, h, step))
    xs, ys = np.linspace(-0.5, w - 0.5, w + 1), np.linspace(-0.5, h - 0.5, h + 1)
    left, right, top, bottom = np.full(h + 1, -0.5), np.full(h + 1, w - 0.5), \
        np.full(w + 1, -0.5), np.full(w + 1, h - 0.5)
    border = np.concatenate([np.stack([xs, top], 1), np.stack([xs, bottom], 1),
                             np.stack([left, ys], 1), np.stack([right, ys], 1)])
    px = np.concatenate([np.stack([gx.ravel(), gy.ravel()], 1), border])
    rays, valid = camera.unproject_with_validity(px)
    angle = np.arctan2(np.hypot(rays[:, 0], rays[:, 1]), rays[:, 2])
    return rays[valid & (angle <= fov)]


def conversion_error(cam: ForeignCamera, target: Projector, fov: float,
                     camera: CameraModel | None = None) -> tuple[float, float, int]:
    """(max, RMS) pixel distance between `cam` and `target`, rays: over the rays within `fov`
    of a grid in angle and azimuth that `cam` projects into the image, and (with `camera`, the
    mvba side of the conversion) over the rays of `camera`'s pixel grid and image border."""
    rays = image_rays(cam, fov, _EVAL_GRID)
    if camera is not None:
        extra = pixel_rays(camera, fov)
        src, ok = cam.project(extra)
        rays = np.concatenate([rays, extra[ok & _in_image(src, cam.width, cam.height)]])
    src, _ = cam.project(rays)
    dst, _ = target(rays)
    err = np.linalg.norm(dst - src, axis=1)
    err = np.where(np.isfinite(err), err, np.inf)
    return float(err.max()), float(np.sqrt(np.mean(err * err))), int(len(rays))


# ----------------------------------------------------------------------------- fitting
def _initial_params(model: str, focal) -> np.ndarray:
    fx, fy, cx, cy = focal
    extra = {"EUCM": [0.5, 1.0], "DOUBLE_SPHERE": [0.0, 0.5], "PINHOLE": []}.get(model,
                                                                                [0.0] * 4)
    return np.array([fx, fy, cx, cy] + extra, dtype=float)


def fit_model(cam: ForeignCamera, model: str, fov: float) -> CameraModel:
    """Least-squares fit of mvba `model` to `cam` over the rays of the image within `fov`
    (pixel residuals, analytic Jacobians); raises ConfigError if the fit leaves the model's
    parameter space."""
    from scipy.optimize import least_squares

    rays = image_rays(cam, fov, _FIT_GRID)
    target, _ = cam.project(rays)
    cls = model_class(model)
    lower = np.full(cls(cam.width, cam.height, _initial_params(model, cam.focal)).num_params,
                    -np.inf)
    upper = -lower
    if model == "EUCM":
        lower[4:], upper[4:] = [0.0, 1e-6], [1.0, np.inf]
    if model == "DOUBLE_SPHERE":
        lower[4:], upper[4:] = [-1.0, 0.0], [1.0, 1.0]

    def camera(p):
        return cls(cam.width, cam.height, p)

    def residuals(p):
        pix, _ = camera(p).project(rays)
        return (pix - target).ravel()

    def jacobian(p):
        return camera(p).project_with_jacobians(rays)[3].reshape(-1, len(p))

    p0 = np.clip(_initial_params(model, cam.focal), lower + 1e-9, upper - 1e-9)
    try:
        sol = least_squares(residuals, p0, jac=jacobian, bounds=(lower, upper), x_scale="jac",
                            xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200)
    except ValueError as e:           # a step left the model's domain (CameraConfigError)
        raise ConfigError(f"{cam.label}: fitting {model} failed ({e})") from None
    return camera(sol.x)


def convert_camera(cam: ForeignCamera, name: str, max_ray_angle: float | None = None,
                   model: str | None = None) -> tuple[CameraModel, Conversion]:
    """The mvba camera for `cam` and the conversion's error.

    The field of view is the part of the model's one-to-one domain that the image covers
    (`max_ray_angle` rad overrides it: the user knows the lens). `model` forces the mvba model
    (else: the exact one if there is one, otherwise the best fit of `cam.fit_models`).
    """
    notes = []
    domain = one_to_one_limit(cam)
    fov = field_of_view(cam, domain)
    if fov <= 0.0:
        raise ConfigError(f"camera {name} ({cam.label}): no ray of its model lands in its "
                          f"{cam.width}x{cam.height} image; check the intrinsics")
    if max_ray_angle is not None:
        if max_ray_angle > domain + 1e-9:
            notes.append(f"{cam.label} is defined to {math.degrees(domain):.1f} deg only; "
                         f"its formula is extended to the {math.degrees(max_ray_angle):.1f} "
                         "deg asked for")
        fov = max_ray_angle
    candidates = _candidates(cam, model)
    best = None
    for m in candidates:
        if cam.exact is not None and cam.exact[0] == m:
            mvba_cam, exact = model_class(m)(cam.width, cam.height, cam.exact[1]), True
        else:
            mvba_cam, exact = fit_model(cam, m, min(fov, domain)), False
        mx, rms, n = conversion_error(cam, mvba_projector(mvba_cam), min(fov, domain),
                                       mvba_cam)
        if best is None or mx < best[1]:
            best = (mvba_cam, mx, rms, n, exact)
    mvba_cam, mx, rms, n, exact = best
    final = camera_from_colmap(mvba_cam.model_name, cam.width, cam.height, mvba_cam.params,
                               max_ray_angle=min(fov, mvba_cam.model_angle_limit))
    if fov > mvba_cam.model_angle_limit + 1e-9:
        notes.append(f"field of view cut to {math.degrees(final.max_ray_angle):.1f} deg, where "
                     f"{final.model_name} stops being one-to-one")
    conv = Conversion(name, cam.label, final.model_name, exact, mx, rms,
                      math.degrees(min(fov, domain)), n, tuple(notes))
    return final, conv


def in_models(camera: CameraModel, name: str, models: tuple[str, ...]) -> CameraModel:
    """`camera` itself if its model is one of `models` (a format's), else OPENCV_FISHEYE
    fitted to it over its field of view (the caller reports the error against `camera`)."""
    if camera.model_name in models:
        return camera
    fc = foreign_from_mvba(camera, f"mvba {camera.model_name}")
    return convert_camera(fc, name, camera.max_ray_angle, "OPENCV_FISHEYE")[0]


def _candidates(cam: ForeignCamera, model: str | None) -> tuple[str, ...]:
    """The forced model; else the exact one if it is a COLMAP model (the double sphere is
    not: COLMAP export and compare-batch need one), else the models to fit."""
    from mvba.cameras import MODEL_NAMES

    if model is not None:
        model_class(model)            # unknown name: CameraConfigError listing the models
        return (model,)
    if cam.exact is not None and (cam.exact[0] in MODEL_NAMES or not cam.fit_models):
        return (cam.exact[0],)
    return cam.fit_models
