"""Rig calibration from detected board corners: per-camera initialisation, rig initialisation,
the calibrating bundle adjustment with outlier-view rejection, and the uncertainty of the result.

`calibrate_detections` is pure (no files); `mvba.calibration.stage.calibrate` wraps it with image
detection and the outputs.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from mvba.calibration.bundle import (CalibratingBA, Observations, RigState, Solution,
                                     pixel_residuals)
from mvba.calibration.config import CalibrationConfig
from mvba.calibration.detect import (Detections, ImageSet, detect_corners, merge_detections,
                                     union_detections, virtual_views)
from mvba.calibration.intrinsics import initial_intrinsics, view_poses
from mvba.calibration.multiboard import (BoardSet, board_of, combine_detections,
                                         with_extra_targets)
from mvba.calibration.poses import initial_rig, robust_average_pose
from mvba.calibration.target import Target
from mvba.cameras import CameraModel, ray_angle
from mvba.errors import ConfigError, EstimationError, InputError, MvbaError
from mvba.geometry import Rigid3, matrix_to_quat
from mvba.rig import CalibrationSigma, Rig, RigCamera

logger = logging.getLogger(__name__)


@dataclass
class CalibrationResult:
    """Everything `calibrate_detections` found; `rig` is what rig.yaml holds."""
    rig: Rig
    state: RigState
    obs: Observations                 # observations of the final adjustment
    obs_frame: np.ndarray             # (N,) frame index (into detections.frame_names)
    obs_corner: np.ndarray            # (N,) board corner id
    frames: np.ndarray                # (T,) frame index of each rig_from_board pose
    pixel_residual: np.ndarray        # (N, 2) projected prediction - measured (px)
    ray_angle_deg: np.ndarray         # (N,) observed ray angle from the optical axis
    solution: Solution
    rejected: list[dict] = field(default_factory=list)   # views not used, with the reason
    initial: dict = field(default_factory=dict)           # per-camera initialisation summary
    timings: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    corners_rejected: dict = field(default_factory=dict)  # per camera: outlier corners removed


def _fixed_masks(cfg: CalibrationConfig, names: list[str], cams: list[CameraModel],
                 all_names: list[str] | None = None) -> list[np.ndarray]:
    """Per camera a bool mask of the parameters held constant (`fix_params`): "k4" fixes k4
    of every camera, "cam1.k4" only cam1's. Entries are checked against `all_names`."""
    all_names = all_names or names
    masks = [np.zeros(cam.num_params, bool) for cam in cams]
    for entry in cfg.fix_params:
        cam_name, _, pname = entry.rpartition(".")
        if cam_name and cam_name not in all_names:
            raise ConfigError(f"fix_params: '{entry}' names camera '{cam_name}', but the "
                              f"cameras are {', '.join(all_names)}")
        targets = [i for i, n in enumerate(names) if not cam_name or n == cam_name]
        for i in targets:
            if pname not in cams[i].param_names:
                raise ConfigError(f"fix_params: '{entry}' is no parameter of "
                                  f"{cams[i].model_name} (parameters: "
                                  f"{', '.join(cams[i].param_names)})")
            masks[i][cams[i].param_names.index(pname)] = True
    return masks


def _problem(o, state, ref, cfg, fixed, names, exact: bool = True) -> CalibratingBA:
    return CalibratingBA(o, state, reference=ref, pixel_sigma=cfg.pixel_sigma, fixed=fixed,
                         loss=cfg.loss, loss_scale=cfg.loss_scale, weighting=cfg.weighting,
                         camera_names=names, weight_derivative=exact,
                         covariance_model=cfg.covariance)


