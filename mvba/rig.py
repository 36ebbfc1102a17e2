"""A camera rig: cameras, their `cam_from_rig` poses, stereo pairs and image noise; `rig.yaml` I/O.

Format (docs/formats.md §3)::

    cameras:
      - name: cam0
        model: OPENCV_FISHEYE
        width: 752
        height: 480
        params: [fx, fy, cx, cy, k1, k2, k3, k4]   # COLMAP order, mvba pixel convention
        max_ray_angle_deg: 97.5
        cam_from_rig: {rotation_wxyz: [1, 0, 0, 0], translation: [0, 0, 0]}   # metres
        pixel_sigma: 0.5
        sigma:                    # OPTIONAL a-priori std of this calibration (mvba calibrate)
          params: [sfx, sfy, scx, scy, sk1, sk2, sk3, sk4]   # params order/units; null: unknown
          # rad; m; null: unknown
          cam_from_rig: {rotation: [sx, sy, sz], translation: [sx, sy, sz]}
    stereo_pairs: [[cam0, cam1], [cam2, cam3]]

`sigma` (`CalibrationSigma`): standard deviations of the calibrated values, used as a-priori
observations by compare-batch's calibrating bundle adjustment. ``rotation``: std of the three
components of ``log(R R_calib^T)`` (rad, axis-angle of a left rotation, camera frame);
``translation``: std of the three components of cam_from_rig's translation (m, camera frame).
A file without `sigma` is valid (no a-priori precision known).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import yaml

from mvba.cameras import CameraModel, camera_from_colmap
from mvba.config import finite_float, read_yaml, short_repr
from mvba.errors import ConfigError
from mvba.geometry import Rigid3

_CAMERA_KEYS = {"name", "model", "width", "height", "params", "max_ray_angle_deg",
                "cam_from_rig", "pixel_sigma", "sigma", "image_blur_px"}
_SIGMA_KEYS = ("params", "cam_from_rig")          # in the order a missing one is named
MAX_IMAGE_BLUR_PX = 3.0     # image_blur_px's range: the tracker's `klt.image_blur_px` (calibrate's
#                             edge bands of <= 5 px either side measure at most 2.5)
_SIGMA_POSE_KEYS = ("rotation", "translation")
_POSE_KEYS = {"rotation_wxyz", "translation"}
_RIG_KEYS = {"cameras", "stereo_pairs"}
_MAX_IMAGE_SIDE = 100_000  # pixels; larger sizes are typos (and overflow image-sized arrays)


@dataclass(frozen=True)
class CalibrationSigma:
    """A-priori standard deviations of one camera's calibration (rig.yaml `sigma:` block).

    `params` (P,): std of each intrinsic parameter, in the camera's params order and units
    (pixels for focal lengths and principal point).
    `rotation` (3,) rad: std of the components of ``log(R R_calib^T)`` (left, camera frame).
    `translation` (3,) m: std of the components of cam_from_rig's translation (camera frame).
    NaN (``null`` in rig.yaml): not known, no prior on that value (e.g. a camera whose
    cam_from_rig calibrate held). Every given value is finite and > 0.
    """
    params: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self) -> None:
        for k, n in (("params", None), ("rotation", 3), ("translation", 3)):
            v = np.asarray(getattr(self, k), dtype=float).reshape(-1).copy()
            if n is not None and v.size != n:
                raise ConfigError(f"sigma.{k} must have {n} values, found {v.size}")
            known = v[~np.isnan(v)]
            if not np.all(np.isfinite(known) & (known > 0)):
                raise ConfigError(f"sigma.{k} must be finite and positive, found "
                                  f"{short_repr(v.tolist())}")
            v.setflags(write=False)
            object.__setattr__(self, k, v)

    @classmethod
    def from_covariance(cls, params_cov, cam_from_rig_cov, cam_from_rig: Rigid3,
                        fixed=()) -> "CalibrationSigma":
        """What `mvba calibrate` passes: `params_cov` (P,P) of the intrinsics (params order,
        params' units), `cam_from_rig_cov` (6,6) of the left perturbation ``[omega, v]`` of
        `cam_from_rig` (``T' = exp([omega, v]) T``; rad, m) and that pose. The translation std
        is that of ``t' = exp(omega) t + v``, i.e. of ``v - [t]x omega`` to first order.
        `fixed`: indices of parameters that were not estimated (std NaN: no prior)."""
        P = np.asarray(params_cov, dtype=float)
        Cp = np.asarray(cam_from_rig_cov, dtype=float)
        if P.ndim != 2 or P.shape[0] != P.shape[1] or Cp.shape != (6, 6):
            raise ConfigError(f"calibration covariance must be (P,P) and (6,6), found "
                              f"{P.shape} and {Cp.shape}")
        sp = np.sqrt(np.clip(np.diag(P), 0.0, None))
        sp[list(fixed)] = np.nan
        sp[sp == 0] = np.nan       # not estimated: unknown
        t = np.asarray(cam_from_rig.translation, dtype=float)
        J = np.zeros((3, 6))
        J[:, :3] = -np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        J[:, 3:] = np.eye(3)
        st = np.sqrt(np.clip(np.diag(J @ Cp @ J.T), 0.0, None))
        sr = np.sqrt(np.clip(np.diag(Cp)[:3], 0.0, None))
        sr[sr == 0] = np.nan       # a held pose (e.g. the reference camera): unknown
        st[st == 0] = np.nan
        return cls(sp, sr, st)

    def to_dict(self) -> dict:
        def out(a):
            return [None if np.isnan(v) else float(v) for v in a]

        return {"params": out(self.params),
                "cam_from_rig": {"rotation": out(self.rotation),
                                 "translation": out(self.translation)}}


@dataclass(frozen=True)
class RigCamera:
    """One camera of the rig."""
    name: str                 # unique name, also the image folder name (cam0, ...)
    camera: CameraModel       # intrinsics: pixel <-> ray
    cam_from_rig: Rigid3      # pose of the rig frame in the camera frame (metres)
    pixel_sigma: float = 0.5  # std of a measured image point (pixels)
    sigma: CalibrationSigma | None = None   # a-priori precision of the calibration, if known
    image_blur_px: float | None = None  # the images' own blur (Gaussian sigma, px), measured by
    #                                     `mvba calibrate` on the board edges; None: not known

    def __post_init__(self) -> None:
        if self.sigma is not None and len(self.sigma.params) != len(self.camera.params):
            raise ConfigError(f"camera {self.name}: sigma.params has {len(self.sigma.params)} "
                              f"values, the {self.camera.model_name} model "
                              f"{len(self.camera.params)} params")


@dataclass
class Rig:
    """Cameras rigidly mounted together; `stereo_pairs` are index pairs with overlap."""
    cameras: list[RigCamera]
    stereo_pairs: list[tuple[int, int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ConfigError(f"camera names must be unique, found {names}")
        for a, b in self.stereo_pairs:
            if not (0 <= a < len(self.cameras) and 0 <= b < len(self.cameras)) or a == b:
                raise ConfigError(f"stereo pair ({a}, {b}) does not name two cameras of {names}")

    def __len__(self) -> int:
        return len(self.cameras)

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def index(self, name: str) -> int:
        """Index of camera `name`; `ConfigError` if the rig has no such camera."""
        try:
            return self.names.index(name)
        except ValueError:
            raise ConfigError(f"rig has no camera '{name}' (cameras: {', '.join(self.names)})") \
                from None

    def cam_from_rig_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(C,3,3) rotations and (C,3) translations of all `cam_from_rig`, for vectorised code."""
        R = np.stack([c.cam_from_rig.rotation_matrix for c in self.cameras])
        t = np.stack([c.cam_from_rig.translation for c in self.cameras])
        return R, t

    def observation_rays(self, camera: np.ndarray, pixel: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
        """(rays (N, 3), angular sigma (N,) rad) of pixels (N, 2) seen by cameras `camera`
        (N,): each camera's unprojection and the ray sigma of its `pixel_sigma`."""
        pixel = np.asarray(pixel, float)
        rays, sigma = np.zeros((len(pixel), 3)), np.zeros(len(pixel))
        for c, rc in enumerate(self.cameras):
            m = camera == c
            if np.any(m):
                rays[m] = rc.camera.unproject(pixel[m])
                sigma[m] = rc.camera.ray_sigma(pixel[m], rc.pixel_sigma)
        return rays, sigma

    def replace_camera(self, index: int, **changes) -> "Rig":
        """A copy of the rig with camera `index` changed (e.g. `camera=..., cam_from_rig=...`)."""
        cams = list(self.cameras)
        old = cams[index]
        cams[index] = replace(old, **changes)
        return Rig(cams, list(self.stereo_pairs))

    def has_sigma(self) -> bool:
        """True if every camera carries an a-priori `sigma` block."""
        return all(c.sigma is not None for c in self.cameras)

    # ---------------------------------------------------------------- I/O
    def to_dict(self) -> dict:
        cams = []
        for c in self.cameras:
            cams.append({
                "name": c.name,
                "model": c.camera.model_name,
                "width": int(c.camera.width),
                "height": int(c.camera.height),
                "params": [float(p) for p in c.camera.params],
                "max_ray_angle_deg": float(math.degrees(c.camera.max_ray_angle)),
                "cam_from_rig": {
                    "rotation_wxyz": [float(v) for v in c.cam_from_rig.rotation_wxyz],
                    "translation": [float(v) for v in c.cam_from_rig.translation],
                },
                "pixel_sigma": float(c.pixel_sigma),
            })
            if c.sigma is not None:
                cams[-1]["sigma"] = c.sigma.to_dict()
            if c.image_blur_px is not None:
                cams[-1]["image_blur_px"] = round(float(c.image_blur_px), 4)
        pairs = [[self.cameras[a].name, self.cameras[b].name] for a, b in self.stereo_pairs]
        return {"cameras": cams, "stereo_pairs": pairs}

    def save(self, path: str | Path) -> Path:
        """Write rig.yaml atomically; returns the path."""
        from mvba.io.atomic import atomic_write_text

        text = yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None,
                              width=100)
        return atomic_write_text(path, text)

    @classmethod
    def load(cls, path: str | Path) -> "Rig":
        """Read and validate rig.yaml; every problem is a `ConfigError` naming file and key."""
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: rig file not found; pass --rig PATH to a rig.yaml "
                              "(written by `mvba calibrate` or `mvba simulate`)")
        return cls.from_dict(read_yaml(path), source=str(path))

    @classmethod
    def from_dict(cls, data, source: str = "<rig>") -> "Rig":
        if not isinstance(data, dict):
            found = "an empty file" if data is None else type(data).__name__
            raise ConfigError(f"{source}: expected a mapping with 'cameras' and 'stereo_pairs', "
                              f"found {found}")
        _reject_unknown(data, _RIG_KEYS, source, "")
        cams_data = data.get("cameras")
        if not isinstance(cams_data, list) or not cams_data:
            raise ConfigError(f"{source}: 'cameras' must be a non-empty list of cameras")
        cameras = [_camera_from_dict(c, source, f"cameras[{i}]")
                   for i, c in enumerate(cams_data)]
        names = [c.name for c in cameras]
        if len(set(names)) != len(names):
            raise ConfigError(f"{source}: camera names must be unique, found "
                              f"{short_repr(names)}")
        pairs = []
        pairs_data = data.get("stereo_pairs") or []
        if not isinstance(pairs_data, list):
            raise ConfigError(f"{source}: 'stereo_pairs' must be a list of [name, name] pairs")
        for i, pair in enumerate(pairs_data):
            key = f"stereo_pairs[{i}]"
            if not isinstance(pair, (list, tuple)) or len(pair) != 2:
                raise ConfigError(f"{source}: '{key}' must be a pair of camera names, "
                                  f"found {short_repr(pair)}")
            idx = []
            for name in pair:
                if name not in names:
                    raise ConfigError(f"{source}: '{key}' names camera {short_repr(name)}, "
                                      f"but the rig has {short_repr(names)}")
                idx.append(names.index(name))
            if idx[0] == idx[1]:
                raise ConfigError(f"{source}: '{key}' pairs camera {short_repr(pair[0])} "
                                  "with itself")
            pairs.append((idx[0], idx[1]))
        return cls(cameras, pairs)


def _reject_unknown(data: dict, known, source: str, prefix: str) -> None:
    for k in data:
        if k not in known:
            raise ConfigError(f"{source}: unknown key '{prefix}{k}' (known keys: "
                              f"{', '.join(sorted(known))}); check its spelling")


def _numbers(value, n: int | None, source: str, key: str) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise ConfigError(f"{source}: '{key}' must be a list of numbers, "
                          f"found {short_repr(value)}")
    if n is not None and len(value) != n:
        raise ConfigError(f"{source}: '{key}' must have {n} numbers, found {len(value)}")
    try:
        arr = np.asarray(value, dtype=float)
    except OverflowError:  # an integer beyond the float range
        arr = np.array([np.inf])
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{source}: '{key}' contains a non-finite number: "
                          f"{short_repr(value)}")
    return arr


