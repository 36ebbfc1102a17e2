"""GNSS/INS priors in compare-batch's calibrating Ceres batch (`mvba.ba.colmap_batch`).

A workspace reconstructed with `gnss:` priors (its model in the local ENU frame of the first
fix: model.npz's meta has ``enu_origin`` and the reconstruct config's ``gnss.path``) is
adjusted by the batch with the same priors the incremental solver used, and **no frame set
held**: the datum comes from the priors, the scale from the stereo baseline (the scale
camera's cam_from_rig held) and the priors. Every GNSS epoch of gnss.csv (fix and INS
attitude) between registered frame sets (`GnssPriorConfig`: time offset; `mvba.geo.priors.
GnssEpochs`) is carried to the handed-over frame set at or before it through the incremental
poses interpolated to the epoch and checked there (`reject_k` sigma: rejected and listed), the
rest combined into one prior of each kind per frame set (`mvba.geo.adjust.carry_to_keyframes`;
the attitudes with the carrying rotation's error), under a Huber loss at `huber_k` sigma
(`GnssPriorCost`, `AttitudePriorCost`, weighted by the a-priori pixel sigma s0 so that they
share the reprojections' units). The numpy covariance gets the same rows
(`add_to_linearization`), so the pose sigmas are absolute, in ENU.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvba.errors import InputError, MvbaError

__all__ = ["BatchGnssPriors", "batch_gnss_priors", "workspace_gnss_config", "truth_enu_frame",
           "absolute_errors"]


def workspace_gnss_config(model):
    """The `GnssPriorConfig` a georeferenced model was reconstructed with (meta ``config``'s
    ``gnss`` with a path and an ``enu_origin``), else None."""
    from mvba.config import load_config
    from mvba.geo.incremental import GnssPriorConfig

    meta = model.meta or {}
    g = (meta.get("config") or {}).get("gnss") or {}
    if not g.get("path") or not meta.get("enu_origin"):
        return None
    known = {k: v for k, v in g.items() if k in GnssPriorConfig.__dataclass_fields__}
    return load_config(GnssPriorConfig, known, "model.npz's reconstruct config (gnss)")


@dataclass
class BatchGnssPriors:
    """The priors of the batch: per handed-over frame set one combined fix and attitude."""
    frame: object                  # LocalTangentFrame of the model's ENU world
    antenna_in_rig: np.ndarray     # (3,) lever arm, m
    fixes: dict                    # frame -> (enu (3,), sigma (3,)) combined
    attitudes: dict                # frame -> (enu_from_rig (3, 3), sigma rad) combined
    huber_k: float
    reject_k: float
    s0: float                      # px: the priors' weight (a-priori pixel sigma)
    fixes_used: int                # GNSS epochs whose fix entered
    fixes_rejected: list           # the frame set at or before each rejected epoch
    attitudes_used: int
    attitudes_rejected: list
    path: str

    @property
    def observations(self) -> int:
        """Residuals the priors add to the problem (3 per prior)."""
        return 3 * (len(self.fixes) + len(self.attitudes))

    def add_to(self, prob) -> None:
        """Their residual blocks in a `_CeresProblem` (`mvba.geo.adjust.add_gnss_priors`)."""
        from mvba.geo.adjust import add_gnss_priors

        add_gnss_priors(prob, prob.model, prob.handover, self.fixes, self.antenna_in_rig,
                        self.attitudes, self.huber_k, self.s0)

    def terms(self, model, frame_col: np.ndarray):
        """Whitened prior rows at `model`'s poses for the frames with a column in
        `frame_col` (F,): list of (column, J (3, 6) in mvba's [omega, v] left tangent of
        rig_from_world, r (3,)), Huber's sqrt(rho') applied as Ceres does; and their cost
        0.5 sum rho. Position: ``p = R^T (a - t)``, ``dp = R^T [a]x omega - R^T v``;
        attitude: ``r = log(obs^T R^T)``, ``dr = -Jr^-1(r) omega``."""
        from mvba.estimation.robust import squared_loss
        from mvba.geometry import skew, so3_log, so3_right_jacobian_inverse

        out, cost = [], 0.0
        a = self.antenna_in_rig
        rows = []
        for f, (g, sig) in self.fixes.items():
            R, t = model.rig_from_world_R[f], model.rig_from_world_t[f]
            w = self.s0 / np.asarray(sig)
            rows.append((f, w * (R.T @ (a - t) - g),
                         w[:, None] * np.c_[R.T @ skew(a), -R.T]))
        for f, (obs, sig) in self.attitudes.items():
            R = model.rig_from_world_R[f]
            r = so3_log(obs.T @ R.T)
            w = self.s0 / sig
            rows.append((f, w * r, np.c_[-w * so3_right_jacobian_inverse(r), np.zeros((3, 3))]))
        for f, r, J in rows:
            rho, rho1 = squared_loss(np.array(r @ r), "huber", self.huber_k * self.s0)
            cost += 0.5 * float(rho)
            if frame_col[f] >= 0:
                sq = math.sqrt(float(rho1))
                out.append((int(frame_col[f]), sq * J, sq * r))
        return out, cost

    def add_to_linearization(self, lin, model) -> None:
        """Add the rows' ``J^T J`` to ``lin.S``, ``J^T r`` to ``lin.g`` and their cost to
        ``lin.cost`` (in place; the priors involve no point: the back-substitution is the
        same)."""
        rows, cost = self.terms(model, lin.frame_col)
        for c, J, r in rows:
            lin.S[c:c + 6, c:c + 6] += J.T @ J
            if lin.g is not None:
                lin.g[c:c + 6] += J.T @ r
        lin.cost += cost

    def report(self, rig_from_world_R: np.ndarray, rig_from_world_t: np.ndarray) -> dict:
        """comparison.json's ``georeference`` of a batch: what entered, the residuals at the
        solution's poses (F, 3, 3), (F, 3) and the priors beyond `reject_k` sigma there."""
        from mvba.geo.priors import antenna_positions
        from mvba.geometry import so3_log

        fr = np.array(sorted(self.fixes), np.int64)
        out = {"georeferenced": True, "world_frame": self.frame.world_frame_name(),
               "enu_origin": self.frame.to_dict(), "gnss_path": self.path,
               "antenna_in_rig_m": self.antenna_in_rig.tolist(),
               "gauge": "GNSS priors (no frame set held) + the scale camera's baseline",
               "huber_k": self.huber_k, "reject_k": self.reject_k,
               "position_priors": int(len(fr)), "fixes_used": self.fixes_used,
               "fixes_rejected": len(self.fixes_rejected),
               "fixes_rejected_frames": self.fixes_rejected[:1000],
               "attitude_priors": len(self.attitudes), "attitudes_used": self.attitudes_used,
               "attitudes_rejected": len(self.attitudes_rejected),
               "attitudes_rejected_frames": self.attitudes_rejected[:1000]}
        if len(fr):
            ant = antenna_positions(rig_from_world_R[fr], rig_from_world_t[fr],
                                    self.antenna_in_rig)
            g = np.array([self.fixes[f][0] for f in fr.tolist()])
            s = np.array([self.fixes[f][1] for f in fr.tolist()])
            n = np.linalg.norm((ant - g) / s, axis=1) / np.sqrt(3)
            out["position_residual_rms_m"] = float(np.sqrt(np.mean(np.sum((ant - g) ** 2, 1))))
            out["position_priors_beyond_reject_k"] = int(np.count_nonzero(n > self.reject_k))
        if self.attitudes:
            fa = sorted(self.attitudes)
            ang = [np.linalg.norm(so3_log(self.attitudes[f][0].T @ rig_from_world_R[f].T))
                   for f in fa]
            out["attitude_residual_rms_deg"] = float(np.degrees(np.sqrt(np.mean(np.square(ang)))))
        return out


