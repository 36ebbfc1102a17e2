"""`mvba compare-batch` and `mvba export`: the calibrating batch BA and the comparisons.

`compare_batch(config, workspace, sequence_dir=None, overwrite=False, progress=None)` reads an
mvba workspace (`model.npz` + `rig.yaml`, from `mvba reconstruct`) and compares, side by side:

- **incremental**: the model as reconstructed (mvba's iSAM2-style solution);
- **mvba batch**: the batch mode of mvba's own ray solver (`RayBundleAdjuster.solve_batch`, rig
  fixed) on the model's observations;
- **Ceres batch**: the calibrating batch BA through pycolmap (`mvba.ba.colmap_batch`: refines
  intrinsics and cam_from_rig too; the observations COLMAP cannot hold are counted);
- **pycolmap reference**: pycolmap's own SIFT + matching + incremental mapping on the same
  images (`mvba.evaluation.reference`), when the sequence's images are available;
- **ground truth**: the sequence's `groundtruth.txt` (TUM, world_from_rig), when present.

Incremental and both batch solutions share their datum (the first keyframe held at the same
pose, the metric rig), so their per-keyframe deviations need no alignment (the paper's Fig. 19);
they are divided by the batch's propagated standard deviations. Against the ground truth and
for the reference, trajectories are aligned by Umeyama (SE3 and Sim3 both reported).
A workspace reconstructed with GNSS priors (in ENU) gets them in the Ceres batch too, with no
frame set held (`mvba.geo.batch`), and in the mvba batch, with no keyframe fixed (`mvba_batch`);
the incremental solution and both batches then share the ENU frame, and where the truth's
geodetic frame is known all three are also compared with it without alignment
(``absolute_enu``).

Outputs in the workspace (`OUTPUTS`): ``comparison.json`` (its presence marks the stage as
done), ``compare_deviations.png``, ``compare_trajectory.png``, ``compare_calibration.png``,
``compare_timings.png``, ``batch_ceres/`` (the refined SparseModel + its COLMAP model + the
Ceres log) and ``reference/`` (pycolmap's database, model and log). They are all written into
one hidden staging folder ``<ws>/.compare.XXXX.partial/`` and published together at the end
(`mvba.io.atomic.publish`: SIGINT deferred, the previous run's outputs moved away first,
``comparison.json`` moved in last), so an interrupt, a failure or a full disk leaves the
previous complete outputs (or none) and no temporary entry; what a run killed outright
(SIGKILL) left is rolled back and removed by the next run (`mvba.io.atomic.recover`). The
incremental result (``model.npz``) is never modified.

`export(config, workspace, fmt, out, ...)` writes a workspace's model as COLMAP (binary / text),
PLY, JSON or TUM.
"""
from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

import numpy as np

from mvba.ba.colmap_batch import CeresBatchConfig
from mvba.config import load_config
from mvba.errors import ConfigError, InputError, MvbaError, OutputError
from mvba.evaluation.reference import ReferenceConfig
from mvba.results import CeresBatchSummary

logger = logging.getLogger(__name__)

__all__ = ["CompareConfig", "compare_batch", "ExportConfig", "export", "load_workspace",
           "EXPORT_FORMATS", "mvba_batch"]

EXPORT_FORMATS = ("colmap", "colmap-text", "ply", "json", "tum")
COMPARISON_FORMAT = "mvba-comparison"
COMPARISON_VERSION = 1
# every output of compare-batch in the workspace, published as one unit; the done marker last
OUTPUTS = ("batch_ceres", "reference", "compare_deviations.png", "compare_trajectory.png",
           "compare_calibration.png", "compare_timings.png", "comparison.json")


@dataclass
class CompareConfig:
    """Configuration of `mvba compare-batch` (configs/compare_batch.yaml)."""
    ceres: CeresBatchConfig = field(default_factory=CeresBatchConfig)  # calibrating Ceres BA
    mvba_batch: bool = True                # run the batch mode of mvba's ray solver
    mvba_batch_gnss_priors: bool = True    # ... with a GNSS workspace's priors, no keyframe fixed
    reference: bool = True                 # run pycolmap's own pipeline on the images
    reference_pipeline: ReferenceConfig = field(default_factory=ReferenceConfig)  # its options
    groundtruth_max_dt: float = 0.02       # s: timestamps matched to groundtruth.txt within this
    rpe_delta: int = 1                     # RPE over pairs of keyframes this far apart
    write_models: bool = True              # write batch_ceres/ (model.npz, rig.yaml, colmap/)
    plots: bool = True                     # write the PNG plots

    def validate(self) -> None:
        self.ceres.validate()
        self.reference_pipeline.validate()
        if self.groundtruth_max_dt <= 0:
            raise ConfigError(f"groundtruth_max_dt must be positive, found "
                              f"{self.groundtruth_max_dt}")
        if self.rpe_delta < 1:
            raise ConfigError(f"rpe_delta must be >= 1, found {self.rpe_delta}")


