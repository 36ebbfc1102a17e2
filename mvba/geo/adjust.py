"""GNSS position priors inside a Ceres bundle adjustment of a georeferenced model.

`mvba georeference --adjust`: the model, already rigidly aligned to the fixes (in ENU), is
handed to COLMAP/Ceres as compare-batch's problem is (`mvba.ba.colmap_batch._CeresProblem`:
tracked reprojections, wide rays, far points and points at infinity as directions) with **no
frame held**: the datum comes from the fixes. One `GnssPriorCost` per handed-over frame set
with a fix, ``s0 (p - g) / sigma`` (s0 the a-priori pixel sigma of camera 0, so that prior and
reprojections share the pixels' scale), under a Huber loss at 3 sigma. The scale keeps the
stereo baselines (the scale camera's cam_from_rig held); the calibration is held (this adjusts
the map to the fixes, it does not re-calibrate). Fixes beyond 5 sigma after the solve are
reported as outliers.

Only keyframes carry observations in a workspace's model, so only the keyframes are adjusted
and carry priors (a prior on a frame set without observations would only move that pose): the
GNSS epochs after a keyframe (up to the next) are carried to it through the registered poses
interpolated to each epoch, relative to the keyframe's, and combined into one prior of each
kind (`mvba.geo.priors.GnssEpochs`, `carry_fixes`, `combine_fixes`, ...), as the incremental
solver does. The
other registered frame sets get the correction of the keyframes around them, interpolated in
time (`carry_corrections`).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from mvba.errors import EstimationError

logger = logging.getLogger(__name__)

__all__ = ["GnssAdjustment", "adjust_with_gnss", "carry_corrections", "add_gnss_priors",
           "carry_to_keyframes", "keyframe_rotation_sigmas"]

HUBER_SIGMA = 3.0               # the prior's Huber loss bends at this many sigma
OUTLIER_SIGMA = 5.0             # |r / sigma| / sqrt(3) beyond: reported as an outlier


@dataclass
class GnssAdjustment:
    """The adjusted model (ENU) and what the solve did."""
    model: object                   # SparseModel in ENU, adjusted (no covariances)
    frames: np.ndarray              # (M,) frame sets with a prior
    residual_enu_m: np.ndarray      # (M, 3) antenna minus fix after the solve
    outlier: np.ndarray             # (M,) bool
    attitude_priors: int            # frame sets with an INS attitude prior
    fixes_combined: int             # GNSS epochs whose fixes the priors combine
    initial_cost: float
    final_cost: float
    iterations: int
    seconds: float

    def to_dict(self) -> dict:
        keep = ~self.outlier
        return {"priors_in_adjustment": True, "frame_sets_with_prior": int(len(self.frames)),
                "frame_sets_with_attitude_prior": self.attitude_priors,
                "fixes_combined_into_priors": self.fixes_combined,
                "outliers_after_adjustment": int(self.outlier.sum()),
                "residual_rms_after_adjustment_m": float(np.sqrt(np.mean(np.sum(
                    self.residual_enu_m[keep] ** 2, axis=1)))) if keep.any() else None,
                "ceres": {"initial_cost": self.initial_cost, "final_cost": self.final_cost,
                          "iterations": self.iterations, "seconds": self.seconds},
                "calibration": "held", "pose_covariance": "not computed"}


def _config():
    from mvba.ba.colmap_batch import CeresBatchConfig

    return CeresBatchConfig(refine_focal_length=False, refine_principal_point=False,
                            refine_extra_params=False, refine_cam_from_rig=False,
                            covariance=False, rig_prior="none", frames="keyframes")


def add_gnss_priors(prob, model, handover, fixes: dict, antenna_in_rig,
                    attitudes: dict | None = None, huber_k: float = HUBER_SIGMA,
                    s0: float | None = None) -> list[int]:
    """Into the Ceres problem `prob` (`mvba.ba.colmap_batch._CeresProblem`): a GnssPriorCost
    per handed-over frame set in `fixes` (frame -> (enu (3,), sigma (3,))) and an
    AttitudePriorCost per one in `attitudes` (frame -> (enu_from_rig (3, 3), sigma rad)),
    weighted by the pixel sigma `s0` (None: camera 0's), under a Huber loss at `huber_k`
    sigma; returns the frames given a position prior."""
    from mvba.geo.priors import AttitudePriorCost, GnssPriorCost
    from mvba.io.colmap import colmap_rig_frame_offset

    cam0_from_rig = colmap_rig_frame_offset(model.rig)
    a = cam0_from_rig.apply(np.asarray(antenna_in_rig, float)[None])[0]
    s0 = float(model.rig.cameras[0].pixel_sigma) if s0 is None else float(s0)
    loss = prob.pyceres.HuberLoss(huber_k * s0)
    prob.keep.append(loss)
    used = []
    for f in handover.frames.tolist():
        block = [prob.rec.frames[f + 1].rig_from_world.params]
        costs = []
        if f in fixes:
            g, sig = fixes[f]
            costs.append(GnssPriorCost(a, g - handover.origin, sig, weight=s0))
            used.append(f)
        if attitudes and f in attitudes:
            R, sig_att = attitudes[f]
            costs.append(AttitudePriorCost(cam0_from_rig.rotation_matrix, R, sig_att, s0))
        for cost in costs:
            prob.keep.append(cost)
            prob.problem.add_residual_block(cost, loss, block)
    return used


def adjust_with_gnss(model_enu, epochs, antenna_in_rig, reject_k: float | None = OUTLIER_SIGMA,
                     log_path=None) -> GnssAdjustment:
    """Bundle-adjust `model_enu` (a SparseModel in ENU) with the GNSS fixes and INS attitudes
    of `epochs` (a `mvba.geo.priors.GnssEpochs` of its frame sets) as position and attitude
    priors, each epoch carried to its keyframe and checked there at `reject_k` sigma
    (`carry_to_keyframes`; module docstring)."""
    from mvba.ba.colmap_batch import _CeresProblem, _Holds, scale_camera_index
    from mvba.geo.priors import antenna_positions
    from mvba.io.colmap import read_back, to_colmap

    t0 = time.perf_counter()
    cfg = _config()
    handover = to_colmap(model_enu, cfg.handover_options())
    scale_cam = scale_camera_index(model_enu.rig, cfg.scale_camera)
    if scale_cam is None:
        raise EstimationError("georeference --adjust needs a rig with a stereo pair (its "
                              "baseline keeps the metric scale against the fixes)")
    prob = _CeresProblem(model_enu, handover, cfg, None, scale_cam, None,
                         _Holds.none(len(model_enu.rig)))
    epochs = epochs.placed(np.isfinite(model_enu.rig_from_world_t[:, 0]))
    fixes, attitudes, bad_fix, _ = carry_to_keyframes(
        model_enu, np.asarray(handover.frames, np.int64), epochs, antenna_in_rig, reject_k)
    used = add_gnss_priors(prob, model_enu, handover, fixes, antenna_in_rig, attitudes)
    if len(used) < 3:
        raise EstimationError(f"georeference --adjust: {len(used)} handed-over frame sets have "
                              "a GNSS fix (at least 3 needed to fix the datum)")
    summary = prob.solve(log_path, [])
    n_att = sum(1 for f in handover.frames.tolist() if attitudes and f in attitudes)
    refined = carry_corrections(model_enu, read_back(model_enu, handover),
                                np.asarray(handover.frames, np.int64))
    used = np.asarray(used, np.int64)
    ant = antenna_positions(refined.rig_from_world_R[used], refined.rig_from_world_t[used],
                            antenna_in_rig)
    g = np.array([fixes[f][0] for f in used.tolist()])
    s = np.array([fixes[f][1] for f in used.tolist()])
    res = ant - g
    out = np.linalg.norm(res / s, axis=1) / np.sqrt(3) > OUTLIER_SIGMA
    steps = int(summary.num_successful_steps + summary.num_unsuccessful_steps)
    return GnssAdjustment(refined, used, res, out, n_att, epochs.fixes - len(bad_fix),
                          float(summary.initial_cost), float(summary.final_cost), steps,
                          time.perf_counter() - t0)


def carry_to_keyframes(model, keyframes: np.ndarray, epochs, antenna_in_rig,
                       reject_k: float | None = None):
    """(fixes, attitudes, rejected fix epochs, rejected attitude epochs): per keyframe (dicts
    as `add_gnss_priors` takes them) the GNSS epochs after it (up to the next keyframe; the
    first keyframe takes earlier ones; `epochs`: a `mvba.geo.priors.GnssEpochs` of `model`'s
    frame sets) carried to it through `model`'s poses interpolated to each epoch and
    combined. With `reject_k`, a carried fix (attitude) more than `reject_k` sigma
    (normalised by sqrt(3)) from the keyframe's own antenna (rotation) in `model` is left out
    and listed (indices into `epochs`), as the incremental solver does
    (`mvba.geo.incremental.GnssPriors`). A carried attitude has the error of the rotation it
    was carried through: its interpolated frame sets' rotation errors given the map (its own)
    minus the keyframe's (shared by the keyframe's attitudes), all of the keyframe's rotation
    sigma given its points (`keyframe_rotation_sigmas`; `combine_attitudes`)."""
    from mvba.geo.priors import (antenna_positions, carry_attitudes, carry_fixes,
                                 carried_rotation_error, combine_attitudes, combine_fixes,
                                 poses_at)
    from mvba.geometry import so3_log

    R, t = model.rig_from_world_R, model.rig_from_world_t
    use = np.flatnonzero(epochs.placeable(np.isfinite(t[:, 0])))
    f0, w = epochs.frame[use], epochs.w[use]
    Re, te = poses_at(R, t, f0, w)
    owner = keyframes[np.clip(np.searchsorted(keyframes, f0, side="right") - 1, 0, None)]
    fixes, atts, bad_fix, bad_att = {}, {}, [], []
    has_fix = np.all(np.isfinite(epochs.enu[use]), axis=1)
    has_att = np.zeros(len(use), bool) if epochs.att is None else \
        np.isfinite(epochs.att_sigma[use]) & np.all(np.isfinite(epochs.att[use]), axis=(1, 2))
    owners = np.unique(owner[has_att])
    rel_sigma = dict(zip(owners.tolist(), keyframe_rotation_sigmas(model, owners).tolist()))
    for k in np.unique(owner).tolist():
        m = np.flatnonzero((owner == k) & has_fix)
        if len(m):
            g = carry_fixes(Re[m], te[m], R[k], t[k], antenna_in_rig, epochs.enu[use[m]])
            sig = epochs.sigma[use[m]]
            ok = np.ones(len(m), bool)
            if reject_k is not None:
                pred = antenna_positions(R[k][None], t[k][None], antenna_in_rig)[0]
                ok = np.linalg.norm((g - pred) / sig, axis=1) / np.sqrt(3) <= reject_k
                bad_fix += use[m[~ok]].tolist()
            if ok.any():
                fixes[k] = combine_fixes(g[ok], sig[ok])
        m = np.flatnonzero((owner == k) & has_att)
        if not len(m):
            continue
        obs = carry_attitudes(Re[m], R[k], epochs.att[use[m]])
        sa = epochs.att_sigma[use[m]]
        ok = np.ones(len(m), bool)
        if reject_k is not None:
            ok = np.linalg.norm(so3_log(R[k] @ obs), axis=1) / sa / np.sqrt(3) <= reject_k
            bad_att += use[m[~ok]].tolist()
        if ok.any():
            shared, own = carried_rotation_error(f0[m], w[m], k)
            own_sigma = np.where(own > 0, own * rel_sigma[k], 0.0)
            mean, s = combine_attitudes(obs[ok], np.hypot(sa, own_sigma)[ok], R[k].T,
                                        shared[ok], rel_sigma[k])
            if np.isfinite(s):
                atts[k] = (mean, s)
    return fixes, (atts if epochs.att is not None else None), bad_fix, bad_att


def keyframe_rotation_sigmas(model, frames: np.ndarray) -> np.ndarray:
    """Rotation std per axis (rad, RMS over the axes; (len(frames),)) of frame sets `frames`
    of `model` given the model's points: each pose's resection covariance with the points
    held (`mvba.geo.priors.rotation_sigma_given_points`) from its observations (rays from
    the pixels, sigma from the pixel sigma, as mvba's batch weighs them); inf where a frame
    set has fewer than 3 observations."""
    from mvba.estimation.residuals import linearize_rays
    from mvba.geo.priors import rotation_information_sigma

    frames = np.asarray(frames, np.int64)
    row = np.full(model.num_frames, -1)
    row[frames] = np.arange(len(frames))
    m = (row[model.obs_frame] >= 0) & np.all(np.isfinite(model.obs_pixel), axis=1)
    of, oc = model.obs_frame[m], model.obs_camera[m]
    rays, sig = model.rig.observation_rays(oc, model.obs_pixel[m])
    good = np.isfinite(sig) & (sig > 0)
    of, oc, rays, sig = of[good], oc[good], rays[good], sig[good]
    Rc, tc = model.rig.cam_from_rig_arrays()
    L = linearize_rays(model.points[model.obs_point[m][good]], model.rig_from_world_R[of],
                       model.rig_from_world_t[of], Rc[oc], tc[oc], rays, sig, with_point=False)
    H = np.zeros((len(frames), 6, 6))
    np.add.at(H, row[of], np.swapaxes(L.d_pose, 1, 2) @ L.d_pose)
    return rotation_information_sigma(H, np.bincount(row[of], minlength=len(frames)))


def carry_corrections(before, after, adjusted: np.ndarray):
    """`after` with every registered frame set outside `adjusted` (frame indices, increasing)
    moved by the world-side correction ``C = world_from_rig_after world_from_rig_before^-1``
    of the adjusted frame sets around it, interpolated in time (rotation on SO(3), translation
    linearly; the nearest one beyond the ends)."""
    from mvba.geometry import so3_exp, so3_log

    Rb, tb = before.rig_from_world_R, before.rig_from_world_t
    Ra, ta = after.rig_from_world_R, after.rig_from_world_t
    # C = world_from_rig_after o rig_from_world_before: x_after = C_R x_before + C_t
    C_R = np.swapaxes(Ra[adjusted], 1, 2) @ Rb[adjusted]
    C_t = np.einsum("kba,kb->ka", Ra[adjusted], tb[adjusted] - ta[adjusted])
    others = np.setdiff1d(np.flatnonzero(before.registered), adjusted)
    if len(others) == 0 or len(adjusted) == 0:
        return after
    t_k, t_f = before.timestamps[adjusted], before.timestamps[others]
    j = np.clip(np.searchsorted(t_k, t_f), 1, max(len(t_k) - 1, 1))
    i = j - 1
    if len(t_k) == 1:
        i = j = np.zeros(len(t_f), np.int64)
    w = np.where(j > i, np.clip((t_f - t_k[i]) / np.maximum(t_k[j] - t_k[i], 1e-12), 0, 1), 0)
    R_c = C_R[i] @ so3_exp(w[:, None] * so3_log(np.swapaxes(C_R[i], 1, 2) @ C_R[j]))
    t_c = (1 - w)[:, None] * C_t[i] + w[:, None] * C_t[j]
    # rig_from_world_after = rig_from_world_before C^-1
    R_new = Rb[others] @ np.swapaxes(R_c, 1, 2)
    t_new = tb[others] - np.einsum("fab,fb->fa", R_new, t_c)
    after.rig_from_world_R[others] = R_new
    after.rig_from_world_t[others] = t_new
    return after
