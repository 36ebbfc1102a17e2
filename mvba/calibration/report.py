"""calibration_report.json and the PNG plots of a calibration (residuals, coverage, view RMS)."""
from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from mvba.calibration.config import CalibrationConfig
from mvba.calibration.correlations import correlation_warning
from mvba.calibration.detect import Detections
from mvba.calibration.multiboard import BoardSet, with_extra_targets
from mvba.calibration.pipeline import CalibrationResult
from mvba.calibration.target import Target
from mvba.config import to_dict
from mvba.geometry import matrix_to_quat


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(a ** 2, axis=1)))) if len(a) else float("nan")


def view_table(result: CalibrationResult, det: Detections) -> list[dict]:
    """Per view (camera, frame) of the final adjustment: corners, RMS (px), widest angle."""
    o = result.obs
    F = len(det.frame_names)
    key = o.camera * F + result.obs_frame
    uniq, inv = np.unique(key, return_inverse=True)
    ss = np.bincount(inv, np.sum(result.pixel_residual ** 2, axis=1))
    cnt = np.bincount(inv)
    amax = np.full(len(uniq), -np.inf)
    np.maximum.at(amax, inv, result.ray_angle_deg)
    w = result.solution.robust_weight
    down = np.bincount(inv, (w < 0.999).astype(float))
    rows = []
    for i, k in enumerate(uniq):
        c, f = divmod(int(k), F)
        rows.append({"camera": det.camera_names[c], "frame": det.frame_names[f],
                     "corners": int(cnt[i]), "rms_px": float(np.sqrt(ss[i] / cnt[i])),
                     "max_ray_angle_deg": float(amax[i]),
                     "corners_downweighted": int(down[i])})
    return rows


def correlated_pairs(names: list[str], cov: np.ndarray, threshold: float) -> list[dict]:
    """Parameter pairs with |correlation| > threshold, strongest first."""
    if cov is None or not len(cov):
        return []
    sd = np.sqrt(np.maximum(np.diag(cov), 0))
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = cov / np.outer(sd, sd)
    out = []
    iu = np.triu_indices(len(names), 1)
    for i, j in zip(*iu):
        if np.isfinite(rho[i, j]) and abs(rho[i, j]) > threshold:
            out.append({"a": names[i], "b": names[j], "rho": float(rho[i, j])})
    out.sort(key=lambda d: -abs(d["rho"]))
    return out


def board_table(result: CalibrationResult, boards: BoardSet, sd: np.ndarray,
                pindex: dict) -> list[dict]:
    """Per board of a calibration room: its description, board0_from_board (rotation wxyz,
    translation in metres) with sigma (degrees about the board-0 axes, mm) and its corners used."""
    st = result.state
    bidx = result.obs.board_index()
    out = []
    for b, t in enumerate(boards.targets):
        entry = {"board": b, "target": t.describe(), "source": t.source,
                 "corners_used": int(np.sum(bidx == b))}
        if st.sub_R is not None:
            entry["board0_from_board"] = {
                "rotation_wxyz": [float(v) for v in matrix_to_quat(st.sub_R[b])],
                "translation": [float(v) for v in st.sub_t[b]]}
            k = pindex.get(f"board{b}.board0_from_board.rx")
            if k is not None:
                entry["board0_from_board"]["sigma_rotation_deg"] = [
                    float(math.degrees(v)) for v in sd[k:k + 3]]
                entry["board0_from_board"]["sigma_translation_mm"] = [
                    float(v * 1000) for v in sd[k + 3:k + 6]]
        out.append(entry)
    return out


def covariance_summary(sol) -> dict:
    """How the reported sigmas were computed, and their ratio to the white-noise sigmas
    (variance factor x (J^T W J)^-1) over the free global parameters."""
    out = {"model": sol.covariance_model}
    if sol.covariance is None or sol.covariance_white is None or not len(sol.covariance):
        return out
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.sqrt(np.diag(sol.covariance) / np.diag(sol.covariance_white))
    ratio = ratio[np.isfinite(ratio)]
    if len(ratio):
        out["sigma_over_white"] = {"median": float(np.median(ratio)),
                                   "min": float(ratio.min()), "max": float(ratio.max())}
    return out


