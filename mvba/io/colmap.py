"""Hand-over between mvba's `SparseModel` and `pycolmap.Reconstruction`; COLMAP model files.

COLMAP holds neither points at infinity nor rays more than 90 deg off the optical axis (its camera
models project through x/z: such a residual is NaN / silently zero). What is handed over, and
how (docs/compare_batch.md has the reasoning):

- **One rig** (``rig_id`` 1) whose reference sensor is camera 0. COLMAP's rig frame *is* the frame
  of its reference sensor, mvba's rig frame need not be: ``colmap rig_from_world = cam_from_rig[0]
  @ rig_from_world`` and ``sensor_from_rig[c] = cam_from_rig[c] @ cam_from_rig[0]^-1``. Reading
  back inverts this and keeps ``cam_from_rig[0]`` (it defines mvba's rig frame).
- Ids: ``camera_id = c + 1``, ``frame_id = f + 1``, ``image_id = f * C + c + 1``,
  ``point3D_id = row + 1``; image names ``"<camera name>/<frame name><ext>"``.
- **Frames**: ``frames="keyframes"`` (the default; the frame sets that carry observations, what a
  bundle adjustment uses) or ``"registered"`` (every frame set with a pose; non-keyframes get
  images without keypoints, so the exported trajectory is complete).
- **Pixels**: keypoints and principal points get +0.5 (COLMAP puts the centre of the top-left
  pixel at (0.5, 0.5), mvba at (0, 0)); -0.5 when reading back (via the camera classes).
- **Quaternions**: pycolmap's ``[x, y, z, w]`` is converted here only (`to_colmap_rigid`).
- **Points at infinity that the observations place at a finite distance**
  (``triangulate_at_infinity``, on for the batch BA, off for exports): a point with ``Xh = 0``
  whose used observations triangulate (weighted least squares on the world rays) in front of
  every observing camera, within ``far_point_distance``, and fit them better there than any
  direction does (chi^2 gain > 0), is handed over as an ordinary (free) point at that
  triangulation (`Handover.triangulated`). Held at infinity it would force rays with parallax to
  be parallel: on the rendered fault_clean flight 155 of the 550 points at infinity are really at
  a finite distance (median 20 m, a tenth nearer than 8 m), nearly all seen only by the stereo
  pair cam0/cam1 of the first keyframe (1.5 px residual at infinity); held, they biased cy by
  10 sigma and the scale by -3.5 %.
- **Far points**: points at infinity (``Xh ~ 0``) are placed on the sphere of radius
  ``far_point_radius`` around the centre of the handed-over rig positions in their direction;
  finite points farther than ``far_point_distance`` from that centre stay where they are. Both
  are flagged (`Handover.far`). As Euclidean variables their depth is unobservable (Ceres'
  steps carried them through infinity to the antipode, where COLMAP's x/z projection puts them
  behind the cameras and their residuals silently become zero): `mvba.ba.colmap_batch` makes
  them directions (a sphere manifold about the handed-over origin, ``world_origin:
  "centre"``). Reading back, a far point keeps its kind: a point at infinity gets the
  (refined) direction and ``Xh = 0``, a far finite point its position.
- **Wide rays** (``wide_rays: "separate"``, the batch BA): observations beyond
  ``max_ray_angle_deg`` are used but kept out of the tracks (`Handover.obs_wide`) for a solver
  that projects them with mvba's camera model; only those beyond that model's range are left
  out. ``"leave_out"`` (exports) leaves them all out, counted.
- **Camera models COLMAP lacks** (DOUBLE_SPHERE): COLMAP files cannot hold them (a one-line
  `InputError`). The batch BA (``wide_rays: "separate"``) hands such a camera over as a COLMAP
  camera of a stand-in model with the same parameters in the same order (`COLMAP_STAND_IN`:
  EUCM, fx fy cx cy + 2), a parameter container only: every observation of that camera is in
  `Handover.obs_wide` (projected with mvba's model) and also in the tracks, so that pycolmap's
  adjuster makes the camera's, sensor's and frames' parameter blocks; `mvba.ba.colmap_batch`
  removes the stand-in's residual blocks from the Ceres problem before adding mvba's.
- **Observations left out** are counted per camera and reason (`LEFT_OUT_REASONS`); every
  observation is either used or counted under exactly one reason (the first that applies).
"""
from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import sys
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterator, Literal

import numpy as np

from mvba.errors import DiskFullError, InputError, OutputError
from mvba.geometry import Rigid3
from mvba.io.atomic import sigint_deferred
from mvba.rig import Rig, RigCamera

logger = logging.getLogger(__name__)

__all__ = [
    "HandoverOptions", "Handover", "LEFT_OUT_REASONS", "to_colmap", "read_back",
    "to_colmap_rigid", "from_colmap_rigid", "rig_to_colmap", "check_colmap_models",
    "write_colmap", "read_colmap",
    "image_poses", "split_image_name", "native_output_captured", "colmap_rig_frame_offset",
    "ExportOptions", "FAR_POINTS_SIDECAR", "finish_export", "COLMAP_STAND_IN",
    "stand_in_cameras", "colmap_model_name",
]

#: Why an observation was not handed to COLMAP, in the order the checks are applied.
LEFT_OUT_REASONS = (
    "frame_not_handed_over",          # frame set not registered (or not a keyframe)
    "point_not_finite",               # NaN point
    "pixel_not_finite",               # NaN / inf pixel
    "ray_beyond_colmap_limit",        # observed ray more than max_ray_angle_deg off the axis
    "predicted_beyond_colmap_limit",  # the point, as estimated, lies beyond that angle
    "duplicate_in_image",             # second observation of one point in one image
    "track_too_short",                # fewer than min_track_length usable observations left
    "ray_beyond_camera_model",        # wide_rays "separate": observed ray beyond the camera's range
    "predicted_beyond_camera_model",  # wide_rays "separate": the estimate beyond the model's
                                      # one-to-one range (`model_angle_limit`)
    "rejected_as_outlier",            # the caller's `exclude` (a rejection step)
)


