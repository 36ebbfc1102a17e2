"""Trajectory errors: ATE, RPE and per-keyframe deviations between two solutions.

Poses enter as mvba stores them, ``rig_from_world`` rotations (K, 3, 3) and translations (K, 3);
errors are stated for ``world_from_rig`` (rig centres ``c = -R^T t`` and orientations ``R^T``),
as in the TUM / evo conventions. Rotation angles are given in gon (400 gon = 360 deg) where the
paper does (Schneider et al. 2013, Fig. 19), and in degrees for RPE.
"""
from __future__ import annotations

import numpy as np

from mvba.evaluation.alignment import align_positions
from mvba.geometry import GON_PER_RAD

__all__ = ["GON_PER_RAD", "centres", "rotation_angle", "rotation_log", "ate", "rpe",
           "deviations", "position_sigma", "summarize", "evo_trajectory", "evo_errors",
           "evo_of_model", "EVO_MAX_DIFF_S"]

EVO_MAX_DIFF_S = 0.01       # evo's default --t_max_diff for associating stamps (seconds)


def centres(R_rw: np.ndarray, t_rw: np.ndarray) -> np.ndarray:
    """Rig centres in the world (K, 3) from rig_from_world (K,3,3), (K,3)."""
    return -np.einsum("kji,kj->ki", np.asarray(R_rw, float), np.asarray(t_rw, float))


def rotation_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (K, 3) of rotation matrices (K, 3, 3) (`mvba.geometry.so3_log`)."""
    from mvba.geometry import so3_log

    return so3_log(np.asarray(R, float).reshape(-1, 3, 3))


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angles (K,) in rad of rotation matrices (K, 3, 3) (`mvba.geometry.rotation_angle`)."""
    from mvba.geometry import rotation_angle as angle

    return angle(np.asarray(R, float).reshape(-1, 3, 3))


def _stats(err: np.ndarray) -> dict:
    err = np.asarray(err, float)
    if err.size == 0:
        return {"n": 0, "rmse": None, "mean": None, "median": None, "max": None}
    return {"n": int(err.size), "rmse": float(np.sqrt(np.mean(err ** 2))),
            "mean": float(np.mean(err)), "median": float(np.median(err)),
            "max": float(np.max(err))}


def ate(est_centres, ref_centres, align: str = "se3") -> dict:
    """Absolute trajectory error of rig centres (N, 3) vs reference (N, 3), metres.

    `align`: 'se3' (rigid, Umeyama), 'sim3' (with scale) or 'none'. Returns rmse, mean, median,
    max of the per-frame position error after alignment, the alignment itself and its scale.
    """
    est = np.asarray(est_centres, float).reshape(-1, 3)
    ref = np.asarray(ref_centres, float).reshape(-1, 3)
    sim = align_positions(est, ref, align)
    err = np.linalg.norm(sim.apply(est) - ref, axis=1)
    out = _stats(err)
    out.update(align=align, alignment=sim.to_dict(), scale=float(sim.scale))
    return out


def rpe(est_R_rw, est_t_rw, ref_R_rw, ref_t_rw, delta: int = 1,
        scale: float = 1.0) -> dict:
    """Relative pose error over pairs (i, i + delta) of consecutive entries (evo's RPE).

    E_i = (Q_i^-1 Q_{i+d})^-1 (P_i^-1 P_{i+d}) with P, Q world_from_rig of estimate and
    reference; the estimate's translations are multiplied by `scale` first (a Sim(3) alignment's
    scale; RPE is invariant to the rest). Returns translation (m) and rotation (deg) statistics.
    """
    eR = np.asarray(est_R_rw, float); et = np.asarray(est_t_rw, float) * scale
    rR = np.asarray(ref_R_rw, float); rt = np.asarray(ref_t_rw, float)
    n = len(eR)
    if n <= delta:
        return {"delta": delta, "translation": _stats([]), "rotation_deg": _stats([])}
    i, j = np.arange(n - delta), np.arange(delta, n)
    # relative motion rig_i_from_rig_j = rig_i_from_world @ world_from_rig_j
    def rel(R, t):
        Rij = R[i] @ np.swapaxes(R[j], 1, 2)
        tij = t[i] - np.einsum("kab,kb->ka", Rij, t[j])
        return Rij, tij
    eRij, etij = rel(eR, et)
    rRij, rtij = rel(rR, rt)
    # E = inv(ref_rel) @ est_rel
    ER = np.swapaxes(rRij, 1, 2) @ eRij
    Et = np.einsum("kba,kb->ka", rRij, etij - rtij)
    return {"delta": delta, "translation": _stats(np.linalg.norm(Et, axis=1)),
            "rotation_deg": _stats(np.degrees(rotation_angle(ER)))}