def camera_table(result: CalibrationResult, det: Detections, views: list[dict],
                 sd: np.ndarray, pindex: dict) -> list[dict]:
    """calibration_report.json's `cameras`: per camera its parameters with sigma, cam_from_rig
    with sigma, RMS, images, views and corners used (`sd`: std of the free globals, `pindex`:
    their index by name)."""
    o = result.obs
    cameras = []
    for c, rc in enumerate(result.rig.cameras):
        sel = o.camera == c
        cam = rc.camera
        params = {n: float(v) for n, v in zip(cam.param_names, cam.params)}
        sig = {n: (float(sd[pindex[f"{rc.name}.{n}"]]) if f"{rc.name}.{n}" in pindex else 0.0)
               for n in cam.param_names}
        pose_sig = {}
        if f"{rc.name}.cam_from_rig.rx" in pindex:
            k = pindex[f"{rc.name}.cam_from_rig.rx"]
            pose_sig = {"sigma_rotation_deg": [float(math.degrees(v)) for v in sd[k:k + 3]],
                        "sigma_translation_mm": [float(v * 1000) for v in sd[k + 3:k + 6]]}
        else:
            pose_sig = {"sigma_rotation_deg": [0.0, 0.0, 0.0],
                        "sigma_translation_mm": [0.0, 0.0, 0.0], "fixed": True}
        n_views = sum(1 for v in views if v["camera"] == rc.name)
        ang = result.ray_angle_deg[sel]
        cameras.append({
            "name": rc.name, "model": cam.model_name,
            "image_size": [int(cam.width), int(cam.height)],
            "params": params, "sigma": sig,
            "max_ray_angle_deg": float(math.degrees(cam.max_ray_angle)),
            "cam_from_rig": {"rotation_wxyz": [float(v) for v in rc.cam_from_rig.rotation_wxyz],
                             "translation": [float(v) for v in rc.cam_from_rig.translation],
                             **pose_sig},
            "rms_px": _rms(result.pixel_residual[sel]),
            "images": int(det.images[c].sum()),
            "views_with_board": int(det.found[c].sum()),
            "views_used": n_views,
            "corners_used": int(sel.sum()),
            "corners_beyond_90deg": int(np.sum(ang > 90.0)),
            "corners_rejected": int(result.corners_rejected.get(rc.name, 0)),
            "max_corner_angle_deg": float(ang.max()) if len(ang) else None,
            "initialisation": result.initial.get("cameras", {}).get(rc.name, {}),
        })
    return cameras


def build_report(result: CalibrationResult, det: Detections, target: Target,
                 cfg: CalibrationConfig, images_dir: Path | None = None) -> dict:
    """The content of calibration_report.json (see docs/calibration.md)."""
    sol = result.solution
    names = det.camera_names
    o = result.obs
    cov = sol.covariance
    sd = np.sqrt(np.maximum(np.diag(cov), 0)) if cov is not None else np.zeros(0)
    pindex = {n: i for i, n in enumerate(sol.param_names)}
    views = view_table(result, det)
    cameras = camera_table(result, det, views, sd, pindex)
    not_found = [{"camera": names[c], "frame": det.frame_names[f], "reason": why}
                 for (c, f), why in sorted(det.status.items()) if not det.found[c, f]]
    corr = correlated_pairs(sol.param_names, cov, cfg.correlation_warning)
    warnings = list(result.warnings)
    weak = correlation_warning(corr, cfg.correlation_warning)   # harmless kinds: listed only
    if weak:
        warnings.append(weak)
    w = sol.robust_weight
    target = with_extra_targets(target, cfg.extra_targets)
    return {
        "images_dir": str(images_dir) if images_dir is not None else None,
        **({"boards": board_table(result, target, sd, pindex)}
           if isinstance(target, BoardSet) else {}),
        "target": {"type": target.type, "description": target.describe(),
                   "source": target.source, "square_size": target.square_size},
        "config": to_dict(cfg),
        "summary": {
            "cameras": len(names), "frames_used": int(len(result.frames)),
            "views_used": len(views), "corners_used": int(len(o)),
            "corners_beyond_90deg": int(np.sum(result.ray_angle_deg > 90.0)),
            "rms_px": _rms(result.pixel_residual),
            "rejected_views": len(result.rejected),
            "rejected_corners": int(sum(result.corners_rejected.values())),
        },
        "cameras": cameras,
        "adjustment": {
            "residual": "ray in the tangent plane of the observed ray, whitened by its "
                        f"propagated covariance ({cfg.weighting})",
            "observations": int(len(o)), "unknowns": int(sol_unknowns(result)),
            "iterations": int(sol.iterations), "converged": bool(sol.converged),
            "variance_factor": float(sol.variance_factor),
            "sigma0": float(math.sqrt(sol.variance_factor)),
            "pixel_sigma_prior": cfg.pixel_sigma,
            "corner_noise_px_estimate": float(cfg.pixel_sigma * math.sqrt(sol.variance_factor)),
            "robust_loss": cfg.loss,
            "downweighted_corners": int(np.sum(w < 0.999)),
            "covariance": covariance_summary(sol),
        },
        "correlations": corr,
        "views": views,
        "rejected_views": result.rejected,
        "board_not_found": not_found,
        "rig_initialisation": result.initial.get("rig_edges", []),
        **({"half_turns": result.initial["half_turns"]} if "half_turns" in result.initial
           else {}),
        "stereo_pairs": [[result.rig.cameras[a].name, result.rig.cameras[b].name]
                         for a, b in result.rig.stereo_pairs],
        "warnings": warnings,
        "timings_s": {k.replace("_s", ""): round(float(v), 3)
                      for k, v in result.timings.items()},
    }


