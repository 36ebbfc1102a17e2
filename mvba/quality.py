"""The quality summary of `mvba run`: every figure with what it means and whether it is good.

`run_quality(results)` reads the stage outputs of one run (calibration_report.json,
calibration_vs_rig.json, report.json, model.npz, comparison.json) and returns a `RunQuality`:
rows of (figure, value, verdict, meaning + threshold). `str()` is the table `mvba run` prints,
`to_dict()` the `run_summary.json` it writes. Verdicts: "good" (within the stated threshold),
"check" (look at the named plot/report before trusting the result), "bad" (the result is not
usable as it is), "info" (a count with no threshold). The thresholds are stated in each row's
`meaning`; they are rules of thumb for this kind of rig, not statistical tests, except where a
row says "sigma" (then it is an error over the solution's own standard deviation).
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from mvba.calibration.correlations import correlation_kind

VERDICTS = ("good", "check", "bad", "info")
STAGES = ("calibrate", "track", "reconstruct", "compare-batch", "truth")
SUMMARY_FORMAT = "mvba-run-summary"
SUMMARY_VERSION = 1


@dataclass(frozen=True)
class Figure:
    """One row of the quality table."""
    stage: str                    # calibrate | track | reconstruct | compare-batch | truth
    name: str                     # e.g. "reprojection RMS"
    value: float | int | None     # the number, in `unit` (None where it could not be computed)
    unit: str                     # "px", "%", "cm", "" ...
    text: str                     # the value as printed (may hold several numbers)
    verdict: str                  # one of VERDICTS
    meaning: str                  # what it means, and the threshold of the verdict
    source: str = ""              # file the figure was read from (relative to the run folder)


@dataclass
class RunQuality:
    """The quality table of one `mvba run` (see the module docstring)."""
    out_dir: str
    figures: list[Figure] = field(default_factory=list)
    outputs: dict[str, str] = field(default_factory=dict)

    def add(self, *args, **kwargs) -> None:
        fig = Figure(*args, **kwargs)
        if fig.verdict not in VERDICTS:
            raise ValueError(f"verdict {fig.verdict!r} is not one of {VERDICTS}")
        self.figures.append(fig)

    @property
    def worst(self) -> str:
        """'bad' if any row is bad, else 'check' if any row asks for a look, else 'good'."""
        verdicts = {f.verdict for f in self.figures}
        return next((v for v in ("bad", "check") if v in verdicts), "good")

    def to_dict(self) -> dict:
        return {"format": SUMMARY_FORMAT, "version": SUMMARY_VERSION, "out_dir": self.out_dir,
                "overall": self.worst, "outputs": self.outputs,
                "verdicts": {"good": "within the stated threshold",
                             "check": "look at the named plot or report before trusting it",
                             "bad": "not usable as it is", "info": "a count, no threshold"},
                "figures": [asdict(f) for f in self.ordered()]}

    def ordered(self) -> list[Figure]:
        """The rows by stage (calibrate, track, reconstruct, compare-batch, truth)."""
        order = {s: i for i, s in enumerate(STAGES)}
        return sorted(self.figures, key=lambda f: order.get(f.stage, len(order)))

    def __str__(self) -> str:
        import textwrap

        if not self.figures:
            return "quality: no figures (no stage output found)"
        rows = self.ordered()
        w_name = max(len(f"{f.stage}: {f.name}") for f in rows)
        where = Path(self.out_dir) / "run_summary.json"
        lines = [f"quality summary (overall: {self.worst}; also in {where})"]
        for f in rows:
            lines.append(f"  {f.verdict.upper():<5}  {f.stage + ': ' + f.name:<{w_name}}  "
                         f"{f.text}")
            lines += textwrap.wrap(f.meaning, 98, initial_indent=" " * 9,
                                   subsequent_indent=" " * 9)
        return "\n".join(lines)

    def save(self, path: str | Path) -> Path:
        from mvba.io.atomic import atomic_write_text

        return atomic_write_text(path, json.dumps(self.to_dict(), indent=1) + "\n")


def grade(value: float | None, good: float, check: float) -> str:
    """'good' if value <= good, 'check' if <= check, else 'bad' (None/NaN: 'check')."""
    if value is None or not math.isfinite(value):
        return "check"
    return "good" if value <= good else "check" if value <= check else "bad"


def _read(path: Path) -> dict | None:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _rel(path: Path, out_dir: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(out_dir.resolve()))
    except ValueError:
        return str(path)


def gon_deg(gon: float) -> str:
    """'0.0059 gon (0.0053 deg)' or, below 0.01 gon, '0.029 mgon (0.026 mdeg)': gon with
    degrees beside (400 gon = 360 deg)."""
    if abs(gon) < 0.01:
        return f"{1e3 * gon:.3f} mgon ({0.9e3 * gon:.3f} mdeg)"
    return f"{gon:.4f} gon ({0.9 * gon:.4f} deg)"


def run_quality(results: dict[str, Path], out_dir: str | Path) -> RunQuality:
    """The quality table of a run from its stage outputs (`run_all`'s result)."""
    out_dir = Path(out_dir)
    q = RunQuality(str(out_dir), outputs={k: str(v) for k, v in results.items()})
    sections = []
    if "calibrate" in results:
        sections.append((calibration_figures, Path(results["calibrate"]).parent))
    if "calibration_check" in results:
        sections.append((lambda q_, p, o: rig_check_figures(q_, "calibrate", p, o),
                         Path(results["calibration_check"])))
    if "reconstruct" in results:
        sections += [(reconstruction_figures, Path(results["reconstruct"])),
                     (truth_figures, Path(results["reconstruct"]))]
    if results.get("compare-batch"):
        sections.append((comparison_figures, Path(results["compare-batch"])))
    if "batch_calibration_check" in results:
        sections.append((lambda q_, p, o: rig_check_figures(q_, "compare-batch", p, o),
                         Path(results["batch_calibration_check"])))
    for figures, path in sections:
        try:
            figures(q, path, out_dir)
        except (AttributeError, KeyError, TypeError, ValueError, IndexError) as exc:
            # a file of another mvba version: say so in the table rather than fail the run
            stage = ("truth" if path.name.endswith("_vs_rig.json") else "compare-batch"
                     if path.name == "comparison.json" else "calibrate"
                     if path.name == "calibration" else "reconstruct")
            q.add(stage, f"figures of {path.name}",
                  None, "", "not read", "check", f"{path}: unexpected content ({exc!r}); "
                  "re-run the stage with --overwrite", _rel(path, out_dir))
    return q


# ---------------------------------------------------------------- calibrate
def calibration_figures(q: RunQuality, folder: Path, out_dir: Path) -> None:
    """Rows from calibration/calibration_report.json: RMS, views, sigma, correlations."""
    path = folder / "calibration_report.json"
    rep = _read(path)
    if rep is None:
        return
    src = _rel(path, out_dir)
    s = rep.get("summary", {})
    rms = s.get("rms_px")
    q.add("calibrate", "reprojection RMS", rms, "px", f"{rms:.3f} px, {s.get('corners_used')} "
          "corners", grade(rms, 0.5, 1.0),
          "board corners predicted by the calibrated rig vs detected; good <= 0.5 px (sharp "
          "board images), check <= 1 px (blur, wrong model), bad above; "
          "calibration_residuals.png shows where", src)
    views, rejected = s.get("views_used", 0), s.get("rejected_views", 0)
    share = rejected / max(views + rejected, 1)
    q.add("calibrate", "views used", views, "", f"{views} used, {rejected} rejected",
          grade(share, 0.05, 0.25), "(camera, frame) views with a board in the adjustment; "
          "good: <= 5 % rejected as outliers, check <= 25 % (see calibration_view_rms.png)", src)
    cams = rep.get("cameras", [])
    f_rel = [100 * c["sigma"][k] / c["params"][k] for c in cams for k in ("fx", "fy")
             if c.get("sigma") and c["sigma"].get(k) is not None]
    rot = [v for c in cams[1:] for v in (c.get("cam_from_rig") or {}).get("sigma_rotation_deg")
           or []]
    tra = [v for c in cams[1:] for v in (c.get("cam_from_rig") or {}).get(
        "sigma_translation_mm") or []]
    if f_rel and rot and tra:
        verdict = max((grade(max(f_rel), 0.1, 1.0), grade(max(rot), 0.01, 0.1),
                       grade(max(tra), 0.5, 5.0)), key=("good", "check", "bad").index)
        q.add("calibrate", "calibration sigma (worst)", max(f_rel), "%",
              f"focal {max(f_rel):.4f} %, rot {max(rot):.4f} deg, trans {max(tra):.3f} mm",
              verdict, "1-sigma uncertainty from the adjustment's covariance (cam_from_rig of "
              "cameras 1.. in camera 0's frame); good: focal <= 0.1 %, rotation <= 0.01 deg, "
              "translation <= 0.5 mm; check up to 10x that (more views, tilted boards)", src)
    corr = rep.get("correlations", [])
    threshold = (rep.get("config") or {}).get("correlation_warning", 0.95)
    kinds: dict[str, int] = {}
    for c in corr:
        k = correlation_kind(c["a"], c["b"])
        kinds[k] = kinds.get(k, 0) + 1
    structural = [c for c in corr if correlation_kind(c["a"], c["b"]) == "structural"]
    text = f"{len(corr)} pairs |rho| > {threshold}"
    detail = ", ".join(f"{n} {k}" for k, n in sorted(kinds.items())) or "none"
    meaning = (f"{detail}. Pairs within one camera's distortion coefficients, fx ~ fy, or "
               "between board poses are harmless: the data fix their joint effect on the "
               "projection (read no coefficient alone, do not extrapolate beyond the covered "
               "ray angles). A pair with the principal point, cam_from_rig or across cameras "
               "means weak geometry (more, more varied views). good: only harmless pairs; "
               "check: any other pair")
    if structural:
        meaning += f" (here: {structural[0]['a']} ~ {structural[0]['b']})"
    q.add("calibrate", "parameter correlations", len(corr), "pairs", text,
          "check" if structural else "good", meaning, src)


def rig_check_figures(q: RunQuality, stage: str, path: Path, out_dir: Path) -> None:
    """Rows from a compare_rigs JSON: worst errors vs the reference rig, and over sigma."""
    rep = _read(path)
    if rep is None:
        return
    rows = rep["cameras"]
    rot = max((r["rotation_error_deg"] for r in rows[1:]), default=float("nan"))
    tra = max((r["translation_error_mm"] for r in rows[1:]), default=float("nan"))
    foc = max((max(r["focal_error_percent"]) for r in rows if "focal_error_percent" in r),
              default=float("nan"))
    z = [abs(v) for r in rows for k in ("rotation_over_sigma", "translation_over_sigma",
                                        "focal_over_sigma") for v in r.get(k, [])]
    z_rms = float(np.sqrt(np.mean(np.square(z)))) if z else None
    what = "calibrated rig" if stage == "calibrate" else "Ceres batch's refined rig"
    text = f"rot {rot:.4f} deg, trans {tra:.3f} mm, focal {foc:.4f} %"
    if z_rms is not None:
        text += f", {z_rms:.2f} sigma RMS"
        verdict = grade(z_rms, 3.0, 5.0)
        rule = ("good: the errors' RMS over the rig's own sigma <= 3 (the sigma can be "
                "trusted), check <= 5, bad above (the sigma is too optimistic)")
    else:
        verdict = max((grade(rot, 0.01, 0.1), grade(tra, 0.5, 5.0), grade(foc, 0.1, 1.0)),
                      key=("good", "check", "bad").index)
        rule = "good: rotation <= 0.01 deg, translation <= 0.5 mm, focal <= 0.1 %"
    q.add("truth", f"{what} vs reference rig.yaml", z_rms if z_rms is not None else rot,
          "sigma" if z_rms is not None else "deg", text, verdict,
          f"worst camera, cam_from_cam0 and intrinsics against {rep.get('reference')}; {rule}",
          _rel(path, out_dir))


# ---------------------------------------------------------------- reconstruct
def reprojection_errors(model) -> np.ndarray:
    """(O,) pixel distance between each observation of a SparseModel and the projection of
    its point (homogeneous: points at infinity by rotation only); NaN where not projectable."""
    R_rw, t_rw = model.rig_from_world_R, model.rig_from_world_t
    R_cr, t_cr = model.rig.cam_from_rig_arrays()
    f, c = model.obs_frame, model.obs_camera
    X = model.points[model.obs_point]                                  # (O, 4)
    x_rig = np.einsum("oij,oj->oi", R_rw[f], X[:, :3]) + t_rw[f] * X[:, 3:]
    x_cam = np.einsum("oij,oj->oi", R_cr[c], x_rig) + t_cr[c] * X[:, 3:]
    err = np.full(len(f), np.nan)
    for k, rc in enumerate(model.rig.cameras):
        sel = c == k
        if np.any(sel):
            pix, valid = rc.camera.project(x_cam[sel])
            e = np.linalg.norm(pix - model.obs_pixel[sel], axis=1)
            err[sel] = np.where(valid, e, np.nan)
    return err


def reconstruction_figures(q: RunQuality, workspace: Path, out_dir: Path) -> None:
    """Rows from reconstruction/report.json and model.npz."""
    path = workspace / "report.json"
    rep = _read(path)
    if rep is None:
        return
    src = _rel(path, out_dir)
    n = rep.get("counts", {})
    frames, reg, segs = n.get("frames", 0), n.get("registered", 0), n.get("segments", 1)
    share = reg / max(frames, 1)
    verdict = "good" if share >= 0.95 else "check" if share >= 0.5 else "bad"
    if segs > 1 and verdict == "good":
        verdict = "check"
    q.add("reconstruct", "frame sets registered", 100 * share, "%",
          f"{reg} of {frames} ({100 * share:.0f} %), {segs} segment(s)", verdict,
          "frame sets with a pose; good >= 95 % in one segment, check >= 50 % or several "
          "segments (each has its own world frame; only the largest is in the model), bad "
          "below (report.json 'frames' gives each one's method and inliers)", src)
    q.add("reconstruct", "keyframes", n.get("keyframes"), "", f"{n.get('keyframes')}", "info",
          "frame sets in the incremental bundle adjustment; the others are resected against "
          "the map (keyframe reasons in report.json 'keyframes')", src)
    pts, inf = n.get("points", 0), n.get("points_at_infinity", 0)
    q.add("reconstruct", "points", pts, "", f"{pts - inf} finite, {inf} at infinity",
          "good" if pts - inf >= 50 else "check",
          "a point at infinity is a direction only (parallax below 3 sigma of its rays): it "
          "fixes rotations, not positions, and is drawn on a sky sphere by `mvba view`; good: "
          ">= 50 finite points to hold the positions", src)
    rms = _model_rms(workspace)
    if rms is not None:
        value, median, count = rms
        q.add("reconstruct", "reprojection RMS", value, "px",
              f"{value:.3f} px (median {median:.3f}) over {count} obs.", grade(value, 0.5, 1.5),
              "observed vs projected pixel of every BA observation (keyframes), points at "
              "infinity included; good <= 0.5 px (tracked corners), check <= 1.5 px, bad above",
              _rel(workspace / "model.npz", out_dir))
    b = rep.get("batch") or {}
    ev = rep.get("evaluation") or {}
    if b.get("max_position_deviation_m") is not None:
        path_m = ev.get("path_length_m") or _path_length(workspace)
        rel = 100 * b["max_position_deviation_m"] / path_m if path_m else None
        q.add("reconstruct", "incremental vs batch (same rig)", rel, "% of path",
              f"{1e3 * b['max_position_deviation_m']:.3f} mm, "
              f"{gon_deg(b['max_rotation_deviation_gon'])}",
              grade(rel, 0.01, 0.1), "largest keyframe difference between the incremental "
              "solution and a batch re-solve of the same problem; good <= 0.01 % of the path "
              "(the incremental updates converged), check <= 0.1 %", src)


def _model_rms(workspace: Path) -> tuple[float, float, int] | None:
    """(RMS, median, count) of the model's reprojection errors (px), None without a model."""
    from mvba.errors import InputError
    from mvba.model import SparseModel

    try:
        model = SparseModel.load(workspace)
    except (InputError, OSError):
        return None
    err = reprojection_errors(model)
    ok = np.isfinite(err)
    if not np.any(ok):
        return None
    return float(np.sqrt(np.mean(err[ok] ** 2))), float(np.median(err[ok])), int(ok.sum())


def _path_length(workspace: Path) -> float | None:
    try:
        c = np.loadtxt(workspace / "trajectory.txt", ndmin=2)[:, 1:4]
    except (OSError, ValueError, IndexError):
        return None
    return float(np.sum(np.linalg.norm(np.diff(c, axis=0), axis=1))) or None


def truth_figures(q: RunQuality, workspace: Path, out_dir: Path) -> None:
    """Rows from report.json's 'evaluation' (reconstruct vs groundtruth.txt), when present."""
    path = workspace / "report.json"
    ev = (_read(path) or {}).get("evaluation") or {}
    if ev.get("ate_rmse_m") is None:
        return
    src = _rel(path, out_dir)
    frame = (ev.get("frame") or {}).get("name", "rig")
    pct = ev["ate_rmse_percent_of_path"]
    q.add("truth", f"reconstruct vs ground truth ({frame} trajectory)", pct, "% of path",
          f"ATE {100 * ev['ate_rmse_m']:.2f} cm = {pct:.3f} % of {ev['path_length_m']:.1f} m",
          grade(pct, 0.1, 1.0),
          f"RMS position error of the {frame} trajectory over {ev['frames']} frame sets after "
          f"a {ev['align']} alignment to groundtruth.txt (evo_ape's APE translation); good <= "
          "0.1 % of the path length, check <= 1 %, bad above", src)
    if ev.get("rotation_rmse_gon") is not None:
        g = ev["rotation_rmse_gon"]
        d = ev.get("se3_vs_orientation_alignment_gon")
        q.add("truth", "reconstruct rotation error", g, "gon", gon_deg(g), grade(g, 0.1, 1.0),
              "RMS rotation angle vs the truth after the rotation that maps the estimated "
              "orientations best onto the true ones (report.json's definition). evo_ape -r "
              "angle_deg uses the SE(3) alignment fitted to the positions instead"
              + (f", whose rotation differs from it by {gon_deg(d)} here" if d is not None
                 else "") + " (a short straight path leaves its roll free); good <= 0.1 gon, "
              "check <= 1 gon", src)


# ---------------------------------------------------------------- compare-batch
def comparison_figures(q: RunQuality, path: Path, out_dir: Path) -> None:
    """Rows from comparison.json: incremental vs each batch in sigmas, the Ceres batch's
    residuals, outliers and intrinsics changes, and its errors vs the truth."""
    rep = _read(path)
    if rep is None:
        return
    src = _rel(path, out_dir)
    labels = {"mvba_batch": "mvba batch (rig fixed)", "ceres_batch": "Ceres batch (calibrating)"}
    for name, dev in (rep.get("incremental_vs_batch") or {}).items():
        sm = dev.get("summary") or {}
        if dev.get("status") != "ok" or not sm:
            continue
        pos = max(sm[k]["max_abs"] or 0.0 for k in ("dx", "dy", "dz"))
        z = [sm[k]["max_abs"] for k in ("dx_norm", "dy_norm", "dz_norm", "angle_norm")
             if sm.get(k, {}).get("max_abs") is not None]
        zmax = max(z) if z else None
        text = f"{1e3 * pos:.2f} mm, {gon_deg(sm['angle_gon']['max_abs'] or 0.0)}"
        text += f", <= {zmax:.2f} sigma" if zmax is not None else ""
        q.add("compare-batch", f"incremental vs {labels.get(name, name)}", zmax, "sigma", text,
              grade(zmax, 1.0, 3.0), "largest keyframe difference (x, y, z of the rig centre, "
              "rotation angle) over the batch's own sigma; good <= 1 sigma (the incremental "
              "solution is as good as the batch), check <= 3, bad above "
              "(compare_deviations.png)", src)
    ceres = (rep.get("solutions") or {}).get("ceres_batch") or {}
    if ceres.get("status") == "ok":
        _ceres_figures(q, ceres, rep.get("calibration_changes") or [], src)
    gt = (rep.get("ground_truth") or {}).get("ceres_batch") or {}
    kf = gt.get("keyframes") or {}
    if kf.get("status") == "ok":
        pct = 100 * kf["ate_se3"]["rmse"] / kf["path_length_m"]
        frame = ((rep.get("ground_truth") or {}).get("frame") or {}).get("name", "rig")
        q.add("truth", f"Ceres batch vs ground truth ({frame} trajectory, keyframes)", pct,
              "% of path", f"ATE {100 * kf['ate_se3']['rmse']:.2f} cm = {pct:.3f} % of "
              f"{kf['path_length_m']:.1f} m", grade(pct, 0.1, 1.0),
              "RMS position error of the calibrating batch's keyframes after an SE(3) "
              "alignment to groundtruth.txt; good <= 0.1 % of the path length, check <= 1 %",
              src)
    se = gt.get("scale_error") or {}
    if se.get("status") == "ok":
        z = abs(se["over_sigma"])
        q.add("truth", "Ceres batch scale error", 100 * se["relative"], "%",
              f"{100 * se['relative']:+.3f} %, {z:.2f} sigma", grade(z, 3.0, 5.0),
              "Sim(3) scale of the batch trajectory vs the truth, over its own scale sigma "
              f"({100 * se['sigma_relative']:.3f} % a priori; "
              f"{abs(se.get('over_sigma_a_posteriori') or 0):.2f} sigma a posteriori); "
              "good <= 3 sigma, check <= 5", src)


def _ceres_figures(q: RunQuality, ceres: dict, changes: list[dict], src: str) -> None:
    res = ceres.get("residuals_after") or {}
    if res.get("rms_px") is not None:
        s0, s0_prior = ceres.get("sigma0_a_posteriori_px"), ceres.get("sigma0_a_priori_px")
        text = f"{res['rms_px']:.3f} px over {res.get('n')} observations"
        q.add("compare-batch", "Ceres batch reprojection RMS", res["rms_px"], "px", text,
              grade(res["rms_px"], 0.5, 1.5),
              f"after the calibrating batch, outliers removed; sigma0 {s0:.3f} px a posteriori "
              f"vs {s0_prior} px assumed (below: the covariances are conservative); good <= "
              "0.5 px, check <= 1.5 px", src)
    out = ceres.get("outlier_rejection")
    if isinstance(out, dict) and out.get("rejected_fraction") is not None:
        share = 100 * out["rejected_fraction"]
        q.add("compare-batch", "batch outliers", share, "%",
              f"{out['rejected']} ({share:.1f} %) beyond {out['threshold_px']:.3f} px",
              grade(share, 5.0, 20.0), "observations the batch rejected (5 robust sigma); "
              "good <= 5 %, check <= 20 % (tracking errors), bad above", src)
    z = [abs(v) for ch in changes for v in ch.get("change_over_sigma", []) if v is not None]
    if z:
        q.add("compare-batch", "intrinsics change by the batch", max(z), "sigma",
              f"<= {max(z):.2f} sigma of the calibration", grade(max(z), 3.0, 5.0),
              "how far the calibrating batch moved each intrinsic parameter, over the "
              "calibration's sigma; good <= 3 (the sequence agrees with the calibration), "
              "check <= 5, bad above: the calibration does not fit the sequence "
              "(compare_calibration.png)", src)