def position_sigma(R_rw: np.ndarray, pose_cov: np.ndarray) -> np.ndarray:
    """(K, 3) standard deviations of world rig centres from pose covariances (K, 6, 6).

    pose_cov is the covariance of ``xi = [omega, v]`` with ``rig_from_world' = exp(xi) @
    rig_from_world``; to first order the centre moves by ``-R^T v``, so
    ``Cov(c) = R^T Cov(v) R``.
    """
    R = np.asarray(R_rw, float)
    Cvv = np.asarray(pose_cov, float)[:, 3:, 3:]
    Cc = np.swapaxes(R, 1, 2) @ Cvv @ R
    return np.sqrt(np.clip(np.diagonal(Cc, axis1=1, axis2=2), 0.0, None))


def deviations(R_a, t_a, R_b, t_b, pose_cov_b=None) -> dict:
    """Per-entry deviations of solution a from solution b (same datum; no alignment).

    Returns arrays: ``dx, dy, dz`` (m) of the rig centre ``c_a - c_b`` in world axes,
    ``angle_gon`` the angle of the relative rotation ``R_a R_b^T``; with `pose_cov_b` (K,6,6)
    also their standard deviations (``sigma_x .. sigma_z``; ``sigma_angle_gon`` =
    sqrt(trace Cov(omega)), the RMS of the angle |omega| the covariance predicts) and the
    normalised deviations ``*_norm`` = deviation / sigma (each with RMS 1 when the covariance
    is right).
    """
    R_a = np.asarray(R_a, float); R_b = np.asarray(R_b, float)
    d = centres(R_a, t_a) - centres(R_b, t_b)
    dR = R_a @ np.swapaxes(R_b, 1, 2)
    omega = rotation_log(dR) if len(dR) else np.zeros((0, 3))
    ang = np.linalg.norm(omega, axis=1)
    out = {"dx": d[:, 0], "dy": d[:, 1], "dz": d[:, 2], "angle_gon": ang * GON_PER_RAD}
    if pose_cov_b is not None:
        cov = np.asarray(pose_cov_b, float)
        sig = position_sigma(R_b, cov)
        s_ang = np.sqrt(np.clip(np.trace(cov[:, :3, :3], axis1=1, axis2=2), 0.0, None))
        with np.errstate(divide="ignore", invalid="ignore"):
            for k, axis in enumerate("xyz"):
                out[f"sigma_{axis}"] = sig[:, k]
                out[f"d{axis}_norm"] = d[:, k] / sig[:, k]
            out["sigma_angle_gon"] = s_ang * GON_PER_RAD
            out["angle_norm"] = ang / s_ang
    return out


def summarize(dev: dict) -> dict:
    """Max |.| and RMS of each deviation array (finite entries), as plain floats."""
    out = {}
    for key, arr in dev.items():
        if key.startswith("sigma_"):
            continue
        a = np.asarray(arr, float)
        a = a[np.isfinite(a)]
        out[key] = {"max_abs": float(np.max(np.abs(a))) if a.size else None,
                    "rms": float(np.sqrt(np.mean(a ** 2))) if a.size else None,
                    "n": int(a.size)}
    return out


def evo_trajectory(timestamps: np.ndarray, R_rw: np.ndarray, t_rw: np.ndarray):
    """An `evo.core.trajectory.PoseTrajectory3D` of world_from_rig poses (what trajectory.txt
    holds) from rig_from_world rotations (K, 3, 3), translations (K, 3) and times (K,) s."""
    from evo.core.trajectory import PoseTrajectory3D

    from mvba.geometry import matrix_to_quat

    R_wr = np.swapaxes(np.asarray(R_rw, float), 1, 2)
    return PoseTrajectory3D(positions_xyz=centres(R_rw, t_rw),
                            orientations_quat_wxyz=matrix_to_quat(R_wr),
                            timestamps=np.asarray(timestamps, float))