@dataclass(frozen=True)
class HandoverOptions:
    """How a SparseModel is handed to COLMAP."""
    frames: Literal["keyframes", "registered"] = "keyframes"  # frame sets handed over
    max_ray_angle_deg: float = 88.0     # observations beyond this angle off the axis are left out
    far_point_distance: float = 1.0e3   # m: finite points beyond this are handed over as far
    far_point_radius: float = 1.0e5     # m: far points are placed on a sphere of this radius
    min_track_length: int = 2           # points with fewer usable observations are left out
    image_ext: str = ".png"             # suffix of image names "<camera>/<frame><ext>"
    triangulate_at_infinity: bool = False  # hand over points at infinity with parallax as finite
    # observations beyond max_ray_angle_deg: "leave_out" (counted; COLMAP files) or "separate":
    # used, kept out of the reconstruction's tracks (`Handover.obs_wide`) for a solver that
    # projects them with mvba's camera model (the batch BA), if that model's range holds them
    wide_rays: Literal["leave_out", "separate"] = "leave_out"
    # world of the reconstruction: "model" (mvba's) or "centre" (shifted by `Handover.origin`,
    # the centre of the handed-over rig positions: far points then lie on spheres about it)
    world_origin: Literal["model", "centre"] = "model"

    def validate(self) -> None:
        from mvba.errors import ConfigError

        if not 0.0 < self.max_ray_angle_deg < 90.0:
            raise ConfigError("max_ray_angle_deg must be in (0, 90): COLMAP projects through "
                              f"x/z, found {self.max_ray_angle_deg}")
        if not 0.0 < self.far_point_distance <= self.far_point_radius:
            raise ConfigError("need 0 < far_point_distance <= far_point_radius, found "
                              f"{self.far_point_distance}, {self.far_point_radius}")
        if self.min_track_length < 1:
            raise ConfigError(f"min_track_length must be >= 1, found {self.min_track_length}")
        if self.wide_rays not in ("leave_out", "separate"):
            raise ConfigError(f"wide_rays must be 'leave_out' or 'separate', found "
                              f"{self.wide_rays!r}")
        if self.world_origin not in ("model", "centre"):
            raise ConfigError(f"world_origin must be 'model' or 'centre', found "
                              f"{self.world_origin!r}")


@dataclass
class Handover:
    """A SparseModel as a pycolmap.Reconstruction, with the mapping back and what was left out."""
    reconstruction: object                # pycolmap.Reconstruction
    frames: np.ndarray                    # (Fh,) frame-set indices handed over (frame_id = f + 1)
    points: np.ndarray                    # (Ph,) rows of model.points handed over (id = row + 1)
    far: np.ndarray                       # (P,) bool: handed over as a far point (held)
    centre: np.ndarray                    # (3,) centre of the far-point sphere, world, metres
    radius: float                         # metres
    obs_used: np.ndarray                  # (O,) bool: observation handed over
    obs_image_id: np.ndarray              # (O,) image id (0 where not used)
    obs_point2D_idx: np.ndarray           # (O,) keypoint index in its image (-1 where not used)
    left_out: dict[str, list[int]]        # reason -> per-camera counts
    used_per_camera: list[int]            # observations handed over, per camera
    camera_names: list[str]
    options: HandoverOptions = field(default_factory=HandoverOptions)
    triangulated: np.ndarray | None = None  # (P,) bool: at infinity, handed over finite (free)
    obs_wide: np.ndarray | None = None    # (O,) bool: used, projected by mvba (beyond the COLMAP
    # limit: not in tracks; of a camera COLMAP lacks: in tracks too, `COLMAP_STAND_IN`)
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))  # model world = rec + origin
    obs_ray_angle_deg: np.ndarray | None = None  # (O,) observed ray angle off the axis (NaN: none)
    obs_camera: np.ndarray | None = None  # (O,) camera of each observation

    @property
    def num_cameras(self) -> int:
        return len(self.camera_names)

    def image_id(self, f, c):
        return np.asarray(f) * self.num_cameras + np.asarray(c) + 1

    def report(self) -> dict:
        """JSON-ready counts: used and left out, per camera and reason, with the decisions."""
        left = {r: dict(zip(self.camera_names, map(int, v))) for r, v in self.left_out.items()}
        total_left = {r: int(sum(v)) for r, v in self.left_out.items()}
        return {
            "frames_handed_over": int(len(self.frames)),
            "points_handed_over": int(len(self.points)),
            "far_points_held": int(np.count_nonzero(self.far[self.points]))
            if len(self.points) else 0,
            "points_at_infinity_handed_over_finite": int(np.count_nonzero(
                self.triangulated[self.points])) if self.triangulated is not None and
            len(self.points) else 0,
            "far_point_radius_m": float(self.radius),
            "far_point_distance_m": float(self.options.far_point_distance),
            "far_point_centre": [float(v) for v in self.centre],
            "max_ray_angle_deg": float(self.options.max_ray_angle_deg),
            "frames": self.options.frames,
            "observations_used": dict(zip(self.camera_names, map(int, self.used_per_camera))),
            "observations_used_total": int(sum(self.used_per_camera)),
            "observations_left_out": left,
            "observations_left_out_total": total_left,
            "wide_rays": self.options.wide_rays,
            "observations_wide": dict(zip(self.camera_names, map(int, self.wide_per_camera()))),
            "observations_used_beyond_90deg": self.used_beyond(90.0),
        }

    def wide_per_camera(self) -> list[int]:
        """Used observations beyond the COLMAP limit (wide_rays "separate"), per camera."""
        if self.obs_wide is None:
            return [0] * self.num_cameras
        return np.bincount(self.obs_camera[self.obs_wide],
                           minlength=self.num_cameras).astype(int).tolist()

    def used_beyond(self, angle_deg: float) -> int:
        """Used observations whose observed ray is more than `angle_deg` off the axis."""
        if self.obs_ray_angle_deg is None:
            return 0
        with np.errstate(invalid="ignore"):
            return int(np.count_nonzero(self.obs_used & (self.obs_ray_angle_deg > angle_deg)))


# ---------------------------------------------------------------------------- conversions
def _pycolmap():
    try:
        import pycolmap
    except ImportError as e:  # pragma: no cover - a dependency
        raise InputError(f"pycolmap is not importable ({e}); reinstall mvba's dependencies") \
            from None
    return pycolmap


def to_colmap_rigid(pose: Rigid3):
    """mvba `Rigid3` (quaternion [w, x, y, z]) -> pycolmap.Rigid3d (quaternion [x, y, z, w])."""
    pc = _pycolmap()
    w, x, y, z = pose.rotation_wxyz
    return pc.Rigid3d(pc.Rotation3d(np.array([x, y, z, w])), np.asarray(pose.translation, float))


def from_colmap_rigid(pose) -> Rigid3:
    """pycolmap.Rigid3d -> mvba `Rigid3`."""
    x, y, z, w = np.asarray(pose.rotation.quat, float)
    return Rigid3(np.array([w, x, y, z]) / np.linalg.norm([w, x, y, z]),
                  np.asarray(pose.translation, float))


def colmap_rig_frame_offset(rig: Rig) -> Rigid3:
    """``cam0_from_rig``: maps mvba's rig frame to COLMAP's (= camera 0's) rig frame."""
    return rig.cameras[0].cam_from_rig


def _sensor(pc, camera_index: int):
    return pc.sensor_t(type=pc.SensorType.CAMERA, id=int(camera_index) + 1)


#: COLMAP model that carries the parameters of a model COLMAP lacks in the batch BA (same count
#: and order; its projection is never used: module docstring, "Camera models COLMAP lacks").
COLMAP_STAND_IN = {"DOUBLE_SPHERE": "EUCM"}


def stand_in_cameras(rig: Rig) -> np.ndarray:
    """(C,) bool: cameras whose model COLMAP lacks and that have a `COLMAP_STAND_IN`."""
    return np.array([rc.camera.model_name in COLMAP_STAND_IN for rc in rig.cameras], bool)