def _camera_from_dict(data, source: str, key: str) -> RigCamera:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: '{key}' must be a mapping, found {short_repr(data)}")
    _reject_unknown(data, _CAMERA_KEYS, source, f"{key}.")
    for required in ("name", "model", "width", "height", "params"):
        if required not in data:
            raise ConfigError(f"{source}: '{key}.{required}' is missing")
    name = data["name"]
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{source}: '{key}.name' must be a non-empty string, "
                          f"found {short_repr(name)}")
    if name in (".", "..") or any(ch in name for ch in "/\\\0"):
        raise ConfigError(f"{source}: '{key}.name' must be a plain folder name (the camera's "
                          f"images are read from SEQUENCE/NAME), found {short_repr(name, 40)}")
    key = f"{key}({name if name.isprintable() and len(name) <= 40 else short_repr(name, 40)})"
    for dim in ("width", "height"):
        v = data[dim]
        if isinstance(v, bool) or not isinstance(v, int) or not 0 < v <= _MAX_IMAGE_SIDE:
            raise ConfigError(f"{source}: '{key}.{dim}' must be a positive integer (pixels, at "
                              f"most {_MAX_IMAGE_SIDE}), found {short_repr(v)}")
    params = _numbers(data["params"], None, source, f"{key}.params")
    max_angle = data.get("max_ray_angle_deg")
    if max_angle is not None:
        max_angle = finite_float(max_angle, source, f"{key}.max_ray_angle_deg")
        if not 0 < max_angle <= 180:
            raise ConfigError(f"{source}: '{key}.max_ray_angle_deg' must be in (0, 180], "
                              f"found {max_angle}")
        max_angle = math.radians(max_angle)
    try:
        camera = camera_from_colmap(str(data["model"]), data["width"], data["height"], params,
                                    max_ray_angle=max_angle)
    except ValueError as e:
        raise ConfigError(f"{source}: '{key}': {e}") from None
    _check_field_of_view(camera, source, key)
    pose = data.get("cam_from_rig", {"rotation_wxyz": [1, 0, 0, 0], "translation": [0, 0, 0]})
    if not isinstance(pose, dict):
        raise ConfigError(f"{source}: '{key}.cam_from_rig' must be a mapping with "
                          f"rotation_wxyz and translation, found {short_repr(pose)}")
    _reject_unknown(pose, _POSE_KEYS, source, f"{key}.cam_from_rig.")
    q = _numbers(pose.get("rotation_wxyz"), 4, source, f"{key}.cam_from_rig.rotation_wxyz")
    t = _numbers(pose.get("translation"), 3, source, f"{key}.cam_from_rig.translation")
    with np.errstate(over="ignore"):  # [1e308, ...] has norm inf: rejected just below
        q_norm = float(np.linalg.norm(q))
    if abs(q_norm - 1.0) > 1e-6:
        raise ConfigError(f"{source}: '{key}.cam_from_rig.rotation_wxyz' must be a unit "
                          f"quaternion, found norm {q_norm:.6g}")
    sigma = data.get("pixel_sigma", 0.5)
    sigma = finite_float(sigma, source, f"{key}.pixel_sigma")
    if sigma <= 0:
        raise ConfigError(f"{source}: '{key}.pixel_sigma' must be positive, found {sigma}")
    calib_sigma = _sigma_from_dict(data["sigma"], len(camera.params), camera.model_name,
                                   source, f"{key}.sigma") if "sigma" in data else None
    blur = data.get("image_blur_px")
    if blur is not None:
        blur = finite_float(blur, source, f"{key}.image_blur_px")
        if not 0 < blur <= MAX_IMAGE_BLUR_PX:
            raise ConfigError(f"{source}: '{key}.image_blur_px' must be in (0, "
                              f"{MAX_IMAGE_BLUR_PX:g}] px (the images' blur sigma that mvba "
                              f"calibrate measures), found {blur}")
    return RigCamera(name=name, camera=camera, cam_from_rig=Rigid3(q / q_norm, t),
                     pixel_sigma=sigma, sigma=calib_sigma, image_blur_px=blur)


