"""Calibrating batch bundle adjustment through Ceres (pycolmap + pyceres), with covariances.

**One Ceres problem, solved to convergence; its solution is the answer** (`_CeresProblem`):
pycolmap's default bundle adjuster builds the reprojection residuals of the tracked
observations (COLMAP's C++ costs and camera models) and mvba adds, to the same
``pyceres.Problem`` (`mvba.ba.ceres_terms`):

- the observations beyond ``max_ray_angle_deg`` (COLMAP projects through x/z: none past
  90 deg), projected with mvba's camera model (`WideRayCost`, same blocks and robust loss);
- far points (at infinity, or beyond ``far_point_distance``) as variables on spheres about the
  handed-over origin (the centre of the rig positions): `SphereManifold`, i.e. directions
  (points at infinity on the ``far_point_radius`` sphere, far finite points at their distance);
- the calibration prior (rig.yaml's optional ``sigma`` blocks, ``rig_prior: rig_yaml``) as
  residual blocks ``s0 (x - x_calib) / sigma`` of intrinsics and cam_from_rig (`RigPrior`).

``pyceres.solve`` runs Ceres (it releases the GIL, so Ceres' threads may call the Python
costs). Ceres' final cost is the reported cost. numpy linearises at Ceres' final state for the
covariance (`linearize_batch`, the same residuals with mvba's analytic Jacobians; the estimate
is not changed). With a prior, it is tested per parameter (`prior_tests`: Baarda's normalised
residual ``w``); a group contradicted by the data (max |w| > ``rig_prior_flag``) loses its
residual block, one at a time, and Ceres re-solves.

**Self-calibration** (`mvba.ba.calibration_report`): per calibration parameter the
a-posteriori sigma against the prior's and its largest correlation; a parameter with a prior
is determined where ``sigma_post <= determined_ratio * sigma_prior``. With
``hold_undetermined`` the parameters the data do not determine at the incremental solution are
held at their calibrated values (intrinsics one by one, a cam_from_rig as a whole).
**A rig.yaml without sigma blocks** states no precision of its calibration (an imported
Kalibr/Basalt/COLMAP calibration): with ``rig_prior: rig_yaml`` (default) the whole calibration
(every refined intrinsic, every refined cam_from_rig) is held at rig.yaml's values and reported
so, with the a-posteriori sigmas and correlations the data alone would give it at the
incremental solution; ``rig_prior: none`` asks for the free self-calibration from the data
alone (docs/compare_batch.md section 6i: on 14-51-keyframe flights it is not determined).

**Gauge.** Seven degrees of freedom are not observable: position and orientation of the whole
block (6) and -- because the rig is refined -- its scale (1). They are fixed by holding

- the pose of one frame set constant (default: the first keyframe, at its incremental value:
  the incremental solution and the batch then share their datum and can be compared without any
  alignment), and
- the ``cam_from_rig`` of one more camera (``scale_camera``; default: camera 0's stereo
  partner, else the camera farthest from camera 0) constant at its calibrated value: the
  calibrated metric baseline carries the scale.
  pycolmap can only hold a sensor pose as a whole, so that camera's rotation relative to camera 0
  is not refined either (5 of its 6 constraints are real, not gauge; stated in the result).

A workspace reconstructed with GNSS priors (model in ENU; ``gnss_priors``) holds no frame set:
its GNSS/INS priors (`mvba.geo.batch`) give the datum, the scale camera's baseline the scale;
the numpy covariance has their rows (absolute sigmas, in ENU).

COLMAP's ``TWO_CAMS_FROM_WORLD`` gauge is not used: it fixes the distance between two frames at
its initial value and so takes the scale from the initial guess, not from the rig. With a single
camera there is no baseline; then that gauge is the only choice and the result says so.

**Covariances.** ``sigma0^2 (J^T J)^-1`` at the solution, points eliminated by the Schur
complement (far points in their 2-D tangent), marginal over all other parameters; sigma0 is
the a-priori pixel sigma of the rig (or, configurable, the a-posteriori one). The default
backend (``covariance_backend: numpy``) computes it from mvba's analytic camera Jacobians in
mvba's tangents ``[omega, v]`` (left perturbations); pycolmap's estimator
(``experimental_custom_poses``: one pose block per frame) is the other choice and is used for
the one-camera ``TWO_CAMS_FROM_WORLD`` gauge; Ceres' quaternion tangent ``delta`` rotates by
``2 |delta|``, so its blocks are mapped by ``omega = 2 delta_q``, ``v = delta_t + [t]x omega``
and the adjoint of ``rig_from_cam0``. The numpy backend also gives the sigma of the block's
scale (`trajectory_scale_gradient`), and the refined rig carries the posterior sigma blocks of
the calibration (`posterior_sigma`).
"""
from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from mvba.ba.blas import blas_threads
from mvba.ba.calibration_report import determinacy
from mvba.ba.covariance import covariance_from as _covariance_from
from mvba.ba.rig_prior import RigPrior, prior_tests
from mvba.ba.covariance import trajectory_scale_gradient
from mvba.ba.schur import PointSchur as _PointSchur
from mvba.errors import ConfigError, EstimationError
from mvba.estimation.robust import squared_loss
from mvba.geometry import GON_PER_RAD, Rigid3, skew
from mvba.io.colmap import (Handover, HandoverOptions, colmap_model_name,
                            colmap_rig_frame_offset, from_colmap_rigid, native_output_captured,
                            read_back, stand_in_cameras, to_colmap)
from mvba.results import CeresBatchSummary

logger = logging.getLogger(__name__)

__all__ = ["CeresBatchConfig", "CeresBatchResult", "run_ceres_batch", "scale_camera_index",
           "ceres_to_left_jacobian", "adjoint", "RigPrior", "prior_tests",
           "trajectory_scale_gradient", "posterior_sigma"]


@dataclass
class CeresBatchConfig:
    """Calibrating batch BA through pycolmap/Ceres."""
    refine_focal_length: bool = True       # refine fx, fy
    refine_principal_point: bool = True    # refine cx, cy
    refine_extra_params: bool = True       # refine distortion / EUCM alpha, beta
    refine_cam_from_rig: bool = True       # refine cam_from_rig of cameras other than 0 and scale
    loss: Literal["trivial", "huber", "cauchy", "soft_l1"] = "cauchy"  # robust loss
    loss_scale_px: float = 1.5             # pixels where the robust loss starts to bend
    max_iterations: int = 100              # Ceres iterations
    gradient_tolerance: float = 1e-10      # Ceres gradient tolerance (COLMAP default 1e-4)
    function_tolerance: float = 1e-9       # Ceres relative cost decrease (docs/compare_batch.md)
    dense_schur_max_frames: int = 300      # DENSE_SCHUR up to this many frames, else sparse
    num_threads: int = -1                  # Ceres threads (-1: all cores)
    datum_frame: int = -1                  # frame set held constant; -1: the first keyframe
    scale_camera: str = ""                 # camera whose cam_from_rig carries the scale; "": auto
    covariance: bool = True                # estimate covariances of poses, intrinsics, rig
    variance_factor: Literal["a_priori", "a_posteriori"] = "a_priori"  # sigma0 for covariances
    covariance_backend: Literal["pycolmap", "numpy"] = "numpy"  # who computes it
    covariance_damping: float = 1e-8       # damping of the point blocks in the Schur complement
    frames: Literal["keyframes", "registered"] = "keyframes"  # frame sets handed over
    # rays farther off the axis than this are projected with mvba's camera model in Python
    # costs (COLMAP's models project through x/z); up to the camera's own range, beyond 90 deg
    max_ray_angle_deg: float = 88.0
    far_point_distance: float = 1.0e3      # m: finite points beyond are optimised as directions
    far_point_radius: float = 1.0e12       # m: points at infinity lie on this sphere (directions)
    triangulate_at_infinity: bool = True   # points at infinity with parallax: free finite points
    # after the solve, observations more than this many robust sigmas (1.4826 MAD of the
    # residual components) off are rejected (counted) and Ceres re-solves; 0: off (default)
    reject_sigma: float = 0.0
    # ... but never below this fraction of the a-priori pixel sigma (noise-free data)
    reject_floor: float = 0.2
    min_track_length: int = 2              # points with fewer usable observations left out
    # a-priori observations of the calibration as residual blocks of the Ceres problem:
    # "rig_yaml": the `sigma` blocks of rig.yaml (none where a camera has none; a rig.yaml with
    # no sigma block at all: its precision is unknown, the calibration is held); "none": no
    # prior, the calibration is estimated from the data alone (free self-calibration)
    rig_prior: Literal["rig_yaml", "none"] = "rig_yaml"
    # the pixel sigma that weighs the prior against the reprojections: "a_priori" (rig.yaml's
    # pixel_sigma) or "a_posteriori" (the robust sigma of the residuals at the start)
    prior_pixel_sigma: Literal["a_priori", "a_posteriori"] = "a_priori"
    # a calibration parameter with a prior is "determined" by the data where its a-posteriori
    # sigma (data + prior) is at most this fraction of the prior's (1/sqrt(2): the data carry at
    # least as much information as the prior)
    determined_ratio: float = 0.7071
    # parameters with a prior that the data do not determine (at the incremental solution) are
    # held at their calibrated values; false: estimated with their prior
    hold_undetermined: bool = True
    # a camera's prior group (its intrinsics, or its cam_from_rig) whose largest normalised
    # prior residual |w| (Baarda) exceeds this is flagged (the data contradict the calibration)
    rig_prior_flag: float = 4.0
    rig_prior_drop_flagged: bool = True    # flagged groups lose their prior, Ceres re-solves
    # a workspace reconstructed with `gnss:` priors (model in ENU): the same GNSS/INS priors
    # in the batch and no frame set held (mvba.geo.batch); false: the first keyframe held
    gnss_priors: bool = True
    # far points (at infinity, or beyond far_point_distance) in the Ceres problem: "directions"
    # (on their sphere, 2 dof) or "homogeneous" (mvba's point model: (x, w) on S^3, 3 dof, a
    # negative parallax representable; every observation of them through mvba's camera model)
    points_at_infinity: Literal["directions", "homogeneous"] = "directions"

    def validate(self) -> None:
        if self.loss_scale_px <= 0:
            raise ConfigError(f"loss_scale_px must be positive, found {self.loss_scale_px}")
        if self.reject_sigma < 0 or self.reject_floor < 0:
            raise ConfigError("reject_sigma and reject_floor must be >= 0 (0: off), found "
                              f"{self.reject_sigma}, {self.reject_floor}")
        if self.max_iterations < 1:
            raise ConfigError(f"max_iterations must be >= 1, found {self.max_iterations}")
        if self.rig_prior not in ("rig_yaml", "none"):
            raise ConfigError("rig_prior must be 'rig_yaml' (the sigma blocks of rig.yaml) or "
                              f"'none', found {self.rig_prior!r}")
        if not self.rig_prior_flag > 0:
            raise ConfigError(f"rig_prior_flag must be > 0, found {self.rig_prior_flag}")
        if self.prior_pixel_sigma not in ("a_posteriori", "a_priori"):
            raise ConfigError("prior_pixel_sigma must be 'a_posteriori' or 'a_priori', found "
                              f"{self.prior_pixel_sigma!r}")
        if self.points_at_infinity not in ("directions", "homogeneous"):
            raise ConfigError("points_at_infinity must be 'directions' or 'homogeneous', found "
                              f"{self.points_at_infinity!r}")
        if self.points_at_infinity == "homogeneous" and self.covariance_backend != "numpy":
            raise ConfigError("points_at_infinity: homogeneous needs covariance_backend: numpy "
                              "(pycolmap's estimator does not see the homogeneous blocks)")
        if not 0 < self.determined_ratio <= 1:
            raise ConfigError(f"determined_ratio must be in (0, 1], found "
                              f"{self.determined_ratio}")
        self.handover_options().validate()

    def handover_options(self) -> HandoverOptions:
        return HandoverOptions(frames=self.frames, max_ray_angle_deg=self.max_ray_angle_deg,
                               far_point_distance=self.far_point_distance,
                               far_point_radius=self.far_point_radius,
                               min_track_length=self.min_track_length,
                               triangulate_at_infinity=self.triangulate_at_infinity,
                               wide_rays="separate", world_origin="centre")