def colmap_model_name(camera, stand_in: bool = True) -> str:
    """COLMAP's name of the camera's model (its `COLMAP_STAND_IN` where COLMAP lacks it)."""
    name = camera.model_name
    return COLMAP_STAND_IN.get(name, name) if stand_in else name


def check_colmap_models(rig: Rig) -> None:
    """`InputError` (one line) when a camera's model is not one of COLMAP's (DOUBLE_SPHERE):
    the rig cannot be written as a COLMAP model or reconstructed by COLMAP (the Ceres batch
    takes it through `COLMAP_STAND_IN`)."""
    pc = _pycolmap()
    known = {m for m in dir(pc.CameraModelId) if m.isupper() and m != "INVALID"}
    for rc in rig.cameras:
        name = rc.camera.model_name
        if name not in known:
            raise InputError(
                f"{rc.name}: the {name} camera model is not a COLMAP model, so this rig cannot "
                "be written as a COLMAP model or reconstructed by COLMAP (compare-batch's Ceres "
                "batch takes it); for COLMAP re-import the calibration with `mvba rig import "
                "FILE --format F --model EUCM --out rig.yaml` (COLMAP's EUCM; it reports the "
                "conversion error in px) and reconstruct with that rig")


def rig_to_colmap(rig: Rig, stand_in: bool = False):
    """(cameras, pycolmap.Rig) of an mvba rig: camera ids c + 1, reference sensor camera 0;
    `InputError` for a camera model COLMAP lacks (`check_colmap_models`), unless `stand_in`
    (the batch BA): then its `COLMAP_STAND_IN` carries the parameters."""
    pc = _pycolmap()
    if not stand_in:
        check_colmap_models(rig)
    cams = []
    for c, rc in enumerate(rig.cameras):
        cam = rc.camera
        cams.append(pc.Camera(camera_id=c + 1, model=colmap_model_name(cam, stand_in),
                              width=int(cam.width),
                              height=int(cam.height),
                              params=np.asarray(cam.colmap_params(), float)))
    prig = pc.Rig(rig_id=1)
    prig.add_ref_sensor(_sensor(pc, 0))
    rig0_inv = colmap_rig_frame_offset(rig).inverse()
    for c in range(1, len(rig)):
        prig.add_sensor(_sensor(pc, c), to_colmap_rigid(rig.cameras[c].cam_from_rig @ rig0_inv))
    return cams, prig


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / n


def _ray_angle_deg(rays: np.ndarray) -> np.ndarray:
    r = _unit(rays)
    return np.degrees(np.arccos(np.clip(r[..., 2], -1.0, 1.0)))


# ---------------------------------------------------------------------------- to COLMAP
def to_colmap(model, options: HandoverOptions | None = None,
              exclude: np.ndarray | None = None) -> Handover:
    """Hand a `SparseModel` to pycolmap (see the module docstring for every decision).

    `exclude` (O,) bool: observations the caller leaves out (counted as
    ``rejected_as_outlier``). Raises `InputError` when no frame set is registered. Observations
    that cannot be used are counted, never silently dropped (`Handover.left_out`,
    `Handover.report()`).
    """
    pc = _pycolmap()
    opt = options or HandoverOptions()
    opt.validate()
    rig: Rig = model.rig
    sel = _frames_handed_over(model, opt)
    frames = np.flatnonzero(sel)
    # COLMAP rig frame = camera 0
    A = colmap_rig_frame_offset(rig)                      # cam0_from_rig
    Rc = A.rotation_matrix @ model.rig_from_world_R        # (F,3,3) cam0_from_world
    tc = model.rig_from_world_t @ A.rotation_matrix.T + A.translation
    pts = _handover_points(model, frames, opt)
    obs = _screen_observations(model, opt, sel, pts, Rc, tc, A, exclude)
    # ---- build the reconstruction
    rec = pc.Reconstruction()
    cams, prig = rig_to_colmap(rig, stand_in=opt.wide_rays == "separate")
    for cam in cams:
        rec.add_camera(cam)
    rec.add_rig(prig)
    kp = _keypoint_slots(model, obs)
    _add_frames_and_images(pc, rec, model, frames, Rc, tc, pts.origin, kp, opt.image_ext)
    pts_used = _add_points3D(pc, rec, model, pts, obs, kp)
    return Handover(reconstruction=rec, frames=frames, points=pts_used, far=obs.far,
                    centre=pts.centre, radius=pts.radius, obs_used=obs.used,
                    obs_image_id=kp.image_id, obs_point2D_idx=kp.point2D_idx,
                    left_out=obs.left_out, used_per_camera=obs.used_per_camera,
                    camera_names=list(rig.names), options=opt, triangulated=obs.triangulated,
                    obs_wide=obs.wide, origin=pts.origin,
                    obs_ray_angle_deg=np.where(np.isfinite(obs.ray_angle_deg), obs.ray_angle_deg,
                                               np.nan),
                    obs_camera=model.obs_camera.copy())


def _frames_handed_over(model, opt: HandoverOptions) -> np.ndarray:
    """(F,) bool: the registered frame sets (or keyframes) handed over; InputError if none."""
    F = model.num_frames
    registered = model.registered
    if not np.any(registered):
        raise InputError("model has no registered frame set; nothing to hand to COLMAP")
    if opt.frames == "keyframes":
        sel = np.zeros(F, bool)
        kf = model.keyframes[(model.keyframes >= 0) & (model.keyframes < F)]
        sel[kf] = True
        sel &= registered
    else:
        sel = registered.copy()
    if not np.any(sel):
        raise InputError("model has no registered keyframe; nothing to hand to COLMAP")
    return sel


@dataclass
class _HandoverPoints:
    """The model's points as COLMAP gets them (mvba's world, metres)."""
    Y: np.ndarray            # (P, 3) Euclidean positions; points at infinity on the far sphere
    centre: np.ndarray       # (3,) centre of the handed-over rig positions (far-point sphere)
    radius: float            # far-point sphere radius
    origin: np.ndarray       # (3,) world origin of the reconstruction in mvba's world
    finite: np.ndarray       # (P,) bool: a finite, non-zero homogeneous vector
    at_inf: np.ndarray       # (P,) bool: finite and at infinity (Xh = 0)
    beyond: np.ndarray       # (P,) bool: Euclidean but beyond far_point_distance