def sol_unknowns(result: CalibrationResult) -> int:
    return len(result.solution.param_names) + 6 * len(result.frames)


# ---------------------------------------------------------------------------- plots
def _angle_curve(cam, angle_rad: float, n: int = 360) -> np.ndarray | None:
    """Pixels (n, 2) of the rays at `angle_rad` from the optical axis (None if outside)."""
    if angle_rad > cam.model_angle_limit + 1e-9:
        return None
    ph = np.linspace(0, 2 * np.pi, n)
    rays = np.stack([np.sin(angle_rad) * np.cos(ph), np.sin(angle_rad) * np.sin(ph),
                     np.full(n, np.cos(angle_rad))], axis=1)
    px, _ = cam.project(rays)
    return px


def _frame_axes(ax, cam, title: str):
    W, H = cam.width, cam.height
    from matplotlib.patches import Rectangle

    ax.add_patch(Rectangle((-0.5, -0.5), W, H, fill=False, ec="0.3", lw=1))
    c90 = _angle_curve(cam, math.pi / 2)
    if c90 is not None:
        ax.plot(c90[:, 0], c90[:, 1], "--", color="tab:orange", lw=1, label="90° off axis")
    cmax = _angle_curve(cam, cam.max_ray_angle)
    if cmax is not None:
        ax.plot(cmax[:, 0], cmax[:, 1], ":", color="0.4", lw=1,
                label=f"max ray angle {math.degrees(cam.max_ray_angle):.1f}°")
    ax.set_xlim(-0.05 * W, 1.05 * W)
    ax.set_ylim(1.05 * H, -0.05 * H)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.tick_params(labelsize=7)


def _nice(x: float) -> float:
    """The largest of 1, 2, 5 x 10^k not above x."""
    e = 10.0 ** math.floor(math.log10(x))
    return max(m * e for m in (1, 2, 5) if m * e <= x)


def _grid(n: int):
    cols = min(n, 2)
    rows = int(math.ceil(n / cols))
    return rows, cols