# ============================================================================ workspace
def load_workspace(workspace: str | Path):
    """The SparseModel of a workspace, with one-line messages for what is missing or old."""
    from mvba.model import SparseModel

    ws = Path(workspace)
    if not ws.is_dir():
        raise InputError(f"{ws}: workspace folder not found; pass the output folder of "
                         "`mvba reconstruct`")
    if not (ws / "model.npz").is_file():
        raise InputError(f"{ws}: no model.npz; expected an output folder of `mvba reconstruct`")
    if not (ws / "rig.yaml").is_file():
        raise InputError(f"{ws}: model.npz has no rig.yaml beside it; the workspace is "
                         "incomplete, re-run `mvba reconstruct`")
    try:
        return SparseModel.load(ws)
    except InputError:
        raise
    except MvbaError as e:          # rig.yaml malformed (ConfigError)
        raise InputError(f"{ws}: {e}") from None


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _clean(o):
    """Replace non-finite floats by None, recursively (strict JSON)."""
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, np.ndarray):
        return _clean(o.tolist())
    if isinstance(o, (np.floating, float)):
        v = float(o)
        return v if math.isfinite(v) else None
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    return o


# ============================================================================ mvba batch
def mvba_batch(model, options=None, ray_weighting: str | None = None,
               gnss_priors: bool = True) -> dict:
    """The batch mode of mvba's ray solver on the model's keyframe observations.

    Builds a `mvba.ba.RayBundleAdjuster` as the reconstruction does (rays unprojected from the
    pixels, angular sigma from the pixel sigma -- or, with `ray_weighting` "exact", the 2x2
    square-root information of the pixel noise; None: the reconstruction's
    ``ray_weighting`` from model.npz's config, else "isotropic" --, first keyframe fixed, rig
    fixed, each point anchored at the first keyframe that sees it), runs `solve_batch()` and
    returns keyframe poses, their covariances and the solver's statistics. Raises ImportError
    when the solver is not available.

    A model reconstructed with GNSS priors (in ENU: `mvba.geo.batch.workspace_gnss_config`)
    gets, with `gnss_priors`, the same position (and INS attitude) priors as the Ceres batch
    (`batch_gnss_priors`: every GNSS epoch's fix carried to its keyframe, checked
    at `reject_k`, combined; Huber at `huber_k`) through the solver's prior API, whitened by
    their sigmas as the incremental solver's, and **no keyframe is fixed**: the datum comes
    from the priors (the rig, fixed, keeps the scale of its baselines), the pose covariances
    are absolute, in ENU; the result's ``georeference`` says what entered (None without).
    Without priors nothing changes (the first keyframe fixed). `InputError` when the fixes
    file is gone or is no longer the model's (as for the Ceres batch).
    """
    from mvba.ba.solver import RayBundleAdjuster

    opts, ray_weighting = _mvba_batch_settings(model, options, ray_weighting)
    cam_R, cam_t = model.rig.cam_from_rig_arrays()
    kfs = np.asarray(model.keyframes)
    kindex = np.full(model.num_frames, -1)
    kindex[kfs] = np.arange(len(kfs))
    t0 = time.perf_counter()
    pri = _mvba_batch_priors(model, kfs) if gnss_priors else None
    ba = RayBundleAdjuster(cam_R, cam_t, opts)
    for f in kfs:     # with priors no keyframe fixed (None: the solver's gauge, pose 0 fixed)
        ba.add_pose(model.rig_from_world_R[f], model.rig_from_world_t[f],
                    fixed=False if pri is not None else None)
    _add_keyframe_rays(ba, model, kindex, ray_weighting)
    if pri is not None:
        _add_mvba_batch_priors(ba, pri, kindex)
    ba.update()                    # linearise once (the batch starts from the model's state)
    t_build = time.perf_counter() - t0
    st = ba.solve_batch()
    R, t = ba.pose_estimates()
    t1 = time.perf_counter()
    pose_cov, _ = ba.covariances()
    t_cov = time.perf_counter() - t1
    geo = None
    if pri is not None:           # what entered and the residuals at the solution
        Rf, tf = model.rig_from_world_R.copy(), model.rig_from_world_t.copy()
        Rf[kfs], tf[kfs] = R, t
        geo = dict(pri.report(Rf, tf),
                   gauge="GNSS priors (no keyframe fixed) + the fixed rig's baselines")
    return {"R": R, "t": t, "pose_cov": pose_cov, "georeference": geo,
            "stats": {k: (v if not isinstance(v, (np.floating, np.integer)) else v.item())
                      for k, v in vars(st).items() if not k.startswith("_")},
            "times": {"build_s": t_build, "solve_s": float(st.time_s), "covariance_s": t_cov,
                      "total_s": time.perf_counter() - t0}}


def _mvba_batch_settings(model, options, ray_weighting: str | None):
    """(SolverOptions, ray weighting) of the mvba batch: the reconstruction's `ba` options and
    ``ray_weighting`` from model.npz's config where it has them (else `options` or the
    defaults, "isotropic"); an explicit `ray_weighting` wins."""
    from mvba.ba.solver import SolverOptions

    opts = options or SolverOptions()
    meta_cfg = model.meta.get("config")
    if isinstance(meta_cfg, dict) and isinstance(meta_cfg.get("ba"), dict):
        try:
            from mvba.config import load_config
            opts = load_config(SolverOptions, meta_cfg["ba"], source="model.npz meta.config.ba")
        except MvbaError:
            opts = options or SolverOptions()
    if ray_weighting is None:
        ray_weighting = (meta_cfg.get("ray_weighting", "isotropic")
                         if isinstance(meta_cfg, dict) else "isotropic")
    return opts, ray_weighting


