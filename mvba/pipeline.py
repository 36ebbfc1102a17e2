"""`mvba run`: every stage chained on one sequence (default: the bundled `sample_data/`).

calibrate (on a calibration set, when one is given) -> track -> reconstruct -> COLMAP export of
the incremental model (`<workspace>/colmap/`, all registered frame sets) -> compare-batch.
The rig it calibrated is the rig of every later stage (`stage_rig`); without a calibration the
sequence's own `rig.yaml`. The calibration is compared with the calibration set's rig.yaml (for
the sample: the true rig) camera by camera (`calibration/calibration_vs_rig.json`); reconstruct
and compare-batch evaluate against `groundtruth.txt` in the frame both rigs share (camera 0 when
the rig frames differ: `mvba.evaluation.frames`). `run_summary` gives the quality table
`mvba run` prints and writes to `run_summary.json` (`mvba.quality`).
"""
from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mvba.errors import InputError

if TYPE_CHECKING:
    from mvba.quality import RunQuality

logger = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[1]
SAMPLE_SEQUENCE = REPO / "sample_data" / "uav"
SAMPLE_CALIBRATION = REPO / "sample_data" / "calib"


@dataclass
class RunConfig:
    """Which stages `mvba run` chains, and their configs (YAML paths or None for defaults)."""
    calibrate: bool = True                  # calibrate on the calibration set first (if any)
    compare_batch: bool = True              # run the calibrating batch BA and the comparisons
    reference: bool = True                  # include pycolmap's own SIFT pipeline in compare
    track_config: str | None = None         # YAML for the track stage
    reconstruct_config: str | None = None   # YAML for the reconstruct stage
    calibrate_config: str | None = None     # YAML for the calibrate stage
    compare_config: str | None = None       # YAML for the compare-batch stage

    def relative_to(self, base: str | Path) -> RunConfig:
        """This config with its relative stage-config paths taken from folder `base` (the
        folder of the run config file that names them), not from the current folder."""
        fields = ("track_config", "reconstruct_config", "calibrate_config", "compare_config")
        return replace(self, **{f: str(Path(base) / getattr(self, f)) for f in fields
                                if getattr(self, f) and not Path(getattr(self, f)).is_absolute()})


def run_all(sequence_dir: str | Path | None, out_dir: str | Path,
            calibration_dir: str | Path | None = None, target_path: str | Path | None = None,
            config: RunConfig | None = None, overwrite: bool = False,
            progress: Callable | None = None,
            on_stage: Callable[[str, Path], None] | None = None,
            rig_path: str | Path | None = None,
            topics: dict[str, str] | None = None) -> dict[str, Path]:
    """Run all stages; returns {stage: output path}. `on_stage(name, path)` after each stage.

    `sequence_dir` None means the bundled sample (and then its calibration set, unless
    `calibration_dir` is given); it may be a ROS 1 .bag or ROS 2 bag folder (`mvba.io.rosbag`;
    `topics` {camera: topic} as track's bag_topics). `rig_path` (default SEQUENCE/rig.yaml) is
    the rig when nothing is calibrated.
    """
    from mvba.compare import CompareConfig, ExportConfig, export
    from mvba.config import load_config
    from mvba.io.atomic import release_held_interrupt
    from mvba.reconstruction import ReconstructConfig, reconstruct
    from mvba.tracking import TrackConfig, track

    cfg = config or RunConfig()
    sequence_dir, calibration_dir, bag = _run_inputs(sequence_dir, calibration_dir, cfg,
                                                     rig_path)
    out_dir = Path(out_dir)
    # every stage's config is read before the first stage runs: a typo fails in a second,
    # not after tracking
    track_cfg = load_config(TrackConfig, cfg.track_config)
    if topics:
        from mvba.config import override
        track_cfg = override(track_cfg, {"bag_topics": dict(topics)}, source="--topics")
    rec_cfg = load_config(ReconstructConfig, cfg.reconstruct_config)
    cmp_cfg = load_config(CompareConfig, cfg.compare_config) if cfg.compare_batch else None
    notify = on_stage or (lambda name, path: None)
    results: dict[str, Path] = {}

    if calibration_dir is not None:
        _run_calibrate(cfg, calibration_dir, target_path, out_dir, overwrite, progress, results)
        notify("calibrate", results["calibrate"])
    rig_path = stage_rig(results, sequence_dir, rig_path)

    release_held_interrupt()     # a Ctrl-C since the last stage's commit
    tracks_path = track(track_cfg, sequence_dir, rig_path,
                        out_dir / "tracks", overwrite=overwrite, progress=progress)
    results["track"] = tracks_path
    notify("track", tracks_path)

    release_held_interrupt()     # a Ctrl-C since the last stage's commit
    groundtruth = sequence_dir / "groundtruth.txt"
    rec_cfg = replace(rec_cfg, images=rec_cfg.images or str(sequence_dir),  # points.ply colours
                      bag_topics=rec_cfg.bag_topics or track_cfg.bag_topics or None)
    workspace = reconstruct(rec_cfg, tracks_path,
                            rig_path, out_dir / "reconstruction",
                            groundtruth=groundtruth if groundtruth.is_file() else None,
                            overwrite=overwrite, progress=progress)
    results["reconstruct"] = workspace
    notify("reconstruct", workspace)

    release_held_interrupt()     # a Ctrl-C since the last stage's commit
    colmap_dir = Path(workspace) / "colmap"
    if overwrite or not colmap_dir.is_dir():
        export(ExportConfig(images=str(sequence_dir), bag_topics=track_cfg.bag_topics or None),
               workspace, "colmap", colmap_dir, overwrite=True)
    results["export"] = colmap_dir
    notify("export", colmap_dir)

    if cfg.compare_batch:
        from mvba.compare import compare_batch

        release_held_interrupt()     # a Ctrl-C since the last stage's commit
        if not cfg.reference:
            cmp_cfg.reference = False
        results["compare-batch"] = compare_batch(cmp_cfg, workspace,
                                                 sequence_dir=None if bag else sequence_dir,
                                                 overwrite=overwrite, progress=progress)
        notify("compare-batch", results["compare-batch"])
        check = batch_calibration_check(results, sequence_dir, out_dir)
        if check is not None:
            results["batch_calibration_check"] = check
    return results


