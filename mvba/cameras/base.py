"""The abstract camera model: pixel <-> unit ray in the camera frame, with Jacobians.

Conventions (docs/formats.md §1, docs/architecture.md "mvba.cameras"):

- **Pixels** use the mvba/OpenCV convention: the centre of the top-left pixel is (0, 0), so the
  image covers [-0.5, width - 0.5] x [-0.5, height - 0.5]. `params` hold the principal point in
  this convention; `colmap_params()` adds 0.5 to (cx, cy), `from_colmap_params` subtracts it.
- **Parameters** are in COLMAP order (`param_names`), e.g. OPENCV_FISHEYE = fx, fy, cx, cy, k1..k4.
- **Rays** are 3-vectors in the camera frame (x right, y down, z forward); any norm on input,
  unit norm on output. A ray is *valid* when its angle from the optical axis (+z) is at most
  `max_ray_angle` (rad); `max_ray_angle` never exceeds the angle up to which the model is
  defined and one-to-one (for fisheye models this can be well past 90 degrees).
- Everything vectorises over leading dimensions: rays `(..., 3)`, pixels `(..., 2)`.

Models are immutable; `with_params` returns a new one. Shapes and finiteness are checked once at
the public methods; errors are `ValueError` (model/parameter errors are `CameraConfigError`, a
`ValueError` that is also an `mvba.errors.ConfigError`).
"""
from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from numbers import Integral
from typing import Any, ClassVar

import numpy as np

from mvba.errors import ConfigError

logger = logging.getLogger(__name__)

# Registry of concrete models by COLMAP name, filled by CameraModel.__init_subclass__.
_REGISTRY: dict[str, type["CameraModel"]] = {}

# Leading-dimension batches of pixels processed at once by valid_mask (bounds memory).
_MASK_CHUNK_ROWS = 256
# valid_mask's fast path: rays sampled on the boundary cone, and the half width (px) of the
# band around the projected boundary where every pixel is tested exactly
_MASK_BOUNDARY_SAMPLES = 2048
_MASK_BAND_PX = 3


class CameraConfigError(ConfigError, ValueError):
    """A camera description is wrong: unknown model, wrong parameter count, bad value."""