def _add_keyframe_rays(ba, model, kindex: np.ndarray, ray_weighting: str) -> None:
    """The model's keyframe observations as `ba`'s points and ray factors: rays unprojected
    from the pixels, angular sigma from the pixel sigma (or, "exact", the 2x2 square-root
    information of the pixel noise), each point anchored at the centre of the first keyframe
    that sees it. `kindex` (F,): keyframe pose index of each frame set (-1: none)."""
    rig, kfs = model.rig, np.asarray(model.keyframes)
    of, oc, op, px = model.obs_frame, model.obs_camera, model.obs_point, model.obs_pixel
    ok = (kindex[of] >= 0) & np.all(np.isfinite(px), axis=1)
    of, oc, op, px = of[ok], oc[ok], op[ok], px[ok]
    rays, sig = rig.observation_rays(oc, px)
    good = np.isfinite(sig) & (sig > 0)
    of, oc, op, px, rays, sig = of[good], oc[good], op[good], px[good], rays[good], sig[good]
    centres = model.world_from_rig_positions()
    first = np.full(len(model.points), np.iinfo(np.int64).max)
    np.minimum.at(first, op, kindex[of])
    seen = first < np.iinfo(np.int64).max
    anchors = np.zeros((len(model.points), 3))
    anchors[seen] = centres[kfs[first[seen]]]
    idx = ba.add_points(model.points, anchors)
    if ray_weighting == "exact":        # as the reconstruction weighs them
        from mvba.reconstruction import ray_sqrt_information

        ba.add_factors(kindex[of], oc, idx[op], rays,
                       sqrt_information=ray_sqrt_information(rig, oc, px, sig))
    else:
        ba.add_factors(kindex[of], oc, idx[op], rays, sig)


def _mvba_batch_priors(model, kfs: np.ndarray):
    """The GNSS/INS priors of a georeferenced model on its keyframes `kfs`
    (`mvba.geo.batch.batch_gnss_priors`; s0 = 1: the ray solver whitens them by their sigmas),
    or None (no priors, or none of the fixes kept: the first keyframe is then fixed)."""
    from mvba.geo.batch import batch_gnss_priors

    pri = batch_gnss_priors(model, np.asarray(kfs, np.int64), 1.0)
    if pri is None:
        return None
    if not pri.fixes:
        logger.warning("mvba batch: no GNSS fix kept on any keyframe; its first keyframe is "
                       "fixed as without GNSS")
        return None
    return pri


def _add_mvba_batch_priors(ba, pri, kindex: np.ndarray) -> None:
    """`pri`'s combined fixes and attitudes (frame -> (value, sigma)) as the solver's position
    priors ``diag(1 / sigma)`` on the antenna and attitude priors ``I / sigma``, at the
    keyframes' pose indices `kindex[frame]`, Huber at `pri.huber_k` -- as the incremental
    solver adds them (`mvba.geo.incremental.GnssPriors._prior`)."""
    fr = sorted(pri.fixes)
    g = np.array([pri.fixes[f][0] for f in fr], float).reshape(-1, 3)
    s = np.array([pri.fixes[f][1] for f in fr], float).reshape(-1, 3)
    W = np.zeros((len(fr), 3, 3))
    W[:, [0, 1, 2], [0, 1, 2]] = 1.0 / s
    ba.add_position_priors(kindex[np.array(fr, np.int64)], pri.antenna_in_rig, g, W,
                           pri.huber_k)
    if pri.attitudes:
        fa = sorted(pri.attitudes)
        obs = np.array([pri.attitudes[f][0] for f in fa], float)
        Wa = np.eye(3)[None] / np.array([pri.attitudes[f][1] for f in fa], float)[:, None, None]
        ba.add_attitude_priors(kindex[np.array(fa, np.int64)], obs, Wa, pri.huber_k)


# ============================================================================ the stage
def _sequence_from_report(ws: Path) -> tuple[Path | None, dict | None]:
    rep = _read_json(ws / "report.json")
    if not rep:
        return None, None
    inputs = rep.get("inputs") or {}
    gt = inputs.get("groundtruth")
    if gt:
        return Path(gt).parent, rep
    return None, rep


def _tracks_seconds(report: dict | None) -> float | None:
    if not report:
        return None
    tracks = (report.get("inputs") or {}).get("tracks")
    if not tracks:
        return None
    try:
        from mvba.tracking import load_tracks
        tr = load_tracks(tracks)
        return float(tr.stats.get("summary", {}).get("seconds"))
    except Exception:       # noqa: BLE001 - optional information only
        return None


def _groundtruth(model, sequence_dir: Path | None, max_dt: float):
    """(R (F,3,3), t (F,3)) rig_from_world of the ground truth per frame set (NaN: none)."""
    if sequence_dir is None:
        return None, "no sequence folder known (pass --sequence)"
    path = Path(sequence_dir) / "groundtruth.txt"
    if not path.is_file():
        return None, f"{path} not found"
    from mvba.io.tum import associate, read_tum

    gt = read_tum(path)
    idx = associate(model.timestamps, gt.timestamps, max_dt)
    if np.count_nonzero(idx >= 0) < 3 and len(gt) == model.num_frames:
        idx = np.arange(model.num_frames)        # no usable timestamps: by frame index
    R_all, t_all = gt.rig_from_world()
    R = np.full((model.num_frames, 3, 3), np.nan)
    t = np.full((model.num_frames, 3), np.nan)
    ok = idx >= 0
    R[ok], t[ok] = R_all[idx[ok]], t_all[idx[ok]]
    return (R, t), str(path)