def _handover_points(model, frames: np.ndarray, opt: HandoverOptions) -> _HandoverPoints:
    """Euclidean positions, far points on the sphere."""
    X = model.points
    centre = model.world_from_rig_positions()[frames].mean(axis=0)
    R_far = float(opt.far_point_radius)
    finite_pt = np.all(np.isfinite(X), axis=1) & (np.linalg.norm(X, axis=1) > 0)
    # Xh < 0 (beyond infinity: a small negative parallax, mvba's solver and the homogeneous
    # Ceres points allow it): handed over at infinity, in the direction of x
    at_inf = finite_pt & (model.at_infinity() | (X[:, 3] < 0))
    with np.errstate(divide="ignore", invalid="ignore"):
        Y = X[:, :3] / X[:, 3:4]
    beyond = finite_pt & ~at_inf & (np.linalg.norm(Y - centre, axis=1) > opt.far_point_distance)
    direction = _unit(np.where(finite_pt[:, None], X[:, :3], 1.0))
    origin = centre.copy() if opt.world_origin == "centre" else np.zeros(3)
    Y = np.where(at_inf[:, None], centre + R_far * direction, Y)
    return _HandoverPoints(Y=Y, centre=centre, radius=R_far, origin=origin, finite=finite_pt,
                           at_inf=at_inf, beyond=beyond)


@dataclass
class _ScreenedObservations:
    """Which observations are handed over, and why the others are not."""
    reason: np.ndarray         # (O,) index into LEFT_OUT_REASONS, -1: used
    used: np.ndarray           # (O,) bool
    wide: np.ndarray           # (O,) bool: used, beyond the COLMAP limit, kept out of tracks
    in_tracks: np.ndarray      # (O,) bool: used and in the reconstruction's tracks
    ray_angle_deg: np.ndarray  # (O,) observed ray angle off the axis (inf: not computed)
    triangulated: np.ndarray   # (P,) bool: at infinity, handed over as a finite point
    far: np.ndarray            # (P,) bool: handed over as a far point (held)
    left_out: dict[str, list[int]]   # reason -> per-camera counts
    used_per_camera: list[int]


def _mark(reason: np.ndarray, mask: np.ndarray, k: int) -> None:
    """Give the still-used observations in `mask` the reason `k` (first reason wins)."""
    reason[(reason < 0) & mask] = k


def _screen_observations(model, opt: HandoverOptions, sel: np.ndarray, pts: _HandoverPoints,
                         Rc: np.ndarray, tc: np.ndarray, A: Rigid3,
                         exclude: np.ndarray | None) -> _ScreenedObservations:
    """The checks in the order of LEFT_OUT_REASONS (may place points at infinity with parallax
    at a finite position in `pts.Y`: `triangulate_at_infinity`)."""
    rig: Rig = model.rig
    C, F, P = len(rig), model.num_frames, len(model.points)
    O = len(model.obs_frame)
    of, oc, op, px = model.obs_frame, model.obs_camera, model.obs_point, model.obs_pixel
    if O and (of.min() < 0 or of.max() >= F or oc.min() < 0 or oc.max() >= C
              or op.min() < 0 or op.max() >= P):
        raise InputError("model observations refer to frames, cameras or points that do not "
                         "exist; the model file is inconsistent, re-run `mvba reconstruct`")
    reason = np.full(O, -1, dtype=np.int64)              # -1: used
    _mark(reason, ~sel[of], 0)
    _mark(reason, ~pts.finite[op], 1)
    _mark(reason, ~np.all(np.isfinite(px), axis=1), 2)
    limit = float(opt.max_ray_angle_deg)
    separate = opt.wide_rays == "separate"
    rays, obs_angle = _observed_rays(rig, oc, px, reason)
    if separate:    # beyond the COLMAP limit: solved with mvba's model, within its range
        cam_limit = np.array([np.degrees(rc.camera.max_ray_angle) for rc in rig.cameras])
        _mark(reason, ~(obs_angle <= cam_limit[oc]), 7)
    else:
        _mark(reason, obs_angle > limit, 3)
    triangulated = np.zeros(P, bool)
    if opt.triangulate_at_infinity and np.any(pts.at_inf):
        rows, Yt = triangulate_points_at_infinity(model, reason < 0, rays, pts.centre,
                                                  opt.far_point_distance)
        triangulated[rows] = True
        pts.Y[rows] = Yt
    far = (pts.at_inf & ~triangulated) | pts.beyond
    pred_angle = _predicted_ray_angles(model, pts.Y, Rc, tc, A, reason)
    if separate:    # the estimate may lie a little past the field of view: within the
        # model's one-to-one range its formula still holds it (the observation is inside)
        model_limit = np.array([np.degrees(rc.camera.model_angle_limit)
                                for rc in rig.cameras])
        _mark(reason, ~(pred_angle <= model_limit[oc]), 8)
    else:
        _mark(reason, ~(pred_angle <= limit), 4)
    if exclude is not None:
        _mark(reason, np.asarray(exclude, bool), 9)
    _mark_duplicates_and_short_tracks(reason, of, oc, op, C, P, opt.min_track_length)
    used = reason < 0
    wide = used & ((obs_angle > limit) | (pred_angle > limit)) if separate else np.zeros(O, bool)
    stand_in = stand_in_cameras(rig)[oc] & used if separate else np.zeros(O, bool)
    wide |= stand_in                # a camera COLMAP lacks: every observation projected by mvba
    if separate:    # COLMAP needs >= 2 track elements: a point left with one is wide entirely
        n_track = np.bincount(op[used & ~wide], minlength=P)
        wide |= used & (n_track[op] == 1)
    left_out = {r: np.bincount(oc[reason == k], minlength=C).astype(int).tolist()
                for k, r in enumerate(LEFT_OUT_REASONS)}
    return _ScreenedObservations(
        reason=reason, used=used, wide=wide, in_tracks=used & (~wide | stand_in),
        ray_angle_deg=obs_angle,
        triangulated=triangulated, far=far, left_out=left_out,
        used_per_camera=np.bincount(oc[used], minlength=C).astype(int).tolist())