def _as_float_array(a: Any, last: int, what: str) -> np.ndarray:
    """`a` as a float64 array of shape (..., last), finite; else a ValueError naming `what`."""
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be a numeric array of shape (..., {last}): {exc}") from None
    if arr.ndim == 0 or arr.shape[-1] != last:
        raise ValueError(f"{what} must have shape (..., {last}), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr).all(axis=-1)))
        raise ValueError(f"{what} must be finite; {bad} of {arr.size // last} contain NaN or inf")
    return arr


def _check_size(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (Integral, float)):
        raise CameraConfigError(f"camera {name} must be a positive integer, got {value!r}")
    if isinstance(value, float) and not value.is_integer():
        raise CameraConfigError(f"camera {name} must be a positive integer, got {value!r}")
    if int(value) <= 0:
        raise CameraConfigError(f"camera {name} must be a positive integer, got {value!r}")
    return int(value)


def ray_angle(rays: np.ndarray) -> np.ndarray:
    """Angle (rad) of rays (..., 3) from the optical axis +z, in [0, pi]; accurate everywhere."""
    rays = np.asarray(rays, dtype=np.float64)
    return np.arctan2(np.hypot(rays[..., 0], rays[..., 1]), rays[..., 2])


def _per_pixel(sig: np.ndarray, lead: tuple) -> np.ndarray:
    """`sig` broadcast to the pixels' leading shape (one-line ValueError when it cannot)."""
    try:
        return np.broadcast_to(sig, lead)
    except ValueError:
        raise ValueError(f"pixel_sigma of shape {sig.shape} does not broadcast to the pixels' "
                         f"leading shape {lead}") from None


class CameraModel(ABC):
    """A central camera: pixel <-> unit ray, valid up to `max_ray_angle` from the optical axis.

    Subclasses set `model_name` (the COLMAP name), `param_names` (COLMAP order) and implement
    `_project`, `_unproject`, `_model_angle_limit` (and optionally `_check_params`).
    """

    model_name: ClassVar[str]
    param_names: ClassVar[tuple[str, ...]]
    #: No model is used beyond this angle even if its formula allows it (rad).
    hard_max_ray_angle: ClassVar[float] = math.radians(179.0)

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        name = cls.__dict__.get("model_name")
        if name is not None:
            _REGISTRY[name] = cls

    def __init__(self, width: int, height: int, params: Any,
                 max_ray_angle: float | None = None) -> None:
        self._width = _check_size(width, "width")
        self._height = _check_size(height, "height")
        self._params = _params_array(type(self), params)
        self._check_params(self._params)
        if max_ray_angle is not None:
            try:
                requested = float(max_ray_angle)
            except (TypeError, ValueError):
                raise CameraConfigError(f"{self.model_name}: max_ray_angle must be a number in "
                                        f"radians, got {max_ray_angle!r}") from None
            if not (math.isfinite(requested) and 0.0 < requested <= math.pi):
                raise CameraConfigError(f"{self.model_name}: max_ray_angle must be in (0, pi] "
                                        f"radians, got {max_ray_angle!r}")
        else:
            requested = None
        self._requested_max_ray_angle = requested
        limit = min(float(self._model_angle_limit()), self.hard_max_ray_angle)
        if limit <= 0.0:
            raise CameraConfigError(f"{self.model_name}: parameters {self._params.tolist()} "
                                    f"define no valid field of view")
        self._model_limit = limit
        if requested is not None and requested > limit:
            logger.warning("%s: requested max_ray_angle %.3f deg exceeds the model's valid "
                           "range %.3f deg; using the latter", self.model_name,
                           math.degrees(requested), math.degrees(limit))
        self._max_ray_angle = limit if requested is None else min(requested, limit)
        self._params.flags.writeable = False

    # ----------------------------------------------------------------- properties
    @property
    def width(self) -> int:
        """Image width in pixels."""
        return self._width

    @property
    def height(self) -> int:
        """Image height in pixels."""
        return self._height

    @property
    def params(self) -> np.ndarray:
        """Parameters (P,) in COLMAP order, principal point in the mvba convention (read-only)."""
        return self._params

    @property
    def num_params(self) -> int:
        return len(self.param_names)

    @property
    def max_ray_angle(self) -> float:
        """Largest valid angle (rad) between a ray and the optical axis (half field of view)."""
        return self._max_ray_angle

    @property
    def model_angle_limit(self) -> float:
        """Angle (rad) up to which the model itself is defined and one-to-one (>= max_ray_angle)."""
        return self._model_limit

    # ----------------------------------------------------------------- hooks
    @abstractmethod
    def _project(self, rays: np.ndarray, jacobians: bool
                 ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """rays (N,3) finite, non-zero -> pixels (N,2) [, d_pixel_d_ray (N,2,3), d_pixel_d_params
        (N,2,P)] (None when `jacobians` is False)."""

    @abstractmethod
    def _unproject(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """pixels (N,2) finite -> (unit rays (N,3), has_preimage (N,) bool).

        `has_preimage` is False where no ray inside the model's domain maps to the pixel (outside
        the image circle); the ray returned there is the nearest one on the domain boundary."""

    @abstractmethod
    def _model_angle_limit(self) -> float:
        """Angle (rad) up to which the projection is defined and one-to-one."""

    def _check_params(self, params: np.ndarray) -> None:
        if params[0] <= 0.0 or params[1] <= 0.0:
            raise CameraConfigError(f"{self.model_name}: focal lengths fx, fy must be positive, "
                                    f"got {params[0]!r}, {params[1]!r}")

    # ----------------------------------------------------------------- projection
    def _project_checked(self, rays: Any, jacobians: bool):
        arr = _as_float_array(rays, 3, "rays")
        lead = arr.shape[:-1]
        flat = arr.reshape(-1, 3)
        zero = ~np.any(flat != 0.0, axis=1)
        work = np.where(zero[:, None], np.array([0.0, 0.0, 1.0]), flat)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            pix, d_ray, d_par = self._project(work, jacobians)
        valid = (~zero) & (ray_angle(work) <= self._max_ray_angle) & np.all(np.isfinite(pix), 1)
        if np.any(zero):
            pix = pix.copy()
            pix[zero] = np.nan
            if jacobians:
                d_ray[zero] = np.nan
                d_par[zero] = np.nan
        out = [pix.reshape(lead + (2,)), valid.reshape(lead)]
        if jacobians:
            out.append(d_ray.reshape(lead + (2, 3)))
            out.append(d_par.reshape(lead + (2, self.num_params)))
        return tuple(out)

    def project(self, rays: Any) -> tuple[np.ndarray, np.ndarray]:
        """Project rays (..., 3) (camera frame, any non-zero norm) to pixels (..., 2).

        Returns (pixels, valid). `valid` is True where the ray is within `max_ray_angle` of the
        optical axis (hence inside the model's domain). Pixels of invalid rays are still computed
        by the model formula where it is finite (e.g. folded back past the model limit); zero
        rays give NaN pixels and valid False.
        """
        return self._project_checked(rays, False)

    def project_with_jacobians(self, rays: Any
                               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Like `project`, plus d_pixel_d_ray (..., 2, 3) and d_pixel_d_params (..., 2, P).

        d_pixel_d_ray is the derivative w.r.t. the ray *as given* (not normalised); since the
        projection only depends on the direction, d_pixel_d_ray @ ray = 0. d_pixel_d_params is
        w.r.t. `params` (mvba convention; the 0.5 shift does not change derivatives). Exact and
        finite at and near the optical axis (analytic limits, no division by the radius).
        """
        return self._project_checked(rays, True)

    def unproject_with_validity(self, pixels: Any) -> tuple[np.ndarray, np.ndarray]:
        """Unproject pixels (..., 2) to (unit rays (..., 3), valid (...,) bool).

        valid is True where some ray inside the model's domain maps to the pixel and its angle
        from the optical axis is at most `max_ray_angle`. For a pixel beyond the model's image
        circle the returned ray is the one on the circle in the same image direction.
        """
        arr = _as_float_array(pixels, 2, "pixels")
        lead = arr.shape[:-1]
        flat = arr.reshape(-1, 2)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            rays, has = self._unproject(flat)
        valid = has & (ray_angle(rays) <= self._max_ray_angle)
        return rays.reshape(lead + (3,)), valid.reshape(lead)

    def unproject(self, pixels: Any) -> np.ndarray:
        """Unproject pixels (..., 2) (mvba convention) to unit rays (..., 3) in the camera frame.

        Valid past 90 degrees for the fisheye models. Use `unproject_with_validity` to learn which
        pixels lie inside the field of view.
        """
        return self.unproject_with_validity(pixels)[0]

    def ray_sigma(self, pixels: Any, pixel_sigma: Any) -> np.ndarray:
        """Angular standard deviation (rad) of the ray unprojected from `pixels` (..., 2).

        The pixel is assumed to carry isotropic noise of std `pixel_sigma` (scalar or array
        broadcastable to the leading shape). With J = d_pixel / d_ray (2x3, at the unit ray n;
        J n = 0), the ray's 2x2 covariance in the tangent plane of n is
        Sigma = pixel_sigma^2 (J_t^T J_t)^-1, J_t = J B for any orthonormal tangent basis B.
        Returned is sqrt(trace(Sigma) / 2), the root mean of its two eigenvalues, computed as
        pixel_sigma * sqrt(|J|_F^2 / (2 det(J J^T))) (basis free). At the optical axis of a
        fisheye with fx = fy = f this is pixel_sigma / f. inf where the pixel has no ray in the
        model's domain or the model is singular there; pixels beyond `max_ray_angle` but inside
        the model's domain get the propagated value.
        """
        sig, lead, rays, has, J = self._ray_jacobians(pixels, pixel_sigma)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            JJt = J @ np.swapaxes(J, -1, -2)
            det = JJt[:, 0, 0] * JJt[:, 1, 1] - JJt[:, 0, 1] * JJt[:, 1, 0]
            frob2 = np.einsum("nij,nij->n", J, J)
            unit = np.sqrt(frob2 / (2.0 * det))
        unit = np.where(has & (det > 0.0) & np.isfinite(unit), unit, np.inf).reshape(lead)
        return unit * _per_pixel(sig, lead)

    def ray_sqrt_information(self, pixels: Any, pixel_sigma: Any,
                             basis: Any = None) -> np.ndarray:
        """Square-root information W (..., 2, 2) of the ray unprojected from `pixels` (..., 2).

        With isotropic pixel noise of std `pixel_sigma` (scalar or broadcastable to the leading
        shape), the ray's tangent-plane covariance in the orthonormal basis B (..., 3, 2) of
        the unit ray n is Sigma = pixel_sigma^2 (J_t^T J_t)^-1, J_t = (d_pixel / d_ray) B;
        returned is W = J_t / pixel_sigma (W^T W = Sigma^-1; a tangent-plane ray offset dr
        moves the pixel by ~ pixel_sigma W dr). B defaults to `mvba.geometry.null_space(n)`,
        the basis of `mvba.estimation.residuals`; a given B must be orthonormal and orthogonal
        to n. `ray_sigma` is sqrt(trace(Sigma) / 2) of the same Sigma. All zeros (no
        information) where `ray_sigma` is inf: no ray in the model's domain, or singular.
        """
        from mvba.geometry.sphere import null_space

        sig, lead, rays, has, J = self._ray_jacobians(pixels, pixel_sigma)
        if basis is None:
            B = null_space(np.where(has[:, None], rays, np.array([0.0, 0.0, 1.0])))
        else:
            B = np.broadcast_to(_as_float_array(basis, 2, "basis"), lead + (3, 2)).reshape(-1, 3, 2)
        Jt = J @ B                                                       # (n, 2, 2)
        det = Jt[:, 0, 0] * Jt[:, 1, 1] - Jt[:, 0, 1] * Jt[:, 1, 0]
        good = has & np.all(np.isfinite(Jt), axis=(1, 2)) & (det != 0.0)
        Jt = np.where(good[:, None, None], Jt, 0.0).reshape(lead + (2, 2))
        return Jt / _per_pixel(sig, lead)[..., None, None]

    def _ray_jacobians(self, pixels: Any, pixel_sigma: Any):
        """(checked pixel_sigma, leading shape, rays (n, 3), has ray (n,), d pixel / d ray
        (n, 2, 3)) of `pixels` (..., 2), flattened: the common part of `ray_sigma` and
        `ray_sqrt_information`."""
        sig = np.asarray(pixel_sigma, dtype=np.float64)
        if not np.all(np.isfinite(sig)) or np.any(sig <= 0.0):
            raise ValueError(f"pixel_sigma must be positive and finite, got {pixel_sigma!r}")
        arr = _as_float_array(pixels, 2, "pixels")
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            rays, has = self._unproject(arr.reshape(-1, 2))
            _, J, _ = self._project(rays, True)
        return sig, arr.shape[:-1], rays, has, J

    # ----------------------------------------------------------------- image domain
    def in_image(self, pixels: Any) -> np.ndarray:
        """True where a pixel (..., 2) lies on the image: -0.5 <= u <= W - 0.5, same for v."""
        arr = _as_float_array(pixels, 2, "pixels")
        u, v = arr[..., 0], arr[..., 1]
        return (u >= -0.5) & (u <= self._width - 0.5) & (v >= -0.5) & (v <= self._height - 0.5)

    def valid_mask(self) -> np.ndarray:
        """(height, width) bool: pixel centres whose unprojected ray is within `max_ray_angle`.

        Fast path: the boundary of the field of view is the projection of the cone of rays at
        `max_ray_angle` (one closed curve around the principal point); the mask is that curve
        filled, and every pixel within `_MASK_BAND_PX` of it is decided by the exact per-pixel
        test (`unproject_with_validity`), so the result equals `valid_mask_exact()`. The fast
        mask is checked against the exact test on a grid of every 8th pixel; a model whose
        field of view is not such a curve (a fold, a curve leaving the finite plane) gets the
        exact mask."""
        fast = self._valid_mask_from_boundary()
        return fast if fast is not None else self.valid_mask_exact()

    def valid_mask_exact(self) -> np.ndarray:
        """`valid_mask` by unprojecting every pixel centre (~0.2 s for 752 x 480)."""
        mask = np.empty((self._height, self._width), dtype=bool)
        cols = np.arange(self._width, dtype=np.float64)
        for r0 in range(0, self._height, _MASK_CHUNK_ROWS):
            rows = np.arange(r0, min(r0 + _MASK_CHUNK_ROWS, self._height), dtype=np.float64)
            uu, vv = np.meshgrid(cols, rows)
            _, valid = self.unproject_with_validity(np.stack([uu, vv], axis=-1))
            mask[r0:r0 + len(rows)] = valid
        return mask

    def _valid_mask_from_boundary(self) -> np.ndarray | None:
        """The fast path of `valid_mask` (None where it does not apply)."""
        import cv2

        H, W = self._height, self._width
        theta = self._max_ray_angle
        phi = np.linspace(0.0, 2.0 * math.pi, _MASK_BOUNDARY_SAMPLES, endpoint=False)
        rays = np.stack([math.sin(theta) * np.cos(phi), math.sin(theta) * np.sin(phi),
                         np.full_like(phi, math.cos(theta))], axis=1)
        with np.errstate(all="ignore"):
            pix, _, _ = self._project(rays, False)
            centre, _, _ = self._project(np.array([[0.0, 0.0, 1.0]]), False)
        lim = 4.0 * (W + H)
        if not (np.all(np.isfinite(pix)) and np.all(np.isfinite(centre))) \
                or np.abs(pix).max() > lim:
            return None
        scale = 16
        poly = np.rint(pix * scale).astype(np.int32)[None]
        fill = np.zeros((H, W), np.uint8)
        cv2.fillPoly(fill, poly, 1, lineType=cv2.LINE_8, shift=4)
        band = np.zeros((H, W), np.uint8)
        cv2.polylines(band, poly, True, 1, thickness=2 * _MASK_BAND_PX + 1,
                      lineType=cv2.LINE_8, shift=4)
        mask = fill.astype(bool)
        vv, uu = np.nonzero(band)
        if len(uu):
            _, ok = self.unproject_with_validity(np.stack([uu, vv], -1).astype(np.float64))
            mask[vv, uu] = ok
        ys, xs = np.arange(0, H, 8), np.arange(0, W, 8)
        gu, gv = np.meshgrid(xs.astype(np.float64), ys.astype(np.float64))
        _, ok = self.unproject_with_validity(np.stack([gu, gv], -1))
        if not np.array_equal(ok, mask[::8, ::8]):
            logger.debug("%s: field-of-view boundary test disagrees; exact mask", self.model_name)
            return None
        return mask

    # ----------------------------------------------------------------- parameters, I/O
    def with_params(self, params: Any) -> "CameraModel":
        """Same model, size and requested max_ray_angle with new params (mvba convention)."""
        return type(self)(self._width, self._height, params, self._requested_max_ray_angle)

    def colmap_params(self) -> np.ndarray:
        """Parameters in COLMAP's pixel convention (centre of the top-left pixel at (0.5, 0.5))."""
        p = np.array(self._params, dtype=np.float64)
        p[2:4] += 0.5
        return p

    @classmethod
    def from_colmap_params(cls, width: int, height: int, params: Any,
                           max_ray_angle: float | None = None) -> "CameraModel":
        """Build from COLMAP-convention parameters (subtracts 0.5 from cx, cy)."""
        p = np.array(_params_array(cls, params), dtype=np.float64)
        p[2:4] -= 0.5
        return cls(width, height, p, max_ray_angle)

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python description, the camera part of a rig.yaml entry (docs/formats.md §3)."""
        return {
            "model": self.model_name,
            "width": self._width,
            "height": self._height,
            "params": [float(v) for v in self._params],
            "max_ray_angle_deg": float(math.degrees(self._max_ray_angle)),
        }

    def __repr__(self) -> str:
        ps = ", ".join(f"{n}={v:.6g}" for n, v in zip(self.param_names, self._params))
        return (f"{type(self).__name__}({self._width}x{self._height}, {ps}, "
                f"max_ray_angle={math.degrees(self._max_ray_angle):.3f} deg)")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraModel):
            return NotImplemented
        return (self.model_name == other.model_name and self._width == other._width
                and self._height == other._height
                and np.array_equal(self._params, other._params)
                and self._max_ray_angle == other._max_ray_angle)

    def __hash__(self) -> int:
        return hash((self.model_name, self._width, self._height, self._params.tobytes(),
                     self._max_ray_angle))


def _params_array(cls: type[CameraModel], params: Any) -> np.ndarray:
    """params as a finite float64 vector of the model's length, else CameraConfigError."""
    names = cls.param_names
    expected = (f"camera model {cls.model_name} expects {len(names)} parameters "
                f"({', '.join(names)})")
    if isinstance(params, (str, bytes)):
        raise CameraConfigError(f"{expected}, got the string {params!r}")
    try:
        p = np.array(params, dtype=np.float64)
    except (TypeError, ValueError):
        raise CameraConfigError(f"{expected}, got {params!r}") from None
    if p.ndim != 1 or p.size != len(names):
        got = f"{p.size} values" if p.ndim == 1 else f"an array of shape {p.shape}"
        raise CameraConfigError(f"{expected}, got {got}")
    if not np.all(np.isfinite(p)):
        raise CameraConfigError(f"camera model {cls.model_name}: parameters must be finite, "
                                f"got {p.tolist()}")
    return p


def supported_models() -> str:
    """'NAME (P: names), ...' for error messages."""
    return "; ".join(f"{n} ({len(c.param_names)}: {', '.join(c.param_names)})"
                     for n, c in _REGISTRY.items())


def model_class(model: str) -> type[CameraModel]:
    """The class for a COLMAP model name; CameraConfigError listing the supported ones."""
    cls = _REGISTRY.get(model) if isinstance(model, str) else None
    if cls is None:
        raise CameraConfigError(f"unknown camera model {model!r}; supported: {supported_models()}")
    return cls


_DICT_KEYS = ("model", "width", "height", "params", "max_ray_angle_deg")


def camera_from_dict(d: dict[str, Any], *, strict: bool = True) -> CameraModel:
    """Inverse of `CameraModel.to_dict`.

    Required keys: model, width, height, params (mvba convention); optional max_ray_angle_deg.
    With strict=True (default) any other key is an error naming it; strict=False ignores other
    keys (e.g. name, cam_from_rig, pixel_sigma of a rig.yaml entry).
    """
    if not isinstance(d, dict):
        raise CameraConfigError(f"a camera must be a mapping, got {type(d).__name__}")
    missing = [k for k in _DICT_KEYS[:4] if k not in d]
    if missing:
        raise CameraConfigError(f"camera description lacks key(s) {', '.join(missing)} "
                                f"(needs {', '.join(_DICT_KEYS[:4])}; optional max_ray_angle_deg)")
    if strict:
        unknown = [k for k in d if k not in _DICT_KEYS]
        if unknown:
            raise CameraConfigError(f"camera description has unknown key(s) "
                                    f"{', '.join(map(str, unknown))}; "
                                    f"allowed: {', '.join(_DICT_KEYS)}")
    cls = model_class(d["model"])
    mra = d.get("max_ray_angle_deg")
    if mra is not None:
        try:
            mra = math.radians(float(mra))
        except (TypeError, ValueError):
            raise CameraConfigError(f"max_ray_angle_deg must be a number, got {mra!r}") from None
    return cls(d["width"], d["height"], d["params"], mra)