@dataclass
class CeresBatchResult:
    """The refined model plus everything a comparison needs."""
    model: object                          # SparseModel, refined (pose_cov set where estimated)
    rig_before: object                     # Rig handed over
    handover: Handover
    intrinsics_cov: list                   # per camera (P,P) in mvba param order, or None
    cam_from_rig_cov: list                 # per camera (6,6) of [omega, v] (left), or None
    pose_cov: np.ndarray                   # (F,6,6) NaN where not estimated; datum frame zeros
    summary: CeresBatchSummary
    log: str = ""                          # captured native output
    obs_used: np.ndarray | None = None     # (O,) bool: used in the end (after any rejection)
    obs_rejected: np.ndarray | None = None  # (O,) bool: rejected as outliers (reject_sigma)
    georeference: dict | None = None       # the GNSS/INS priors' report (mvba.geo.batch)

    def calibration_changes(self) -> list[dict]:
        """Per camera: intrinsics before/after/change/sigma, cam_from_rig change (mm, gon)."""
        out = []
        for c, (a, b) in enumerate(zip(self.rig_before.cameras, self.model.rig.cameras)):
            cov = self.intrinsics_cov[c]
            sig = np.sqrt(np.clip(np.diag(cov), 0, None)) if cov is not None else \
                np.full(len(a.camera.params), np.nan)
            d = np.asarray(b.camera.params) - np.asarray(a.camera.params)
            rel = b.cam_from_rig @ a.cam_from_rig.inverse()
            omega = rel.log()[:3]
            dt = np.asarray(b.cam_from_rig.translation) - np.asarray(a.cam_from_rig.translation)
            pc = self.cam_from_rig_cov[c]
            entry = {
                "camera": a.name,
                "params": list(a.camera.param_names),
                "before": [float(v) for v in a.camera.params],
                "after": [float(v) for v in b.camera.params],
                "change": [float(v) for v in d],
                "sigma": [None if not np.isfinite(v) else float(v) for v in sig],
                "change_over_sigma": [None if not (np.isfinite(s) and s > 0) else float(x / s)
                                      for x, s in zip(d, sig)],
                "cam_from_rig_translation_change_mm": [float(v * 1e3) for v in dt],
                "cam_from_rig_rotation_change_gon": float(np.linalg.norm(omega) * GON_PER_RAD),
                "cam_from_rig_held": self.summary.held_cameras.get(a.name, ""),
                "self_calibration": self._determinacy_of(a.name),
            }
            if pc is not None:
                st = np.sqrt(np.clip(np.diag(pc), 0, None))
                entry["cam_from_rig_sigma_rotation_gon"] = [float(v * GON_PER_RAD)
                                                            for v in st[:3]]
                entry["cam_from_rig_sigma_translation_mm"] = [float(v * 1e3) for v in st[3:]]
                # translation change in the camera frame vs its sigma (left perturbation v)
                v = dt - np.cross(omega, np.asarray(a.cam_from_rig.translation))
                entry["cam_from_rig_translation_change_over_sigma"] = [
                    float(x / s) if s > 0 else None for x, s in zip(v, st[3:])]
            out.append(entry)
        return out


    def _determinacy_of(self, camera: str) -> dict:
        """{"group.param": "determined (0.31)" | "not determined (0.92): ..." | "held ..."}
        of one camera, from the summary's self-calibration report."""
        sc = self.summary.self_calibration or {}
        out = {}
        for e in sc.get("parameters", []):
            if e["camera"] == camera and e["sigma_prior"] is not None:
                verdict = "determined" if e["determined"] else "not determined"
                out[f"{e['group']}.{e['param']}"] = (f"{verdict} ({e['sigma_ratio']:.2f}): "
                                                     f"{e['status']}")
        for e in sc.get("held", []):
            if e["camera"] == camera and "sigma_data_alone_at_start" in e:
                out[f"{e['group']}.{e['param']}"] = f"held: {e['held_reason']}"
            elif e["camera"] == camera:
                r = e.get("sigma_ratio_at_start")
                out[f"{e['group']}.{e['param']}"] = ("held, not determined" +
                                                     (f" ({r:.2f})" if r is not None else ""))
        return out


# ---------------------------------------------------------------------------- helpers
def adjoint(pose: Rigid3) -> np.ndarray:
    """6x6 adjoint of ``b_from_a`` for tangents ``[omega, v]``: ``exp(Ad xi) = T exp(xi) T^-1``."""
    R = pose.rotation_matrix
    t = np.asarray(pose.translation)
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[3:, 3:] = R
    Ad[3:, :3] = skew(t) @ R
    return Ad


def ceres_to_left_jacobian(t: np.ndarray) -> np.ndarray:
    """d[omega, v] / d[delta_q, delta_t] for a pycolmap pose block with translation t.

    Ceres' (Eigen)quaternion manifold: ``q' = [cos|d|, sin|d| d/|d|] * q`` (a rotation by 2|d|
    on the left); translation ``t' = t + delta_t``. mvba: ``T' = exp([omega, v]) T``, i.e.
    ``R' = exp(omega) R``, ``t' = exp(omega) t + v``. Hence omega = 2 d, v = delta_t + [t]x omega.
    """
    J = np.zeros((6, 6))
    J[:3, :3] = 2.0 * np.eye(3)
    J[3:, :3] = 2.0 * skew(np.asarray(t, float))
    J[3:, 3:] = np.eye(3)
    return J


def scale_camera_index(rig, name: str = "") -> int | None:
    """Camera whose cam_from_rig is held for the scale: `name`; else camera 0's stereo partner
    (the two see common points, so the held baseline fixes the scale by direct triangulation --
    a held camera without overlap with camera 0 transfers it only through the motion, which a
    short sequence hardly constrains); else the camera farthest from camera 0. None for a
    one-camera rig."""
    if len(rig) < 2:
        return None
    if name:
        c = rig.index(name)
        if c == 0:
            raise ConfigError("scale_camera must not be camera 0 (the reference sensor, always "
                              "held); name another camera of the rig")
        return c
    for a, b in rig.stereo_pairs:
        if 0 in (a, b):
            return b if a == 0 else a
    A = colmap_rig_frame_offset(rig).inverse()
    base = [np.linalg.norm((rc.cam_from_rig @ A).translation) for rc in rig.cameras]
    base[0] = -1.0
    c = int(np.argmax(base))
    if base[c] <= 1e-9:
        return None
    return c


def _sensor(pc, camera_index: int):
    """COLMAP's sensor id of rig camera `camera_index` (camera ids are c + 1, as
    `mvba.io.colmap.rig_to_colmap` builds the rig)."""
    return pc.sensor_t(type=pc.SensorType.CAMERA, id=int(camera_index) + 1)


def _loss_type(pc, name: str):
    return {"trivial": pc.LossFunctionType.TRIVIAL, "huber": pc.LossFunctionType.HUBER,
            "cauchy": pc.LossFunctionType.CAUCHY,
            "soft_l1": pc.LossFunctionType.SOFT_L1}[name]


def bundle_adjustment_options(cfg: CeresBatchConfig, num_frames: int | None = None):
    """pycolmap.BundleAdjustmentOptions of a config (also used by the benchmark).

    COLMAP picks the linear solver by the number of *images*; for a rig the reduced camera
    system has one pose per *frame* (plus a few rig/intrinsics blocks), so up to
    `dense_schur_max_frames` frames DENSE_SCHUR is chosen (1.4-2x faster linear solves here).
    """
    import pycolmap as pc

    o = pc.BundleAdjustmentOptions()
    o.refine_focal_length = cfg.refine_focal_length
    o.refine_principal_point = cfg.refine_principal_point
    o.refine_extra_params = cfg.refine_extra_params
    o.refine_sensor_from_rig = cfg.refine_cam_from_rig
    o.refine_rig_from_world = True
    o.refine_points3D = True
    o.print_summary = False
    o.ceres.loss_function_type = _loss_type(pc, cfg.loss)
    o.ceres.loss_function_scale = float(cfg.loss_scale_px)
    so = o.ceres.solver_options
    so.max_num_iterations = int(cfg.max_iterations)
    so.gradient_tolerance = float(cfg.gradient_tolerance)
    so.function_tolerance = float(cfg.function_tolerance)
    so.num_threads = int(cfg.num_threads)
    if num_frames is not None and num_frames <= cfg.dense_schur_max_frames:
        o.ceres.auto_select_solver_type = False
        so.linear_solver_type = pc._core.pyceres.LinearSolverType.DENSE_SCHUR
    o.ceres.solver_options = so
    o.ceres.min_num_residuals_for_cpu_multi_threading = 1 if cfg.num_threads != 1 else 10 ** 9
    return o


