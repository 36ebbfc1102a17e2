"""The `mvba calibrate` stage: images of a board -> rig.yaml, calibration_report.json, plots."""
from __future__ import annotations

import errno
import json
import logging
import time
from pathlib import Path

from mvba.calibration.config import CalibrationConfig
from mvba.calibration.detect import IMAGE_SUFFIXES, list_images
from mvba.calibration.pipeline import calibrate_detections, detect_board
from mvba.calibration.report import (build_report, plot_coverage, plot_names, plot_residuals,
                                     plot_view_rms)
from mvba.calibration.target import load_target
from mvba.errors import DiskFullError, InputError, OutputError
from mvba.io.atomic import (atomic_write_bytes, atomic_write_text, check_writable,
                            output_lock, publish, recover, staging_dir)

logger = logging.getLogger(__name__)

REPORT_NAME = "calibration_report.json"
STAGING_NAME = "calibrate"      # the staging folder OUT_DIR/.calibrate.XXXX.partial/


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
    `MvbaError` subclass before anything is written.

    The outputs are published as one unit (`mvba.io.atomic.staging_dir` + `publish`, as
    compare-batch does): written into ``OUT_DIR/.calibrate.XXXX.partial/`` and moved beside
    rig.yaml together, rig.yaml (the done marker) last; every previous output of that name
    (the plots too, also when this run makes none) is replaced with them. An interrupt or a
    full disk leaves the previous complete outputs or none, never a mix.
    """
    paths = output_paths(out_path, config.plots)
    out = Path(out_path)
    folder = out.parent if str(out.parent) else Path(".")
    if folder.is_dir():
        recover(folder, STAGING_NAME)   # a run killed mid-publish: previous outputs back first
    # --- issue 14 hook (safety): reuse only a calibration of these images, board and config;
    # never replace a file of the unit that mvba did not write
    from mvba.io.manifest import calibration_reusable, check_unit_replaceable, fingerprint
    from mvba.io.manifest import folder_fingerprint
    fp = fingerprint({"images": folder_fingerprint(images_dir, IMAGE_SUFFIXES),
                      "target": target_path}, config)
    if paths["rig"].exists() and calibration_reusable(paths["rig"], paths["report"], fp,
                                                      overwrite):
        logger.info("%s exists; calibration skipped (overwrite=True recomputes it)",
                    paths["rig"])
        return {k: p for k, p in paths.items() if p.exists()}
    check_unit_replaceable(folder, unit_names(out))
    # --- end of hook
    t0 = time.perf_counter()
    target = load_target(target_path)
    images = list_images(images_dir, config.cameras)
    check_writable(out, overwrite=True)     # read-only or full: one line before the work
    logger.info("%d cameras (%s), %d frames, %d images", len(images.camera_names),
                ", ".join(images.camera_names), len(images.frame_names), images.num_images)
    det, det_info = detect_board(images, target, config, progress=progress)
    if len(det.camera) == 0:            # issue 14 hook (safety): was an IndexError
        raise InputError(f"{images_dir}: the board was found in none of the "
                         f"{images.num_images} images ({target.describe()}); check --target "
                         "(board type, corner counts) and that the images show the board")
    t_det = time.perf_counter()
    result = calibrate_detections(det, target, config, progress=progress)
    result.timings = {"detection_s": t_det - t0, **result.timings}
    blur = _measure_blur(result, images, det, target)
    report = build_report(result, det, target, config, images_dir=Path(images_dir))
    report["image_blur"] = [b.to_dict() for b in blur]
    report["detection"] = det_info
    blobs = {}
    if config.plots:
        blobs["residuals"] = plot_residuals(result)
        blobs["coverage"] = plot_coverage(result)
        blobs["view_rms"] = plot_view_rms(result, det, report)
    report["timings_s"]["total"] = round(time.perf_counter() - t0, 3)
    report["outputs"] = {k: str(p.name) for k, p in paths.items()}
    report["written_by"], report["fingerprint"] = "mvba", fp     # issue 14 hook (safety)
    for w in report["warnings"]:
        logger.warning("%s", w)
    _check_folder(folder)
    with output_lock(out), staging_dir(folder, STAGING_NAME) as stage:   # (a CLI run holds
        for k, data in blobs.items():               # the lock since `check_writable`)
            atomic_write_bytes(stage / paths[k].name, data)
        atomic_write_text(stage / paths["report"].name, json.dumps(report, indent=2) + "\n")
        result.rig.save(stage / paths["rig"].name)
        publish(stage, folder, unit_names(out))
    return paths


def _measure_blur(result, images, det, target) -> list:
    """Each calibrated camera's image blur from its board edges (`mvba.calibration.blur`),
    written into `result.rig` as the cameras' `image_blur_px` (the tracker's
    `klt.image_blur_px: rig`)."""
    from mvba.calibration.blur import measure_blur
    from mvba.calibration.detect import read_gray

    t0 = time.perf_counter()
    rig = result.rig
    cams = [rig.cameras[rig.index(n)].camera if n in rig.names else None
            for n in det.camera_names]
    column = [images.camera_names.index(n) for n in det.camera_names]
    row = [images.frame_names.index(n) for n in det.frame_names]

    def read(c: int, f: int):
        return read_gray(images.paths[column[c]][row[f]])

    blur = measure_blur(read, det, cams, target)
    for b in blur:
        if b.sigma_px is not None:
            rig = rig.replace_camera(rig.index(b.camera), image_blur_px=b.sigma_px)
        logger.info("%s: image blur %s (%d of %d board edges)", b.camera,
                    f"not measured: {b.reason}" if b.sigma_px is None
                    else f"{b.sigma_px:.3f} px", b.edges, b.edges_tried)
    result.rig = rig
    result.timings["image_blur_s"] = time.perf_counter() - t0
    return blur


def unit_names(out_path: str | Path) -> list[str]:
    """The names `calibrate` publishes as one unit beside rig.yaml: every plot (made or not),
    the report, rig.yaml last (its presence marks a finished calibration)."""
    out = Path(out_path)
    return [p.name for p in plot_names(out).values()] + [REPORT_NAME, out.name]


def _check_folder(folder: Path) -> None:
    """Create the output folder (parents too); `OutputError` (one line) when impossible."""
    if folder.is_dir():
        return
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        if e.errno in (errno.ENOSPC, errno.EDQUOT):
            raise DiskFullError(folder) from None
        raise OutputError(f"{folder}: cannot create output folder ({e.strerror}); choose a "
                          "writable location") from None
