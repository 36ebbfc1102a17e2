"""`mvba run`: every stage chained on one sequence (default: the bundled `sample_data/`).

calibrate (on a calibration set, when one is given) -> track -> reconstruct -> COLMAP export of
the incremental model (`<workspace>/colmap/`, all registered frame sets) -> compare-batch.
The sequence is tracked with its own `rig.yaml` (for the sample: the true rig), so that the
trajectory is expressed in the rig frame of its `groundtruth.txt`; the calibration result is
compared with that rig camera by camera (`calibration/calibration_vs_rig.json`).
"""
from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from mvba.errors import InputError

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


def run_all(sequence_dir: str | Path | None, out_dir: str | Path,
            calibration_dir: str | Path | None = None, target_path: str | Path | None = None,
            config: RunConfig | None = None, overwrite: bool = False,
            progress: Callable | None = None,
            on_stage: Callable[[str, Path], None] | None = None) -> dict[str, Path]:
    """Run all stages; returns {stage: output path}. `on_stage(name, path)` after each stage.

    `sequence_dir` None means the bundled sample (and then its calibration set, unless
    `calibration_dir` is given).
    """
    from mvba.calibration import CalibrationConfig, calibrate
    from mvba.config import load_config
    from mvba.reconstruction import ReconstructConfig, reconstruct
    from mvba.tracking import TrackConfig, track

    cfg = config or RunConfig()
    if sequence_dir is None:
        sequence_dir = SAMPLE_SEQUENCE
        if calibration_dir is None and cfg.calibrate:
            calibration_dir = SAMPLE_CALIBRATION
    sequence_dir, out_dir = Path(sequence_dir), Path(out_dir)
    if not sequence_dir.is_dir():
        raise InputError(f"{sequence_dir}: sequence folder not found; expected a folder with "
                         "one image folder per camera (cam0/, cam1/, ...) and rig.yaml")
    rig_path = sequence_dir / "rig.yaml"
    if not rig_path.is_file():
        raise InputError(f"{rig_path}: rig file not found; `mvba run` reads the rig from "
                         "SEQUENCE/rig.yaml (written by `mvba calibrate` or `mvba simulate`)")
    # every stage's config is read before the first stage runs: a typo fails in a second,
    # not after tracking
    from mvba.compare import CompareConfig

    track_cfg = load_config(TrackConfig, cfg.track_config)
    rec_cfg = load_config(ReconstructConfig, cfg.reconstruct_config)
    cmp_cfg = load_config(CompareConfig, cfg.compare_config) if cfg.compare_batch else None
    notify = on_stage or (lambda name, path: None)
    results: dict[str, Path] = {}

    if calibration_dir is not None and cfg.calibrate:
        calibration_dir = Path(calibration_dir)
        target = Path(target_path) if target_path else calibration_dir / "truth" / "target.yaml"
        if not target.is_file():
            raise InputError(f"{target}: target description not found; pass --target "
                             "configs/targets/<board>.yaml for the calibration set")
        ccfg = load_config(CalibrationConfig, cfg.calibrate_config)
        paths = calibrate(ccfg, calibration_dir, target, out_dir / "calibration" / "rig.yaml",
                          overwrite=overwrite, progress=progress)
        results["calibrate"] = paths["rig"]
        reference_rig = calibration_dir / "rig.yaml"
        if reference_rig.is_file():
            results["calibration_check"] = compare_rigs(
                paths["rig"], reference_rig, out_dir / "calibration" / "calibration_vs_rig.json")
        notify("calibrate", paths["rig"])

    tracks_path = track(track_cfg, sequence_dir, rig_path,
                        out_dir / "tracks", overwrite=overwrite, progress=progress)
    results["track"] = tracks_path
    notify("track", tracks_path)

    groundtruth = sequence_dir / "groundtruth.txt"
    workspace = reconstruct(rec_cfg, tracks_path,
                            rig_path, out_dir / "reconstruction",
                            groundtruth=groundtruth if groundtruth.is_file() else None,
                            overwrite=overwrite, progress=progress)
    results["reconstruct"] = workspace
    notify("reconstruct", workspace)

    from mvba.compare import export

    colmap_dir = Path(workspace) / "colmap"
    if overwrite or not colmap_dir.is_dir():
        export(workspace, "colmap", colmap_dir, overwrite=True)
    results["export"] = colmap_dir
    notify("export", colmap_dir)

    if cfg.compare_batch:
        from mvba.compare import compare_batch

        if not cfg.reference:
            cmp_cfg.reference = False
        results["compare-batch"] = compare_batch(cmp_cfg, workspace, sequence_dir=sequence_dir,
                                                 overwrite=overwrite, progress=progress)
        notify("compare-batch", results["compare-batch"])
    return results


def compare_rigs(estimated_path: str | Path, reference_path: str | Path,
                 out_path: str | Path) -> Path:
    """Per-camera differences of an estimated rig from a reference rig -> JSON; returns the path.

    Both rigs are expressed relative to their first camera (a calibration's rig frame is its
    reference camera), so `cam_i_from_cam0` is compared: rotation angle (deg) and translation
    (mm); intrinsics: focal length (relative, %) and principal point (px).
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
        row = {"camera": ce.name, "model": ce.camera.model_name,
               "rotation_error_deg": math.degrees(rel_e.angle_to(rel_r)),
               "translation_error_mm": 1000 * float(np.linalg.norm(rel_e.translation
                                                                    - rel_r.translation))}
        if ce.camera.model_name == cr.camera.model_name:
            row["focal_error_percent"] = [100 * float(abs(pe[i] / pr[i] - 1)) for i in (0, 1)]
            row["principal_point_error_px"] = [float(abs(pe[i] - pr[i])) for i in (2, 3)]
        rows.append(row)
    return atomic_write_text(out_path, json.dumps({"estimated": str(estimated_path),
                                                   "reference": str(reference_path),
                                                   "cameras": rows}, indent=2))