def evo_errors(est, groundtruth, correct_scale: bool = False,
               max_diff: float = EVO_MAX_DIFF_S) -> dict:
    """APE and RPE computed by evo itself (`evo.core.metrics`), as a user gets them from
    ``evo_ape tum GT EST -a [-s] -r trans_part|angle_deg`` and ``evo_rpe tum GT EST [-a -s]
    -r trans_part|angle_deg --delta 1 --delta_unit f``: `est` a PoseTrajectory3D (or a TUM
    file), `groundtruth` a TUM file (or a PoseTrajectory3D); stamps associated within
    `max_diff` s; Umeyama SE(3) alignment of the positions (Sim(3) with `correct_scale`).
    Returns {"ape": {"trans_m", "angle_deg"}, "rpe": {...}, "pairs", "commands"}, each with
    evo's rmse, mean, median, max, std. APE's rotation is the angle of
    ``Q_i^-1 S P_i`` after the position alignment S (not the orientation-aligned one)."""
    import copy

    from evo.core import metrics, sync
    from evo.tools import file_interface

    def load(x):
        return file_interface.read_tum_trajectory_file(str(x)) if not hasattr(x, "poses_se3") \
            else copy.deepcopy(x)

    ref, est = sync.associate_trajectories(load(groundtruth), load(est),
                                         max_diff=max_diff)
    out = {"pairs": int(ref.num_poses), "max_diff_s": max_diff,
           "align": "sim3" if correct_scale else "se3"}
    if ref.num_poses < 3:
        return {**out, "status": f"only {ref.num_poses} poses associated"}
    rel = {"trans_m": metrics.PoseRelation.translation_part,
           "angle_deg": metrics.PoseRelation.rotation_angle_deg}
    # RPE with -a -s: evo aligns before the relative errors (SE(3) alignment changes nothing)
    aligned = copy.deepcopy(est)
    aligned.align(ref, correct_scale=correct_scale)
    for name, metric in (("ape", metrics.APE), ("rpe", metrics.RPE)):
        out[name] = {}
        for key, relation in rel.items():
            m = metric(relation) if name == "ape" else metric(
                relation, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
            m.process_data((ref, aligned))
            out[name][key] = {k: float(v) for k, v in m.get_all_statistics().items()
                              if k in ("rmse", "mean", "median", "max", "std")}
    flags = "-a -s" if correct_scale else "-a"
    out["commands"] = [f"evo_ape tum GT EST {flags} -r {r}" for r in ("trans_part", "angle_deg")]
    out["commands"] += [f"evo_rpe tum GT EST {flags} -r {r} --delta 1 --delta_unit f"
                        for r in ("trans_part", "angle_deg")]
    out["status"] = "ok"
    return out


EVO_NOTE = ("computed by evo on trajectory.txt's poses (world_from_rig of every registered frame "
            "set) and the ground truth file, as the commands say; APE angle_deg is the angle of "
            "Q_i^-1 S P_i after the Umeyama alignment S of the positions, so it holds S's "
            "rotation error (large on a short straight path); rotation_rmse_gon above is "
            "mvba's: after the orientation alignment, in gon")


def evo_of_model(model, groundtruth, scale_arbitrary: bool) -> dict:
    """report.json's `evaluation.evo`: `evo_errors` of a SparseModel's registered poses (what
    trajectory.txt holds) against the TUM file `groundtruth` (None: not available)."""
    if groundtruth is None:
        return {"status": "no ground truth file"}
    reg = np.asarray(model.registered, bool)
    est = evo_trajectory(model.timestamps[reg], model.rig_from_world_R[reg],
                         model.rig_from_world_t[reg])
    from evo import EvoException

    try:
        out = evo_errors(est, groundtruth, correct_scale=scale_arbitrary)
    except EvoException as e:       # a file mvba reads that evo does not: say so, go on
        return {"status": f"evo cannot compute it: {str(e).splitlines()[0]}"}
    return {**out, "note": EVO_NOTE}