def _traj_errors(R_est, t_est, R_gt, t_gt, rpe_delta: int) -> dict:
    from mvba.evaluation.metrics import ate, centres, rpe

    ok = np.all(np.isfinite(t_est), axis=1) & np.all(np.isfinite(t_gt), axis=1)
    if ok.sum() < 3:
        return {"status": "not available", "reason": f"only {int(ok.sum())} poses in common"}
    ce, cg = centres(R_est[ok], t_est[ok]), centres(R_gt[ok], t_gt[ok])
    out = {"n": int(ok.sum())}
    try:
        out["ate_se3"] = ate(ce, cg, "se3")
        out["ate_sim3"] = ate(ce, cg, "sim3")
    except MvbaError as e:
        return {"status": "not available", "reason": str(e)}
    out["ate_none"] = ate(ce, cg, "none")
    out["rpe"] = rpe(R_est[ok], t_est[ok], R_gt[ok], t_gt[ok], delta=rpe_delta)
    seg = np.linalg.norm(np.diff(cg, axis=0), axis=1)
    out["path_length_m"] = float(seg.sum())
    out["status"] = "ok"
    return out


def _scale_error(traj: dict, summary: CeresBatchSummary) -> dict:
    """The block's scale error against the truth (relative: estimate / truth - 1, from the Sim3
    alignment of the keyframe centres) and divided by the propagated trajectory-scale sigma."""
    sig = (summary.covariance or {}).get("trajectory_scale_sigma")
    if traj.get("status") != "ok":
        return {"status": "not available", "reason": traj.get("reason", "no trajectory errors")}
    err = 1.0 / traj["ate_sim3"]["scale"] - 1.0
    out = {"status": "ok", "relative": err}
    if isinstance(sig, dict):
        out["sigma_relative"] = sig["relative"]
        out["over_sigma"] = err / sig["relative"] if sig["relative"] > 0 else None
        a = sig.get("relative_a_posteriori")
        out["sigma_relative_a_posteriori"] = a
        out["over_sigma_a_posteriori"] = err / a if a else None
    else:
        out["sigma_relative"] = None
        out["reason"] = str(sig) if sig is not None else "covariance not estimated"
    return out


def _deviation_entry(model, R_b, t_b, cov_b, sigma_from: str) -> dict:
    from mvba.evaluation.metrics import deviations, summarize

    kf = model.keyframes
    dev = deviations(model.rig_from_world_R[kf], model.rig_from_world_t[kf], R_b, t_b, cov_b)
    return {"status": "ok", "datum": "shared (first keyframe held at the same pose, metric rig)",
            "sign": "incremental minus batch; x, y, z of the rig centre (world axes, m), "
                    "rotation angle of R_inc R_batch^T (gon)",
            "sigma_from": sigma_from,
            "summary": summarize(dev),
            "per_keyframe": {k: np.asarray(v).tolist() for k, v in dev.items()},
            "_dev": dev}


def compare_batch(config: CompareConfig | dict | str | Path | None, workspace: str | Path,
                  sequence_dir: str | Path | None = None, overwrite: bool = False,
                  progress: Callable | None = None) -> Path:
    """Run the batch adjustments and comparisons of a workspace; returns comparison.json.

    Skipped (returns the existing file) when comparison.json exists, records the fingerprint
    of this run's inputs and config, and `overwrite` is False (`OutputError` with the reason
    when it differs, without `overwrite`).
    With `overwrite`, every output of the previous run (`OUTPUTS`, also those this run does not
    produce) is replaced as one unit; nothing changes in the workspace before that swap.
    The workspace is locked meanwhile (`output_lock`: a second compare-batch, or a
    reconstruct into it, fails at once). A failing solution (Ceres, the mvba batch,
    pycolmap's reference) is recorded in the JSON with its one-line reason; the stage fails
    only when nothing could be compared. `config`: a `CompareConfig`, a mapping, a YAML path or
    None (defaults), as every stage function takes.
    """
    from mvba.io.atomic import atomic_write_text, output_lock, publish, recover, staging_dir
    from mvba.io.manifest import fingerprint, recorded_reusable

    cfg = config if isinstance(config, CompareConfig) else load_config(CompareConfig, config)
    cfg.validate()
    ws = Path(workspace)
    out_json = ws / "comparison.json"
    model = load_workspace(ws)
    with output_lock(ws):
        recover(ws, "compare")      # a run killed mid-publish: its previous outputs back first
        seq_from_report, report = _sequence_from_report(ws)
        seq = Path(sequence_dir) if sequence_dir is not None else seq_from_report
        if seq is not None and not seq.is_dir():
            raise InputError(f"{seq}: sequence folder not found; pass --sequence SEQ, the "
                             "folder with the images and groundtruth.txt")
        # issue 14: reused only when made from this model, rig, ground truth and config (a
        # re-run without a sequence may reuse a comparison made with one, as in reconstruct)
        fp_inputs = {"model": ws / "model.npz", "rig": ws / "rig.yaml"}
        if seq is not None:
            fp_inputs["groundtruth"] = seq / "groundtruth.txt"
        gnss = _gnss_input(model, cfg)
        if gnss is not None:        # issue 18: the Ceres batch's GNSS/INS priors
            fp_inputs["gnss"] = gnss
        fp = fingerprint(fp_inputs, cfg)
        if out_json.exists():       # (in an mvba workspace: replaced with --overwrite)
            if recorded_reusable(out_json, out_json, fp, overwrite, "comparison"):
                logger.info("%s: comparison of these inputs exists; compare-batch skipped "
                            "(pass --overwrite to redo)", out_json)
                return out_json
        with staging_dir(ws, "compare") as stage:
            result = _compare_staged(cfg, model, ws, stage, seq, report, progress)
            doc = {**_relocate(_clean(result), stage, ws), "fingerprint": fp}
            atomic_write_text(stage / "comparison.json",
                              json.dumps(doc, indent=1, allow_nan=False))
            publish(stage, ws, list(OUTPUTS))
    return out_json