MIN_FIELD_OF_VIEW_DEG = 1.0     # the whole image within a smaller cone: absurd intrinsics


def _check_field_of_view(camera, source: str, key: str, n: int = 24) -> None:
    """`ConfigError` when the camera model leaves no pixel of an n x n grid over the image with
    a valid ray (cx far outside, fx ~ 0, max_ray_angle_deg ~ 0: the camera would be masked out
    entirely and every image read as "dark"), or maps the whole image into less than
    `MIN_FIELD_OF_VIEW_DEG` around the optical axis (k1 = 1e6)."""
    w, h = camera.width, camera.height
    u = (np.arange(n) + 0.5) / n * w - 0.5
    v = (np.arange(n) + 0.5) / n * h - 0.5
    grid = np.stack(np.meshgrid(u, v), axis=-1).reshape(-1, 2)
    rays, valid = camera.unproject_with_validity(grid)
    params = ", ".join(f"{p} {x:.4g}" for p, x in zip(camera.param_names, camera.params))
    limit = math.degrees(camera.max_ray_angle)
    if not valid.any():
        raise ConfigError(f"{source}: '{key}': no pixel of the {w} x {h} image has a ray within "
                          f"the field of view (max_ray_angle_deg {limit:.4g}; {params}); the "
                          "camera would see nothing: check its intrinsics")
    with np.errstate(invalid="ignore"):
        angle = np.degrees(np.arccos(np.clip(rays[valid][:, 2], -1.0, 1.0)))
    if np.nanmax(angle) < MIN_FIELD_OF_VIEW_DEG:
        raise ConfigError(f"{source}: '{key}': the whole {w} x {h} image lies within "
                          f"{np.nanmax(angle):.3g} deg of the optical axis (expected a field "
                          f"of view of at least {MIN_FIELD_OF_VIEW_DEG:g} deg; {params}): "
                          "check its intrinsics")