def _run_inputs(sequence_dir: str | Path | None, calibration_dir: str | Path | None,
                cfg: RunConfig, rig_path: str | Path | None) -> tuple[Path, Path | None, bool]:
    """(sequence folder or ROS bag, calibration folder or None when not calibrating, whether
    the sequence is a bag): the bundled sample when `sequence_dir` is None; InputError for a
    missing sequence or rig (`mvba.io.rosbag.check_run_inputs`)."""
    from mvba.io.rosbag import check_run_inputs

    if sequence_dir is None:
        sequence_dir = SAMPLE_SEQUENCE
        if calibration_dir is None and cfg.calibrate:
            calibration_dir = SAMPLE_CALIBRATION
    sequence_dir = Path(sequence_dir)
    calibrating = calibration_dir is not None and cfg.calibrate
    bag = check_run_inputs(sequence_dir, rig_path, calibrating)    # a folder or a ROS bag
    return sequence_dir, Path(calibration_dir) if calibrating else None, bag


def _run_calibrate(cfg: RunConfig, calibration_dir: Path, target_path: str | Path | None,
                   out_dir: Path, overwrite: bool, progress: Callable | None,
                   results: dict[str, Path]) -> None:
    """The calibrate stage -> results["calibrate"] (rig.yaml) and, when the calibration set has
    a rig.yaml, results["calibration_check"] (calibration_vs_rig.json)."""
    from mvba.calibration import CalibrationConfig, calibrate
    from mvba.config import load_config

    target = Path(target_path) if target_path else calibration_dir / "truth" / "target.yaml"
    if not target.is_file():
        raise InputError(f"{target}: target description not found; pass --target "
                         "configs/targets/<board>.yaml for the calibration set")
    ccfg = load_config(CalibrationConfig, cfg.calibrate_config)
    if target_path is None:
        ccfg = with_room_boards(ccfg, target)
    paths = calibrate(ccfg, calibration_dir, target, out_dir / "calibration" / "rig.yaml",
                      overwrite=overwrite, progress=progress)
    results["calibrate"] = paths["rig"]
    reference_rig = calibration_dir / "rig.yaml"
    if reference_rig.is_file():
        results["calibration_check"] = compare_rigs(
            paths["rig"], reference_rig, out_dir / "calibration" / "calibration_vs_rig.json")


def batch_calibration_check(results: dict[str, Path], sequence_dir: Path,
                            out_dir: Path) -> Path | None:
    """The calibrating batch's refined rig against the sequence's own rig.yaml (for the sample:
    the true rig), when `mvba run` calibrated the rig it used ->
    `calibration/batch_calibration_vs_rig.json`; None when there is nothing to compare."""
    batch_rig = Path(results["reconstruct"]) / "batch_ceres" / "rig.yaml"
    reference = sequence_dir / "rig.yaml"
    if "calibrate" not in results or not batch_rig.is_file() or not reference.is_file():
        return None
    return compare_rigs(batch_rig, reference,
                        out_dir / "calibration" / "batch_calibration_vs_rig.json")


def run_summary(results: dict[str, Path], out_dir: str | Path) -> RunQuality:
    """The quality table of a finished run (`mvba.quality.RunQuality`: every figure with its
    meaning and verdict), also written to `<out_dir>/run_summary.json`; `str()` of it is what
    `mvba run` prints."""
    from mvba.io.manifest import check_replaceable
    from mvba.quality import run_quality

    summary = run_quality(results, out_dir)
    path = Path(out_dir) / "run_summary.json"
    check_replaceable(path, "json")
    summary.save(path)
    return summary