def _gnss_input(model, cfg: CompareConfig) -> Path | None:
    """The fixes file the Ceres batch takes its priors from (a workspace reconstructed with
    GNSS priors, `mvba.geo.batch`), or None."""
    from mvba.geo.batch import workspace_gnss_config

    g = workspace_gnss_config(model) if cfg.ceres.gnss_priors else None
    return Path(g.path) if g is not None else None


def _relocate(o, stage: Path, ws: Path):
    """Paths inside the staging folder `stage` (in strings, recursively) named at their final
    place in the workspace `ws`."""
    if isinstance(o, dict):
        return {k: _relocate(v, stage, ws) for k, v in o.items()}
    if isinstance(o, list):
        return [_relocate(v, stage, ws) for v in o]
    if isinstance(o, str):
        return o.replace(str(stage), str(ws))
    return o


@dataclass
class _Solved:
    """What the solution steps of compare-batch produced, filled in step by step."""
    solutions: dict[str, dict]            # comparison.json "solutions"
    poses: dict[str, tuple]               # name -> rig_from_world (F,3,3), (F,3)
    timings: dict[str, float | None]      # comparison.json "timings_s"
    devs: dict[str, dict] = field(default_factory=dict)   # incremental minus batch, keyframes
    calib_changes: dict | None = None     # Ceres batch: refined minus input calibration
    ceres_res: object | None = None       # mvba.ba.colmap_batch.CeresBatchResult


def _compare_staged(cfg: CompareConfig, model, ws: Path, stage: Path, seq: Path | None,
                    report: dict | None, progress: Callable | None) -> dict:
    """Run the solutions and comparisons; write their outputs (batch_ceres/, reference/, the
    plots; names as in the workspace) into the staging folder `stage`; return the content of
    comparison.json (paths still inside `stage`)."""
    t_stage = time.perf_counter()
    steps = ["ceres batch", "mvba batch", "reference", "comparisons"]
    it = progress(steps, total=len(steps), desc="compare-batch") if progress else steps
    s = _Solved(
        solutions={"incremental": _incremental_summary(model)},
        poses={"incremental": (model.rig_from_world_R, model.rig_from_world_t)},
        timings={"track_s": _tracks_seconds(report),
                 "reconstruct_s": ((report or {}).get("timing") or {}).get("total_s")})
    for step in it:
        if step == "ceres batch":
            _solve_ceres_batch(s, cfg, model, stage)
        elif step == "mvba batch":
            _solve_mvba_batch(s, cfg, model)
        elif step == "reference":
            _solve_reference(s, cfg, model, seq, ws, stage)
    gt, gt_frame, gt_entry = _groundtruth_entry(s, cfg, model, seq)
    written = _write_ceres_models(s, cfg, ws, stage)
    s.timings["compare_total_s"] = time.perf_counter() - t_stage
    plots = _compare_plots(s, model, stage, gt, gt_frame, gt_entry) if cfg.plots else []
    for d in s.devs.values():
        d.pop("_dev", None)
    if not any(v.get("status") == "ok" for k, v in s.solutions.items() if k != "incremental"):
        reasons = "; ".join(f"{k}: {v.get('error') or v.get('reason')}"
                            for k, v in s.solutions.items() if k != "incremental")
        logger.warning("compare-batch: no batch or reference solution (%s)", reasons)
    return {
        "format": COMPARISON_FORMAT, "version": COMPARISON_VERSION,
        "workspace": str(ws), "sequence": str(seq) if seq else None,
        "solutions": s.solutions,
        "incremental_vs_batch": s.devs,
        "ground_truth": gt_entry,
        "calibration_changes": s.calib_changes,
        "timings_s": s.timings,
        "units": {"positions": "m", "rotations": "gon (400 gon = 360 deg)",
                  "rpe_rotation": "deg", "pixels": "mvba convention"},
        "outputs": {"plots": [str(p) for p in plots], "models": written},
    }


def _incremental_summary(model) -> dict:
    return {"status": "ok", "frames_registered": int(model.registered.sum()),
            "keyframes": int(len(model.keyframes)), "points": int(len(model.points)),
            "points_at_infinity": int(model.at_infinity().sum()),
            "observations": int(len(model.obs_frame)),
            "has_pose_covariance": model.pose_cov is not None}