def bundle_adjustment_config(handover: Handover, datum_frame: int | None,
                             scale_camera: int | None):
    """pycolmap.BundleAdjustmentConfig: all images; one frame (none: `datum_frame` None, the
    datum then comes from priors, e.g. GNSS) and the scale camera constant (far points are
    variable: `_CeresProblem` puts them on spheres)."""
    import pycolmap as pc

    rec = handover.reconstruction
    cfg = pc.BundleAdjustmentConfig()
    for iid in rec.images:
        cfg.add_image(iid)
    if datum_frame is not None:
        cfg.set_constant_rig_from_world_pose(int(datum_frame) + 1)
    if scale_camera is None:
        cfg.fix_gauge(pc.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    else:
        cfg.set_constant_sensor_from_rig_pose(_sensor(pc, scale_camera))
    return cfg


def _variable_param_indices(cfg: CeresBatchConfig, camera) -> np.ndarray:
    """Indices of the refined intrinsics, in COLMAP/mvba order (what pycolmap keeps variable)."""
    import pycolmap as pc

    tmp = pc.Camera(camera_id=1, model=colmap_model_name(camera), width=int(camera.width),
                    height=int(camera.height), params=np.asarray(camera.colmap_params()))
    idx = []
    if cfg.refine_focal_length:
        idx += list(tmp.focal_length_idxs())
    if cfg.refine_principal_point:
        idx += list(tmp.principal_point_idxs())
    if cfg.refine_extra_params:
        idx += list(tmp.extra_params_idxs())
    return np.array(sorted(idx), dtype=int)


@dataclass
class _Linearization:
    """The calibrating BA linearised at one estimate, points eliminated (see `linearize_batch`)."""
    S: np.ndarray                  # (n, n) reduced normal matrix (unit pixel sigma)
    var_frames: list               # frame indices of the 6-blocks at 6 * k
    frame_col: np.ndarray          # (F,) first column of a frame's block, -1 if constant
    sensor_col: np.ndarray         # (C,) first column of a cam_from_rig block, -1 if constant
    intr: list                     # per camera (first column, variable param indices)
    var_points: np.ndarray         # (Q,) model rows of the variable (Euclidean) points
    cost: float                    # 0.5 sum rho(|r|^2), Ceres' cost of this estimate
    g: np.ndarray | None = None    # (n,) reduced gradient
    point_step: object = None      # dc (n,) -> (Q, 3) back-substituted point step
    prior_cost: float = 0.0        # the part of `cost` from the calibration prior


_CHUNK_OBS = 1 << 15    # observations linearised at once (whole images): ~10 MB of Jacobians
_GROUP_BYTES = 1 << 28  # points eliminated together: their B^T (q, 3, n) within ~256 MB


def _image_chunks(of: np.ndarray, a: int, b: int, size: int) -> list[tuple[int, int]]:
    """Split the slice a:b of one camera's observations (sorted by frame `of`) into chunks of
    whole images (frame, camera) of about `size` observations (an image larger than `size`
    is one chunk)."""
    if a == b:
        return []
    starts = a + np.flatnonzero(np.r_[True, of[a + 1:b] != of[a:b - 1]])
    cuts = [a]
    for s in starts[1:].tolist():
        if s - cuts[-1] >= size:
            cuts.append(s)
    cuts.append(b)
    return list(zip(cuts[:-1], cuts[1:]))


def _linearize_chunk(acc: "_PointSchur", model, c: int, vi: np.ndarray, W: int,
                     cam_R: np.ndarray, cam_t: np.ndarray, cfg: "CeresBatchConfig",
                     of, op, px, frame_col, sensor_col: int, point, gradient: bool,
                     tangent: np.ndarray) -> float:
    """Whitened Jacobians of observations (m,) of camera `c` (whole images; frame `of`, point
    `op`, pixel `px` (m,2)) added to `acc`; returns their sum of rho(|r|^2) (px^2).

    Per observation a local dense Jacobian L_o = [pose (6) | cam_from_rig (6) | intrinsics
    `vi`] (m,2,W) (blocks that are not variable are filled too: their columns are trash in
    `acc`); frame pose: dXc/dxi_f = R_c [-[Xr]x | h I]; cam_from_rig: dXc/dxi_c =
    [-[Xc]x | h I]; j^T [v]x = (j x v)^T. The point Jacobian is w.r.t. the point's own
    parametrisation: ``d pixel / d X @ tangent`` (`tangent` (m,3,3), see `_point_tangents`)."""
    m = len(of)
    X = model.points[op]
    finite = X[:, 3] > 0           # far finite points too (held at their own distance)
    Xf = np.where(finite[:, None], X / np.where(finite, X[:, 3], 1.0)[:, None],
                  np.concatenate([X[:, :3] / np.linalg.norm(X[:, :3], axis=1, keepdims=True),
                                  np.zeros((m, 1))], axis=1))
    h = Xf[:, 3:]
    Rf = model.rig_from_world_R[of]
    Xr = np.einsum("nab,nb->na", Rf, Xf[:, :3]) + h * model.rig_from_world_t[of]
    Xc = np.einsum("ab,nb->na", cam_R, Xr) + h * cam_t
    Lo = np.zeros((m, 2, W))
    pix, _, Jray, Jp = model.rig.cameras[c].camera.project_with_jacobians(Xc)
    res = pix - px
    if vi.size:
        Lo[:, :, 12:12 + vi.size] = Jp[:, :, vi]
    rho, rho1 = squared_loss(np.sum(res ** 2, axis=1), cfg.loss, cfg.loss_scale_px)
    wsq = np.sqrt(rho1)[:, None, None]
    JRc = Jray @ cam_R                                          # (m,2,3)
    Lo[:, :, 0:3] = np.cross(Xr[:, None, :], JRc)
    Lo[:, :, 3:6] = JRc * h[:, :, None]
    Lo[:, :, 6:9] = np.cross(Xc[:, None, :], Jray)
    Lo[:, :, 9:12] = Jray * h[:, :, None]
    Lo *= wsq
    acc.add(Lo, (JRc @ Rf) @ tangent * wsq, of, frame_col, np.full(m, sensor_col),
            np.full(m, c), point,
            res * wsq[:, :, 0] if gradient else None)
    return float(np.sum(rho))


def _point_tangents(model, handover: Handover, rows: np.ndarray) -> np.ndarray:
    """(n,3,3) Jacobian of each point of `rows` w.r.t. its parameters in the Ceres problem:
    identity for an ordinary point; for a far point (a direction on a sphere,
    `Handover.far`) ``[rho b1 | rho b2 | 0]`` -- b1, b2 orthonormal, perpendicular to its
    direction d, rho its sphere's radius (the distance from the handed-over origin for a far
    finite point; 1 for a point at infinity, whose Jacobian is w.r.t. d itself). The null third
    column leaves that point block with a zero row and column: the Schur complement's damping
    keeps it invertible and it adds nothing to the reduced system."""
    T = np.broadcast_to(np.eye(3), (len(rows), 3, 3)).copy()
    far = handover.far[rows]
    if not np.any(far):
        return T
    X = model.points[rows[far]]
    inf = X[:, 3] <= 0
    rel = np.where(inf[:, None], X[:, :3],
                   X[:, :3] / np.where(inf, 1.0, X[:, 3])[:, None] - handover.origin)
    rho = np.where(inf, 1.0, np.linalg.norm(rel, axis=1))
    d = rel / np.linalg.norm(rel, axis=1, keepdims=True)
    a = np.where(np.abs(d[:, :1]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
    b1 = np.cross(d, a)
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    b2 = np.cross(d, b1)
    Tf = np.zeros((len(d), 3, 3))
    Tf[:, :, 0] = rho[:, None] * b1
    Tf[:, :, 1] = rho[:, None] * b2
    T[far] = Tf
    return T


UNKNOWN_PRECISION = "rig.yaml has no sigma blocks: its precision is unknown"
UNKNOWN_CAMERA = "rig.yaml has no sigma block for this camera: its precision is unknown"


@dataclass
class _Holds:
    """Calibration parameters held at their calibrated values (not determined by the data, or
    of unknown precision: `reason`)."""
    params: list                   # per camera: param indices held (beyond the config's)
    sensors: set                   # cameras whose cam_from_rig is held (beyond 0 / scale)
    reason: str = "not determined by the data at the incremental solution"
    unknown: set = field(default_factory=set)   # cameras held whole: precision unknown

    @classmethod
    def none(cls, C: int) -> "_Holds":
        return cls([np.zeros(0, int) for _ in range(C)], set())


@dataclass
class _Columns:
    """Column layout of the reduced system: frame poses (6 each) first, then the variable
    cam_from_rig blocks (6 each), then each camera's variable intrinsics."""
    var_frames: list               # frame indices of the 6-blocks at 6 * k
    frame_of: np.ndarray           # (F,) k of a frame's block, -1 if constant
    sensor_col: np.ndarray         # (C,) first column of a cam_from_rig block, -1 if constant
    intr_idx: list                 # per camera: variable param indices
    intr_col: list                 # per camera: first column of its intrinsics
    n: int                         # number of columns


def _columns(model, handover: Handover, cfg: "CeresBatchConfig", datum: int,
             scale_cam: int | None, holds: _Holds) -> _Columns:
    """The reduced system's columns: every handed-over frame but the datum, cam_from_rig of
    the cameras other than 0, the scale camera and held ones, the variable intrinsics."""
    C, F = len(model.rig), model.num_frames
    var_frames = [int(f) for f in handover.frames if int(f) != datum]
    fk = np.full(F, -1)
    fk[var_frames] = np.arange(len(var_frames))
    n = 6 * len(var_frames)
    sk = np.full(C, -1)
    if cfg.refine_cam_from_rig:
        sens = [c for c in range(1, C) if c != scale_cam and c not in holds.sensors]
        for j, c in enumerate(sens):
            sk[c] = n + 6 * j
        n += 6 * len(sens)
    vidx = [np.setdiff1d(_variable_param_indices(cfg, rc.camera), holds.params[c])
            for c, rc in enumerate(model.rig.cameras)]
    ioff = []
    for c in range(C):
        ioff.append(n)
        n += len(vidx[c])
    return _Columns(var_frames, fk, sk, vidx, ioff, n)


def _eliminate_points(model, handover: Handover, cfg: "CeresBatchConfig", cols: _Columns,
                      gradient: bool):
    """Linearise every used observation (`_linearize_chunk`, chunks of whole images) and
    eliminate the points (`PointSchur`), in groups of points whose calibration part of B^T
    stays within `_GROUP_BYTES`. Returns (S (n,n), g (n,) or None, point steps per group,
    sum of rho(|r|^2))."""
    C = len(model.rig)
    n = cols.n
    used = np.flatnonzero(handover.obs_used)
    # camera-major, then frame: each camera and each image (frame, camera) a contiguous slice
    used = used[np.lexsort((model.obs_frame[used], model.obs_camera[used]))]
    of, oc, op = model.obs_frame[used], model.obs_camera[used], model.obs_point[used]
    px = model.obs_pixel[used]
    var_pts = handover.points
    Tq = np.concatenate([_point_tangents(model, handover, var_pts), np.eye(3)[None]])
    pq = np.full(len(model.points), -1)
    pq[var_pts] = np.arange(len(var_pts))
    Q = len(var_pts)
    cam_R, cam_t = model.rig.cam_from_rig_arrays()
    frame_col = np.where(cols.frame_of[of] >= 0, 6 * cols.frame_of[of], -1)
    point = pq[op]
    W = 12 + max([len(v) for v in cols.intr_idx] + [0])
    intr = [(cols.intr_col[c], cols.intr_idx[c].size) for c in range(C)]
    nf = 6 * len(cols.var_frames)
    per = max(1, int(_GROUP_BYTES // (24 * max(n, 1))))
    S = np.zeros((n, n))
    g = np.zeros(n) if gradient else None
    steps = []
    rho_sum = 0.0
    for q0 in range(0, max(Q, 1), per):
        q1 = min(q0 + per, Q)
        mine = (point >= q0) & (point < q1) | ((point < 0) if q0 == 0 else False)
        loc = np.where(point >= 0, point - q0, -1)[mine]
        of_g = of[mine]
        bounds = np.searchsorted(oc[mine], np.arange(C + 1))
        acc = _PointSchur(n, q1 - q0, intr, float(cfg.covariance_damping), gradient, nf)
        for c in range(C):
            for a, b in _image_chunks(of_g, bounds[c], bounds[c + 1], _CHUNK_OBS):
                sl = np.flatnonzero(mine)[a:b]
                rho_sum += _linearize_chunk(acc, model, c, cols.intr_idx[c], W, cam_R[c],
                                            cam_t[c], cfg, of[sl], op[sl], px[sl],
                                            frame_col[sl], cols.sensor_col[c], loc[a:b],
                                            gradient, Tq[point[sl]])
        out = acc.finish()
        if gradient:
            S += out[0]
            g += out[1]
            steps.append(out[2])
        else:
            S += out
    return S, g, steps, rho_sum


def linearize_batch(model, handover: Handover, cfg: "CeresBatchConfig", datum: int | None,
                    scale_cam: int | None, gradient: bool = False,
                    prior: RigPrior | None = None, holds: _Holds | None = None,
                    gnss=None) -> _Linearization:
    """Whitened Jacobians of every used observation (mvba's analytic camera Jacobians, mvba's
    tangents: frame poses and cam_from_rig [omega, v] left perturbations, intrinsics additive in
    mvba's parameter order, Euclidean points), reduced to the pose/rig/intrinsics system by the
    Schur complement of the points; far points constant; robust loss applied as Ceres does
    (``sqrt(rho')`` on residuals and Jacobians; its second-order term only where rho'' > 0, never
    for the supported losses). `gradient`: also the reduced gradient and the point
    back-substitution of a Gauss-Newton step. `prior`: the calibration's a-priori observations
    are added to ``S``, ``g`` and the cost (`RigPrior`). Far points are variable directions
    (`_point_tangents`), as in the Ceres problem; `holds`: calibration parameters held;
    `gnss` (`mvba.geo.batch.BatchGnssPriors`): the GNSS/INS prior rows on the frame poses
    (`datum` None: no frame set held)."""
    C = len(model.rig)
    cols = _columns(model, handover, cfg, datum, scale_cam, holds or _Holds.none(C))
    S, g, steps, rho_sum = _eliminate_points(model, handover, cfg, cols, gradient)
    step = None
    if gradient:
        def step(dc: np.ndarray) -> np.ndarray:
            return np.concatenate([st(dc) for st in steps]) if steps else np.zeros((0, 3))
    lin = _Linearization(S=S, var_frames=cols.var_frames,
                         frame_col=np.where(cols.frame_of >= 0, 6 * cols.frame_of, -1),
                         sensor_col=cols.sensor_col,
                         intr=[(cols.intr_col[c], cols.intr_idx[c]) for c in range(C)],
                         var_points=handover.points, cost=float(0.5 * rho_sum), g=g,
                         point_step=step)
    if prior is not None:
        _add_prior(lin, model.rig, prior)
    if gnss is not None:
        gnss.add_to_linearization(lin, model)
    return lin


def _add_prior(lin: _Linearization, rig, prior: RigPrior) -> None:
    """Add the prior's ``J^T J`` to ``lin.S``, ``J^T r`` to ``lin.g`` and its cost (in place).
    ``g`` of the point-eliminated system gets the prior unchanged: the prior does not involve
    points, so the back-substitution is the same."""
    for c in range(len(rig)):
        o, vi = lin.intr[c]
        ti, tp = prior.terms(rig, c, vi, lin.sensor_col[c] >= 0)
        if ti is not None:
            idx = o + np.arange(vi.size)
            lin.S[idx, idx] += ti[1] ** 2
            if lin.g is not None:
                lin.g[idx] += ti[1] * ti[0]
            lin.prior_cost += 0.5 * float(np.sum(ti[0] ** 2))
        if tp is not None:
            o = lin.sensor_col[c]
            lin.S[o:o + 6, o:o + 6] += tp[1].T @ tp[1]
            if lin.g is not None:
                lin.g[o:o + 6] += tp[1].T @ tp[0]
            lin.prior_cost += 0.5 * float(np.sum(tp[0] ** 2))
    lin.cost += lin.prior_cost


def _residuals(model, handover: Handover) -> np.ndarray:
    """(O_used, 2) reprojection residuals (pixels, NaN where not projectable) of the used
    observations with mvba's camera models, in the order of ``handover.obs_used``."""
    rig = model.rig
    used = handover.obs_used
    of, oc, op = model.obs_frame[used], model.obs_camera[used], model.obs_point[used]
    px = model.obs_pixel[used]
    X = model.points[op]
    res = np.full((used.sum(), 2), np.nan)
    cam_R, cam_t = rig.cam_from_rig_arrays()
    Xr = np.einsum("nab,nb->na", model.rig_from_world_R[of], X[:, :3]) + \
        X[:, 3:] * model.rig_from_world_t[of]
    for c in range(len(rig)):
        m = oc == c
        if not np.any(m):
            continue
        Xc = Xr[m] @ cam_R[c].T + X[m, 3:] * cam_t[c]
        pix, _ = rig.cameras[c].camera.project(Xc)
        res[m] = pix - px[m]
    return res


def robust_cost(model, handover: Handover, cfg: "CeresBatchConfig") -> float:
    """Ceres' cost ``0.5 sum rho(|r|^2)`` of the used observations (far points where `model`
    has them: a point at infinity as a direction)."""
    res = _residuals(model, handover)
    sq = np.sum(res ** 2, axis=1)
    if not np.all(np.isfinite(sq)):
        return math.inf
    return float(0.5 * np.sum(squared_loss(sq, cfg.loss, cfg.loss_scale_px)[0]))


def _residual_sigma0(model, handover: Handover) -> dict:
    """Reprojection residuals (pixels) of the used observations with mvba's camera models."""
    res = _residuals(model, handover)
    r = np.linalg.norm(res, axis=1)
    r = r[np.isfinite(r)]
    if r.size == 0:
        return {"rms_px": None, "median_px": None}
    comp = res[np.all(np.isfinite(res), axis=1)].ravel()
    return {"rms_px": float(np.sqrt(np.mean(r ** 2))), "median_px": float(np.median(r)),
            "robust_sigma_px": float(1.4826 * np.median(np.abs(comp))),
            "max_px": float(np.max(r)), "n": int(r.size)}


def reject_outliers(model, handover: Handover, k: float, min_track_length: int = 2,
                    floor_px: float = 0.0):
    """(Handover with fewer used observations, info): the used observations whose residual
    norm exceeds `k` robust sigmas (sigma = 1.4826 MAD of all residual components, pixels) are
    no longer used, nor are those of points left with fewer than `min_track_length` (or, for
    held far points, 1) of them. The threshold is at least `floor_px`. `info`: sigma,
    threshold (px), counts."""
    res = _residuals(model, handover)
    comp = res[np.all(np.isfinite(res), axis=1)].ravel()
    sigma = float(1.4826 * np.median(np.abs(comp))) if comp.size else 0.0
    thr = max(k * sigma, float(floor_px))
    used = np.flatnonzero(handover.obs_used)
    r = np.linalg.norm(res, axis=1)
    keep = np.isfinite(r) & (r <= thr)
    mask = handover.obs_used.copy()
    mask[used[~keep]] = False
    n_out = int(np.count_nonzero(~keep))
    cnt = np.bincount(model.obs_point[mask], minlength=len(model.points))
    need = np.where(handover.far, 1, int(min_track_length))
    short = mask & (cnt[model.obs_point] < need[model.obs_point])
    mask[short] = False
    per_cam = np.bincount(model.obs_camera[mask], minlength=len(model.rig)).tolist()
    info = {"robust_sigma_px": sigma, "threshold_px": thr, "rejected": n_out,
            "track_too_short": int(np.count_nonzero(short)),
            "rejected_fraction": n_out / max(used.size, 1)}
    return replace(handover, obs_used=mask, used_per_camera=per_cam), info


# ---------------------------------------------------------------------------- main entry
def posterior_sigma(rig, rig_before, intr_cov: list, rig_cov: list):
    """`rig` with every camera's `sigma` block (`mvba.rig.CalibrationSigma`) set from the
    batch's covariance (`intr_cov` (P,P), `rig_cov` (6,6) [omega, v] per camera, variance factor
    applied); what the batch held (fixed intrinsics, the reference and the scale camera's
    cam_from_rig) keeps the value of `rig_before`'s block (NaN: unknown)."""
    from mvba.rig import CalibrationSigma

    for c, rc in enumerate(rig.cameras):
        P = len(rc.camera.params)
        new = CalibrationSigma.from_covariance(
            intr_cov[c] if intr_cov[c] is not None else np.zeros((P, P)),
            rig_cov[c] if rig_cov[c] is not None else np.zeros((6, 6)), rc.cam_from_rig)
        old = rig_before.cameras[c].sigma
        if old is not None:
            new = CalibrationSigma(*(np.where(np.isnan(a), b, a) for a, b in (
                (new.params, old.params), (new.rotation, old.rotation),
                (new.translation, old.translation))))
        rig = rig.replace_camera(c, sigma=new)
    return rig




# ---------------------------------------------------------------------------- the Ceres problem
class _CeresProblem:
    """pycolmap's bundle adjuster for the tracked observations plus mvba's residual blocks in
    the same `pyceres.Problem` (`mvba.ba.ceres_terms`): far points on spheres
    (`SphereManifold`: directions), the wide observations (`WideRayCost`), the calibration prior
    (`IntrinsicsPriorCost`, `SensorPriorCost`); calibration parameters in `holds` constant.
    The Python objects added to the problem are kept here: it does not own them."""

    def __init__(self, model, handover: Handover, cfg: CeresBatchConfig, datum: int,
                 scale_cam: int | None, prior: RigPrior | None, holds: _Holds):
        import pycolmap as pc
        import pyceres

        from mvba.ba.ceres_terms import CameraCache

        self.pc, self.pyceres = pc, pyceres
        self.model, self.handover, self.cfg = model, handover, cfg
        self.rec = rec = handover.reconstruction
        self.options = bundle_adjustment_options(cfg, len(handover.frames))
        self.ba = pc.create_default_ceres_bundle_adjuster(
            self.options, bundle_adjustment_config(handover, datum, scale_cam), rec)
        self.problem = self.ba.problem
        self.keep: list = []                   # Python objects the problem points to
        self.prior_blocks: dict = {}           # (camera, group) -> residual block
        self.caches = [CameraCache(rc.camera) for rc in model.rig.cameras]
        self.scale_cam, self.datum = scale_cam, datum
        self.homogeneous: dict[int, np.ndarray] = {}   # model row -> its (x, w) block (4,)
        self.homogeneous_left_out = 0          # their observations not added (no block)
        self._drop_stand_in_residuals()
        self._set_far_manifolds()
        self.wide_left_out = self._add_wide_rays()
        self._hold(holds)
        if prior is not None:
            self._add_prior(prior, holds)

    # -- blocks
    def _camera_params(self, c: int):
        return self.rec.cameras[c + 1].params

    def _sensor(self, c: int):
        """The sensor_from_rig block of camera c (None: camera 0 or not in the problem)."""
        if c == 0:
            return None
        return self.rec.rigs[1].non_ref_sensors[_sensor(self.pc, c)].params

    def _drop_stand_in_residuals(self) -> None:
        """A camera COLMAP lacks (`mvba.io.colmap.COLMAP_STAND_IN`): pycolmap's residual blocks
        of its stand-in model go (removing the camera's block removes every residual on it;
        the frame, sensor and point blocks they made stay), the block comes back with the
        config's variable parameters; `_add_wide_rays` adds mvba's costs of its observations."""
        P = self.problem
        for c in np.flatnonzero(stand_in_cameras(self.model.rig)).tolist():
            cam = self._camera_params(c)
            if not P.has_parameter_block(cam):
                continue
            P.remove_parameter_block(cam)
            P.add_parameter_block(cam, len(cam))
            var = _variable_param_indices(self.cfg, self.model.rig.cameras[c].camera)
            if var.size == 0:
                P.set_parameter_block_constant(cam)
            elif var.size < len(cam):
                m = self.pyceres.SubsetManifold(len(cam),
                                                np.setdiff1d(np.arange(len(cam)), var).tolist())
                self.keep.append(m)
                P.set_manifold(cam, m)

    def _set_far_manifolds(self) -> None:
        """Far points as directions on their sphere (`_sphere`), or with ``points_at_infinity:
        homogeneous`` as homogeneous points (`_add_homogeneous_points`)."""
        if self.cfg.points_at_infinity == "homogeneous":
            self._add_homogeneous_points()
            return
        ho, P = self.handover, self.problem
        for p in ho.points[ho.far[ho.points]].tolist():
            xyz = self.rec.points3D[p + 1].xyz
            if P.has_parameter_block(xyz):
                self._sphere(xyz)

    def _sphere(self, xyz) -> None:
        m = self.pyceres.SphereManifold(3)
        self.keep.append(m)
        self.problem.set_manifold(xyz, m)

    def _sensor_blocks(self) -> list:
        """Per camera: its sensor_from_rig block, (R, t) if constant, None for camera 0."""
        P, model = self.problem, self.model
        sensors = self.rec.rigs[1].non_ref_sensors
        sensor_of = [None] * len(model.rig)
        for c in range(1, len(model.rig)):
            sp = sensors[_sensor(self.pc, c)]
            sensor_of[c] = sp.params if P.has_parameter_block(sp.params) else (
                from_colmap_rigid(sp).rotation_matrix, np.asarray(sp.translation, float))
        return sensor_of

    def _add_homogeneous_points(self) -> None:
        """Each far point as a block ``(x, w)`` (4,) on S^3 (`SphereManifold(4)`) in the
        reconstruction's world (the model's homogeneous vector with `Handover.origin`
        subtracted: ``(x - w o, w)``), as mvba's solver holds it: pycolmap's residuals on its
        xyz go (the block is removed), each used observation of it (tracked or wide) gets a
        `HomogeneousRayCost`; observations whose frame or camera block is not in the problem
        are counted in `wide_left_out`."""
        from mvba.ba.ceres_terms import HomogeneousRayCost

        ho, model, P = self.handover, self.model, self.problem
        rows = ho.points[ho.far[ho.points]]
        if rows.size == 0:
            return
        if self.scale_cam is None:
            raise ConfigError("points_at_infinity: homogeneous needs the numpy covariance "
                              "backend, i.e. a rig of two or more cameras; use 'directions'")
        X = model.points[rows]
        H = np.concatenate([X[:, :3] - X[:, 3:] * ho.origin, X[:, 3:]], axis=1)
        H /= np.linalg.norm(H, axis=1, keepdims=True)
        for p, h in zip(rows.tolist(), H):
            xyz = self.rec.points3D[p + 1].xyz
            if P.has_parameter_block(xyz):
                P.remove_parameter_block(xyz)      # and pycolmap's residuals on it
            block = np.ascontiguousarray(h)
            self.homogeneous[p] = block
            P.add_parameter_block(block, 4)
            m = self.pyceres.SphereManifold(4)
            self.keep.append(m)
            P.set_manifold(block, m)
        loss = _pyceres_loss(self.pyceres, self.cfg)
        self.keep.append(loss)
        sensor_of = self._sensor_blocks()
        mine = np.zeros(len(model.points), bool)
        mine[rows] = True
        for o in np.flatnonzero(ho.obs_used & mine[model.obs_point]).tolist():
            f, c, p = int(model.obs_frame[o]), int(model.obs_camera[o]), int(model.obs_point[o])
            pose = self.rec.frames[f + 1].rig_from_world.params
            cam = self._camera_params(c)
            if not (P.has_parameter_block(pose) and P.has_parameter_block(cam)):
                self.homogeneous_left_out += 1
                continue
            cost = HomogeneousRayCost(self.caches[c], model.obs_pixel[o] + 0.5, sensor_of[c])
            self.keep.append(cost)
            blocks = [self.homogeneous[p], pose] + ([sensor_of[c]] if cost.has_sensor else [])
            P.add_residual_block(cost, loss, blocks + [cam])

    def read_back(self, model):
        """`read_back` of the problem's current state into a copy of `model`; homogeneous
        points from their blocks (``(x + w o, w)`` normalised: the model's world; ``w`` may be
        negative, a point beyond infinity as in mvba's solver)."""
        refined = read_back(model, self.handover, self.rec)
        if self.homogeneous:
            rows = np.fromiter(self.homogeneous, dtype=np.int64)
            H = np.array([self.homogeneous[p] for p in rows.tolist()])
            X = np.concatenate([H[:, :3] + H[:, 3:] * self.handover.origin, H[:, 3:]], axis=1)
            refined.points[rows] = X / np.linalg.norm(X, axis=1, keepdims=True)
        return refined

    def _add_wide_rays(self) -> int:
        """A `WideRayCost` per wide observation (those of homogeneous points have theirs);
        returns how many could not be added (their frame, sensor or camera block is not in
        the problem: no tracked observation there)."""
        from mvba.ba.ceres_terms import WideRayCost

        ho, model, P = self.handover, self.model, self.problem
        left = self.homogeneous_left_out
        if ho.obs_wide is None or not np.any(ho.obs_wide):
            return left
        loss = _pyceres_loss(self.pyceres, self.cfg)
        self.keep.append(loss)
        sensor_of = self._sensor_blocks()
        wide = ho.obs_wide.copy()
        if self.homogeneous:
            wide &= ~np.isin(model.obs_point, np.fromiter(self.homogeneous, dtype=np.int64))
        skipped = left
        for o in np.flatnonzero(wide).tolist():
            f, c, p = int(model.obs_frame[o]), int(model.obs_camera[o]), int(model.obs_point[o])
            pose = self.rec.frames[f + 1].rig_from_world.params
            cam = self._camera_params(c)
            sens = sensor_of[c]
            if not (P.has_parameter_block(pose) and P.has_parameter_block(cam)):
                skipped += 1
                continue
            xyz = self.rec.points3D[p + 1].xyz
            new_point = not P.has_parameter_block(xyz)
            cost = WideRayCost(self.caches[c], model.obs_pixel[o] + 0.5, sens)
            self.keep.append(cost)
            blocks = [xyz, pose] + ([sens] if cost.has_sensor else []) + [cam]
            P.add_residual_block(cost, loss, blocks)
            if new_point and ho.far[p]:
                self._sphere(xyz)
        return skipped

    def _hold(self, holds: _Holds) -> None:
        """Hold the parameters of `holds` (SubsetManifold over the config's variable ones)."""
        P = self.problem
        for c, idx in enumerate(holds.params):
            cam = self._camera_params(c)
            if not idx.size or not P.has_parameter_block(cam):
                continue
            var = np.setdiff1d(_variable_param_indices(self.cfg, self.model.rig.cameras[c].camera),
                               idx)
            if var.size == 0:
                P.set_parameter_block_constant(cam)
                continue
            const = np.setdiff1d(np.arange(len(cam)), var)
            m = self.pyceres.SubsetManifold(len(cam), const.tolist())
            self.keep.append(m)
            P.set_manifold(cam, m)
        for c in holds.sensors:
            s = self._sensor(c)
            if s is not None and P.has_parameter_block(s):
                P.set_parameter_block_constant(s)

    def _add_prior(self, prior: RigPrior, holds: _Holds) -> None:
        """The prior's residual blocks of every camera with a `sigma` block, for the parameters
        that are variable (not held by the config, the gauge or `holds`)."""
        from mvba.ba.ceres_terms import IntrinsicsPriorCost, SensorPriorCost

        P = self.problem
        A = colmap_rig_frame_offset(self.model.rig)
        for c, ref in enumerate(prior.rig.cameras):
            sig = ref.sigma
            if sig is None:
                continue
            cam = self._camera_params(c)
            vi = np.setdiff1d(_variable_param_indices(self.cfg, ref.camera), holds.params[c])
            vi = vi[~np.isnan(sig.params[vi])]
            if prior.active[c][0] and vi.size and P.has_parameter_block(cam):
                cost = IntrinsicsPriorCost(ref.camera.colmap_params(), vi,
                                           prior.s0 / sig.params[vi])
                self.keep.append(cost)
                self.prior_blocks[(c, 0)] = P.add_residual_block(cost, None, [cam])
            s = self._sensor(c)
            if (prior.active[c][1] and s is not None and P.has_parameter_block(s)
                    and not P.is_parameter_block_constant(s)):
                sp = np.r_[sig.rotation, sig.translation]
                w = np.where(np.isnan(sp), 0.0, prior.s0 / np.where(np.isnan(sp), 1.0, sp))
                if not np.any(w):
                    continue
                cost = SensorPriorCost(A.rotation_matrix, np.asarray(A.translation),
                                       ref.cam_from_rig.rotation_matrix,
                                       np.asarray(ref.cam_from_rig.translation), w)
                self.keep.append(cost)
                self.prior_blocks[(c, 1)] = P.add_residual_block(cost, None, [s])

    def drop_prior(self, c: int, group: int) -> None:
        blk = self.prior_blocks.pop((c, group), None)
        if blk is not None:
            self.problem.remove_residual_block(blk)

    def solve(self, log_path, log_parts: list):
        """Ceres on the whole problem (`pyceres.solve`: it releases the GIL, so Ceres' threads
        can evaluate the Python costs; pycolmap's own solve keeps the GIL and would deadlock)."""
        so = ceres_solver_options(self.options, len(self.handover.frames), self.cfg)
        summary = self.pyceres.SolverSummary()
        with _ctrl_c_stops_ceres(self.pyceres, so) as interrupted:
            with native_output_captured(log_path) as captured:
                self.pyceres.solve(so, self.problem, summary)
        log_parts += captured
        if interrupted:
            raise KeyboardInterrupt
        if not summary.IsSolutionUsable():
            raise EstimationError(f"Ceres batch adjustment failed: {summary.message}")
        return summary


@contextlib.contextmanager
def _ctrl_c_stops_ceres(pyceres, solver_options):
    """While Ceres runs (GIL released, its threads calling the Python costs), SIGINT only
    records itself; an iteration callback then aborts the solve at the end of the iteration,
    and the caller raises KeyboardInterrupt once Ceres has returned (a KeyboardInterrupt inside
    a cost evaluated on the main thread left Ceres' workers running into the interpreter's
    teardown: SIGSEGV). Yields the list that receives the signal. Main thread only."""
    pending: list = []
    if threading.current_thread() is not threading.main_thread():
        yield pending
        return

    class _Abort(pyceres.IterationCallback):
        def __call__(self, summary):
            return (pyceres.CallbackReturnType.SOLVER_ABORT if pending
                    else pyceres.CallbackReturnType.SOLVER_CONTINUE)

    cb = _Abort()
    solver_options.callbacks = [cb]
    old = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, lambda signum, frame: pending.append(signum))
    try:
        yield pending
    finally:
        signal.signal(signal.SIGINT, old)


def ceres_solver_options(ba_options, num_frames: int, cfg: CeresBatchConfig):
    """pyceres.SolverOptions equal to what pycolmap's adjuster would use with `ba_options`
    (every solver option copied by name) and the linear solver chosen by the number of
    frames (`bundle_adjustment_options`; beyond `dense_schur_max_frames`: SPARSE_SCHUR)."""
    import pyceres

    src = ba_options.ceres.solver_options
    so = pyceres.SolverOptions()
    for name in dir(so):
        if name.startswith("_") or name in ("callbacks", "summary") or not hasattr(src, name):
            continue
        v = getattr(src, name)
        if callable(v):
            continue
        enum = getattr(pyceres, type(v).__name__, None)
        setattr(so, name, enum.__members__[v.name] if hasattr(v, "name") and enum else v)
    if num_frames > cfg.dense_schur_max_frames:
        so.linear_solver_type = pyceres.LinearSolverType.SPARSE_SCHUR
    else:
        so.linear_solver_type = pyceres.LinearSolverType.DENSE_SCHUR
    if so.num_threads < 1:
        so.num_threads = os.cpu_count() or 1
    so.minimizer_progress_to_stdout = False
    so.logging_type = pyceres.LoggingType.SILENT
    return so


def _pyceres_loss(pyceres, cfg: CeresBatchConfig):
    """The robust loss of the config as a pyceres loss (the one pycolmap uses)."""
    scale = float(cfg.loss_scale_px)
    return {"trivial": lambda: pyceres.TrivialLoss(), "huber": lambda: pyceres.HuberLoss(scale),
            "cauchy": lambda: pyceres.CauchyLoss(scale),
            "soft_l1": lambda: pyceres.SoftLOneLoss(scale)}[cfg.loss]()


# ---------------------------------------------------------------------------- main entry
def _holds_from(report: list[dict], rig) -> _Holds:
    """Parameters with a prior that the data do not determine: intrinsics one by one; a
    cam_from_rig only as a whole (pycolmap's pose block is held entirely or not at all) when
    none of its six components with a prior is determined and all six have one."""
    holds = _Holds.none(len(rig))
    for c, rc in enumerate(rig.cameras):
        mine = [e for e in report if e["camera"] == rc.name]
        idx = [list(rc.camera.param_names).index(e["param"]) for e in mine
               if e["group"] == "intrinsics" and e["determined"] is False]
        holds.params[c] = np.array(sorted(idx), dtype=int)
        rig_e = [e for e in mine if e["group"] == "cam_from_rig"]
        if len(rig_e) == 6 and all(e["determined"] is False for e in rig_e):
            holds.sensors.add(c)
    return holds


def _a_priori_sigma0(model, counts) -> float:
    """Observation-weighted RMS of the cameras' pixel_sigma (px)."""
    ps = np.array([rc.pixel_sigma for rc in model.rig.cameras])
    n = np.asarray(counts, float)
    return float(np.sqrt(np.sum(n * ps ** 2) / max(n.sum(), 1)))


def _held_group_tests(refined, handover, cfg, datum, scale_cam, prior: RigPrior,
                      holds: _Holds, gnss=None) -> dict:
    """Tests of the held calibration groups: one Gauss-Newton step from Ceres' solution with
    them free (their prior included, `linearize_batch(gradient=True)`) predicts where the data
    would take them; `prior_tests` at that point. Returns {(camera, group): test entry} of the
    groups with a held parameter (group 0 intrinsics, 1 cam_from_rig)."""
    held = {(c, 0) for c, idx in enumerate(holds.params) if idx.size} | \
        {(c, 1) for c in holds.sensors}
    held = {(c, g) for c, g in held if c not in holds.unknown}   # no prior to test against
    if not held:
        return {}
    with blas_threads(1):
        lin = linearize_batch(refined, handover, cfg, datum, scale_cam, gradient=True, prior=prior,
                              gnss=gnss)
        try:
            dc = -np.linalg.solve(0.5 * (lin.S + lin.S.T), lin.g)
            cv = _covariance_from(lin, refined)
        except (np.linalg.LinAlgError, EstimationError):
            return {}
    rig = refined.rig
    for c, g in held:
        rc = rig.cameras[c]
        if g == 0:
            o, vi = lin.intr[c]
            p = np.array(rc.camera.params, dtype=float)
            p[vi] += dc[o:o + vi.size]
            rig = rig.replace_camera(c, camera=rc.camera.with_params(p))
        elif lin.sensor_col[c] >= 0:
            o = lin.sensor_col[c]
            rig = rig.replace_camera(c, cam_from_rig=Rigid3.exp(dc[o:o + 6]) @ rc.cam_from_rig)
    tests = prior_tests(prior, rig, cv.intrinsics, cv.cam_from_rig, prior.s0)
    out = {}
    for c, g in held:
        t = tests[c][("intrinsics", "cam_from_rig")[g]]
        if t is not None:
            out[(c, g)] = dict(t, prior="held (not determined); tested by one Gauss-Newton "
                                        "step with it free")
    return out


def _solve_with_prior_tests(prob: "_CeresProblem", prior: RigPrior | None, model, handover,
                            cfg: CeresBatchConfig, datum: int | None, scale_cam, holds: _Holds,
                            log_path, log_parts: list, rounds: list, gnss=None):
    """Ceres solves; with a prior, its tests (`prior_tests`; held groups by
    `_held_group_tests`) and, while a group is flagged (max |w| > rig_prior_flag) and
    `rig_prior_drop_flagged`, the group with the largest |w| loses its prior (its residual
    block; a held group is freed without it) and Ceres re-solves (one group at a time: data
    snooping). Returns (problem, refined model, last Ceres summary, linearisation at the end,
    prior info)."""
    info: dict = {"flag_threshold": cfg.rig_prior_flag, "dropped": [], "flagged": []}
    while True:
        cs = prob.solve(log_path, log_parts)
        rounds.append({"method": "ceres",
                       "iterations": int(cs.num_successful_steps + cs.num_unsuccessful_steps),
                       "initial_cost": float(cs.initial_cost), "final_cost": float(cs.final_cost),
                       **({"after_dropping": info["dropped"][-1]} if info["dropped"] else {})})
        refined = prob.read_back(model)
        t = time.perf_counter()
        with blas_threads(1):   # the covariance's linearisation at Ceres' solution
            lin = linearize_batch(refined, handover, cfg, datum, scale_cam, prior=prior,
                                  holds=holds, gnss=gnss)
            cv = _covariance_from(lin, refined) if prior is not None else None
        info["linearize_s"] = info.get("linearize_s", 0.0) + time.perf_counter() - t
        if prior is None:
            return prob, refined, cs, lin, info
        tests = prior_tests(prior, refined.rig, cv.intrinsics, cv.cam_from_rig, prior.s0)
        for (c, g), t in _held_group_tests(refined, handover, cfg, datum, scale_cam, prior,
                                           holds, gnss).items():
            tests[c][("intrinsics", "cam_from_rig")[g]] = t
        worst, flagged = None, []
        for c, t in enumerate(tests):
            for g, name in enumerate(("intrinsics", "cam_from_rig")):
                grp = t[name]
                if grp is None or grp["max_abs_w"] <= cfg.rig_prior_flag:
                    continue
                flagged.append(f"{t['camera']}.{name}")
                if prior.active[c][g] and (worst is None or grp["max_abs_w"] > worst[2]):
                    worst = (c, g, grp["max_abs_w"])
        info["tests"], info["flagged"] = tests, flagged
        if worst is None or not cfg.rig_prior_drop_flagged:
            return prob, refined, cs, lin, info
        c, g, w = worst
        prior.active[c][g] = False
        info["dropped"].append(f"{tests[c]['camera']}.{('intrinsics', 'cam_from_rig')[g]}")
        logger.info("rig prior of %s flagged (max |w| %.1f): dropped", info["dropped"][-1], w)
        if (g == 0 and holds.params[c].size) or (g == 1 and c in holds.sensors):
            if g == 0:          # free the held group (without its prior): a new problem
                holds.params[c] = np.zeros(0, int)
            else:
                holds.sensors.discard(c)
            prob = _problem(model, handover, cfg, datum, scale_cam, prior, holds, gnss)
        else:
            prob.drop_prior(c, g)


def _handover_and_gauge(model, cfg: CeresBatchConfig, times: dict):
    """(handover, datum frame, scale camera, GNSS priors) of the model and the config (errors
    for an empty hand-over or a datum frame not handed over). A model reconstructed with GNSS
    priors (`mvba.geo.batch`; `gnss_priors`, a rig with a scale camera) gets its priors and no
    datum frame (None; `datum_frame` is then not used); else GNSS priors None."""
    t0 = time.perf_counter()
    handover = to_colmap(model, cfg.handover_options())
    times["handover_s"] = time.perf_counter() - t0
    if len(handover.points) == 0 or sum(handover.used_per_camera) == 0:
        raise EstimationError("no observation could be handed to COLMAP (all left out: "
                              f"{handover.report()['observations_left_out_total']})")
    frames = handover.frames
    scale_cam = scale_camera_index(model.rig, cfg.scale_camera)
    gnss = _gnss_priors(model, handover, cfg, scale_cam)
    if gnss is not None:
        return handover, None, scale_cam, gnss
    datum = int(frames[0]) if cfg.datum_frame < 0 else int(cfg.datum_frame)
    if datum not in set(frames.tolist()):
        raise ConfigError(f"datum_frame {datum} is not a handed-over frame set "
                          f"(handed over: {frames.tolist()[:10]}...)")
    return handover, datum, scale_cam, None


def _gnss_priors(model, handover: Handover, cfg: CeresBatchConfig, scale_cam: int | None):
    """The GNSS/INS priors of a georeferenced workspace on the handed-over frame sets
    (`mvba.geo.batch.batch_gnss_priors`, weighted by the a-priori pixel sigma), or None: not
    georeferenced, `gnss_priors` off, or a one-camera rig (no baseline: the first keyframe is
    held, as without priors; logged)."""
    from mvba.geo.batch import batch_gnss_priors, workspace_gnss_config

    if not cfg.gnss_priors or workspace_gnss_config(model) is None:
        return None
    if scale_cam is None:
        logger.warning("Ceres batch: GNSS priors not used (a one-camera rig has no baseline "
                       "for the scale); the first keyframe is held")
        return None
    gnss = batch_gnss_priors(model, np.asarray(handover.frames, np.int64),
                             _a_priori_sigma0(model, handover.used_per_camera))
    if gnss is not None and len(gnss.fixes) < 3:
        raise EstimationError(f"Ceres batch: {len(gnss.fixes)} handed-over frame sets have a "
                              "GNSS prior (at least 3 fix the datum); set ceres.gnss_priors: "
                              "false to hold a keyframe instead")
    return gnss


def _problem(model, handover: Handover, cfg: CeresBatchConfig, datum: int | None, scale_cam,
             prior, holds: _Holds, gnss=None) -> "_CeresProblem":
    """`_CeresProblem` plus the GNSS/INS priors' residual blocks (`gnss`, or none)."""
    prob = _CeresProblem(model, handover, cfg, datum, scale_cam, prior, holds)
    if gnss is not None:
        gnss.add_to(prob)
    return prob


def _precision_unknown(rig, cfg: CeresBatchConfig) -> bool:
    """True where the batch holds the whole calibration: ``rig_prior: rig_yaml`` and no camera
    of `rig` has a sigma block (its precision is unknown)."""
    return cfg.rig_prior == "rig_yaml" and not any(rc.sigma is not None for rc in rig.cameras)


def _hold_calibration(model, cfg: CeresBatchConfig, scale_cam: int | None) -> _Holds:
    """Every calibration parameter the config refines, held (`UNKNOWN_PRECISION`)."""
    params = [_variable_param_indices(cfg, rc.camera) for rc in model.rig.cameras]
    sensors = {c for c in range(1, len(model.rig)) if c != scale_cam} \
        if cfg.refine_cam_from_rig else set()
    return _Holds(params, sensors, UNKNOWN_PRECISION, set(range(len(model.rig))))


def _hold_cameras_without_sigma(holds: _Holds, model, cfg: CeresBatchConfig,
                                scale_cam: int | None) -> _Holds:
    """`holds` plus, where rig.yaml gives sigma blocks for some cameras only, every refined
    parameter of the cameras without one (`UNKNOWN_CAMERA`: their precision is unknown, as
    a rig.yaml without any sigma block, `_hold_calibration`)."""
    if cfg.rig_prior != "rig_yaml":
        return holds
    for c, rc in enumerate(model.rig.cameras):
        if rc.sigma is not None:
            continue
        holds.params[c] = np.union1d(holds.params[c], _variable_param_indices(cfg, rc.camera)
                                     ).astype(int)
        if cfg.refine_cam_from_rig and c not in (0, scale_cam):
            holds.sensors.add(c)
        holds.unknown.add(c)
    return holds


def _data_alone_at_start(start, handover, cfg, datum, scale_cam, s0: float, times,
                         gnss=None) -> list[dict]:
    """`determinacy` of the free calibration at the incremental solution, no prior: the
    a-posteriori sigma (a-priori sigma0 `s0`) and largest correlation the data alone give each
    parameter ([] where the free problem is singular, or for a one-camera rig: the numpy
    covariance models the metric-baseline gauge only)."""
    if scale_cam is None:
        return []
    t1 = time.perf_counter()
    try:
        with blas_threads(1):
            lin0 = linearize_batch(start, handover, cfg, datum, scale_cam, gnss=gnss)
            cv0 = _covariance_from(lin0, start)
        out = determinacy(lin0, cv0.full, start.rig, None, s0, cfg.determined_ratio)
    except (np.linalg.LinAlgError, EstimationError) as e:
        logger.warning("self-calibration at the start (data alone): %s", e)
        out = []
    times["determinacy_s"] = time.perf_counter() - t1
    return out


def _holds_at_start(start, model, handover, cfg, datum, scale_cam, prior, times, gnss=None,
                    s0: float = 0.0):
    """(holds, determinacy report at the incremental solution): with a prior and
    `hold_undetermined`, the parameters the data do not determine there are held; without a
    sigma block in rig.yaml (`_precision_unknown`) the whole calibration is held, the report is
    the data alone's (`_data_alone_at_start`, a-priori sigma0 `s0`)."""
    C = len(model.rig)
    if prior is None and _precision_unknown(model.rig, cfg):
        holds = _hold_calibration(model, cfg, scale_cam)
        if not (any(p.size for p in holds.params) or holds.sensors):
            return _Holds.none(C), None         # the config refines nothing
        return holds, _data_alone_at_start(start, handover, cfg, datum, scale_cam, s0, times,
                                           gnss)
    if prior is None:
        return _Holds.none(C), None
    if not cfg.hold_undetermined:
        return _hold_cameras_without_sigma(_Holds.none(C), model, cfg, scale_cam), None
    t1 = time.perf_counter()
    with blas_threads(1):
        lin0 = linearize_batch(start, handover, cfg, datum, scale_cam, prior=prior, gnss=gnss)
        cv0 = _covariance_from(lin0, start)
    start_report = determinacy(lin0, cv0.full, model.rig, prior, prior.s0,
                               cfg.determined_ratio)
    times["determinacy_s"] = time.perf_counter() - t1
    holds = _hold_cameras_without_sigma(_holds_from(start_report, model.rig), model, cfg,
                                        scale_cam)
    return holds, start_report


def _reject_and_resolve(model, refined, handover, cfg, datum, scale_cam, prior, holds, state,
                        log_path, log_parts, rounds, gnss=None):
    """With `reject_sigma`: reject the outliers of Ceres' solution (`reject_outliers`), hand
    over again without them and re-solve. `state` = (prob, refined, cs, lin, prior_info).
    Returns (handover, state, rejection info, rejected (O,) bool)."""
    rejected = np.zeros(len(model.obs_frame), bool)
    if cfg.reject_sigma <= 0:
        return handover, state, "none", rejected
    floor = cfg.reject_floor * min(rc.pixel_sigma for rc in model.rig.cameras)
    worked, reject_info = reject_outliers(refined, handover, cfg.reject_sigma,
                                          cfg.min_track_length, floor)
    if reject_info["rejected"]:
        rejected = handover.obs_used & ~worked.obs_used
        handover = to_colmap(refined, cfg.handover_options(), exclude=rejected)
        prob = _problem(refined, handover, cfg, datum, scale_cam, prior, holds, gnss)
        state = _solve_with_prior_tests(prob, prior, model, handover, cfg, datum, scale_cam,
                                        holds, log_path, log_parts, rounds, gnss)
    return handover, state, reject_info, rejected


def run_ceres_batch(model, config: CeresBatchConfig | None = None,
                    log_path=None) -> CeresBatchResult:
    """Calibrating batch BA of a SparseModel: one Ceres problem (pycolmap's adjuster plus
    mvba's residual blocks, `_CeresProblem`) solved to convergence; its solution is the result
    and Ceres' final cost the reported cost. numpy computes the covariance at that solution.
    See the module docstring for the gauge and the conventions.

    Raises `EstimationError` when Ceres fails or there is nothing to adjust.
    """
    cfg = config or CeresBatchConfig()
    cfg.validate()
    times: dict = {}
    t0 = time.perf_counter()
    handover, datum, scale_cam, gnss = _handover_and_gauge(model, cfg, times)
    frames = handover.frames
    # numpy models the metric-baseline gauge only; TWO_CAMS_FROM_WORLD (one camera): pycolmap;
    # the GNSS priors' rows: numpy only
    backend = cfg.covariance_backend if scale_cam is not None else "pycolmap"
    if gnss is not None:
        backend = "numpy"
    if backend == "pycolmap" and stand_in_cameras(model.rig).any():
        raise ConfigError("the pycolmap covariance backend (also the one of a one-camera rig) "
                          "would project a DOUBLE_SPHERE camera with its COLMAP stand-in; "
                          "use covariance_backend: numpy with a rig of two or more cameras")
    start = read_back(model, handover)    # as handed over (triangulated points finite)
    s0_prior, s0_source = _prior_pixel_sigma(model, start, handover, cfg)
    prior, prior_status = _make_prior(model, cfg, scale_cam, s0_prior)
    holds, start_report = _holds_at_start(start, model, handover, cfg, datum, scale_cam, prior,
                                          times, gnss, s0_prior)
    t2 = time.perf_counter()
    log_parts: list = []
    rounds: list = []
    prob = _problem(model, handover, cfg, datum, scale_cam, prior, holds, gnss)
    state = _solve_with_prior_tests(prob, prior, model, handover, cfg, datum, scale_cam, holds,
                                    log_path, log_parts, rounds, gnss)
    handover, state, reject_info, rejected = _reject_and_resolve(
        model, state[1], handover, cfg, datum, scale_cam, prior, holds, state, log_path,
        log_parts, rounds, gnss)
    prob, refined, cs, lin, prior_info = state
    times["linearize_s"] = prior_info.pop("linearize_s", 0.0)
    times["solve_s"] = time.perf_counter() - t2 - times["linearize_s"]
    prior_info["status"] = prior_status
    if prior is not None:
        prior_info["pixel_sigma_px"] = prior.s0
        prior_info["pixel_sigma_source"] = s0_source
        prior_info["prior_observations"] = _prior_observation_count(prior, refined.rig, lin)
    cov_result = _covariances(refined, model, handover, prob, lin, cfg, backend, datum,
                              scale_cam, frames, cs, times, log_path, log_parts, prior,
                              prior_info, rounds, gnss)
    refined, pose_cov, intr_cov, rig_cov, cov_info, stats = cov_result
    calib = _calibration_report(lin, cov_info, refined.rig, prior, holds, start_report, cfg)
    times["total_s"] = time.perf_counter() - t0
    summary = _summary(model, handover, cfg, cs, rounds, prob, prior_info, reject_info, datum,
                       scale_cam, stats, cov_info, calib, times)
    refined.meta = dict(model.meta)
    refined.meta["ceres_batch"] = {k: v for k, v in summary.to_dict().items()
                                   if k != "handover"}
    geo = None
    if gnss is not None:
        geo = gnss.report(refined.rig_from_world_R, refined.rig_from_world_t)
        refined.meta["gauge"] = "GNSS/INS priors in the Ceres batch (no frame set held)"
    return CeresBatchResult(model=refined, rig_before=model.rig, handover=handover,
                            intrinsics_cov=intr_cov, cam_from_rig_cov=rig_cov,
                            pose_cov=pose_cov, summary=summary, log="".join(log_parts),
                            obs_used=handover.obs_used, obs_rejected=rejected,
                            georeference=geo)


def _prior_pixel_sigma(model, start, handover: Handover, cfg: CeresBatchConfig):
    """(s0 px, source): the pixel sigma that weighs the calibration prior against the
    reprojections (prior residual ``s0 (x - x_calib) / sigma``). ``a_priori`` (default):
    rig.yaml's pixel_sigma; ``a_posteriori``: the robust sigma (1.4826 MAD of the residual
    components) of the hand-over state -- the data's white-noise level, which on rendered
    flights is 10x below rig.yaml's 0.5 px but ignores the tracks' correlated errors: there the
    prior tests flag a true calibration (docs/compare_batch.md section 6d)."""
    s_apriori = _a_priori_sigma0(model, handover.used_per_camera)
    if cfg.prior_pixel_sigma == "a_priori":
        return s_apriori, "a_priori (rig.yaml pixel_sigma)"
    r = _residual_sigma0(start, handover).get("robust_sigma_px")
    if r is None or not np.isfinite(r):
        return s_apriori, "a_priori (no residuals to estimate it)"
    return max(float(r), 1e-3), "a_posteriori (robust sigma of the residuals at the start)"


def _make_prior(model, cfg: CeresBatchConfig, scale_cam, s0: float):
    """(RigPrior or None, status string) of the config and the rig's sigma blocks."""
    if cfg.rig_prior != "rig_yaml":
        return None, "none (rig_prior: none)"
    if _precision_unknown(model.rig, cfg):
        return None, f"none ({UNKNOWN_PRECISION}; the calibration is held)"
    if scale_cam is None:
        return None, "not applied: a one-camera rig has no metric-baseline gauge"
    status = "rig_yaml: " + ", ".join(f"{rc.name} {'sigma' if rc.sigma is not None else 'none'}"
                                      for rc in model.rig.cameras)
    return RigPrior.from_rig(model.rig, s0), status


def _prior_observation_count(prior: RigPrior, rig, lin: _Linearization) -> int:
    n = 0
    for c in range(len(rig)):
        ti, tp = prior.terms(rig, c, lin.intr[c][1], lin.sensor_col[c] >= 0)
        n += (int(np.count_nonzero(ti[1])) if ti is not None else 0) + \
            (int(np.count_nonzero(np.any(tp[1] != 0, axis=1))) if tp is not None else 0)
    return n


def _unknowns(lin: _Linearization, handover: Handover) -> int:
    """Unknowns of the problem: the reduced system's plus 3 per point (2 per far point)."""
    far = handover.far[handover.points]
    return int(lin.S.shape[0] + 3 * np.count_nonzero(~far) + 2 * np.count_nonzero(far))


def _covariances(refined, model, handover, prob, lin, cfg, backend, datum, scale_cam, frames,
                 cs, times, log_path, log_parts, prior, prior_info, rounds, gnss=None):
    """Covariances at Ceres' solution (numpy: `_covariance_from` of the final linearisation;
    or pycolmap's estimator) and the fit statistics. Returns (refined with pose_cov and the
    posterior sigma blocks, pose_cov, intr_cov, rig_cov, cov_info, stats)."""
    import pycolmap as pc

    C, F = len(model.rig), model.num_frames
    pose_cov = np.full((F, 6, 6), np.nan)
    intr_cov: list = [None] * C
    rig_cov: list = [None] * C
    cov_info: dict = {"estimated": False}
    resid = _residual_sigma0(refined, handover)
    s0_prior = _a_priori_sigma0(model, handover.used_per_camera)
    n_obs = 2 * int(sum(handover.used_per_camera))
    n_prior = prior_info.get("prior_observations", 0) if prior is not None else 0
    n_prior += gnss.observations if gnss is not None else 0
    redundancy = n_obs + n_prior - _unknowns(lin, handover)
    final_cost = float(cs.final_cost)
    s0_post = float(math.sqrt(2.0 * final_cost / redundancy)) if redundancy > 0 else None
    s0 = s0_prior if cfg.variance_factor == "a_priori" or s0_post is None else s0_post
    t3 = time.perf_counter()
    if cfg.covariance and backend == "numpy":
        try:
            with blas_threads(1):   # small dense algebra: extra BLAS threads only spin
                cv = _covariance_from(lin, refined, frames)
            s2 = s0 * s0
            pose_cov = cv.pose * s2
            if datum is not None:
                pose_cov[datum] = 0.0
            intr_cov = [None if x is None else x * s2 for x in cv.intrinsics]
            rig_cov = [None if x is None else x * s2 for x in cv.cam_from_rig]
            cov_info["full_unit"] = cv.full
            cov_info["trajectory_scale_sigma"] = {
                "relative": s0 * math.sqrt(cv.scale_var),
                "relative_a_posteriori": (s0_post * math.sqrt(cv.scale_var)
                                          if s0_post is not None else None),
                "definition": "sigma of ds/s, s = RMS distance of the handed-over frame sets' "
                              "rig centres from their mean (first order: the Sim3 scale "
                              "against any reference)"}
            cov_info.update(estimated=True, sigma0_px=s0, variance_factor=cfg.variance_factor,
                            backend="numpy (mvba camera Jacobians at Ceres' solution, Schur "
                                    "complement)")
        except EstimationError as e:
            cov_info["error"] = str(e)
            logger.warning("covariance: %s", e)
    elif cfg.covariance:
        pose_cov, intr_cov, rig_cov = _pycolmap_covariance(
            pc, model, prob, cfg, frames, datum, scale_cam, s0, cov_info, log_path, log_parts)
    times["covariance_s"] = time.perf_counter() - t3
    refined.pose_cov = pose_cov if cov_info["estimated"] else None
    if cov_info["estimated"]:
        refined = replace(refined, rig=posterior_sigma(refined.rig, model.rig, intr_cov, rig_cov))
    stats = {"sigma0_a_priori_px": s0_prior, "sigma0_a_posteriori_px": s0_post,
             "redundancy": int(redundancy), "residuals_after": resid,
             "final_cost": final_cost}
    return refined, pose_cov, intr_cov, rig_cov, cov_info, stats


def _pycolmap_covariance(pc, model, prob, cfg, frames, datum, scale_cam, s0, cov_info,
                         log_path, log_parts):
    """pycolmap's estimate_ba_covariance at the solution (experimental_custom_poses: one pose
    block per frame), mapped to mvba's tangents. It runs on a plain pycolmap problem of the
    solved reconstruction (its estimator needs the standard BA structure): the tracked
    observations only, far points constant -- stated in `cov_info`. Returns (pose_cov,
    intr_cov, rig_cov)."""
    C, F = len(model.rig), model.num_frames
    rec = prob.rec
    ho = prob.handover
    bcfg = bundle_adjustment_config(ho, datum, scale_cam)
    for p in ho.points[ho.far[ho.points]].tolist():
        if rec.points3D[p + 1].track.length() > 0:
            bcfg.add_constant_point(p + 1)
    plain = pc.create_default_ceres_bundle_adjuster(prob.options, bcfg, rec)
    n_wide = int(np.count_nonzero(ho.obs_wide)) if ho.obs_wide is not None else 0
    cov_info["pycolmap_problem"] = (f"tracked observations only ({n_wide} wide observations "
                                    "left out), far points held: approximate where those exist")
    pose_cov = np.full((F, 6, 6), np.nan)
    intr_cov: list = [None] * C
    rig_cov: list = [None] * C
    copt = pc.BACovarianceOptions()
    copt.params = pc.BACovarianceOptionsParams.ALL
    copt.damping = float(cfg.covariance_damping)
    custom = []
    var_frames = [int(f) for f in frames if int(f) != datum]
    for f in var_frames:
        pp = pc.ExperimentalPoseParam()
        pp.image_id = int(f) * C + 1
        # the frame's 7-vector pose block [qx qy qz qw tx ty tz]; the binding takes the
        # block's start address through a view of its first 4 values
        pp.cam_from_world = rec.frames[f + 1].rig_from_world.params[:4]
        custom.append(pp)
    copt.experimental_custom_poses = custom
    with native_output_captured(log_path) as captured:
        try:
            bac = pc.estimate_ba_covariance(copt, rec, plain)
        except Exception as e:  # pycolmap raises ValueError/RuntimeError on check failures
            bac = None
            cov_info["error"] = f"{type(e).__name__}: {e}"
    log_parts += captured
    if bac is None:
        cov_info.setdefault("error", "pycolmap covariance estimation failed (the problem "
                            "is rank deficient: a gauge freedom or a degenerate block)")
        logger.warning("covariance: %s", cov_info["error"])
        return pose_cov, intr_cov, rig_cov
    cov_info.update(estimated=True, sigma0_px=s0, variance_factor=cfg.variance_factor,
                    backend="pycolmap estimate_ba_covariance (experimental_custom_poses)",
                    trajectory_scale_sigma="not available: pycolmap's estimator gives "
                    "marginal pose blocks only (the numpy backend gives it)")
    s2 = s0 * s0
    A = colmap_rig_frame_offset(model.rig)
    Ad = adjoint(A.inverse())
    for f in var_frames:
        Cq = bac.get_cam_cov_from_world(int(f) * C + 1)
        if Cq is None or np.shape(Cq) != (6, 6):
            continue
        pose_c = from_colmap_rigid(rec.frames[f + 1].rig_from_world)
        J = Ad @ ceres_to_left_jacobian(pose_c.translation)
        pose_cov[f] = s2 * J @ np.asarray(Cq) @ J.T
    pose_cov[datum] = 0.0
    sensors = rec.rigs[1].non_ref_sensors
    for c in range(C):
        cam = rec.cameras[c + 1]
        vi = _variable_param_indices(cfg, model.rig.cameras[c].camera)
        Ci = bac.get_other_params_cov(cam.params) if vi.size else None
        if Ci is not None and np.shape(Ci) == (vi.size, vi.size):
            full = np.zeros((len(cam.params), len(cam.params)))
            full[np.ix_(vi, vi)] = s2 * np.asarray(Ci)
            intr_cov[c] = full
        if c == 0 or c == scale_cam or not cfg.refine_cam_from_rig:
            continue
        sp = sensors[_sensor(pc, c)]
        Cs = bac.get_other_params_cov(sp.params)
        if Cs is not None and np.shape(Cs) == (6, 6):
            J = ceres_to_left_jacobian(np.asarray(sp.translation))
            rig_cov[c] = s2 * J @ np.asarray(Cs) @ J.T
    return pose_cov, intr_cov, rig_cov


def _calibration_report(lin, cov_info, rig, prior, holds: _Holds, start_report, cfg) -> dict:
    """comparison.json's self-calibration section: per calibration parameter whether the data
    determine it (at the end: the final covariance; held ones: the check at the start)."""
    out = {"determined_ratio": cfg.determined_ratio,
           "rule": "determined: a-posteriori sigma (data + prior) <= determined_ratio x the "
                   "prior's sigma (the data carry at least as much information as the prior)",
           "hold_undetermined": cfg.hold_undetermined, "parameters": [],
           "held": _held_entries(rig, holds, start_report)}
    if holds.reason == UNKNOWN_PRECISION:
        out["calibration_held"] = (f"{UNKNOWN_PRECISION}; rig_prior: none estimates the "
                                   "calibration from the data alone")
    if cov_info.get("full_unit") is None:
        out["status"] = "not available (no numpy covariance)"
        return out
    s0 = prior.s0 if prior is not None else cov_info["sigma0_px"]
    final = determinacy(lin, cov_info.pop("full_unit"), rig, prior, s0,
                        cfg.determined_ratio)
    for e in final:
        e["status"] = "estimated"
        c = rig.index(e["camera"])
        g = 0 if e["group"] == "intrinsics" else 1
        if prior is not None and e["sigma_prior"] is not None and not prior.active[c][g]:
            e["status"] = "estimated from the data alone (its prior was dropped: flagged)"
        elif e["determined"] is False:
            e["status"] = "estimated with its prior (not determined by the data"
            e["status"] += "; cam_from_rig is held only as a whole)" \
                if e["group"] == "cam_from_rig" else ")"
        elif e["determined"] is None:
            e["status"] = "estimated from the data alone (no prior)"
    out["parameters"] = final
    out["status"] = "ok"
    return out


def _held_entries(rig, holds: _Holds, start_report) -> list[dict]:
    """The held calibration parameters with the check at the start (`start_report`): the sigma
    ratio with a prior; of unknown precision, the sigma and largest correlation the data alone
    give it (cam_from_rig rotation rad, translation m)."""
    start = {(e["camera"], e["group"], e["param"]): e for e in (start_report or [])}
    out = []
    for c, rc in enumerate(rig.cameras):
        unknown = c in holds.unknown
        reason = holds.reason if holds.reason == UNKNOWN_PRECISION or not unknown \
            else UNKNOWN_CAMERA
        held = [("intrinsics", rc.camera.param_names[i]) for i in holds.params[c].tolist()]
        if c in holds.sensors:
            held += [("cam_from_rig", n) for n in ("rx", "ry", "rz", "tx", "ty", "tz")]
        for grp, name in held:
            e0 = start.get((rc.name, grp, name), {})
            entry = {"camera": rc.name, "group": grp, "param": name,
                     "status": f"held at the calibration ({reason})",
                     "held_reason": reason,
                     "sigma_ratio_at_start": e0.get("sigma_ratio"),
                     "sigma_prior": e0.get("sigma_prior")}
            if unknown:
                entry["sigma_data_alone_at_start"] = e0.get("sigma_post")
                entry["max_correlation_at_start"] = e0.get("max_correlation")
            out.append(entry)
    return out


def _gauge_text(model, datum: int | None, scale_cam: int | None) -> str:
    if scale_cam is None:
        return "TWO_CAMS_FROM_WORLD (single camera: scale from the initial guess)"
    held = (f"cam_from_rig of {model.rig.cameras[scale_cam].name} held (metric baseline)")
    if datum is None:
        return "GNSS/INS priors (no frame set held: the datum from the priors) + " + held
    return "first keyframe held + " + held


def _summary(model, handover, cfg, cs, rounds, prob, prior_info, reject_info, datum,
             scale_cam, stats, cov_info, calib, times) -> CeresBatchSummary:
    held = {model.rig.cameras[0].name: "reference sensor (defines the COLMAP rig frame)"}
    if scale_cam is not None:
        held[model.rig.cameras[scale_cam].name] = "scale camera (metric baseline held)"
    if not cfg.refine_cam_from_rig:
        for rc in model.rig.cameras[1:]:
            held.setdefault(rc.name, "cam_from_rig not refined (config)")
    why = UNKNOWN_PRECISION if calib.get("calibration_held") else "not determined by the data"
    for e in calib.get("held", []):
        if e["group"] == "cam_from_rig":
            held.setdefault(e["camera"], (UNKNOWN_CAMERA if e["held_reason"] == UNKNOWN_CAMERA
                                          else why) + " (calibration held)")
    n_far = int(np.count_nonzero(handover.far[handover.points]))
    return CeresBatchSummary(
        solver="ceres (pycolmap's adjuster + mvba's residual blocks, one problem)",
        termination=str(cs.termination_type).split(".")[-1],
        message=cs.message,
        iterations=int(sum(r["iterations"] for r in rounds)),
        rounds=rounds,
        far_points_as_directions=n_far,
        wide_observations=int(np.count_nonzero(handover.obs_wide))
        if handover.obs_wide is not None else 0,
        wide_observations_not_in_problem=int(prob.wide_left_out),
        initial_cost=float(rounds[0]["initial_cost"]),
        final_cost=stats["final_cost"],
        cost="Ceres' final cost 0.5 sum rho(|r|^2) of reprojections (px) and prior",
        outlier_rejection=reject_info,
        rig_prior=prior_info,
        self_calibration=calib,
        num_residuals=int(cs.num_residuals),
        num_threads_used=int(cs.num_threads_used),
        linear_solver=str(cs.linear_solver_type_used).split(".")[-1],
        datum_frame=datum,
        datum_frame_name=model.frame_names[datum] if datum is not None else None,
        gauge=_gauge_text(model, datum, scale_cam),
        scale_camera=model.rig.cameras[scale_cam].name if scale_cam is not None else None,
        held_cameras=held,
        loss=cfg.loss, loss_scale_px=cfg.loss_scale_px,
        sigma0_a_priori_px=stats["sigma0_a_priori_px"],
        sigma0_a_posteriori_px=stats["sigma0_a_posteriori_px"],
        redundancy=stats["redundancy"],
        residuals_after=stats["residuals_after"],
        covariance=cov_info,
        handover=handover.report(),
        times=times,
    )
