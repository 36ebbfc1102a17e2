"""JSON exports of a sparse model: poses, finite points, points at infinity, with uncertainty.

Quaternions are ``[w, x, y, z]`` (mvba's order), poses ``rig_from_world`` plus the rig centre in
the world. Uncertainties are propagated from the model's covariances where it has them:

- frame sets: ``sigma_position_m`` (x, y, z of the rig centre, world axes) and
  ``sigma_rotation_gon`` (the three components of the left perturbation omega, rig axes);
- finite points: ``sigma_m`` (x, y, z), from the S^3 reduced-coordinate covariance
  ``Cov(X) = J(X) C J(X)^T`` through ``d(X0 / Xh) / dX``;
- points at infinity (``Xh ~ 0``): ``direction`` (unit, world), ``sigma_direction_mrad`` (per
  tangent axis: sqrt(trace/2) of the direction covariance) and ``sigma_inverse_distance_per_m``
  (the std of ``Xh / |X0|``, 0 for the estimate) with ``min_distance_3sigma_m = 1 / (3 sigma)``,
  the distance the point is beyond at 3 sigma.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from mvba.geometry import GON_PER_RAD, matrix_to_quat, null_space

__all__ = ["model_to_json_dict", "points_at_infinity_dict", "write_model_json",
           "write_points_at_infinity_json", "point_uncertainties"]

JSON_FORMAT = "mvba-sparse-json"
JSON_VERSION = 1


def _f(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _l(a) -> list:
    return [_f(v) for v in np.asarray(a, float).ravel()]


def point_uncertainties(model) -> dict[str, np.ndarray]:
    """Per point (NaN where unknown): ``sigma_xyz`` (P,3) for finite points, and for points at
    infinity ``sigma_dir`` (P,) rad per tangent axis and ``sigma_rho`` (P,) 1/m."""
    X = np.asarray(model.points, float)
    P = len(X)
    out = {"sigma_xyz": np.full((P, 3), np.nan), "sigma_dir": np.full(P, np.nan),
           "sigma_rho": np.full(P, np.nan)}
    if model.point_cov is None or P == 0:
        return out
    C = np.asarray(model.point_cov, float)
    ok = np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(C), axis=(1, 2))
    if not np.any(ok):
        return out
    J = null_space(X[ok])                                  # (n,4,3)
    S = J @ C[ok] @ np.swapaxes(J, 1, 2)                   # (n,4,4) covariance of X
    Xo = X[ok]
    inf = model.at_infinity()[ok]
    idx = np.flatnonzero(ok)
    # finite: G = d(X0/Xh)/dX = [I/Xh, -X0/Xh^2]
    fin = ~inf
    if np.any(fin):
        xh = Xo[fin, 3]
        G = np.zeros((fin.sum(), 3, 4))
        G[:, :, :3] = np.eye(3) / xh[:, None, None]
        G[:, :, 3] = -Xo[fin, :3] / (xh ** 2)[:, None]
        Ce = G @ S[fin] @ np.swapaxes(G, 1, 2)
        out["sigma_xyz"][idx[fin]] = np.sqrt(np.clip(np.diagonal(Ce, axis1=1, axis2=2), 0, None))
    if np.any(inf):
        x0 = Xo[inf, :3]
        n0 = np.linalg.norm(x0, axis=1)
        d = x0 / n0[:, None]
        Pm = (np.eye(3) - d[:, :, None] * d[:, None, :]) / n0[:, None, None]
        Cd = Pm @ S[inf][:, :3, :3] @ np.swapaxes(Pm, 1, 2)
        out["sigma_dir"][idx[inf]] = np.sqrt(np.clip(np.trace(Cd, axis1=1, axis2=2) / 2, 0,
                                                     None))
        out["sigma_rho"][idx[inf]] = np.sqrt(np.clip(S[inf][:, 3, 3], 0, None)) / n0
    return out


def _pose_sigmas(model) -> tuple[np.ndarray, np.ndarray]:
    F = model.num_frames
    sp = np.full((F, 3), np.nan)
    sr = np.full((F, 3), np.nan)
    if model.pose_cov is None:
        return sp, sr
    from mvba.evaluation.metrics import position_sigma

    cov = np.asarray(model.pose_cov, float)
    ok = model.registered & np.all(np.isfinite(cov), axis=(1, 2))
    if np.any(ok):
        sp[ok] = position_sigma(model.rig_from_world_R[ok], cov[ok])
        sr[ok] = np.sqrt(np.clip(np.diagonal(cov[ok][:, :3, :3], axis1=1, axis2=2), 0, None))
    return sp, sr


def points_at_infinity_dict(model) -> dict:
    """The ``points_at_infinity.json`` content (docs/formats.md §5): directions and uncertainty."""
    unc = point_uncertainties(model)
    inf = np.flatnonzero(model.at_infinity() & np.all(np.isfinite(model.points), axis=1))
    items = []
    for p in inf:
        x0 = model.points[p, :3]
        d = x0 / np.linalg.norm(x0)
        s_rho = unc["sigma_rho"][p]
        items.append({
            "id": int(model.point_ids[p]),
            "direction": _l(d),
            "sigma_direction_mrad": _f(unc["sigma_dir"][p] * 1e3),
            "sigma_inverse_distance_per_m": _f(s_rho),
            "min_distance_3sigma_m": _f(1.0 / (3.0 * s_rho)) if np.isfinite(s_rho) and s_rho > 0
            else None,
        })
    return {"format": JSON_FORMAT + "-points-at-infinity", "version": JSON_VERSION,
            "frame": "world", "count": len(items), "points_at_infinity": items}


def model_to_json_dict(model) -> dict:
    """Poses, finite points and points at infinity of a model, with uncertainty (module doc)."""
    sp, sr = _pose_sigmas(model)
    kf = set(int(k) for k in model.keyframes)
    reg = model.registered
    pos = model.world_from_rig_positions()
    frames = []
    for f in range(model.num_frames):
        e = {"index": f, "name": model.frame_names[f], "timestamp": _f(model.timestamps[f]),
             "keyframe": f in kf, "registered": bool(reg[f])}
        if reg[f]:
            e["rig_from_world"] = {"rotation_wxyz": _l(matrix_to_quat(model.rig_from_world_R[f])),
                                   "translation": _l(model.rig_from_world_t[f])}
            e["world_position"] = _l(pos[f])
            if np.all(np.isfinite(sp[f])):
                e["sigma_position_m"] = _l(sp[f])
                e["sigma_rotation_gon"] = _l(sr[f] * GON_PER_RAD)
        frames.append(e)
    unc = point_uncertainties(model)
    X = model.points
    fin = np.flatnonzero(~model.at_infinity() & np.all(np.isfinite(X), axis=1))
    pts = []
    for p in fin:
        e = {"id": int(model.point_ids[p]), "xyz": _l(X[p, :3] / X[p, 3])}
        if np.all(np.isfinite(unc["sigma_xyz"][p])):
            e["sigma_m"] = _l(unc["sigma_xyz"][p])
        pts.append(e)
    inf = points_at_infinity_dict(model)
    return {
        "format": JSON_FORMAT, "version": JSON_VERSION,
        "conventions": {
            "pose": "rig_from_world: x_rig = R x_world + t; quaternion [w, x, y, z]",
            "world_position": "rig centre in the world, metres",
            "sigma_rotation_gon": ("std of the left perturbation omega (rig axes); "
                                   "400 gon = 360 deg"),
            "pixels": "mvba convention: centre of the top-left pixel at (0, 0)",
        },
        "rig": model.rig.to_dict(),
        "counts": {"frames": model.num_frames, "registered": int(reg.sum()),
                   "keyframes": len(kf), "points": len(pts),
                   "points_at_infinity": inf["count"],
                   "observations": int(len(model.obs_frame))},
        "frames": frames,
        "points": pts,
        "points_at_infinity": inf["points_at_infinity"],
    }


def _dump(d: dict) -> str:
    return json.dumps(d, indent=1, allow_nan=False) + "\n"


def write_model_json(model, path: str | Path) -> Path:
    """Write `model_to_json_dict` atomically."""
    from mvba.io.atomic import atomic_write_text

    return atomic_write_text(path, _dump(model_to_json_dict(model)))


def write_points_at_infinity_json(model, path: str | Path) -> Path:
    """Write `points_at_infinity_dict` atomically."""
    from mvba.io.atomic import atomic_write_text

    return atomic_write_text(path, _dump(points_at_infinity_dict(model)))
