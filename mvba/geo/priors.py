"""GNSS position priors: the antenna's place on the rig, a robust alignment of a trajectory to
the fixes, and the prior residual of a frame pose in the Ceres problem of the batch.

The antenna of a rig pose ``rig_from_world = (R, t)`` is at
``p = R^T (antenna_in_rig - t)`` (world); a fix `g` with one-sigma `sigma` (east, north, up)
gives the residual ``w (p - g) / sigma`` (3,), w the scale that puts it in the units of the
other residuals (the reprojections' pixels: ``w = s0``, the a-priori pixel sigma).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyceres

from mvba.ba.ceres_terms import quat_matrix, quaternion_left_jacobian
from mvba.errors import EstimationError
from mvba.evaluation.alignment import Similarity
from mvba.geometry import skew

__all__ = ["antenna_positions", "GnssAlignment", "align_to_gnss", "rotation_sigma_deg",
           "GnssPriorCost"]

ORIENTATION_SIGMA_MAX_DEG = 0.1


def antenna_positions(rig_from_world_R, rig_from_world_t, antenna_in_rig) -> np.ndarray:
    """(K, 3) world positions of the antenna for poses (K, 3, 3), (K, 3); lever arm (3,) m."""
    R = np.asarray(rig_from_world_R, float).reshape(-1, 3, 3)
    t = np.asarray(rig_from_world_t, float).reshape(-1, 3)
    a = np.asarray(antenna_in_rig, float).reshape(3)
    return np.einsum("kba,kb->ka", R, a - t)


@dataclass(frozen=True)
class GnssAlignment:
    """enu_from_map and which fixes it kept."""
    enu_from_map: Similarity
    inlier: np.ndarray          # (K,) bool
    normalised: np.ndarray      # (K,) |residual / sigma| after the alignment
    rms_m: float                # RMS of the inliers' residuals (m)
    rotation_sigma_deg: float = float("nan")   # std of the worst-determined rotation axis

    @property
    def orientation_determined(self) -> bool:
        """Whether the fixes fix the map's orientation to 0.1 deg (not so for a short or
        straight path: its roll about the path is free)."""
        return bool(self.rotation_sigma_deg <= ORIENTATION_SIGMA_MAX_DEG)


def _weighted_umeyama(src, dst, w, with_scale: bool) -> Similarity:
    """Umeyama's solution (mvba.evaluation.alignment) with per-point weights w (N,) >= 0."""
    w = np.asarray(w, float) / np.sum(w)
    mu_s, mu_d = w @ src, w @ dst
    xs, xd = src - mu_s, dst - mu_d
    var_s = float(w @ np.sum(xs * xs, axis=1))
    U, D, Vt = np.linalg.svd((xd * w[:, None]).T @ xs)
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt)) or 1.0])
    if var_s <= 0 or D[1] <= 1e-9 * max(D[0], 1e-300):
        raise EstimationError("GNSS alignment: the fixes are (nearly) collinear; the rotation "
                              "about the flight line is undetermined (fly a turn or give an "
                              "attitude)")
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    return Similarity(scale, R, mu_d - scale * R @ mu_s)


