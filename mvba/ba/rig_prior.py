"""The calibration prior of the batch: rig.yaml's ``sigma`` blocks as a-priori observations.

`RigPrior` gives the prior residuals and Jacobians in mvba's tangents (for the numpy
linearisation of `mvba.ba.colmap_batch`; in the Ceres problem they are
`mvba.ba.ceres_terms.IntrinsicsPriorCost` / `SensorPriorCost`); `prior_tests` tests each
calibrated value against the batch's estimate (Baarda's normalised residual).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mvba.geometry import skew

__all__ = ["RigPrior", "prior_tests"]


@dataclass
class RigPrior:
    """A-priori observations of the calibration (rig.yaml `sigma` blocks) for the Gauss-Newton
    steps: per camera the calibrated values (`rig`, the rig handed over) and their std.

    Residuals, in pixel units so that they add to the reprojection cost:
    intrinsics ``s0 (p - p_calib) / sigma_p``; cam_from_rig rotation
    ``s0 log(R R_calib^T) / sigma_rot`` (rad, camera frame) and translation
    ``s0 (t - t_calib) / sigma_t`` (m). `s0` (px): the a-priori pixel sigma of the data, so that
    ``S^-1 s0^2`` is the covariance of data and prior. `active[c]` = (intrinsics, cam_from_rig):
    which groups still carry their prior (a flagged group can be dropped).
    """
    rig: object                    # Rig: the calibrated values (centre of the prior)
    s0: float                      # px
    active: list                   # per camera [bool intrinsics, bool cam_from_rig]

    @classmethod
    def from_rig(cls, rig, s0: float) -> "RigPrior | None":
        """The prior of every camera with a `sigma` block; None if no camera has one."""
        if not any(rc.sigma is not None for rc in rig.cameras):
            return None
        return cls(rig, float(s0), [[rc.sigma is not None] * 2 for rc in rig.cameras])

    def terms(self, rig, c: int, vi: np.ndarray, rig_variable: bool):
        """Prior residuals and Jacobians of camera `c` at the estimate `rig`:
        (r_i (k,), J_i (k,) diagonal w.r.t. the variable intrinsics `vi`, r_p (6,), J_p (6,6)
        w.r.t. the left perturbation [omega, v] of cam_from_rig; rows of NaN sigmas zero) or None
        for a group without prior (or not variable)."""
        from mvba.geometry import so3_left_jacobian_inverse, so3_log

        sig = self.rig.cameras[c].sigma
        out_i = out_p = None
        if sig is not None and self.active[c][0] and vi.size:
            sp = sig.params[vi]
            w = np.where(np.isnan(sp), 0.0, self.s0 / np.where(np.isnan(sp), 1.0, sp))
            d = np.asarray(rig.cameras[c].camera.params)[vi] - \
                np.asarray(self.rig.cameras[c].camera.params)[vi]
            out_i = (w * d, w)
        if sig is not None and self.active[c][1] and rig_variable:
            cur, ref = rig.cameras[c].cam_from_rig, self.rig.cameras[c].cam_from_rig
            e = so3_log(cur.rotation_matrix @ ref.rotation_matrix.T)
            t = np.asarray(cur.translation)
            J = np.zeros((6, 6))
            J[:3, :3] = so3_left_jacobian_inverse(e)
            J[3:, :3] = -skew(t)       # t' = exp(omega) t + v
            J[3:, 3:] = np.eye(3)
            sp = np.r_[sig.rotation, sig.translation]
            wp = np.where(np.isnan(sp), 0.0, self.s0 / np.where(np.isnan(sp), 1.0, sp))
            r = wp * np.r_[e, t - np.asarray(ref.translation)]
            out_p = (r, wp[:, None] * J)
        return out_i, out_p

    def cost(self, rig, lin) -> float:
        """0.5 sum of the squared prior residuals at `rig` (the groups variable in `lin`)."""
        total = 0.0
        for c in range(len(rig)):
            ti, tp = self.terms(rig, c, lin.intr[c][1], lin.sensor_col[c] >= 0)
            for t in (ti, tp):
                if t is not None:
                    total += 0.5 * float(np.sum(t[0] ** 2))
        return total



def prior_tests(prior: RigPrior, rig, intr_cov: list, rig_cov: list, s0: float) -> list[dict]:
    """Per camera and prior group: how far the batch moved each calibrated value.

    `rig`: the estimate; `intr_cov` (P,P) / `rig_cov` (6,6) [omega, v] per camera: its
    covariance of unit pixel sigma (scaled here by `s0`^2). For every parameter with a prior:
    change ``x - x_calib`` (params' units; rotation rad as ``log(R R_calib^T)``; translation m),
    ``change / sigma_prior``, ``change / sigma_post`` and Baarda's normalised residual of the
    a-priori observation ``w = change / sqrt(sigma_prior^2 - sigma_post^2)`` while the prior is
    in the adjustment (``/ sqrt(sigma_prior^2 + sigma_post^2)`` once it was dropped: then the
    estimate is the data's alone). ``max_abs_w`` per group; None where not estimated."""
    from mvba.geometry import so3_left_jacobian_inverse, so3_log

    out = []
    for c, ref in enumerate(prior.rig.cameras):
        sig = ref.sigma
        entry = {"camera": ref.name, "intrinsics": None, "cam_from_rig": None}
        out.append(entry)
        if sig is None:
            continue
        groups = []
        if intr_cov[c] is not None:
            d = np.asarray(rig.cameras[c].camera.params) - np.asarray(ref.camera.params)
            vi = np.flatnonzero(np.diag(intr_cov[c]) > 0)
            groups.append(("intrinsics", 0, [ref.camera.param_names[i] for i in vi], d[vi],
                           sig.params[vi], np.diag(intr_cov[c])[vi]))
        if rig_cov[c] is not None:
            cur = rig.cameras[c].cam_from_rig
            e = so3_log(cur.rotation_matrix @ ref.cam_from_rig.rotation_matrix.T)
            J = np.zeros((6, 6))
            J[:3, :3] = so3_left_jacobian_inverse(e)
            J[3:, :3] = -skew(np.asarray(cur.translation))
            J[3:, 3:] = np.eye(3)
            d = np.r_[e, np.asarray(cur.translation) - np.asarray(ref.cam_from_rig.translation)]
            groups.append(("cam_from_rig", 1, ["rx", "ry", "rz", "tx", "ty", "tz"], d,
                           np.r_[sig.rotation, sig.translation], np.diag(J @ rig_cov[c] @ J.T)))
        for name, g, names, d, sp, var in groups:
            known = ~np.isnan(sp)
            active = bool(prior.active[c][g])
            sp_, d_ = sp[known], d[known]
            post = s0 * np.sqrt(np.clip(var[known], 0.0, None))
            denom = np.sqrt(np.maximum(sp_ ** 2 - post ** 2, 1e-6 * sp_ ** 2)) if active \
                else np.sqrt(sp_ ** 2 + post ** 2)
            w = d_ / denom
            entry[name] = {
                "params": [n for n, k in zip(names, known) if k],
                "change": d_.tolist(), "sigma_prior": sp_.tolist(), "sigma_post": post.tolist(),
                "change_over_sigma_prior": (d_ / sp_).tolist(),
                "change_over_sigma_post": (d_ / np.maximum(post, 1e-300)).tolist(),
                "w": w.tolist(), "max_abs_w": float(np.max(np.abs(w))) if w.size else 0.0,
                "prior": "applied" if active else "dropped (flagged)"}
    return out