def _observed_rays(rig: Rig, oc: np.ndarray, px: np.ndarray, reason: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Unprojected camera rays (O, 3) of the still-used observations (zero elsewhere) and their
    angle off the axis (O,) in degrees (inf elsewhere)."""
    obs_angle = np.full(len(oc), np.inf)
    rays = np.zeros((len(oc), 3))
    for c in range(len(rig)):
        m = (oc == c) & (reason < 0)
        if np.any(m):
            rays[m] = rig.cameras[c].camera.unproject(px[m])
    obs_angle[reason < 0] = _ray_angle_deg(rays[reason < 0])
    return rays, obs_angle


def _predicted_ray_angles(model, Y: np.ndarray, Rc: np.ndarray, tc: np.ndarray, A: Rigid3,
                          reason: np.ndarray) -> np.ndarray:
    """(O,) angle off the axis (deg) of each still-used observation's point as estimated, in
    its camera (inf elsewhere). Rc, tc: cam0_from_world per frame set; A: cam0_from_rig."""
    rig: Rig = model.rig
    of, oc, op = model.obs_frame, model.obs_camera, model.obs_point
    pred_angle = np.full(len(of), np.inf)
    for c in range(len(rig)):
        m = (oc == c) & (reason < 0)
        if not np.any(m):
            continue
        Xr = np.einsum("nab,nb->na", Rc[of[m]], Y[op[m]]) + tc[of[m]]   # cam0 frame
        # camera c from cam0 = cam_from_rig[c] @ A^-1
        S = rig.cameras[c].cam_from_rig @ A.inverse()
        pred_angle[m] = _ray_angle_deg(Xr @ S.rotation_matrix.T + S.translation)
    return pred_angle


def _mark_duplicates_and_short_tracks(reason: np.ndarray, of: np.ndarray, oc: np.ndarray,
                                      op: np.ndarray, C: int, P: int, min_track: int) -> None:
    """Reason 5 for a second observation of one point in one image, then 6 for points left
    with fewer than `min_track` usable observations."""
    ok = np.flatnonzero(reason < 0)
    if ok.size:
        key = (of[ok] * C + oc[ok]) * (P + 1) + op[ok]
        _, first = np.unique(key, return_index=True)
        dup = np.ones(ok.size, bool)
        dup[first] = False
        reason[ok[dup]] = 5
    counts = np.bincount(op[reason < 0], minlength=P)
    _mark(reason, counts[op] < min_track, 6)


@dataclass
class _KeypointSlots:
    """Where each observation goes: image and keypoint index, and the keypoints per image."""
    image_id: np.ndarray       # (O,) COLMAP image id f * C + c + 1 (0 where not used)
    point2D_idx: np.ndarray    # (O,) keypoint index in its image (-1 where not in tracks)
    order: np.ndarray          # observations in tracks, sorted by image then point
    bounds: dict[int, tuple[int, int]]   # image id -> slice of `order`
    in_tracks: np.ndarray      # (n,) indices of the observations in tracks (unsorted)


def _keypoint_slots(model, obs: _ScreenedObservations) -> _KeypointSlots:
    C = len(model.rig)
    of, oc, op = model.obs_frame, model.obs_camera, model.obs_point
    image_id = np.where(obs.used, of * C + oc + 1, 0)
    point2D_idx = np.full(len(of), -1, dtype=np.int64)
    u_idx = np.flatnonzero(obs.in_tracks)
    order = u_idx[np.lexsort((op[u_idx], image_id[u_idx]))]
    img_sorted = image_id[order]
    starts = np.flatnonzero(np.r_[True, img_sorted[1:] != img_sorted[:-1]]) if order.size else \
        np.zeros(0, int)
    rank = np.arange(order.size) - np.repeat(starts, np.diff(np.r_[starts, order.size]))
    point2D_idx[order] = rank
    bounds = {}
    for s, e in zip(starts, np.r_[starts[1:], order.size]):
        bounds[int(img_sorted[s])] = (s, e)
    return _KeypointSlots(image_id=image_id, point2D_idx=point2D_idx, order=order,
                          bounds=bounds, in_tracks=u_idx)


def _add_frames_and_images(pc, rec, model, frames: np.ndarray, Rc: np.ndarray, tc: np.ndarray,
                           origin: np.ndarray, kp: _KeypointSlots, ext: str) -> None:
    """One pycolmap Frame per frame set handed over, one Image per camera with its keypoints."""
    C = len(model.rig)
    names = model.rig.names
    pixels = model.obs_pixel + 0.5                           # COLMAP pixel convention
    for f in frames:
        fr = pc.Frame(frame_id=int(f) + 1, rig_id=1)
        # X_cam0 = Rc (Y' + origin) + tc: the shifted world's translation is tc + Rc origin
        fr.rig_from_world = pc.Rigid3d(pc.Rotation3d(Rc[f]), tc[f] + Rc[f] @ origin)
        for c in range(C):
            fr.add_data_id(pc.data_t(sensor_id=_sensor(pc, c), id=int(f) * C + c + 1))
        rec.add_frame(fr)
        for c in range(C):
            iid = int(f) * C + c + 1
            name = f"{names[c]}/{model.frame_names[f]}{ext}"
            if iid in kp.bounds:
                s, e = kp.bounds[iid]
                # the keypoints overload builds all Point2D in C++ (vectorised)
                im = pc.Image(name=name, keypoints=np.ascontiguousarray(pixels[kp.order[s:e]]),
                              camera_id=c + 1, image_id=iid)
            else:
                im = pc.Image(name=name, camera_id=c + 1, image_id=iid)
            im.frame_id = int(f) + 1
            rec.add_image(im)


def _add_points3D(pc, rec, model, pts: _HandoverPoints, obs: _ScreenedObservations,
                  kp: _KeypointSlots) -> np.ndarray:
    """One Point3D (id = row + 1) per point with a used observation (wide ones too), tracks of
    the observations in tracks. Returns those rows of model.points."""
    op = model.obs_point
    P = len(model.points)
    pts_used = np.flatnonzero(np.bincount(op[obs.used], minlength=P) > 0)   # wide ones too
    by_point = kp.in_tracks[np.argsort(op[kp.in_tracks], kind="stable")]
    p_sorted = op[by_point]
    p_starts = np.searchsorted(p_sorted, pts_used)
    p_ends = np.searchsorted(p_sorted, pts_used, side="right")
    iids = kp.image_id.tolist()
    kidx = kp.point2D_idx.tolist()
    for p, s, e in zip(pts_used.tolist(), p_starts.tolist(), p_ends.tolist()):
        tr = pc.Track()
        add = tr.add_element
        for o in by_point[s:e].tolist():
            add(iids[o], kidx[o])
        rec.add_point3D_with_id(p + 1, pc.Point3D(xyz=pts.Y[p] - pts.origin, track=tr))
    return pts_used


def triangulate_points_at_infinity(model, usable: np.ndarray, rays: np.ndarray,
                                   centre: np.ndarray, max_distance: float
                                   ) -> tuple[np.ndarray, np.ndarray]:
    """Points at infinity (Xh = 0) that their observations place at a finite distance.

    `usable` (O,) bool selects the observations that may be handed over, `rays` (O,3) their
    unprojected camera rays. Per point at infinity with >= 2 of them: the weighted least-squares
    point ``Y = argmin sum_k |(I - d_k d_k^T)(Y - o_k)|^2 / sigma_k^2`` (world rays d_k from
    camera centres o_k, sigma_k the ray's angular sigma from the pixel sigma) and the chi^2 of
    the angular residuals at Y and at the best direction (the normalised mean of the d_k).
    Returns (rows, Y (n,3) world, metres) of the points whose Y lies in front of every observing
    camera, within `max_distance` of `centre` and fits better than every direction (chi^2 gain
    > 0, the one extra unknown, depth, is what the data ask for).
    """
    at_inf = model.at_infinity()
    sel = usable & at_inf[model.obs_point]
    P = len(model.points)
    op = model.obs_point[sel]
    cnt = np.bincount(op, minlength=P)
    cand = np.flatnonzero(at_inf & (cnt >= 2))
    if cand.size == 0:
        return cand, np.zeros((0, 3))
    sel &= np.isin(model.obs_point, cand)
    op, of, oc = model.obs_point[sel], model.obs_frame[sel], model.obs_camera[sel]
    rig = model.rig
    cam_R, cam_t = rig.cam_from_rig_arrays()
    sig = np.zeros(len(op))
    for c in range(len(rig)):
        m = oc == c
        if np.any(m):
            rc = rig.cameras[c]
            sig[m] = rc.camera.ray_sigma(model.obs_pixel[sel][m], rc.pixel_sigma)
    w = 1.0 / np.where(np.isfinite(sig) & (sig > 0), sig, np.inf) ** 2
    R_f, t_f = model.rig_from_world_R[of], model.rig_from_world_t[of]
    d = _unit(np.einsum("nba,nb->na", R_f, np.einsum("nba,nb->na", cam_R[oc], rays[sel])))
    o = np.einsum("nba,nb->na", R_f, -np.einsum("nba,nb->na", cam_R[oc], cam_t[oc]) - t_f)
    A = np.eye(3) - d[:, :, None] * d[:, None, :]                 # (n,3,3) ray normal space
    Ao = np.einsum("nab,nb->na", A, o)
    idx = np.searchsorted(cand, op)
    SA = np.stack([np.bincount(idx, weights=w * A[:, i, j], minlength=cand.size)
                   for i in range(3) for j in range(3)], axis=1).reshape(-1, 3, 3)
    Sb = np.stack([np.bincount(idx, weights=w * Ao[:, i], minlength=cand.size)
                   for i in range(3)], axis=1)
    ev = np.linalg.eigvalsh(SA)
    ok = ev[:, 0] > 1e-12 * np.maximum(ev[:, -1], 1e-300)        # rays not all parallel
    Y = np.full((cand.size, 3), np.nan)
    Y[ok] = np.linalg.solve(SA[ok], Sb[ok][:, :, None])[:, :, 0]
    dbar = _unit(np.stack([np.bincount(idx, weights=d[:, i], minlength=cand.size)
                           for i in range(3)], axis=1))
    v = Y[idx] - o
    depth = np.einsum("ni,ni->n", v, d)
    with np.errstate(invalid="ignore"):
        e_fin = np.arccos(np.clip(depth / np.linalg.norm(v, axis=1), -1.0, 1.0))
    e_inf = np.arccos(np.clip(np.einsum("ni,ni->n", dbar[idx], d), -1.0, 1.0))
    gain = np.bincount(idx, weights=w * (e_inf ** 2 - np.nan_to_num(e_fin, nan=np.pi) ** 2),
                       minlength=cand.size)
    front = np.bincount(idx, weights=~(depth > 0), minlength=cand.size) == 0
    near = np.linalg.norm(Y - centre, axis=1) <= max_distance
    keep = ok & front & near & (gain > 0)
    return cand[keep], Y[keep]


# ---------------------------------------------------------------------------- back to mvba
def _camera_from_colmap_camera(old, pcam):
    """mvba camera of the same model with pycolmap's (COLMAP-convention) parameters."""
    cam = old.camera
    if pcam.model_name not in (cam.model_name, COLMAP_STAND_IN.get(cam.model_name)):
        raise InputError(f"COLMAP camera {pcam.camera_id} has model {pcam.model_name}, "
                         f"the rig has {cam.model_name}")
    return type(cam).from_colmap_params(cam.width, cam.height, np.asarray(pcam.params, float),
                                        cam.max_ray_angle)


def read_rig(rig: Rig, rec) -> Rig:
    """The rig with intrinsics and cam_from_rig taken from a reconstruction made by `to_colmap`
    (camera 0 keeps its cam_from_rig: it defines mvba's rig frame)."""
    pc = _pycolmap()
    A = colmap_rig_frame_offset(rig)
    prig = rec.rigs[1]
    sensors = prig.non_ref_sensors
    cams = []
    for c, rc in enumerate(rig.cameras):
        camera = _camera_from_colmap_camera(rc, rec.cameras[c + 1])
        if c == 0:
            cam_from_rig = rc.cam_from_rig
        else:
            cam_from_rig = from_colmap_rigid(sensors[_sensor(pc, c)]) @ A
        cams.append(RigCamera(name=rc.name, camera=camera, cam_from_rig=cam_from_rig,
                              pixel_sigma=rc.pixel_sigma))
    return Rig(cams, list(rig.stereo_pairs))


def read_back(model, handover: Handover, rec=None):
    """A copy of `model` with rig, poses and points taken from `rec` (default: the handover's
    reconstruction, e.g. after a bundle adjustment). Frame sets and points that were not handed
    over keep their values; covariances are dropped (they belong to the old estimate)."""
    rec = handover.reconstruction if rec is None else rec
    rig = read_rig(model.rig, rec)
    A_inv = colmap_rig_frame_offset(model.rig).inverse()
    R = model.rig_from_world_R.copy()
    t = model.rig_from_world_t.copy()
    o = np.asarray(handover.origin, float)
    for f in handover.frames:
        fr = rec.frames[int(f) + 1]
        pose = A_inv @ from_colmap_rigid(fr.rig_from_world)
        # shifted world: X_rig = R (X - o) + t' = R X + (t' - R o)
        R[f], t[f] = pose.rotation_matrix, pose.translation - pose.rotation_matrix @ o
    X = model.points.copy()
    if len(handover.points):
        Y = np.array([rec.points3D[int(p) + 1].xyz for p in handover.points]) + o
        rel = Y - handover.centre
        far = handover.far[handover.points]
        was_inf = model.at_infinity()[handover.points]
        Xn = np.concatenate([Y, np.ones((len(Y), 1))], axis=1)
        inf = far & was_inf          # on the sphere: direction only; a far finite point and
        Xn[inf] = np.concatenate([rel[inf], np.zeros((inf.sum(), 1))], axis=1)  # the others: Y
        Xn /= np.linalg.norm(Xn, axis=1, keepdims=True)
        X[handover.points] = Xn
    return replace(model, rig=rig, rig_from_world_R=R, rig_from_world_t=t, points=X,
                   point_cov=None, pose_cov=None, meta=dict(model.meta))


def split_image_name(name: str) -> tuple[str, str]:
    """``"cam0/000012.png" -> ("cam0", "000012")`` (folder, stem without suffix)."""
    p = Path(name)
    folder = p.parent.as_posix() if p.parent.as_posix() != "." else ""
    return folder, p.stem


def image_poses(rec) -> dict[str, Rigid3]:
    """cam_from_world of every registered image of any reconstruction, by image name."""
    out = {}
    for im in rec.images.values():
        if not im.has_pose:
            continue
        out[im.name] = from_colmap_rigid(im.cam_from_world())
    return out


# ---------------------------------------------------------------------------- export
#: Sidecar of a COLMAP export: the far points and points at infinity, where and why.
FAR_POINTS_SIDECAR = "far_points.json"

FAR_POINTS_WHY = (
    "COLMAP has no points at infinity, and a far point's depth is unobservable: a viewer that "
    "fits the view to such points shows the map as a dot. 'at_infinity': the model holds only a "
    "direction (Xh = 0); 'far_finite': farther than far_point_distance_m from the centre of the "
    "exported rig positions.")

KEYFRAME_OBSERVATIONS_NOTE = (
    "model.npz keeps the observations of keyframes only (those the bundle adjustment used); "
    "the other registered frame sets are exported with their poses and images without "
    "keypoints: their tracked features are not stored in the model, and none are invented.")


@dataclass(frozen=True)
class ExportOptions:
    """What a COLMAP export (`mvba export`) adds to the hand-over (`finish_export`).

    ``far_points``: "leave_out" (default) removes far points and points at infinity from the
    model and lists them in the sidecar `FAR_POINTS_SIDECAR`; "sphere" puts them (far finite
    points too, in their direction from the centre) on the sphere of
    `HandoverOptions.far_point_radius` (coloured `mvba.io.ply.FAR_COLOUR`) and lists their
    point3D ids in the sidecar. Every written point gets its colour (from the images of
    ``images``, the sequence, when given: `image_point_colours`; else points.ply's) and its
    mean reprojection error (`pycolmap.Reconstruction.update_point_3d_errors`)."""
    far_points: Literal["leave_out", "sphere"] = "leave_out"
    images: str | None = None    # the sequence (folder, video, bag): colours from its images
    bag_topics: dict | None = None   # with a bag: {camera: topic}, as track's bag_topics

    def validate(self) -> None:
        from mvba.errors import ConfigError

        if self.far_points not in ("leave_out", "sphere"):
            raise ConfigError(f"far_points must be 'leave_out' or 'sphere', found "
                              f"{self.far_points!r}")


def _far_point_records(model, ho: Handover) -> list[dict]:
    """One JSON record per handed-over far point: id, kind, world direction, distance."""
    rows = ho.points[ho.far[ho.points]] if len(ho.points) else np.zeros(0, int)
    X = model.points[rows]
    inf = model.at_infinity()[rows]
    rel = np.where(inf[:, None], X[:, :3], X[:, :3] / np.where(inf, 1.0, X[:, 3])[:, None]
                   - ho.centre)
    unit = _unit(rel)
    rec = ho.reconstruction
    out = []
    for k, p in enumerate(rows.tolist()):
        pt = rec.points3D[p + 1]
        out.append({"point3D_id": p + 1, "track_id": int(model.point_ids[p]),
                    "kind": "at_infinity" if inf[k] else "far_finite",
                    "direction_world": [float(v) for v in unit[k]],
                    "distance_m": None if inf[k] else float(np.linalg.norm(rel[k])),
                    "observations": int(pt.track.length()),
                    "xyz_on_sphere": [float(v) for v in ho.centre + ho.radius * unit[k]]})
    return out


def _colour_points(model, rec, images: str | Path | None = None,
                   topics: dict | None = None) -> str:
    """Give every point3D its colour: the median over its observations of the images' pixels
    (`image_point_colours`) when `images` (the sequence) is given, else (and for points no
    image gives a colour, e.g. far points) points.ply's (`mvba.io.ply.point_cloud_arrays`).
    Returns what the summary says about the colours."""
    from mvba.io.ply import point_cloud_arrays

    _, col, _, rows = point_cloud_arrays(model)
    by_row = dict(zip(rows.tolist(), col))
    how = "as points.ply (mvba.io.ply: grey by height, far points light blue)"
    if images is not None:
        from mvba.errors import MvbaError

        try:
            rgb, seen = image_point_colours(model, images, topics)
            by_row.update({int(r): rgb[r] for r in np.flatnonzero(seen)})
            how = (f"from the images in {images}: median over each point's observations in "
                   f"the keyframe images ({int(seen.sum())} of {len(seen)} points); the others "
                   "as points.ply (grey by height, far points light blue)")
        except MvbaError as e:      # colours are not worth failing an export: say why not
            logger.warning("points not coloured from the images: %s", e)
            how = f"{how}; not from the images ({e})"
    for pid in rec.point3D_ids():
        rec.points3D[pid].color = by_row[int(pid) - 1]
    return how


def _keyframe_image(sources, c: int, name: str, colour: bool) -> np.ndarray | None:
    """Camera c's image `name` as (H, W, 3) uint8 RGB (a grey image repeated), None if absent:
    colour image files are read in colour, other sources (videos, bags) as `open_sequence`
    reads them (grey)."""
    import cv2

    src = sources[c]
    path = getattr(src, "files", {}).get(name)
    if path is not None and colour:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        return None if img is None else img[:, :, ::-1]
    frame = next(iter(src.reader([name], 0)), None)
    if frame is None or frame.image is None:
        return None
    return np.repeat(frame.image[:, :, None], 3, axis=2)


def image_point_colours(model, images: str | Path, topics: dict | None = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """(colours (P, 3) uint8 RGB, seen (P,) bool) of the model's points from the sequence
    `images` (folder, video or ROS bag, read by `mvba.io.images.open_sequence`): per point the
    median of the pixels (nearest) under its observations in the keyframe images."""
    from mvba.io.images import open_sequence

    seq = open_sequence(images, model.rig.names, allow_missing_frames=True, bag_topics=topics)
    P = len(model.points)
    vals, pts = [], []
    pairs = np.unique(np.c_[model.obs_frame, model.obs_camera], axis=0)
    for f, c in pairs.tolist():
        img = _keyframe_image(seq.sources, c, model.frame_names[f], colour=True)
        if img is None:
            continue
        sel = np.flatnonzero((model.obs_frame == f) & (model.obs_camera == c))
        xy = np.rint(model.obs_pixel[sel]).astype(int)
        inside = (xy[:, 0] >= 0) & (xy[:, 1] >= 0) & (xy[:, 0] < img.shape[1]) \
            & (xy[:, 1] < img.shape[0])
        vals.append(img[xy[inside, 1], xy[inside, 0]])
        pts.append(model.obs_point[sel[inside]])
    rgb = np.zeros((P, 3), np.uint8)
    if not vals:
        return rgb, np.zeros(P, bool)
    return _median_by_point(np.concatenate(pts), np.concatenate(vals), P)


def _median_by_point(point: np.ndarray, values: np.ndarray, P: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Per-point median (P, 3) uint8 of `values` (n, 3) grouped by `point` (n,) (the mean of
    the two middle values for an even count, rounded), and which points have any value."""
    count = np.bincount(point, minlength=P)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    seen = count > 0
    lo = start[seen] + (count[seen] - 1) // 2
    hi = start[seen] + count[seen] // 2
    out = np.zeros((P, 3), np.uint8)
    for ch in range(3):
        order = np.lexsort((values[:, ch], point))
        v = values[order, ch].astype(np.float64)
        out[seen, ch] = np.rint((v[lo] + v[hi]) / 2).astype(np.uint8)
    return out, seen


def finish_export(model, ho: Handover, export: ExportOptions) -> tuple[dict, dict]:
    """Make `ho.reconstruction` a model COLMAP's tools show truthfully; returns (summary
    additions, sidecar JSON). Far points are removed or kept flagged (`ExportOptions`), then
    colours and per-point mean reprojection errors are filled."""
    export.validate()
    rec = ho.reconstruction
    far = _far_point_records(model, ho)
    obs_far = sum(r["observations"] for r in far)
    for r in far:       # on the sphere (far finite ones too), or out of the model
        if export.far_points == "leave_out":
            rec.delete_point3D(r["point3D_id"])
            del r["xyz_on_sphere"]
        else:
            rec.points3D[r["point3D_id"]].xyz = np.asarray(r["xyz_on_sphere"]) - ho.origin
    colours = _colour_points(model, rec, export.images, export.bag_topics)
    rec.update_point_3d_errors()
    kept = export.far_points == "sphere"
    n_inf = sum(r["kind"] == "at_infinity" for r in far)
    no_kp = sum(im.num_points2D() == 0 for im in rec.images.values())
    kf = np.zeros(model.num_frames, bool)
    kf[model.keyframes] = True
    summary = {
        "far_points": export.far_points, "far_points_sidecar": FAR_POINTS_SIDECAR,
        "far_points_at_infinity": int(n_inf), "far_points_finite": int(len(far) - n_inf),
        ("far_points_on_sphere" if kept else "far_points_left_out"): len(far),
        "observations_of_far_points_left_out": 0 if kept else int(obs_far),
        "points_written": int(rec.num_points3D()),
        "observations_written": int(rec.compute_num_observations()),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "colours": colours,
        "images_without_keypoints": int(no_kp),
        "frames_without_observations": int(np.count_nonzero(~kf[ho.frames])),
        "observations_note": KEYFRAME_OBSERVATIONS_NOTE,
    }
    sidecar = {"format": "mvba-far-points", "version": 1, "why": FAR_POINTS_WHY,
               "mode": export.far_points,
               "in_colmap_model": kept, "centre_world": [float(v) for v in ho.centre],
               "far_point_distance_m": float(ho.options.far_point_distance),
               "far_point_radius_m": float(ho.radius) if kept else None, "points": far}
    return summary, sidecar


# ---------------------------------------------------------------------------- files
def write_colmap(model, folder: str | Path, text: bool = False,
                 options: HandoverOptions | None = None, overwrite: bool = False,
                 export: ExportOptions | None = None) -> dict:
    """Write the model as a COLMAP sparse model (binary ``*.bin`` or text ``*.txt``: cameras,
    images, points3D, rigs, frames) into `folder`, atomically. Returns `Handover.report()`.
    Default frames: every registered frame set (the full trajectory). With `export`
    (`mvba export`): far points per `ExportOptions`, colours, errors and the sidecar
    `FAR_POINTS_SIDECAR`, the summary extended (`finish_export`). A model in ENU (its meta has
    an ``enu_origin``) gets `mvba.geo.export.GEOREFERENCE_SIDECAR` beside it."""
    import json

    opt = options or HandoverOptions(frames="registered")
    ho = to_colmap(model, opt)
    report = ho.report()
    sidecar = None
    if export is not None:
        extra, sidecar = finish_export(model, ho, export)
        report.update(extra)
    from mvba.geo.export import GEOREFERENCE_SIDECAR, georeference_sidecar
    from mvba.io.atomic import atomic_dir, atomic_write_text

    geo = georeference_sidecar(model.meta)
    if geo is not None:
        report["georeference_sidecar"] = GEOREFERENCE_SIDECAR
    with atomic_dir(folder, overwrite=overwrite, kind="colmap") as tmp:
        try:
            if text:
                ho.reconstruction.write_text(str(tmp))
            else:
                ho.reconstruction.write_binary(str(tmp))
        except Exception as e:  # pycolmap raises RuntimeError/ValueError variants
            raise OutputError(f"{folder}: pycolmap could not write the model ({e})") from None
        sidecars = {FAR_POINTS_SIDECAR: sidecar, GEOREFERENCE_SIDECAR: geo}
        for name, content in sidecars.items():
            if content is None:
                continue
            try:            # a full disk is reported for the model, as for its files
                atomic_write_text(tmp / name, json.dumps(content, indent=1) + "\n")
            except DiskFullError:
                raise DiskFullError(tmp) from None
    return report


def read_colmap(folder: str | Path):
    """Read a COLMAP sparse model folder (binary or text) into a pycolmap.Reconstruction."""
    pc = _pycolmap()
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder; expected a COLMAP sparse model folder")
    have = {p.name for p in folder.iterdir()}
    if not ({"cameras.bin", "images.bin"} <= have or {"cameras.txt", "images.txt"} <= have):
        raise InputError(f"{folder}: no cameras/images files; expected a COLMAP sparse model")
    rec = pc.Reconstruction()
    try:
        rec.read(str(folder))
    except Exception as e:
        raise InputError(f"{folder}: pycolmap cannot read this model ({e})") from None
    return rec


# ---------------------------------------------------------------------------- native logs
@contextlib.contextmanager
def native_output_captured(log_path: str | Path | None = None) -> Iterator[list[str]]:
    """Redirect the process's stdout and stderr file descriptors (where COLMAP, glog and Ceres
    write) while the block runs: into `log_path` (appended, readable live) or a temporary file.
    Yields a list that receives the captured text afterwards."""
    captured: list[str] = []
    for s in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            s.flush()
    libc = None
    with contextlib.suppress(Exception):
        libc = ctypes.CDLL(None)
    # Ctrl-C is deferred while the descriptors are swapped (either way): interrupted half-way,
    # the process would go on writing its own messages into the log and lose them with it. A
    # Ctrl-C deferred that way arrives inside the `try`, so the descriptors are always restored.
    saved: tuple[int, int] | None = None
    sink = None
    start = 0
    try:
        with sigint_deferred():
            with contextlib.suppress(OSError):  # no usable descriptors: nothing to capture
                saved = (os.dup(1), os.dup(2))
            if saved is not None:
                sink = (open(log_path, "ab") if log_path is not None
                        else tempfile.TemporaryFile(mode="w+b"))
                start = sink.seek(0, os.SEEK_END)
                os.dup2(sink.fileno(), 1)
                os.dup2(sink.fileno(), 2)
        yield captured
    finally:
        with sigint_deferred():         # restored and closed completely, then a Ctrl-C
            _restore_native_output(saved, sink, log_path, start, libc, captured)


def _restore_native_output(saved, sink, log_path, start, libc, captured: list[str]) -> None:
    """The end of `native_output_captured`: flush, put descriptors 1 and 2 back, close the
    sink and append its text (from offset `start`) to `captured`."""
    if saved is not None:
        if libc is not None:
            with contextlib.suppress(Exception):
                libc.fflush(None)
        for s in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                s.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        os.close(saved[0])
        os.close(saved[1])
    if sink is not None:
        sink.flush()
        if log_path is not None:
            sink.close()
            with open(log_path, "rb") as f:
                f.seek(start)
                text = f.read().decode("utf-8", errors="replace")
        else:
            sink.seek(start)
            text = sink.read().decode("utf-8", errors="replace")
            sink.close()
        captured.append(text)