def _view_rms(res_px: np.ndarray, key: np.ndarray, n: int) -> np.ndarray:
    ss = np.bincount(key, np.sum(res_px ** 2, axis=1), minlength=n)
    cnt = np.bincount(key, minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(ss / cnt)


def _outlier_views(rms: np.ndarray, cfg: CalibrationConfig) -> tuple[np.ndarray, float]:
    ok = np.isfinite(rms)
    med = float(np.median(rms[ok])) if ok.any() else 0.0
    thr = max(cfg.outlier_view_factor * med, cfg.outlier_view_min_px)
    return ~ok | (rms > thr), thr


@dataclass
class _Outliers:
    """Outlier corners and views after an adjustment (`_find_outliers`)."""
    corner: np.ndarray           # (N,) bool: corner far off in a view that is kept
    view: np.ndarray             # (V,) bool: view rejected as a whole
    rms: np.ndarray              # (V,) RMS of all its corners (px)
    inlier_rms: np.ndarray       # (V,) RMS of its corners that are no outliers (px)
    n_corners: np.ndarray        # (V,) corners in the view
    n_outliers: np.ndarray       # (V,) of them outliers
    threshold: float             # view RMS threshold (px)

    def reason(self, v: int, cfg: CalibrationConfig) -> str:
        """Why view v was rejected (one line)."""
        limit = f"{self.threshold:.2f} px ({cfg.outlier_view_factor:g} x median)"
        k, n = int(self.n_outliers[v]), int(self.n_corners[v])
        if np.isfinite(self.inlier_rms[v]) and self.inlier_rms[v] > self.threshold:
            return (f"RMS {self.inlier_rms[v]:.2f} px > {limit}"
                    + (f" without its {k} outlier corners" if k else ""))
        return (f"{k} of its {n} corners are outliers (RMS {self.rms[v]:.2f} px; views are "
                f"rejected above {limit} or with more than half of their corners outliers)")


def _find_outliers(res_px: np.ndarray, camera: np.ndarray, view: np.ndarray, n_views: int,
                   cfg: CalibrationConfig) -> _Outliers:
    """Corners with error > `outlier_corner_factor` x their camera's robust std and >
    `outlier_corner_min_px`; then views whose RMS without those corners is > `outlier_view_factor`
    x the median and > `outlier_view_min_px`, or with more than half of their corners (or all
    but fewer than `min_corners`) outliers. A single far-off corner costs the corner, not its
    view. `res_px` (N, 2), `camera`, `view` (N,) per observation."""
    nrm = np.linalg.norm(res_px, axis=1)
    bad_corner = np.zeros(len(nrm), bool)
    for c in np.unique(camera):
        m = camera == c
        s_c = np.median(nrm[m]) / 1.1774            # robust std of one coordinate
        bad_corner |= m & (nrm > max(cfg.outlier_corner_factor * s_c, cfg.outlier_corner_min_px))
    good = ~bad_corner
    inlier_rms = _view_rms(res_px[good], view[good], n_views)
    bad_view, thr = _outlier_views(inlier_rms, cfg)
    n_all = np.bincount(view, minlength=n_views)
    n_good = np.bincount(view[good], minlength=n_views)
    bad_view |= (n_good < 0.5 * n_all) | (n_good < cfg.min_corners)
    return _Outliers(bad_corner & ~bad_view[view], bad_view, _view_rms(res_px, view, n_views),
                     inlier_rms, n_all, n_all - n_good, thr)


def _connected(pairs_frames: dict[int, set[int]], C: int, ref: int) -> set[int]:
    """Cameras connected to `ref` through shared frames (frames -> set of cameras)."""
    adj = {c: set() for c in range(C)}
    for cams in pairs_frames.values():
        for a in cams:
            adj[a] |= cams - {a}
    seen, stack = {ref}, [ref]
    while stack:
        a = stack.pop()
        for b in adj[a] - seen:
            seen.add(b)
            stack.append(b)
    return seen


@dataclass
class _Layout:
    """The detections grouped for the calibration (`_layout`)."""
    names: list[str]             # camera names
    ref: int                     # reference camera (its frame is the rig frame)
    symmetric: bool              # board labels must be made consistent (`_consistent_labels`)
    obj_all: np.ndarray          # (K, 3) object points of every corner id
    B: int                       # number of boards
    det_board: np.ndarray        # (N,) board of every detection
    views: dict                  # (camera, frame) -> detection rows
    bviews: dict                 # (camera, frame * B + board) -> detection rows


def _layout(det: Detections, target, cfg: CalibrationConfig) -> _Layout:
    """Check the config against the detections and group the corners by view (camera, frame)
    and by board view (camera, frame * B + board)."""
    names = det.camera_names
    C = len(names)
    for k in cfg.camera_models:
        if k not in names:
            raise ConfigError(f"camera_models names camera '{k}', but the cameras are "
                              f"{', '.join(names)}")
    ref = 0 if cfg.reference_camera is None else (
        names.index(cfg.reference_camera) if cfg.reference_camera in names else -1)
    if ref < 0:
        raise ConfigError(f"reference_camera '{cfg.reference_camera}' is not one of "
                          f"{', '.join(names)}")
    symmetric = C > 1 and not target.orientation_unique      # labels made consistent below
    if symmetric and (target.inner_corners[0] == target.inner_corners[1]
                      or cfg.extra_targets):
        raise ConfigError(f"{target.source}: a chessboard with {target.inner_corners[0]}x"
                          f"{target.inner_corners[1]} inner corners looks the same turned by "
                          f"{'90' if target.inner_corners[0] == target.inner_corners[1] else '180'}"
                          " degrees; mvba resolves 180-degree turns of a single rectangular "
                          "board only: use different counts (e.g. 9x6 or 8x6) or a ChArUco board")
    bof = board_of(target)                      # several boards: board of every corner id
    B = 1 if bof is None else len(np.unique(bof))
    det_board = np.zeros(len(det.camera), int) if bof is None else bof[det.corner_id]
    views = _group(det.camera, det.frame, det.corner_id)
    bviews = views if B == 1 else _group(det.camera, det.frame * B + det_board, det.corner_id)
    for c in range(C):
        if not any(k[0] == c for k in views):
            n_img = int(det.images[c].sum())
            raise InputError(f"{names[c]}: the board ({target.describe()}) was not found in any "
                             f"of its {n_img} images; check the --target file and that the "
                             "board is visible and sharp")
    return _Layout(names, ref, symmetric, target.object_points(), B, det_board, views, bviews)


def _initialise_camera(c: int, det: Detections, lay: _Layout, cfg: CalibrationConfig,
                       rejected: list[dict], corner_ok: np.ndarray
                       ) -> tuple[CameraModel, dict, dict, dict]:
    """Camera c alone: generic intrinsics, board poses by the ray DLT, then the single-camera
    adjustment (intrinsics + cam_from_board) with outlier rejection (`_camera_adjustment`;
    rejected views are appended to `rejected`, rejected corners set False in `corner_ok` (N,)).
    Returns (camera, cam_from_board R and t keyed (c, frame * B + board), the initialisation
    summary)."""
    names, B, obj_all, bviews = lay.names, lay.B, lay.obj_all, lay.bviews
    W, H = det.image_sizes[c]
    model = cfg.model_of(names[c])
    fr = sorted(f for (cc, f) in bviews if cc == c)      # f * B + board
    rows = [bviews[(c, f)] for f in fr]
    pix = [det.pixel[r] for r in rows]
    objs = [obj_all[det.corner_id[r]] for r in rows]
    try:
        cam, generic_rms = initial_intrinsics(model, W, H, pix, objs)
    except EstimationError as e:
        raise EstimationError(f"{names[c]}: intrinsics initialisation failed ({e})") from None
    R, t, ok, _ = view_poses(cam, pix, objs)
    for v in np.flatnonzero(~ok):
        rejected.append({"camera": names[c], "frame": det.frame_names[fr[v] // B],
                         **({"board": fr[v] % B} if B > 1 else {}),
                         "stage": "initialisation", "reason": "board pose not found"})
    keep = np.flatnonzero(ok)
    if len(keep) == 0:
        raise EstimationError(f"{names[c]}: no board pose could be initialised")
    state = RigState([cam], np.eye(3)[None], np.zeros((1, 3)), R[keep], t[keep])
    state, vidx, rms_px = _camera_adjustment(c, det, lay, cfg, state, list(keep), rows,
                                             rejected, corner_ok)
    Rd = {(c, fr[v]): state.board_R[i] for i, v in enumerate(vidx)}
    td = {(c, fr[v]): state.board_t[i] for i, v in enumerate(vidx)}
    info = {"model": model, "generic_focal_rms_px": float(generic_rms), "views": len(vidx),
            "rms_px": rms_px, "params": [float(p) for p in state.cameras[0].params]}
    logger.info("%s: single-camera %s calibration RMS %.3f px over %d views", names[c],
                model, info["rms_px"], len(vidx))
    return state.cameras[0], Rd, td, info


def _camera_adjustment(c: int, det: Detections, lay: _Layout, cfg: CalibrationConfig,
                       state: RigState, vidx: list[int], rows: list[np.ndarray],
                       rejected: list[dict], corner_ok: np.ndarray
                       ) -> tuple[RigState, list[int], float]:
    """Camera c's adjustment (intrinsics + its board poses `state.board_*`, one per view in
    `vidx`, an index into `rows`: the detection rows of each view), repeated after removing
    outlier corners and views (`_find_outliers`, at most `max_rejection_rounds`). Returns
    (state, the views kept, the RMS of the corners used, px)."""
    names, B, fr = lay.names, lay.B, sorted(f for (cc, f) in lay.bviews if cc == c)
    fixed = _fixed_masks(cfg, [names[c]], list(state.cameras), names)
    for rnd in range(cfg.max_rejection_rounds + 1):
        sel = [rows[v][corner_ok[rows[v]]] for v in vidx]
        used = np.concatenate(sel)
        o = Observations(np.zeros(len(used), int),
                         np.concatenate([np.full(len(s), i) for i, s in enumerate(sel)]),
                         lay.obj_all[det.corner_id[used]], det.pixel[used])
        ba = _problem(o, state, 0, cfg, fixed, [names[c]], exact=False)
        state = ba.adjust(state, max_iterations=cfg.max_iterations,
                          tolerance=cfg.tolerance).state
        res = pixel_residuals(state, o)
        out = _find_outliers(res, o.camera, o.view, len(vidx), cfg)
        if not (out.view.any() or out.corner.any()) or rnd == cfg.max_rejection_rounds \
                or out.view.all():
            break
        for i in np.flatnonzero(out.view):
            rejected.append({"camera": names[c], "frame": det.frame_names[fr[vidx[i]] // B],
                             **({"board": fr[vidx[i]] % B} if B > 1 else {}),
                             "stage": "camera", "rms_px": float(out.rms[i]),
                             "reason": out.reason(i, cfg)})
        corner_ok[used[out.corner]] = False
        keepi = np.flatnonzero(~out.view)
        vidx = [vidx[i] for i in keepi]
        state = state.with_boards(state.board_R[keepi], state.board_t[keepi])
    return state, vidx, float(np.sqrt(np.mean(np.sum(res ** 2, axis=1))))


def _initialise_rig(det: Detections, lay: _Layout, target, cams: list[CameraModel],
                    cam_from_board_R: dict, cam_from_board_t: dict):
    """Rig initialisation from the single-camera board poses: consistent labels (symmetric
    boards), the board layout (rooms), cam_from_rig along the spanning tree, rig_from_board
    per instant. Returns (det, views (both relabelled where needed), the (camera, frame) views
    in use, the initial RigState, frame -> board pose index, rig edges, board edges,
    half turns)."""
    C, ref, names, views = len(lay.names), lay.ref, lay.names, lay.views
    half_turns = None
    if lay.symmetric:
        det, views, cam_from_board_R, cam_from_board_t, half_turns = _consistent_labels(
            det, views, target, cam_from_board_R, cam_from_board_t, C, ref, names)
    sub_R = sub_t = None
    board_edges: list = []
    if lay.B > 1:
        sub_R, sub_t, board_edges, cam_from_board_R, cam_from_board_t = _initial_boards(
            cam_from_board_R, cam_from_board_t, lay.B, target)
    cam_R, cam_t, edges = initial_rig(cam_from_board_R, cam_from_board_t, C, ref, names)
    frames = sorted({f for (_, f) in cam_from_board_R})
    frame_pos = {f: i for i, f in enumerate(frames)}
    board_R = np.zeros((len(frames), 3, 3))
    board_t = np.zeros((len(frames), 3))
    for f in frames:
        cs = [c for c in range(C) if (c, f) in cam_from_board_R]
        Rs = np.stack([cam_R[c].T @ cam_from_board_R[(c, f)] for c in cs])
        ts = np.stack([cam_R[c].T @ (cam_from_board_t[(c, f)] - cam_t[c]) for c in cs])
        if len(cs) > 1:
            Rm, tm, _ = robust_average_pose(Rs, ts)
        else:
            Rm, tm = Rs[0], ts[0]
        board_R[frame_pos[f]], board_t[frame_pos[f]] = Rm, tm
    state = RigState(cams, cam_R, cam_t, board_R, board_t, sub_R, sub_t)
    return (det, views, sorted(cam_from_board_R), state, frame_pos, edges, board_edges,
            half_turns)


def _remove_outliers(det: Detections, views: dict, cfg: CalibrationConfig, names: list[str],
                     state: RigState, o: Observations, used: list, fr_used: list,
                     corner_ok: np.ndarray, corners_rejected: np.ndarray,
                     rejected: list[dict]) -> tuple[list, bool]:
    """After a rig adjustment: single corners far off (a mislocated corner) and views far worse
    than the others without them (wrong detection, blur) (`_find_outliers`). Updates
    `corner_ok`, `corners_rejected` and `rejected`; returns (the views kept, whether anything
    was removed)."""
    res = pixel_residuals(state, o)
    vkey = np.array([k[0] * len(det.frame_names) + k[1] for k in used])
    okey = o.camera * len(det.frame_names) + np.array(fr_used)[o.view]
    pos = np.searchsorted(vkey, okey)
    out = _find_outliers(res, o.camera, pos, len(used), cfg)
    for i in np.flatnonzero(out.view):
        c, f = used[i]
        rejected.append({"camera": names[c], "frame": det.frame_names[f], "stage": "rig",
                         "rms_px": float(out.rms[i]), "reason": out.reason(i, cfg)})
    rows = np.concatenate([views[k][corner_ok[views[k]]] for k in used])
    corner_ok[rows[out.corner]] = False
    np.add.at(corners_rejected, o.camera[out.corner], 1)
    new_used = [k for i, k in enumerate(used) if not out.view[i]]
    return new_used, bool(out.view.any() or out.corner.any())


def _adjust_rig(det: Detections, views: dict, lay: _Layout, cfg: CalibrationConfig,
                state: RigState, used: list, frame_pos: dict, rejected: list[dict],
                corner_ok: np.ndarray):
    """The calibrating bundle adjustment of the whole rig, repeated after removing outlier
    views and corners (at most `max_rejection_rounds`). `corner_ok` (N,): the detections not
    rejected as outliers so far (updated). Returns (state, solution, its observations, the
    views used, the frames used, corner_ok (N,), corners rejected per camera, those rejected
    by the single-camera adjustments included)."""
    names, C = lay.names, len(lay.names)
    corners_rejected = np.zeros(C, int)
    used_rows = np.concatenate([views[k] for k in used])
    np.add.at(corners_rejected, det.camera[used_rows[~corner_ok[used_rows]]], 1)
    fixed = _fixed_masks(cfg, names, state.cameras)
    for rnd in range(cfg.max_rejection_rounds + 1):
        fr_used = sorted({f for (_, f) in used})
        fpos = {f: i for i, f in enumerate(fr_used)}
        sel = [views[k][corner_ok[views[k]]] for k in used]
        rows = np.concatenate(sel)
        o = Observations(det.camera[rows],
                         np.concatenate([np.full(len(s), fpos[f]) for s, (_, f) in
                                         zip(sel, used)]),
                         lay.obj_all[det.corner_id[rows]], det.pixel[rows],
                         None if lay.B == 1 else lay.det_board[rows])
        # keep the board poses of the frames still in use
        keep_idx = np.array([frame_pos[f] for f in fr_used])
        state = state.with_boards(state.board_R[keep_idx], state.board_t[keep_idx])
        frame_pos = fpos
        by_frame: dict[int, set[int]] = {}
        for (c, f) in used:
            by_frame.setdefault(f, set()).add(c)
        conn = _connected(by_frame, C, lay.ref)
        lost = [names[c] for c in range(C) if c not in conn]
        if lost:
            raise EstimationError(
                f"after rejecting outlier views, camera(s) {', '.join(lost)} no longer share a "
                f"frame with {names[lay.ref]} or a camera connected to it; cam_from_rig is "
                "undetermined (add frames where it sees the board together with another camera)")
        ba = _problem(o, state, lay.ref, cfg, fixed, names)
        sol = ba.adjust(state, max_iterations=cfg.max_iterations, tolerance=cfg.tolerance,
                        covariance=True)
        state = sol.state
        if rnd == cfg.max_rejection_rounds:
            break
        new_used, removed = _remove_outliers(det, views, cfg, names, state, o, used, fr_used,
                                             corner_ok, corners_rejected, rejected)
        if not removed:
            break
        used = new_used
    return state, sol, o, used, fr_used, corner_ok, corners_rejected


def _rig_of(state: RigState, sol: Solution, o: Observations, names: list[str],
            cfg: CalibrationConfig) -> tuple[Rig, np.ndarray]:
    """rig.yaml's rig (field of view, sigma blocks, stereo pairs) and the observed ray angle
    of every observation (deg)."""
    angles = np.empty(len(o))
    for c in range(len(names)):
        idx = np.flatnonzero(o.camera == c)
        angles[idx] = np.degrees(ray_angle(state.cameras[c].unproject(o.pixel[idx])))
    rig_cams = []
    for c in range(len(names)):
        cam = state.cameras[c]
        mra = _max_ray_angle(cam, angles[o.camera == c], cfg.max_ray_angle_deg)
        cam = cam.__class__(cam.width, cam.height, cam.params, mra)
        q = matrix_to_quat(state.cam_R[c])
        rig_cams.append(RigCamera(names[c], cam, Rigid3(q, state.cam_t[c]), cfg.rig_pixel_sigma,
                                  sigma=_calibration_sigma(sol, names[c], cam)))
    return Rig(rig_cams, _stereo_pairs(state, names)), angles


def calibrate_detections(det: Detections, target: Target, cfg: CalibrationConfig,
                         progress=None) -> CalibrationResult:
    """Calibrate the rig from detected corners (see the module docstring)."""
    t0 = time.perf_counter()
    target = with_extra_targets(target, cfg.extra_targets)
    lay = _layout(det, target, cfg)
    names, C, B = lay.names, len(lay.names), lay.B
    rejected: list[dict] = []
    cams: list[CameraModel] = []
    cam_from_board_R: dict = {}
    cam_from_board_t: dict = {}
    init_info = {}
    corner_ok = np.ones(len(det.camera), bool)  # detections not rejected as outliers
    steps = range(C) if progress is None else progress(range(C), total=C,
                                                         desc="initialise cameras")
    for c in steps:
        cam, Rd, td, init_info[names[c]] = _initialise_camera(c, det, lay, cfg, rejected,
                                                              corner_ok)
        cams.append(cam)
        cam_from_board_R.update(Rd)
        cam_from_board_t.update(td)
    t_init = time.perf_counter()
    det, views, used, state, frame_pos, edges, board_edges, half_turns = _initialise_rig(
        det, lay, target, cams, cam_from_board_R, cam_from_board_t)
    state, sol, o, used, fr_used, corner_ok, corners_rejected = _adjust_rig(
        det, views, lay, cfg, state, used, frame_pos, rejected, corner_ok)
    t_ba = time.perf_counter()
    rig, angles = _rig_of(state, sol, o, names, cfg)
    rows_used = np.concatenate([views[k][corner_ok[views[k]]] for k in used])
    return CalibrationResult(
        rig=rig, state=state, obs=o, obs_frame=np.array(fr_used)[o.view],
        obs_corner=det.corner_id[rows_used], frames=np.array(fr_used),
        pixel_residual=pixel_residuals(state, o), ray_angle_deg=angles, solution=sol,
        rejected=rejected,
        initial={"cameras": init_info,
                 "rig_edges": [{"from": names[a], "to": names[b], "shared_frames": n,
                                "inliers": i} for a, b, n, i in edges],
                 **({"board_edges": board_edges} if B > 1 else {}),
                 **({"half_turns": half_turns} if half_turns else {})},
        timings={"initialisation_s": t_init - t0, "adjustment_s": t_ba - t_init},
        corners_rejected={names[c]: int(corners_rejected[c]) for c in range(C)},
        warnings=[])


def _consistent_labels(det: Detections, views: dict, target: Target, cam_from_board_R: dict,
                       cam_from_board_t: dict, C: int, ref: int, names: list[str]):
    """Views of a half-turn symmetric chessboard relabelled so that all cameras agree in every
    frame (`mvba.calibration.symmetric`): (detections, views, poses, report entry)."""
    from dataclasses import replace

    from mvba.calibration.symmetric import flipped_ids, resolve_half_turns

    turns, cam_from_board_R, cam_from_board_t = resolve_half_turns(
        cam_from_board_R, cam_from_board_t, target, C, ref)
    corner_id = det.corner_id.copy()
    for key in turns.flipped:
        corner_id[views[key]] = flipped_ids(target, corner_id[views[key]])
    det = replace(det, corner_id=corner_id)
    views = _group(det.camera, det.frame, det.corner_id)
    info = {"views_relabelled": len(turns.flipped),
            "pairs": [{"from": names[a], "to": names[b], "consistent_frames": k,
                       "shared_frames": n} for (a, b), (k, n) in turns.pair_support.items()]}
    logger.info("symmetric board: %d views relabelled by a half turn", len(turns.flipped))
    return det, views, cam_from_board_R, cam_from_board_t, info


def _group(camera: np.ndarray, frame: np.ndarray, corner_id: np.ndarray) -> dict:
    """{(camera, frame): row indices (sorted by corner id)} of the detections."""
    order = np.lexsort((corner_id, frame, camera))
    cam_s, frm_s = camera[order], frame[order]
    key = cam_s * (int(frame.max()) + 1 if len(frame) else 1) + frm_s
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    ends = np.r_[starts[1:], len(key)]
    return {(int(cam_s[s]), int(frm_s[s])): order[s:e] for s, e in zip(starts, ends)}


def _initial_boards(cam_from_board_R: dict, cam_from_board_t: dict, B: int, target):
    """board0_from_board[b] from cameras that saw two boards at one instant, and the per-view
    poses of board 0 (the room frame).

    cam_from_board_R/t map (camera, frame * B + board) -> pose. The boards are chained to board
    0 like cameras to the reference (`initial_rig` with boards as nodes and (camera, frame) as
    the shared object: node_from_common = board_from_cam). Every view's cam_from_board0 is the
    robust mean over the boards it saw of cam_from_board[b] * board_b_from_board0.
    Returns (sub_R (B,3,3), sub_t (B,3), edges, cam_from_board0_R, cam_from_board0_t) with the
    last two keyed (camera, frame).
    """
    inv_R = {(b, (c, pf // B)): R.T for (c, pf), R in cam_from_board_R.items()
             for b in [pf % B]}
    inv_t = {(b, (c, pf // B)): -R.T @ cam_from_board_t[(c, pf)]
             for (c, pf), R in cam_from_board_R.items() for b in [pf % B]}
    keys = sorted({k for (_, k) in inv_R})
    kpos = {k: i for i, k in enumerate(keys)}
    R_n = {(b, kpos[k]): v for (b, k), v in inv_R.items()}
    t_n = {(b, kpos[k]): v for (b, k), v in inv_t.items()}
    try:
        bR, bt, edges = initial_rig(R_n, t_n, B, 0, [f"board{b}" for b in range(B)])
    except EstimationError:
        by_key: dict = {}
        for (bb, k) in R_n:
            by_key.setdefault(k, set()).add(bb)
        lost = sorted(set(range(B)) - _connected(by_key, B, 0))
        raise EstimationError(
            f"board{'s' if len(lost) > 1 else ''} {', '.join(map(str, lost))} ("
            + "; ".join(target.targets[bb].describe() for bb in lost)
            + f") never appear{'' if len(lost) > 1 else 's'} in one image together with a "
            "board linked to board 0, so their place in the room is undetermined; add views in "
            "which a camera sees two boards at once") from None
    # bR[b] = board_b_from_board0
    sub_R = np.swapaxes(bR, 1, 2)
    sub_t = -np.einsum("bji,bj->bi", bR, bt)
    out_R, out_t = {}, {}
    for k in keys:
        c, f = k
        bs = [b for b in range(B) if (b, k) in inv_R]
        Rs = np.stack([cam_from_board_R[(c, f * B + b)] @ bR[b] for b in bs])
        ts = np.stack([cam_from_board_R[(c, f * B + b)] @ bt[b] + cam_from_board_t[(c, f * B + b)]
                       for b in bs])
        if len(bs) > 1:
            Rm, tm, _ = robust_average_pose(Rs, ts)
        else:
            Rm, tm = Rs[0], ts[0]
        out_R[k], out_t[k] = Rm, tm
    edge_info = [{"from": f"board{a}", "to": f"board{b}", "shared_views": n, "inliers": i}
                 for a, b, n, i in edges]
    return sub_R, sub_t, edge_info, out_R, out_t


def _max_ray_angle(cam: CameraModel, observed_deg: np.ndarray, requested: float | None
                   ) -> float:
    """Validity (rad) written to rig.yaml: the requested value, else the largest angle that the
    image border reaches, capped 5 degrees past the widest corner used (the model is not
    constrained beyond) and at the model's own limit."""
    if requested is not None:
        return min(math.radians(requested), cam.model_angle_limit)
    W, H = cam.width, cam.height
    s = np.linspace(0, 1, 200)
    border = np.concatenate([np.c_[s * (W - 1), np.zeros_like(s)],
                             np.c_[s * (W - 1), np.full_like(s, H - 1)],
                             np.c_[np.zeros_like(s), s * (H - 1)],
                             np.c_[np.full_like(s, W - 1), s * (H - 1)]])
    rays, valid = cam.unproject_with_validity(border)
    border_max = float(np.max(ray_angle(rays))) if len(rays) else cam.model_angle_limit
    obs_max = math.radians(float(np.max(observed_deg))) if len(observed_deg) else border_max
    return float(min(border_max, obs_max + math.radians(5.0), cam.model_angle_limit))


def _calibration_sigma(sol, name: str, cam) -> CalibrationSigma | None:
    """rig.yaml's `sigma` block of camera `name` from the bundle's covariance (`Solution.
    covariance`: the sandwich or the white one, `CalibrationConfig.covariance`): std of every
    intrinsic (params order) and of cam_from_rig's left rotation
    perturbation omega (rad) and additive translation v (m), the bundle's own tangent
    (``R <- exp(omega) R``, ``t <- t + v``). Parameters the bundle held (the reference camera's
    pose, fixed intrinsics) are unknown (NaN)."""
    if sol.covariance is None:
        return None
    sd = np.sqrt(np.maximum(np.diag(sol.covariance), 0.0))
    index = {n: i for i, n in enumerate(sol.param_names)}

    def std(key: str) -> float:
        i = index.get(f"{name}.{key}")
        return float(sd[i]) if i is not None and sd[i] > 0 else float("nan")

    return CalibrationSigma(
        params=np.array([std(n) for n in cam.param_names]),
        rotation=np.array([std(f"cam_from_rig.{k}") for k in ("rx", "ry", "rz")]),
        translation=np.array([std(f"cam_from_rig.{k}") for k in ("tx", "ty", "tz")]))


def _stereo_pairs(state: RigState, names: list[str]) -> list[tuple[int, int]]:
    """Camera pairs whose optical axes are less than 60 degrees apart (a large common field of
    view, usable for stereo association), closest pairs first, each camera in one pair."""
    C = len(names)
    axes = np.stack([state.cam_R[c].T @ np.array([0.0, 0.0, 1.0]) for c in range(C)])
    pairs = []
    used = set()
    cand = sorted(((float(np.degrees(np.arccos(np.clip(axes[a] @ axes[b], -1, 1)))), a, b)
                   for a in range(C) for b in range(a + 1, C)))
    for ang, a, b in cand:
        if ang < 60.0 and a not in used and b not in used:
            pairs.append((a, b))
            used |= {a, b}
    return pairs


# ---------------------------------------------------------------------------- detection
def predicted_roi(result: CalibrationResult, camera: int, frame: int, obj: np.ndarray,
                  min_fraction: float = 0.8) -> tuple[int, int, int, int] | None:
    """Image region (x0, y0, x1, y1) where camera `camera` should see the board of frame
    `frame` under a calibration `result`, or None if it should not see (enough of) it."""
    pos = np.flatnonzero(result.frames == frame)
    if not len(pos):
        return None
    st = result.state
    i = int(pos[0])
    pr = obj @ st.board_R[i].T + st.board_t[i]
    pc = pr @ st.cam_R[camera].T + st.cam_t[camera]
    # the printed side faces the camera iff the camera centre lies on the board's -z side
    centre_board = st.board_R[i].T @ (-st.cam_R[camera].T @ st.cam_t[camera] - st.board_t[i])
    if centre_board[2] >= 0:
        return None
    cam = st.cameras[camera]
    px, valid = cam.project(pc)
    ok = valid & cam.in_image(px)
    if ok.mean() < min_fraction:
        return None
    lo, hi = px[ok].min(axis=0), px[ok].max(axis=0)
    pad = 0.25 * (hi - lo) + 12.0
    x0, y0 = np.maximum(np.floor(lo - pad), 0).astype(int)
    x1 = int(min(np.ceil(hi[0] + pad[0]), cam.width))
    y1 = int(min(np.ceil(hi[1] + pad[1]), cam.height))
    return int(x0), int(y0), x1, y1


def _camera_subset(det: Detections, cams: list[int]) -> Detections:
    """Detections of cameras `cams` only, re-indexed 0..len(cams)-1."""
    m = np.isin(det.camera, cams)
    remap = np.full(det.num_cameras, -1)
    remap[cams] = np.arange(len(cams))
    return Detections([det.camera_names[c] for c in cams], det.frame_names,
                      [det.image_sizes[c] for c in cams], remap[det.camera[m]], det.frame[m],
                      det.corner_id[m], det.pixel[m], det.images[cams], det.found[cams],
                      {(int(remap[c]), f): v for (c, f), v in det.status.items() if c in cams})


def _components(found: np.ndarray) -> list[list[int]]:
    """Cameras connected through frames in which both saw the board (found (C, F))."""
    C = found.shape[0]
    by_frame = {f: set(np.flatnonzero(found[:, f]).tolist()) for f in range(found.shape[1])}
    left, comps = set(range(C)), []
    while left:
        c = min(left)
        comp = sorted(_connected(by_frame, C, c))
        comps.append(comp)
        left -= set(comp)
    return comps


def _quick_calibrations(det: Detections, target: Target, cfg: CalibrationConfig):
    """Per connected component of cameras (shared views) with a detection: (cameras [c],
    quick calibration of their detections: no rejection rounds), in order; a component no
    quick calibration fits is left out (logged)."""
    import dataclasses

    quick = dataclasses.replace(cfg, max_rejection_rounds=0, fix_params=[], camera_models={
        k: v for k, v in cfg.camera_models.items()})
    for comp in _components(det.found):
        if not det.found[comp].any():
            continue
        sub = _camera_subset(det, [c for c in comp if det.found[c].any()])
        names = sub.camera_names
        q = dataclasses.replace(quick, reference_camera=None, camera_models={
            k: v for k, v in quick.camera_models.items() if k in names})
        try:
            pre = calibrate_detections(sub, target, q)
        except (MvbaError, np.linalg.LinAlgError) as e:   # (a singular step: the quick
            logger.info("no quick calibration of %s (%s)", ", ".join(names), e)   # one only
            continue                                       # predicts where to look)
        yield [det.camera_names.index(n) for n in names], pre


def _predict_views(det: Detections, target: Target, cfg: CalibrationConfig,
                   candidates: set) -> tuple[dict, set, dict]:
    """For views (camera, frame) in `candidates` not detected yet: {view: roi} where a quick
    calibration of the camera's connected component predicts the board, the set of views
    where it predicts no (usable) board (views it cannot predict are in neither), and the
    quick calibration's camera model of every camera {camera: CameraModel}."""
    obj = target.object_points()
    visible, invisible, models = {}, set(), {}
    for cams, pre in _quick_calibrations(det, target, cfg):
        frames = set(pre.frames.tolist())
        for ci, c in enumerate(cams):
            models[c] = pre.state.cameras[ci]
            for f in frames:
                if (c, f) in candidates:
                    roi = predicted_roi(pre, ci, f, obj)
                    if roi is None:
                        invisible.add((c, f))
                    else:
                        visible[(c, f)] = roi
    return visible, invisible, models


def _predicted_pixels(pre, ci: int, i: int, obj: np.ndarray) -> np.ndarray | None:
    """(N, 2) pixels of the board corners `obj` in camera ci of the quick calibration `pre`
    at its board pose i (NaN outside the image or the model), None when the printed side
    faces away from the camera."""
    st = pre.state
    pr = obj @ st.board_R[i].T + st.board_t[i]
    centre_board = st.board_R[i].T @ (-st.cam_R[ci].T @ st.cam_t[ci] - st.board_t[i])
    if centre_board[2] >= 0:
        return None
    cam = st.cameras[ci]
    px, valid = cam.project(pr @ st.cam_R[ci].T + st.cam_t[ci])
    return np.where((valid & cam.in_image(px))[:, None], px, np.nan)


# AprilGrid tags too small to decode (~20 % decoded below 14 px per tag on the rendered
# stereo2 sets, 60 % at 17-20 px; docs/calibration.md "Boards") are found from geometry: a
# corner refined from its predicted position is kept within this distance of it (px; the
# quick calibration's predictions of the undecoded corners: p99 0.16 px, max 0.28 px)
APRILGRID_PREDICTED_MAX_MOVE = 0.5


def _predicted_tags(images: ImageSet, det: Detections, target: Target,
                    cfg: CalibrationConfig) -> tuple[Detections, int]:
    """`det` plus the AprilGrid tags no decoder found: the quick calibration of the decoded
    corners predicts every tag of every view whose frame has a board pose; a tag with its
    four corners in the image and none detected is refined as a saddle quad from there
    (`refine_tag_saddles`), a corner kept when it converges within
    `APRILGRID_PREDICTED_MAX_MOVE` px of its prediction. Returns (detections, corners
    added)."""
    from mvba.calibration.aprilgrid import refine_tag_saddles
    from mvba.calibration.detect import read_gray

    obj = target.object_points()
    F = len(det.frame_names)
    have = set(((det.camera * F + det.frame) * 100000 + det.corner_id).tolist())
    cam, frm, cid, pix = [], [], [], []
    for cams, pre in _quick_calibrations(det, target, cfg):
        for i, f in enumerate(pre.frames.tolist()):
            for ci, c in enumerate(cams):
                path = images.paths[c][f]
                px = _predicted_pixels(pre, ci, i, obj) if path is not None else None
                if px is None:
                    continue
                ids = (4 * np.arange(target.num_markers)[:, None] + np.arange(4))
                new = np.array([np.isfinite(px[k]).all() and not any(
                    (c * F + f) * 100000 + int(j) in have for j in k) for k in ids])
                if not new.any():
                    continue
                q, ok = refine_tag_saddles(read_gray(path), px[ids[new]],
                                           max_move=APRILGRID_PREDICTED_MAX_MOVE)
                cid.append(ids[new][ok])
                pix.append(q[ok])
                cam.append(np.full(int(ok.sum()), c))
                frm.append(np.full(int(ok.sum()), f))
    if not cid:
        return det, 0
    cat = np.concatenate
    extra = Detections(det.camera_names, det.frame_names, det.image_sizes, cat(cam), cat(frm),
                       cat(cid), cat(pix), det.images, np.zeros_like(det.found),
                       {k: "aprilgrid tags predicted" for k in zip(cat(cam).tolist(),
                                                                  cat(frm).tolist())})
    out = union_detections(det, extra, cfg.min_corners)
    return out, int(len(out.camera) - len(det.camera))


def _detect_charuco(images: ImageSet, target: Target, cfg: CalibrationConfig, common: dict
                    ) -> tuple[Detections, dict]:
    """ChArUco: the detector on every image, then (wide-angle cameras with a quick
    calibration) again in virtual perspective views of every image, adding the corners the
    first pass missed (near the image circle the markers are too distorted for it)."""
    t0 = time.perf_counter()
    det = detect_corners(images, target, **common)
    info = {"passes": 2, "charuco_views": int(det.found.sum()),
            "charuco_corners": int(len(det.camera)), "timings_s": {}}
    info["timings_s"]["charuco_s"] = round(time.perf_counter() - t0, 2)
    if not det.found.any():
        return det, info
    t0 = time.perf_counter()
    _, _, models = _predict_views(det, target, cfg, set())
    only = {}
    for c, row in enumerate(images.paths):
        if c not in models or not _wide_angle(models[c]):
            continue
        vs = (models[c], virtual_views(models[c]))
        for f, p in enumerate(row):
            if p is not None:
                only[(c, f)] = ("virtual", vs)
    info["timings_s"]["prediction_s"] = round(time.perf_counter() - t0, 2)
    if only:
        t0 = time.perf_counter()
        det2 = detect_corners(images, target, only=only,
                              desc="detect corners (virtual views)", **common)
        det = union_detections(det, det2, cfg.min_corners)
        info["timings_s"]["virtual_s"] = round(time.perf_counter() - t0, 2)
    if target.type == "aprilgrid" and cfg.subpix_half_window > 0:
        t0 = time.perf_counter()
        det, info["predicted_tag_corners"] = _predicted_tags(images, det, target, cfg)
        info["timings_s"]["predicted_tags_s"] = round(time.perf_counter() - t0, 2)
    info["views"] = int(det.found.sum())
    info["corners"] = int(len(det.camera))
    return det, info


def _wide_angle(cam: CameraModel, limit_deg: float = 70.0) -> bool:
    """True if rays from the image corners lie more than `limit_deg` off the optical axis."""
    W, H = cam.width, cam.height
    rays, _ = cam.unproject_with_validity(np.array([[0, 0], [W - 1, 0], [0, H - 1],
                                                    [W - 1, H - 1]], float))
    return bool(np.max(ray_angle(rays)) > math.radians(limit_deg))


def _detect_boards(images: ImageSet, boards: BoardSet, cfg: CalibrationConfig, progress=None
                   ) -> tuple[Detections, dict]:
    """Every board of a calibration room detected on its own (`detect_board` per board); the
    corner ids of board b follow those of board b-1 (`BoardSet`)."""
    one = dataclasses.replace(cfg, extra_targets=[])
    if boards.type == "charuco":
        # markers are detected once per image for all boards (`detect._detect_charuco_set`)
        common = dict(subpix_half_window=cfg.subpix_half_window, min_corners=cfg.min_corners,
                      workers=cfg.workers, progress=progress)
        det, info = _detect_charuco(images, boards, one, common)
        det = _drop_small_board_views(det, boards, cfg.min_corners)
        info["views"] = int(len(np.unique((det.camera * len(det.frame_names) + det.frame)
                                          * boards.num_boards + boards.board_of()[det.corner_id])))
        info["images_with_a_board"] = int(det.found.sum())
        info["boards"] = [{"target": t.describe()} for t in boards.targets]
        return det, info
    parts, infos = [], []
    for t in boards.targets:
        d, i = detect_board(images, t, one, progress)
        parts.append(d)
        infos.append(i)
    det = combine_detections(parts, boards)
    views = [int(d.found.sum()) for d in parts]
    info = {"boards": [{"target": t.describe(), **i} for t, i in zip(boards.targets, infos)],
            "views": int(sum(views)), "images_with_a_board": int(det.found.sum())}
    for k in ("classic_views", "sb_views", "virtual_views"):
        if any(k in i for i in infos):
            info[k] = int(sum(i.get(k, 0) for i in infos))
    if any("timings_s" in i for i in infos):
        info["timings_s"] = {k: round(sum(i.get("timings_s", {}).get(k, 0.0) for i in infos), 2)
                             for k in ("classic_s", "prediction_s", "virtual_s", "sb_s")}
    return det, info


def _drop_small_board_views(det: Detections, boards: BoardSet, min_corners: int) -> Detections:
    """Remove the corners of a board seen in an image with fewer than `min_corners` corners
    (as the one-board detection does per board)."""
    if not len(det.camera):
        return det
    key = (det.camera * len(det.frame_names) + det.frame) * boards.num_boards \
        + boards.board_of()[det.corner_id]
    _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    return det.select(cnt[inv] >= min_corners)


def _virtual_jobs(det: Detections, todo: set, visible: dict, models: dict,
                  tried_virtual: set, views_of: dict) -> dict:
    """`detect_corners` jobs of the classic finder in virtual perspective views, (camera,
    frame) -> ("virtual", (model, views)): the two views facing the board where it is predicted
    (`visible`: its image region), all of them in frames nobody found it in; wide-angle cameras
    only (a pinhole view of a pinhole image gains nothing), each view once (`tried_virtual`).
    `views_of` caches each camera's virtual views."""
    virt = {}
    for (c, f) in sorted(todo):
        if c not in models or (c, f) in tried_virtual or not _wide_angle(models[c]):
            continue
        if c not in views_of:
            views_of[c] = virtual_views(models[c])
        vs = views_of[c]
        if (c, f) in visible:
            x0, y0, x1, y1 = visible[(c, f)]
            ray = models[c].unproject(np.array([[(x0 + x1) / 2, (y0 + y1) / 2]]))[0]
            score = [v.cam_from_view[:, 2] @ ray for v in vs]
            vs = [vs[i] for i in np.argsort(score)[::-1][:2]]
        elif det.found[:, f].any():
            continue
        virt[(c, f)] = ("virtual", (models[c], vs))
    return virt


def _sb_jobs(det: Detections, todo: set, visible: dict, rnd: int, fallback: str) -> dict:
    """`detect_corners` jobs of findChessboardCornersSB, (camera, frame) -> image region or
    None (whole image): the predicted regions not found yet, and whole images of frames nobody
    saw the board in (round 1; every unpredicted view in round 2 with sb_exhaustive)."""
    only = {k: r for k, r in visible.items() if not det.found[k]}
    for (c, f) in todo - set(visible):
        if det.found[c, f]:
            continue
        if (rnd == 1 and not det.found[:, f].any()) or \
                (rnd == 2 and fallback == "sb_exhaustive"):
            only[(c, f)] = None
    return only


def detect_board(images: ImageSet, target: Target, cfg: CalibrationConfig, progress=None
                 ) -> tuple[Detections, dict]:
    """Detect the board in all images; returns the detections and a summary.

    ChArUco: `cv2.aruco.CharucoDetector` on every image. Chessboard: the classic finder on every
    image (fast, also where there is no board), then `findChessboardCornersSB` (slow; finds
    the strongly distorted boards near a fisheye's image circle) where the classic finder
    failed, in two rounds: (1) on the predicted image region where a quick calibration of the
    camera's connected component (cameras linked by shared views) predicts the board, and on
    whole images of frames in which no camera found it; (2) after re-predicting with the new
    views (components may now be linked), on the newly predicted regions. Views predicted to
    lie outside a camera's view are not searched; views no calibration can predict are
    searched whole only with chessboard_fallback = sb_exhaustive.
    """
    target = with_extra_targets(target, cfg.extra_targets)
    if isinstance(target, BoardSet):
        return _detect_boards(images, target, cfg, progress)
    common = dict(subpix_half_window=cfg.subpix_half_window, min_corners=cfg.min_corners,
                  workers=cfg.workers, progress=progress)
    if target.type in ("charuco", "aprilgrid"):      # corners identified one by one
        return _detect_charuco(images, target, cfg, common)
    if cfg.chessboard_fallback == "none":
        det = detect_corners(images, target, fallback="none", **common)
        return det, {"passes": 1}
    t0 = time.perf_counter()
    det = detect_corners(images, target, fallback="none", **common)
    missing = {(c, f) for c, row in enumerate(images.paths) for f, p in enumerate(row)
               if p is not None and not det.found[c, f]}
    tim = {"classic_s": time.perf_counter() - t0, "prediction_s": 0.0, "virtual_s": 0.0,
           "sb_s": 0.0}
    info = {"passes": 2, "classic_views": int(det.found.sum()), "sb_searched_region": 0,
            "sb_searched_whole_image": 0, "sb_views": 0, "not_searched_predicted_absent": 0}
    searched: set = set()
    tried_virtual: set = set()
    views_of: dict = {}
    for rnd in (1, 2):
        todo = missing - searched
        if not todo:
            break
        t0 = time.perf_counter()
        visible, invisible, models = _predict_views(det, target, cfg, todo)
        tim["prediction_s"] += time.perf_counter() - t0
        searched |= invisible
        # (a) the classic finder in perspective views rendered from the fisheye image: the two
        # views facing the predicted board, or all of them in frames nobody found it in
        virt = _virtual_jobs(det, todo - invisible, visible, models, tried_virtual, views_of)
        if virt:
            tried_virtual |= set(virt)
            info["virtual_searched"] = info.get("virtual_searched", 0) + len(virt)
            t0 = time.perf_counter()
            det2 = detect_corners(images, target, only=virt,
                                  desc=f"detect corners (virtual views, round {rnd})", **common)
            tim["virtual_s"] += time.perf_counter() - t0
            info["virtual_views"] = info.get("virtual_views", 0) + int(
                (det2.found & ~det.found).sum())
            det = merge_detections(det, det2)
        # (b) SB on predicted regions and on whole images of frames nobody saw the board in
        only = _sb_jobs(det, todo - invisible, visible, rnd, cfg.chessboard_fallback)
        searched |= {k for k in todo if det.found[k]}
        if not only:
            continue
        searched |= set(only)
        info["sb_searched_region"] += sum(v is not None for v in only.values())
        info["sb_searched_whole_image"] += sum(v is None for v in only.values())
        t0 = time.perf_counter()
        det2 = detect_corners(images, target, classic=False, fallback=cfg.chessboard_fallback,
                              only=only, desc=f"detect corners (SB, round {rnd})", **common)
        tim["sb_s"] += time.perf_counter() - t0
        info["sb_views"] += int((det2.found & ~det.found).sum())
        det = merge_detections(det, det2)
    info["views"] = int(det.found.sum())
    info["timings_s"] = {k: round(v, 2) for k, v in tim.items()}
    return det, info