def _solve_ceres_batch(s: _Solved, cfg: CompareConfig, model, stage: Path) -> None:
    """The calibrating Ceres batch (`mvba.ba.colmap_batch`); a failure is recorded, not raised."""
    from mvba.ba.colmap_batch import run_ceres_batch

    kf = model.keyframes
    try:
        ceres_res = run_ceres_batch(model, cfg.ceres,
                                    log_path=stage / "ceres.log" if cfg.write_models else None)
        s.ceres_res = ceres_res
        summary = ceres_res.summary.to_dict()
        s.solutions["ceres_batch"] = {"status": "ok", **summary}
        m = ceres_res.model
        s.poses["ceres_batch"] = (m.rig_from_world_R, m.rig_from_world_t)
        cov = m.pose_cov[kf] if m.pose_cov is not None else None
        s.devs["ceres_batch"] = _deviation_entry(
            model, m.rig_from_world_R[kf], m.rig_from_world_t[kf], cov,
            "Ceres batch covariance (pycolmap, a-priori sigma0)" if cov is not None
            else "none (covariance not available)")
        if ceres_res.georeference is not None:      # issue 18: the GNSS/INS priors' report
            s.solutions["ceres_batch"]["georeference"] = ceres_res.georeference
            s.devs["ceres_batch"]["datum"] = ("shared ENU frame (both adjusted with the same "
                                              "GNSS/INS priors; no frame set held)")
        s.calib_changes = ceres_res.calibration_changes()
        for k, v in summary["times"].items():
            s.timings[f"ceres_batch_{k}"] = v
    except MvbaError as e:
        s.solutions["ceres_batch"] = {"status": "failed", "error": str(e)}
        logger.warning("Ceres batch failed: %s", e)


def _solve_mvba_batch(s: _Solved, cfg: CompareConfig, model) -> None:
    """The batch mode of mvba's own ray solver (rig fixed), unless disabled."""
    if not cfg.mvba_batch:
        s.solutions["mvba_batch"] = {"status": "not run", "reason": "disabled in config"}
        return
    try:
        mb = mvba_batch(model, gnss_priors=cfg.mvba_batch_gnss_priors)
    except ImportError as e:
        s.solutions["mvba_batch"] = {"status": "not available",
                                     "reason": f"mvba.ba.solver batch mode missing ({e})"}
        return
    except (MvbaError, np.linalg.LinAlgError, ValueError) as e:
        s.solutions["mvba_batch"] = {"status": "failed", "error": str(e)}
        return
    s.solutions["mvba_batch"] = {"status": "ok", "solver": "mvba.ba.RayBundleAdjuster."
                                 "solve_batch (rig fixed)", "stats": mb["stats"],
                                 "times": mb["times"]}
    kf = model.keyframes
    Rf = model.rig_from_world_R.copy()
    tf = model.rig_from_world_t.copy()
    Rf[kf], tf[kf] = mb["R"], mb["t"]
    s.poses["mvba_batch"] = (Rf, tf)
    s.devs["mvba_batch"] = _deviation_entry(model, mb["R"], mb["t"], mb["pose_cov"],
                                            "mvba batch covariance (ray solver)")
    if mb["georeference"] is not None:          # issue 18: the GNSS/INS priors' report
        s.solutions["mvba_batch"]["georeference"] = mb["georeference"]
        s.solutions["mvba_batch"]["solver"] += ", GNSS/INS priors, no keyframe fixed"
        s.devs["mvba_batch"]["datum"] = ("shared ENU frame (both adjusted with the same "
                                         "GNSS/INS priors; no keyframe fixed)")
    s.timings["mvba_batch_s"] = mb["times"]["total_s"]


def _solve_reference(s: _Solved, cfg: CompareConfig, model, seq: Path | None, ws: Path,
                     stage: Path) -> None:
    """pycolmap's own SIFT reconstruction of the sequence, aligned to the incremental one."""
    from mvba.evaluation.metrics import centres

    if not cfg.reference:
        s.solutions["pycolmap_reference"] = {"status": "not run",
                                             "reason": "disabled (--no-reference)"}
        return
    if seq is None:
        s.solutions["pycolmap_reference"] = {
            "status": "not available",
            "reason": "no sequence folder known; pass --sequence SEQ"}
        return
    from mvba.evaluation.reference import run_reference

    try:
        ref_res = run_reference(model, seq, stage / "reference", cfg.reference_pipeline)
    except MvbaError as e:
        s.solutions["pycolmap_reference"] = {"status": "failed", "error": str(e)}
        logger.warning("pycolmap reference failed: %s", _relocate(str(e), stage, ws))
        return
    entry = s.solutions["pycolmap_reference"] = {"status": "ok", **ref_res.summary()}
    for k, v in ref_res.times.items():
        s.timings[f"reference_{k}"] = v
    # aligned to mvba's frame (Sim3 on common frame sets), as the trajectory plot shows
    from mvba.evaluation.alignment import umeyama
    from mvba.evaluation.metrics import ate
    both = ref_res.registered & model.registered
    if both.sum() >= 3:
        cr = centres(ref_res.rig_from_world_R[both], ref_res.rig_from_world_t[both])
        ci = centres(model.rig_from_world_R[both], model.rig_from_world_t[both])
        try:
            entry["vs_incremental"] = {"sim3": ate(cr, ci, "sim3"), "se3": ate(cr, ci, "se3")}
            sim = umeyama(cr, ci, with_scale=True)
            entry["aligned_to_mvba"] = sim.to_dict()
        except MvbaError as e:
            entry["vs_incremental"] = {"error": str(e)}
    s.poses["pycolmap_reference"] = (ref_res.rig_from_world_R, ref_res.rig_from_world_t)


