"""Covariances of the calibrating batch from its points-eliminated normal matrix.

``S`` (n, n) of `mvba.ba.colmap_batch.linearize_batch` (unit pixel sigma; frame poses in columns
``0:nf``, 6 each, then the calibration). Only what is reported is formed from the Cholesky
factor ``S = L L^T`` and ``M = L^-1`` (LAPACK's triangular inverse, ``n^3 / 3``): the frame poses'
6x6 marginal blocks, the calibration block (cam_from_rig and intrinsics, with their
correlations) and the variance of the trajectory scale ``|M g|^2``; never the whole dense
``S^-1`` (``M^T M``: 2 n^3).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg.lapack

from mvba.errors import EstimationError

__all__ = ["ReducedCovariance", "covariance_from", "trajectory_scale_gradient"]


def trajectory_scale_gradient(model, frame_col: np.ndarray, frames) -> np.ndarray:
    """(n,) gradient of the relative trajectory scale w.r.t. the reduced unknowns.

    The scale of a block of frame sets is ``s = sqrt(mean |c_i - c_mean|^2)`` over the rig
    centres ``c_i = -R_i^T t_i`` (world, m) of `frames` (held ones included); to first order its
    relative change ``ds / s = sum_i (c_i - c_mean) . dc_i / sum_i |c_i - c_mean|^2`` is the
    change of the Sim3 (Umeyama) scale against any reference the block is close to. With mvba's
    left perturbation ``[omega, v]`` of rig_from_world, ``dc_i = -R_i^T v_i``. Entries of frames
    without a block (``frame_col < 0``: held) are zero."""
    frames = np.asarray(frames, dtype=int)
    R, t = model.rig_from_world_R[frames], model.rig_from_world_t[frames]
    c = -np.einsum("nba,nb->na", R, t)
    d = c - c.mean(axis=0)
    den = float(np.sum(d * d))
    g = np.zeros(int(frame_col.max()) + 6 if np.any(frame_col >= 0) else 0)
    if den <= 0 or g.size == 0:
        return g
    for k, f in enumerate(frames.tolist()):
        o = int(frame_col[f])
        if o >= 0:
            g[o + 3:o + 6] = -(R[k] @ d[k]) / den     # d(ds/s)/dv_i = -R_i d_i / den
    return g


@dataclass
class ReducedCovariance:
    """Unit-pixel-sigma covariances from a reduced normal matrix (`covariance_from`)."""
    pose: np.ndarray        # (F, 6, 6) of [omega, v] of rig_from_world, NaN where held
    intrinsics: list        # per camera (P, P) (zeros on fixed entries) or None
    cam_from_rig: list      # per camera (6, 6) of [omega, v] or None
    scale_var: float        # variance of the relative trajectory scale (ds / s)^2
    # (n, n) of the reduced system's unknowns: the calibration block (columns nf:n, with its
    # correlations) and the frames' 6x6 diagonal blocks; the rest NaN (not formed)
    full: np.ndarray | None = None


def _inverse_factor(S: np.ndarray) -> np.ndarray:
    """M = L^-1 (n, n) of the Cholesky factor of the symmetrised `S` (EstimationError if it
    is not positive definite)."""
    try:
        L = np.linalg.cholesky(0.5 * (S + S.T))
    except np.linalg.LinAlgError:
        raise EstimationError("covariance: the reduced normal matrix is not positive definite "
                              "(a gauge freedom or degenerate block)") from None
    M, info = scipy.linalg.lapack.dtrtri(L, lower=1)     # n^3 / 3 (a general inverse: 2 n^3)
    if info != 0:
        raise EstimationError(f"covariance: triangular inverse failed (LAPACK info {info})")
    return M                  # lower triangular: L's upper triangle is zero, so is M's


def covariance_from(lin, model, frames=None) -> ReducedCovariance:
    """Unit-pixel-sigma covariances from the reduced normal matrix of `lin` (a
    `_Linearization`: frame blocks at `lin.frame_col`, calibration after them); the trajectory
    scale (`trajectory_scale_gradient`) over `frames` (default: the variable ones)."""
    M = _inverse_factor(lin.S)
    n = M.shape[0]
    nf = 6 * len(lin.var_frames)
    full = np.full((n, n), np.nan)
    Mc = M[:, nf:]
    full[nf:, nf:] = Mc.T @ Mc
    blocks = np.einsum("rfi,rfj->fij", M[:, :nf].reshape(n, -1, 6),
                       M[:, :nf].reshape(n, -1, 6))          # (F_var, 6, 6) diagonal blocks
    pose_cov = np.full((model.num_frames, 6, 6), np.nan)
    for k, f in enumerate(lin.var_frames):
        o = lin.frame_col[f]
        pose_cov[f] = full[o:o + 6, o:o + 6] = blocks[k]
    C = len(model.rig)
    intr = [None] * C
    rigc = [None] * C
    for c in range(C):
        P_ = len(model.rig.cameras[c].camera.params)
        o, vi = lin.intr[c]
        if vi.size:
            intr[c] = np.zeros((P_, P_))
            intr[c][np.ix_(vi, vi)] = full[o:o + vi.size, o:o + vi.size]
        if lin.sensor_col[c] >= 0:
            o = lin.sensor_col[c]
            rigc[c] = full[o:o + 6, o:o + 6].copy()
    g = trajectory_scale_gradient(model, lin.frame_col,
                                  lin.var_frames if frames is None else frames)
    Mg = M @ np.pad(g, (0, n - g.size))
    return ReducedCovariance(pose_cov, intr, rigc, float(Mg @ Mg), full)