def _positive(value, n: int, source: str, key: str, allow_null: bool) -> np.ndarray:
    """`n` finite positive numbers (None -> NaN where `allow_null`) of `value`, or ConfigError."""
    what = "positive numbers" + (" or null" if allow_null else "")
    if not isinstance(value, (list, tuple)) or len(value) != n or not all(
            (v is None and allow_null) or
            (isinstance(v, (int, float)) and not isinstance(v, bool)) for v in value):
        raise ConfigError(f"{source}: '{key}' must be a list of {n} {what} (standard "
                          f"deviations), found {short_repr(value)}")
    arr = np.array([np.nan if v is None else float(v) for v in value])
    known = arr[~np.isnan(arr)]
    if not np.all(np.isfinite(known) & (known > 0)):
        raise ConfigError(f"{source}: '{key}' must be {what} (standard deviations), found "
                          f"{short_repr(value)}")
    return arr


def _checked_mapping(data, keys, source: str, key: str, what: str, missing_hint: str = ""):
    """`data` as a mapping with every one of `keys` and no other key, else a one-line
    ConfigError naming `key` (`what`: what the mapping holds; `missing_hint`: why a key is
    needed)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: '{key}' must be a mapping with {what}, found "
                          f"{short_repr(data)}")
    _reject_unknown(data, keys, source, f"{key}.")
    for required in keys:
        if required not in data:
            raise ConfigError(f"{source}: '{key}.{required}' is missing{missing_hint}")
    return data


def _sigma_from_dict(data, num_params: int, model: str, source: str,
                     key: str) -> CalibrationSigma:
    _checked_mapping(data, _SIGMA_KEYS, source, key,
                     "params and cam_from_rig (standard deviations)",
                     " (a sigma block gives both params and cam_from_rig)")
    if not isinstance(data["params"], (list, tuple)) or len(data["params"]) != num_params:
        raise ConfigError(f"{source}: '{key}.params' must have one std per parameter of "
                          f"{model} ({num_params}), found {short_repr(data['params'])}")
    sp = _positive(data["params"], num_params, source, f"{key}.params", allow_null=True)
    pose = _checked_mapping(data["cam_from_rig"], _SIGMA_POSE_KEYS, source, f"{key}.cam_from_rig",
                            "rotation (rad) and translation (m)")
    sr = _positive(pose["rotation"], 3, source, f"{key}.cam_from_rig.rotation", True)
    st = _positive(pose["translation"], 3, source, f"{key}.cam_from_rig.translation", True)
    return CalibrationSigma(sp, sr, st)