def align_to_gnss(map_antenna, enu_fixes, sigma_enu, with_scale: bool = False,
                  huber_k: float = 2.0, reject_k: float = 5.0,
                  iterations: int = 20) -> GnssAlignment:
    """enu_from_map from antenna positions in the map frame (K, 3) and their fixes (K, 3)
    with one-sigma (K, 3): iteratively reweighted (Huber weights at `huber_k` sigma) weighted
    Umeyama; fixes beyond `reject_k` sigma are outliers (weight 0)."""
    src, dst = np.asarray(map_antenna, float), np.asarray(enu_fixes, float)
    sig = np.asarray(sigma_enu, float)
    w = 1.0 / np.mean(sig**2, axis=1)
    sim = _weighted_umeyama(src, dst, w, with_scale)
    for _ in range(iterations):
        r = np.linalg.norm((sim.apply(src) - dst) / sig, axis=1) / np.sqrt(3)
        huber = np.where(r <= huber_k, 1.0, huber_k / np.maximum(r, 1e-300))
        keep = r <= reject_k
        if keep.sum() < 3:
            raise EstimationError(f"GNSS alignment: {keep.sum()} of {len(r)} fixes agree with "
                                  "the trajectory; check the lever arm, the time offset and "
                                  "the CRS")
        new = _weighted_umeyama(src[keep], dst[keep], (w * huber)[keep], with_scale)
        done = (np.abs(new.t - sim.t).max() < 1e-7 and np.abs(new.R - sim.R).max() < 1e-10)
        sim = new
        if done:
            break
    res = sim.apply(src) - dst
    r = np.linalg.norm(res / sig, axis=1) / np.sqrt(3)
    keep = r <= reject_k
    rms = float(np.sqrt(np.mean(np.sum(res[keep] ** 2, axis=1))))
    return GnssAlignment(sim, keep, r, rms, rotation_sigma_deg(sim.apply(src[keep]),
                                                               sig[keep]))


def rotation_sigma_deg(enu_antenna: np.ndarray, sigma_enu: np.ndarray) -> float:
    """Std (deg) of the worst-determined axis of a rigid alignment's rotation to fixes at
    `enu_antenna` (K, 3) with one-sigma (K, 3): the largest eigenvalue of the inverse of the
    rotation's information ``sum_k [q_k]x^T S_k^-1 [q_k]x`` with the translation eliminated
    (Schur complement). inf when an axis is not determined at all (collinear fixes)."""
    q = np.asarray(enu_antenna, float)
    w = 1.0 / np.asarray(sigma_enu, float) ** 2                     # (K, 3) diagonal S^-1
    J = -skew(q)                                                     # d residual / d omega
    H_ww = np.einsum("kji,kj,kjl->il", J, w, J)
    H_tw = np.einsum("kj,kjl->jl", w, J)                             # translation x rotation
    info = H_ww - H_tw.T @ (H_tw / np.sum(w, axis=0)[:, None])
    ev = np.linalg.eigvalsh(0.5 * (info + info.T))
    if ev[0] <= 1e-12 * max(ev[-1], 1e-300):
        return float("inf")
    return float(np.degrees(np.sqrt(1.0 / ev[0])))


class GnssPriorCost(pyceres.CostFunction):
    """The prior ``w (p - g) / sigma`` (3,) on one frame pose block of pycolmap,
    ``rig_from_world = [qx qy qz qw tx ty tz]`` (7) of COLMAP's rig, whose frame is camera
    0's: `antenna_in_frame` is the lever arm in that frame (``cam0_from_rig`` applied to
    mvba's ``antenna_in_rig``). Jacobians w.r.t. the ambient parameters, the quaternion through
    its left increment: ``d(R^T v) = R^T [v]x omega`` (`quaternion_left_jacobian`)."""

    def __init__(self, antenna_in_frame, fix, sigma, weight: float = 1.0):
        pyceres.CostFunction.__init__(self)
        self.a = np.asarray(antenna_in_frame, float).reshape(3)
        self.g = np.asarray(fix, float).reshape(3)
        self.w = float(weight) / np.asarray(sigma, float).reshape(3)
        self.set_num_residuals(3)
        self.set_parameter_block_sizes([7])

    def Evaluate(self, parameters, residuals, jacobians):
        q, t = parameters[0][:4], parameters[0][4:]
        R = quat_matrix(q)
        v = self.a - t
        residuals[:] = self.w * (R.T @ v - self.g)
        if jacobians is not None:
            J = np.empty((3, 7))
            J[:, :4] = self.w[:, None] * (R.T @ skew(v) @ quaternion_left_jacobian(q))
            J[:, 4:] = -self.w[:, None] * R.T
            jacobians[0][:] = J.ravel()
        return True
