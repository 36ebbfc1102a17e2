"""Self-calibration report of the batch BA: which calibration parameters the data determine.

A parameter with a prior (rig.yaml's ``sigma`` block) is **determined** where its a-posteriori
sigma (data + prior) is at most ``ratio`` times the prior's: with ``ratio = 1/sqrt(2)`` the
data carry at least as much information on it as the prior (``1/s_post^2 = 1/s_prior^2 +
1/s_data^2`` for an uncorrelated parameter). Sigmas of cam_from_rig are in the prior's terms:
rotation ``log(R R_calib^T)`` (rad), translation ``t`` (m). Correlations are those of the
reduced system's tangents (intrinsics additive, cam_from_rig ``[omega, v]`` left).
"""
from __future__ import annotations

import numpy as np

from mvba.geometry import skew

__all__ = ["calibration_columns", "determinacy"]

RIG_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz")


def calibration_columns(lin, rig) -> list[tuple[int, str, str, int]]:
    """(camera, group, parameter name, column of the reduced system) of every variable
    calibration parameter of the linearisation `lin`."""
    out = []
    for c, rc in enumerate(rig.cameras):
        o, vi = lin.intr[c]
        for k, i in enumerate(vi.tolist()):
            out.append((c, "intrinsics", rc.camera.param_names[i], o + k))
        if lin.sensor_col[c] >= 0:
            for k, name in enumerate(RIG_NAMES):
                out.append((c, "cam_from_rig", name, int(lin.sensor_col[c]) + k))
    return out


def _rig_sigma(cov6: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(6,) sigmas of (log rotation, translation t) from the (6,6) covariance of [omega, v]:
    t' = exp(omega) t + v, so dt = v - [t]x omega (first order; d log = omega)."""
    J = np.eye(6)
    J[3:, :3] = -skew(np.asarray(t, float))
    return np.sqrt(np.clip(np.diag(J @ cov6 @ J.T), 0.0, None))


def determinacy(lin, cov: np.ndarray, rig, prior, s0: float, ratio: float) -> list[dict]:
    """Per variable calibration parameter of `lin` (whose unit-sigma covariance is `cov`
    (n,n), the inverse of its reduced normal matrix with the prior): a-posteriori sigma
    (``s0`` scaled), the prior's sigma (None: no prior), their ratio, ``determined`` (None
    without a prior) and the largest correlation with another calibration parameter."""
    cols = calibration_columns(lin, rig)
    if not cols:
        return []
    idx = np.array([k for *_, k in cols])
    sub = cov[np.ix_(idx, idx)]
    sd = np.sqrt(np.clip(np.diag(sub), 1e-300, None))
    corr = sub / np.outer(sd, sd)
    np.fill_diagonal(corr, 0.0)
    post = s0 * sd
    for c in range(len(rig)):       # cam_from_rig in the prior's terms
        ks = [j for j, (cc, g, *_) in enumerate(cols) if cc == c and g == "cam_from_rig"]
        if ks:
            post[ks] = s0 * _rig_sigma(sub[np.ix_(ks, ks)],
                                       rig.cameras[c].cam_from_rig.translation)
    names = [f"{rig.cameras[c].name}.{p}" for c, _, p, _ in cols]
    out = []
    for j, (c, g, p, _) in enumerate(cols):
        sig = prior.rig.cameras[c].sigma if prior is not None else None
        sp = None
        if sig is not None:
            if g == "intrinsics":
                v = sig.params[list(rig.cameras[c].camera.param_names).index(p)]
            else:
                v = np.r_[sig.rotation, sig.translation][RIG_NAMES.index(p)]
            sp = None if np.isnan(v) else float(v)
        k = int(np.argmax(np.abs(corr[j]))) if len(cols) > 1 else j
        r = None if sp is None else float(post[j] / sp)
        out.append({
            "camera": rig.cameras[c].name, "group": g, "param": p,
            "sigma_post": float(post[j]), "sigma_prior": sp, "sigma_ratio": r,
            "determined": None if r is None else bool(r <= ratio),
            "max_correlation": {"with": names[k], "value": float(corr[j, k])}
            if len(cols) > 1 else None})
    return out