def _groundtruth_entry(s: _Solved, cfg: CompareConfig, model, seq: Path | None):
    """(truth rig_from_world or None, its GroundTruthFrame or None, comparison.json
    "ground_truth"): every solution's errors in the frame both rigs share (camera 0 if the
    rigs differ)."""
    kf = model.keyframes
    gt, gt_src = _groundtruth(model, seq, cfg.groundtruth_max_dt)
    gt_entry: dict = {"available": gt is not None, "source": gt_src}
    if gt is None:
        return None, None, gt_entry
    from mvba.evaluation.frames import groundtruth_frame
    gt_frame = groundtruth_frame(gt_src, model.rig)
    gt_entry["frame"] = gt_frame.to_dict()
    for name, (R, t) in s.poses.items():
        f = gt_frame.for_estimate_rig(s.ceres_res.model.rig) if name == "ceres_batch" \
            else gt_frame
        (R, t), (Rg, tg) = f.map_estimate(R, t), f.map_truth(*gt)
        gt_entry[name] = {
            "keyframes": _traj_errors(R[kf], t[kf], Rg[kf], tg[kf], cfg.rpe_delta)}
        if name in ("incremental", "pycolmap_reference"):
            gt_entry[name]["all_frame_sets"] = _traj_errors(R, t, Rg, tg, cfg.rpe_delta)
    if "ceres_batch" in gt_entry and s.ceres_res is not None:
        gt_entry["ceres_batch"]["scale_error"] = _scale_error(
            gt_entry["ceres_batch"]["keyframes"], s.ceres_res.summary)
    _absolute_enu_errors(s, model, seq, gt, gt_frame, gt_entry)
    return gt, gt_frame, gt_entry


def _absolute_enu_errors(s: _Solved, model, seq: Path | None, gt, gt_frame, gt_entry) -> None:
    """For a model in ENU (reconstructed with GNSS priors): each solution's errors against the
    truth in that ENU frame without any alignment (`mvba.geo.batch.absolute_errors`; the
    truth's geodetic frame from a simulated sequence's truth/simulate.yaml), in
    ``gt_entry[name]["absolute_enu"]`` (keyframes; the incremental also every frame set)."""
    from mvba.geo.batch import absolute_errors, truth_enu_frame
    from mvba.geo.frames import LocalTangentFrame

    o = (model.meta or {}).get("enu_origin")
    if not o:
        return
    truth = truth_enu_frame(seq)
    if truth is None:
        gt_entry["absolute_enu"] = {"status": "not available", "reason": "the ground truth's "
                                    "geodetic frame is unknown (no truth/simulate.yaml with "
                                    "gnss: in the sequence)"}
        return
    frame = LocalTangentFrame(o["lat_deg"], o["lon_deg"], o["height_m"])
    kf = model.keyframes
    for name in ("incremental", "mvba_batch", "ceres_batch"):
        if name not in s.poses or name not in gt_entry:
            continue
        f = gt_frame.for_estimate_rig(s.ceres_res.model.rig) if name == "ceres_batch" \
            else gt_frame
        (R, t), (Rg, tg) = f.map_estimate(*s.poses[name]), f.map_truth(*gt)
        e = {"keyframes": absolute_errors(frame, truth, R[kf], t[kf], Rg[kf], tg[kf])}
        if name == "incremental":
            e["all_frame_sets"] = absolute_errors(frame, truth, R, t, Rg, tg)
        gt_entry[name]["absolute_enu"] = e


def _write_ceres_models(s: _Solved, cfg: CompareConfig, ws: Path, stage: Path) -> list[str]:
    """batch_ceres/: the refined SparseModel, its COLMAP model (not for a rig with a camera
    model COLMAP lacks: the Ceres entry says so) and the Ceres log."""
    if s.ceres_res is None or not cfg.write_models:
        return []
    from mvba.io.colmap import stand_in_cameras, write_colmap

    out = stage / "batch_ceres"
    out.mkdir()
    s.ceres_res.model.save(out)
    if stand_in_cameras(s.ceres_res.model.rig).any():
        s.solutions["ceres_batch"]["colmap_model"] = (
            "not written: COLMAP has no model of the rig's DOUBLE_SPHERE camera(s)")
    else:
        write_colmap(s.ceres_res.model, out / "colmap")
    if (stage / "ceres.log").exists():
        (stage / "ceres.log").replace(out / "ceres.log")
    return [str(ws / "batch_ceres")]


def _compare_plots(s: _Solved, model, stage: Path, gt, gt_frame, gt_entry: dict) -> list[Path]:
    """compare_deviations/_trajectory/_calibration/_timings.png in `stage`."""
    from mvba.evaluation import plots as P
    from mvba.evaluation.metrics import centres

    kf = model.keyframes
    plots = []
    if s.devs:
        plots.append(P.plot_deviations(stage / "compare_deviations.png", kf,
                                       {k: v["_dev"] for k, v in s.devs.items()}))
    traj = {}
    if gt is not None:
        traj["ground_truth"] = centres(*gt_frame.truth_in_estimate_rig(*gt))
    for name, (R, t) in s.poses.items():
        c = centres(R, t)
        if name == "pycolmap_reference" and "aligned_to_mvba" in \
                s.solutions["pycolmap_reference"]:
            a = s.solutions["pycolmap_reference"]["aligned_to_mvba"]
            c = a["scale"] * c @ np.asarray(a["R"]).T + np.asarray(a["t"])
        if name in ("ceres_batch", "mvba_batch"):
            c = np.where(np.isin(np.arange(len(c)), kf)[:, None], c, np.nan)
        traj[name] = c
    frame = "workspace world frame (rig frame of the first keyframe)"
    if gt is not None and "incremental" in gt_entry and \
            gt_entry["incremental"]["all_frame_sets"].get("status") == "ok":
        # every solution in the ground truth's world, as trajectory.png: the incremental
        # solution's SE3 alignment mvba -> gt (the batches share its datum)
        al = gt_entry["incremental"]["all_frame_sets"]["ate_se3"]["alignment"]
        Ra, ta = np.asarray(al["R"]), np.asarray(al["t"])
        traj = {k: v if k == "ground_truth" else v @ Ra.T + ta for k, v in traj.items()}
        frame = ("groundtruth.txt's world frame (every solution moved by the incremental "
                 "one's SE(3) alignment)")
    plots.append(P.plot_trajectories(stage / "compare_trajectory.png", traj, frame=frame))
    if s.calib_changes:
        plots.append(P.plot_calibration(stage / "compare_calibration.png", s.calib_changes))
    plots.append(P.plot_timings(stage / "compare_timings.png",
                                {k: v for k, v in s.timings.items() if v is not None}))
    return plots