def batch_gnss_priors(model, frames: np.ndarray, s0: float) -> BatchGnssPriors | None:
    """The priors of a georeferenced model (`workspace_gnss_config`) on the handed-over
    frame sets `frames` (increasing), weighted by `s0` px; None for a model without.
    `InputError` (one line) when the fixes file is gone or is not of the model's ENU frame."""
    from mvba.geo.adjust import carry_to_keyframes
    from mvba.geo.frames import LocalTangentFrame
    from mvba.geo.gnss import read_gnss

    cfg = workspace_gnss_config(model)
    if cfg is None:
        return None
    path = Path(cfg.path)
    if not path.is_file():
        raise InputError(f"{path}: not found; the workspace was reconstructed with these GNSS "
                         "fixes as priors (gnss.path), the Ceres batch needs them: restore "
                         "the file, or set ceres.gnss_priors: false to hold a keyframe")
    track = read_gnss(path)
    o = model.meta["enu_origin"]
    frame = LocalTangentFrame(o["lat_deg"], o["lon_deg"], o["height_m"])
    f0 = track.frame
    if (abs(f0.lat_deg - frame.lat_deg) > 1e-9 or abs(f0.lon_deg - frame.lon_deg) > 1e-9
            or abs(f0.height_m - frame.height_m) > 1e-4):
        raise InputError(f"{path}: its first fix ({track.frame.world_frame_name()}) is not the "
                         f"origin of the model's ENU frame ({frame.world_frame_name()}): the "
                         "file changed since reconstruct; restore it or re-run reconstruct")
    epochs = _batch_epochs(model, track, cfg, np.asarray(frames, np.int64))
    antenna = np.asarray(cfg.antenna_in_rig, float)
    fixes, attitudes, bad_fix, bad_att = carry_to_keyframes(
        model, np.asarray(frames, np.int64), epochs, antenna, cfg.reject_k)
    at = epochs.frame
    return BatchGnssPriors(frame, antenna, fixes, attitudes or {}, float(cfg.huber_k),
                           float(cfg.reject_k), float(s0), epochs.fixes - len(bad_fix),
                           at[bad_fix].tolist(), epochs.attitudes - len(bad_att),
                           at[bad_att].tolist(), str(path))