def stage_rig(results: dict[str, Path], sequence_dir: Path,
              rig_path: str | Path | None = None) -> Path:
    """The rig of track, reconstruct and compare-batch: the one `mvba run` calibrated
    (`results["calibrate"]`), else `rig_path` (--rig), else the sequence's own rig.yaml."""
    if "calibrate" in results:
        return Path(results["calibrate"])
    return Path(rig_path) if rig_path is not None else sequence_dir / "rig.yaml"


def with_room_boards(ccfg, target: Path):
    """A calibration room rendered by `mvba simulate` (the sample's): the other boards
    (`target_board<j>.yaml` beside `target`) as `extra_targets`, unless the config lists some."""
    if ccfg.extra_targets:
        return ccfg
    import dataclasses
    import re

    name = re.compile(re.escape(target.stem) + r"_board(\d+)\.yaml")
    found = [(int(m.group(1)), p) for p in target.parent.glob(f"{target.stem}_board*.yaml")
             if (m := name.fullmatch(p.name))]
    if not found:
        return ccfg
    return dataclasses.replace(ccfg, extra_targets=[str(p) for _, p in sorted(found)])


def compare_rigs(estimated_path: str | Path, reference_path: str | Path,
                 out_path: str | Path) -> Path:
    """Per-camera differences of an estimated rig from a reference rig -> JSON; returns the path.

    Both rigs are expressed relative to their first camera (a calibration's rig frame is its
    reference camera), so `cam_i_from_cam0` is compared: rotation angle (deg) and translation
    (mm); intrinsics: focal length (relative, %) and principal point (px). Where the estimate's
    rig frame is its camera 0 and it has a `sigma` block, the errors per axis are also divided
    by that sigma (`rotation_over_sigma`, `translation_over_sigma`, `focal_over_sigma`).
    """
    from mvba.io.atomic import atomic_write_text
    from mvba.rig import Rig

    est, ref = Rig.load(estimated_path), Rig.load(reference_path)
    if est.names != ref.names:
        raise InputError(f"{estimated_path}: cameras {est.names} differ from the reference "
                         f"{ref.names}")
    e0_inv = est.cameras[0].cam_from_rig.inverse()
    r0_inv = ref.cameras[0].cam_from_rig.inverse()
    rows = []
    for ce, cr in zip(est.cameras, ref.cameras):
        rel_e = ce.cam_from_rig @ e0_inv
        rel_r = cr.cam_from_rig @ r0_inv
        pe, pr = np.asarray(ce.camera.params), np.asarray(cr.camera.params)
        d_rot = (rel_e @ rel_r.inverse()).log()[:3]       # left, camera axes (rad)
        d_t = rel_e.translation - rel_r.translation
        row = {"camera": ce.name, "model": ce.camera.model_name,
               "rotation_error_deg": math.degrees(rel_e.angle_to(rel_r)),
               "rotation_error_axes_deg": np.degrees(d_rot).tolist(),
               "translation_error_mm": 1000 * float(np.linalg.norm(d_t)),
               "translation_error_axes_mm": (1000 * d_t).tolist()}
        if ce.camera.model_name == cr.camera.model_name:
            row["focal_error_percent"] = [100 * float(abs(pe[i] / pr[i] - 1)) for i in (0, 1)]
            row["focal_error_signed_percent"] = [100 * float(pe[i] / pr[i] - 1) for i in (0, 1)]
            row["principal_point_error_px"] = [float(abs(pe[i] - pr[i])) for i in (2, 3)]
        row.update(_over_sigma(ce, est.cameras[0], d_rot, d_t, pe - pr
                               if ce.camera.model_name == cr.camera.model_name else None))
        rows.append(row)
    return atomic_write_text(out_path, json.dumps({"estimated": str(estimated_path),
                                                   "reference": str(reference_path),
                                                   "cameras": rows}, indent=2))


def _over_sigma(cam, cam0, d_rot: np.ndarray, d_t: np.ndarray, d_params) -> dict:
    """Errors divided by the estimate's own sigma block (rig frame = its camera 0 only: then
    cam_from_rig's sigma is that of cam_i_from_cam0); {} where that does not hold."""
    frame_is_cam0 = cam0.cam_from_rig.allclose(cam0.cam_from_rig.identity(), angle_tol=1e-12,
                                               atol=1e-12)
    if cam.sigma is None or not frame_is_cam0:
        return {}
    sg = cam.sigma
    out = {}
    with np.errstate(invalid="ignore", divide="ignore"):
        if np.all(np.isfinite(sg.rotation)):
            out["rotation_sigma_deg"] = np.degrees(sg.rotation).tolist()
            out["rotation_over_sigma"] = (d_rot / sg.rotation).tolist()
            out["translation_sigma_mm"] = (1000 * sg.translation).tolist()
            out["translation_over_sigma"] = (d_t / sg.translation).tolist()
        if d_params is not None and np.all(np.isfinite(sg.params[:2])):
            out["focal_sigma_px"] = sg.params[:2].tolist()
            out["focal_over_sigma"] = (np.asarray(d_params)[:2] / sg.params[:2]).tolist()
    return out