def _save(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def plot_residuals(result: CalibrationResult) -> bytes:
    """Residual vectors (magnified) over each camera's image, coloured by length."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    C = len(result.rig.cameras)
    rows, cols = _grid(C)
    fig, axes = plt.subplots(rows, cols, figsize=(6.2 * cols, 4.4 * rows), squeeze=False)
    o = result.obs
    for c, rc in enumerate(result.rig.cameras):
        ax = axes.flat[c]
        sel = o.camera == c
        px, res = o.pixel[sel], result.pixel_residual[sel]
        mag = np.linalg.norm(res, axis=1)
        p95 = float(np.percentile(mag, 95)) if len(mag) else 1.0
        scale = _nice(0.04 * rc.camera.width / max(p95, 1e-6))
        _frame_axes(ax, rc.camera, f"{rc.name}: residuals x{scale:g}, RMS "
                    f"{_rms(res):.3f} px, {sel.sum()} corners")
        q = ax.quiver(px[:, 0], px[:, 1], res[:, 0] * scale, res[:, 1] * scale, mag,
                      angles="xy", scale_units="xy", scale=1, cmap="viridis", width=0.0025,
                      clim=(0, max(p95, 1e-6)))
        fig.colorbar(q, ax=ax, fraction=0.035, pad=0.02).set_label("residual (px)", fontsize=8)
        ref_px = _nice(max(p95, 1e-6))        # reference arrow: a round length near the p95
        ax.quiverkey(q, 0.04, 0.05, ref_px * scale, f"= {ref_px:g} px residual (drawn x{scale:g})",
                     labelpos="E", coordinates="axes", color="k", fontproperties={"size": 7})
        ax.set_xlabel("x (px)", fontsize=7)
        ax.set_ylabel("y (px)", fontsize=7)
        ax.legend(loc="lower right", fontsize=7)
    for k in range(C, rows * cols):
        axes.flat[k].axis("off")
    fig.suptitle("Reprojection residuals (predicted - measured corner), image pixels; "
                 "source: calibration_report.json's adjustment", fontsize=11)
    fig.tight_layout()
    return _save(fig)


def plot_coverage(result: CalibrationResult) -> bytes:
    """Corner positions over each image, coloured by the angle of their ray from the axis."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    C = len(result.rig.cameras)
    rows, cols = _grid(C)
    fig, axes = plt.subplots(rows, cols, figsize=(6.2 * cols, 4.4 * rows), squeeze=False)
    o = result.obs
    vmax = max(100.0, float(result.ray_angle_deg.max()) if len(o) else 100.0)
    for c, rc in enumerate(result.rig.cameras):
        ax = axes.flat[c]
        sel = o.camera == c
        ang = result.ray_angle_deg[sel]
        # coverage of a 16 x 12 grid of image cells inside the valid field of view
        W, H = rc.camera.width, rc.camera.height
        gx = np.clip((o.pixel[sel, 0] / W * 16).astype(int), 0, 15)
        gy = np.clip((o.pixel[sel, 1] / H * 12).astype(int), 0, 11)
        cu, cv = np.meshgrid((np.arange(16) + 0.5) * W / 16, (np.arange(12) + 0.5) * H / 12)
        _, valid = rc.camera.unproject_with_validity(np.stack([cu, cv], -1).reshape(-1, 2))
        occupied = np.zeros(16 * 12, bool)
        occupied[gy * 16 + gx] = True
        cover = float(np.sum(occupied & valid) / max(valid.sum(), 1))
        _frame_axes(ax, rc.camera, f"{rc.name}: {sel.sum()} corners, {np.sum(ang > 90)} beyond "
                    f"90°, {100 * cover:.0f}% of FOV cells covered")
        sc = ax.scatter(o.pixel[sel, 0], o.pixel[sel, 1], c=ang, s=3, cmap="turbo", vmin=0,
                        vmax=vmax, linewidths=0)
        fig.colorbar(sc, ax=ax, fraction=0.035, pad=0.02).set_label("ray angle (deg)",
                                                                    fontsize=8)
        ax.legend(loc="lower right", fontsize=7)
    for k in range(C, rows * cols):
        axes.flat[k].axis("off")
    fig.suptitle("Coverage of the images by the corners used, image pixels; source: "
                 "calibration_report.json's adjustment", fontsize=11)
    fig.tight_layout()
    return _save(fig)


def plot_view_rms(result: CalibrationResult, det: Detections, report: dict) -> bytes:
    """Per-view RMS (px) per camera over the frames; rejected views marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = det.camera_names
    C = len(names)
    fpos = {f: i for i, f in enumerate(det.frame_names)}
    fig, axes = plt.subplots(C, 1, figsize=(10, 1.9 * C + 0.8), squeeze=False, sharex=True)
    for c, name in enumerate(names):
        ax = axes[c, 0]
        vs = [v for v in report["views"] if v["camera"] == name]
        x = np.array([fpos[v["frame"]] for v in vs])
        y = np.array([v["rms_px"] for v in vs])
        ax.bar(x, y, width=0.8, color="tab:blue", label="used")
        rej = [r for r in result.rejected if r["camera"] == name and "rms_px" in r]
        # the axis follows the used views; taller rejected bars are clipped and labelled
        top = 1.6 * max(y.max() if len(y) else 0.0, 1e-3)
        if rej:
            xr = [fpos[r["frame"]] for r in rej]
            yr = [r["rms_px"] for r in rej]
            ax.bar(xr, np.minimum(yr, top), width=0.8, color="tab:red", label="rejected")
            for xv, yv in zip(xr, yr):
                if yv > top:
                    ax.text(xv, top * 0.97, f"{yv:.2f}", ha="center", va="top", fontsize=6,
                            rotation=90, color="white")
        if len(y):
            ax.axhline(np.median(y), color="0.3", lw=0.8, ls="--", label="median")
        ax.set_ylabel(f"{name}\nRMS (px)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.set_ylim(0, top * 1.05)
        ax.legend(loc="upper right", fontsize=7, ncol=3)
    axes[-1, 0].set_xlabel("frame index", fontsize=8)
    fig.suptitle("Reprojection RMS per view (camera, frame), px; source: "
                 "calibration_report.json 'views' and 'rejected_views'", fontsize=11)
    fig.tight_layout()
    return _save(fig)


def plot_names(out_path: Path) -> dict[str, Path]:
    d = out_path.parent
    return {"residuals": d / "calibration_residuals.png",
            "coverage": d / "calibration_coverage.png",
            "view_rms": d / "calibration_view_rms.png"}