def _batch_epochs(model, track, cfg, frames: np.ndarray):
    """The GNSS epochs the batch's priors come from: with `all_fixes` every epoch between
    registered frame sets (`GnssEpochs.of_track`), else the fixes interpolated at the
    handed-over frame sets `frames` (the keyframes' own, as reconstruct took them)."""
    from mvba.geo.priors import GnssEpochs

    reg = np.asarray(model.registered, bool)
    if cfg.all_fixes:
        return GnssEpochs.of_track(track, model.timestamps, cfg.time_offset_s,
                                   cfg.use_attitude).placed(reg)
    ts = model.timestamps
    gap = cfg.max_gap_s if cfg.max_gap_s is not None else \
        2.5 * float(np.median(np.diff(track.timestamps)))
    enu, sigma, valid = track.at(ts, gap, cfg.time_offset_s)
    att, att_sigma, att_valid = track.attitude_at(ts, gap, cfg.time_offset_s)
    fr = np.intersect1d(np.flatnonzero(reg & valid), frames)
    fa = np.intersect1d(np.flatnonzero(reg & att_valid), frames) if cfg.use_attitude else \
        np.zeros(0, np.int64)
    atts = {int(f): (att[f], float(att_sigma[f])) for f in fa.tolist()}
    return GnssEpochs.at_frames(fr, enu[fr], sigma[fr], atts or None)


def truth_enu_frame(sequence_dir):
    """The LocalTangentFrame of a simulated sequence's ground-truth world (`mvba simulate`
    with `gnss:` takes its world as ENU at ``gnss.origin``: truth/simulate.yaml), else None."""
    from mvba.config import read_yaml
    from mvba.geo.frames import LocalTangentFrame

    p = Path(sequence_dir) / "truth" / "simulate.yaml" if sequence_dir is not None else None
    if p is None or not p.is_file():
        return None
    try:
        g = (read_yaml(p) or {}).get("gnss") or {}
        return LocalTangentFrame(*map(float, g["origin"])) if g.get("enabled") else None
    except (KeyError, TypeError, ValueError, MvbaError):
        return None


def absolute_errors(model_frame, truth_frame, R, t, R_gt, t_gt) -> dict:
    """Errors of rig_from_world poses (K, 3, 3), (K, 3) in the ENU frame `model_frame`
    against the truth's in the ENU frame `truth_frame` (both LocalTangentFrame; the truth
    moved rigidly into the model's frame, no alignment to the estimate): rig centres (m) and
    rotation angles (deg), RMS and max over the poses both have."""
    from mvba.evaluation.alignment import umeyama
    from mvba.geometry import so3_log

    probe = np.array([[0.0, 0, 0], [100, 0, 0], [0, 100, 0], [0, 0, 100]])
    T = umeyama(probe, model_frame.enu_from_crs(truth_frame.crs_from_enu(probe)),
                with_scale=False)                           # exact: both rigid to ECEF
    ok = np.all(np.isfinite(t), axis=1) & np.all(np.isfinite(t_gt), axis=1)
    if ok.sum() == 0:
        return {"status": "not available", "reason": "no pose in common with the truth"}
    c = -np.einsum("kba,kb->ka", R[ok], t[ok])
    c_gt = T.apply(-np.einsum("kba,kb->ka", R_gt[ok], t_gt[ok]))
    e = np.linalg.norm(c - c_gt, axis=1)
    ang = np.degrees(np.linalg.norm(so3_log(R[ok] @ T.R @ np.swapaxes(R_gt[ok], 1, 2)), axis=1))
    return {"status": "ok", "n": int(ok.sum()), "alignment": "none (truth in the model's ENU)",
            "position_rms_m": float(np.sqrt(np.mean(e ** 2))), "position_max_m": float(e.max()),
            "rotation_rms_deg": float(np.sqrt(np.mean(ang ** 2))),
            "rotation_max_deg": float(ang.max())}
