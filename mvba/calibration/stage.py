"""The `mvba calibrate` stage: images of a board -> rig.yaml, calibration_report.json, plots."""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path

from mvba.calibration.config import CalibrationConfig
from mvba.calibration.detect import list_images
from mvba.calibration.pipeline import calibrate_detections, detect_board
from mvba.calibration.report import (build_report, plot_coverage, plot_names, plot_residuals,
                                     plot_view_rms)
from mvba.calibration.target import load_target
from mvba.io.atomic import atomic_write_bytes, atomic_write_text

logger = logging.getLogger(__name__)

REPORT_NAME = "calibration_report.json"


def output_paths(out_path: str | Path, plots: bool = True) -> dict[str, Path]:
    """Where `calibrate` writes: rig, report and (optionally) plots, all beside rig.yaml."""
    out = Path(out_path)
    paths = {"rig": out, "report": out.parent / REPORT_NAME}
    if plots:
        paths.update(plot_names(out))
    return paths


def calibrate(config: CalibrationConfig, images_dir: str | Path, target_path: str | Path,
              out_path: str | Path, overwrite: bool = False, progress=None) -> dict[str, Path]:
    """Calibrate a rig from board images; returns the paths written (see `output_paths`).

    images_dir holds one folder per camera with the same frame names (`detect.list_images`),
    target_path a board description (`target.load_target`). If rig.yaml exists and not
    `overwrite`, nothing is recomputed and the existing paths are returned. Bad input raises an
    `MvbaError` subclass before anything is written; rig.yaml is written last, so its presence
    means a finished calibration.
    """
    paths = output_paths(out_path, config.plots)
    if paths["rig"].exists() and not overwrite:
        logger.info("%s exists; calibration skipped (overwrite=True recomputes it)",
                    paths["rig"])
        return {k: p for k, p in paths.items() if p.exists()}
    t0 = time.perf_counter()
    target = load_target(target_path)
    images = list_images(images_dir)
    logger.info("%d cameras (%s), %d frames, %d images", len(images.camera_names),
                ", ".join(images.camera_names), len(images.frame_names), images.num_images)
    det, det_info = detect_board(images, target, config, progress=progress)
    t_det = time.perf_counter()
    result = calibrate_detections(det, target, config, progress=progress)
    result.timings = {"detection_s": t_det - t0, **result.timings}
    report = build_report(result, det, target, config, images_dir=Path(images_dir))
    report["detection"] = det_info
    blobs = {}
    if config.plots:
        blobs["residuals"] = plot_residuals(result)
        blobs["coverage"] = plot_coverage(result)
        blobs["view_rms"] = plot_view_rms(result, det, report)
    report["timings_s"]["total"] = round(time.perf_counter() - t0, 3)
    report["outputs"] = {k: str(p.name) for k, p in paths.items()}
    for w in report["warnings"]:
        logger.warning("%s", w)
    for k, data in blobs.items():
        atomic_write_bytes(paths[k], data)
    atomic_write_text(paths["report"], json.dumps(report, indent=2) + "\n")
    result.rig.save(paths["rig"])
    return paths