# ============================================================================ export
@dataclass
class ExportConfig:
    """Configuration of `mvba export`."""
    frames: Literal["registered", "keyframes"] = "registered"  # COLMAP: frame sets written
    # COLMAP: far points and points at infinity "leave_out" (not in the model; listed in
    # far_points.json) or "sphere" (on the far_point_radius sphere, ids in far_points.json)
    far_points: Literal["leave_out", "sphere"] = "leave_out"
    far_point_radius: float = 1.0e5        # COLMAP "sphere": far points placed on it (m)
    far_point_distance: float = 1.0e3      # COLMAP: finite points beyond are far points (m)
    max_ray_angle_deg: float = 88.0        # COLMAP: observations beyond are left out
    ply_far_radius: float = 0.0            # PLY: sphere of far points (m); 0: automatic
    ply_binary: bool = True                # PLY: binary (else ASCII)
    images: str | None = None              # COLMAP: sequence whose images colour the points
    bag_topics: dict | None = None         # with a ROS bag as images: {camera: topic}

    def validate(self) -> None:
        from mvba.io.colmap import ExportOptions

        if self.ply_far_radius < 0:
            raise ConfigError(f"ply_far_radius must be >= 0, found {self.ply_far_radius}")
        ExportOptions(far_points=self.far_points).validate()


def export_kind(fmt: str) -> str:
    """The output kind (`mvba.io.manifest`) of export format `fmt`."""
    return "colmap" if fmt.startswith("colmap") else {"ply": "ply", "json": "json"}.get(fmt, "tum")


def export(config: ExportConfig | dict | str | Path | None, workspace: str | Path, fmt: str,
           out: str | Path, overwrite: bool = False) -> tuple[Path, dict]:
    """Write a workspace's model as `fmt` (one of EXPORT_FORMATS) to `out`; returns the path and
    counts (for COLMAP: what was handed over and left out, per camera). `config`: an
    `ExportConfig`, a mapping, a YAML path or None (defaults), as every stage function takes.

    `OutputError` before anything is written when `out` is the workspace's model.npz or
    rig.yaml or a folder holding them (with `overwrite` it would replace the workspace)."""
    from mvba.io.atomic import check_not_over_inputs
    from mvba.io.colmap import ExportOptions, HandoverOptions, write_colmap

    cfg = config if isinstance(config, ExportConfig) else load_config(ExportConfig, config)
    cfg.validate()
    if fmt not in EXPORT_FORMATS:
        raise ConfigError(f"unknown export format {fmt!r}; choose one of "
                          f"{', '.join(EXPORT_FORMATS)}")
    ws = Path(workspace)
    check_not_over_inputs(out, {"model": ws / "model.npz", "rig": ws / "rig.yaml"})
    model = load_workspace(ws)
    out = Path(out)
    from mvba.io.atomic import check_writable       # issue 14: never replace what mvba
    check_writable(out, overwrite, kind=export_kind(fmt))   # did not write
    if fmt in ("colmap", "colmap-text"):
        opt = HandoverOptions(frames=cfg.frames, far_point_radius=cfg.far_point_radius,
                              far_point_distance=cfg.far_point_distance,
                              max_ray_angle_deg=cfg.max_ray_angle_deg)
        info = write_colmap(model, out, text=(fmt == "colmap-text"), options=opt,
                            overwrite=overwrite,
                            export=ExportOptions(far_points=cfg.far_points, images=cfg.images,
                                                 bag_topics=cfg.bag_topics))
        return out, info
    if out.is_dir():
        raise OutputError(f"{out}: is a folder; format {fmt} writes a file")
    if fmt == "ply":
        from mvba.io.ply import write_ply

        info = write_ply(model, out, far_radius=cfg.ply_far_radius or None,
                         binary=cfg.ply_binary, images=cfg.images, bag_topics=cfg.bag_topics)
        return out, info
    if fmt == "json":
        from mvba.io.json_io import write_model_json

        write_model_json(model, out)
        return out, {"frames": model.num_frames, "points": int(len(model.points)),
                     "points_at_infinity": int(model.at_infinity().sum())}
    from mvba.io.tum import Trajectory, write_tum

    reg = model.registered
    traj = Trajectory.from_rig_from_world(model.timestamps[reg], model.rig_from_world_R[reg],
                                          model.rig_from_world_t[reg])
    write_tum(out, traj, header=f"mvba export of {workspace}: world_from_rig of every "
                                "registered frame set")
    return out, {"poses": int(reg.sum())}
