"""`mvba calibrate`: rig calibration from images of a chessboard or ChArUco board."""
from __future__ import annotations

import click

from cli.common import common_options, disk_full_is_an_error, progress

MODELS = ("OPENCV_FISHEYE", "EUCM", "PINHOLE", "OPENCV")


def _parse_models(values: tuple[str, ...]) -> tuple[str | None, dict[str, str]]:
    default, per_camera = None, {}
    for v in values:
        name, sep, model = v.rpartition("=")
        model = model.strip().upper()
        if model not in MODELS:
            raise click.BadParameter(f"unknown camera model '{model}' in '{v}'; choose one of "
                                     f"{', '.join(MODELS)}", param_hint="--model")
        if sep:
            if not name:
                raise click.BadParameter(f"'{v}': expected CAMERA=MODEL", param_hint="--model")
            per_camera[name.strip()] = model
        else:
            default = model
    return default, per_camera


EPILOG = """\b
Examples:
  mvba calibrate sample_data/calib --target sample_data/calib/truth/target.yaml --out calib/rig.yaml
  mvba calibrate my_images --target configs/targets/chessboard.yaml --model EUCM --model \\
      cam2=OPENCV_FISHEYE --out rig.yaml
"""


@click.command("calibrate", epilog=EPILOG)
@click.argument("images_dir", type=click.Path(file_okay=False, path_type=str))
@click.option("--target", "target", required=True, type=click.Path(dir_okay=False),
              help="Board description YAML (e.g. configs/targets/chessboard.yaml).")
@click.option("--model", "models", multiple=True, metavar="MODEL|CAMERA=MODEL",
              help="Camera model for every camera (OPENCV_FISHEYE, EUCM, PINHOLE, OPENCV), or "
                   "for one camera as cam2=EUCM; repeatable. Default: OPENCV_FISHEYE.")
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False),
              help="rig.yaml to write; calibration_report.json and the plots go beside it.")
@click.option("--cameras", "cameras", default=None, metavar="CAM0,CAM1,...",
              help="Camera folders of IMAGES_DIR to calibrate, in rig order (default: every "
                   "sub-folder holding images; an empty sub-folder is then an error).")
@common_options
def command(images_dir, target, models, out, cameras, config_path, overwrite, quiet):
    """Calibrate a camera rig (intrinsics and cam_from_rig) from board images.

    IMAGES_DIR holds one folder per camera; the same file name in two folders means the same
    instant (the board did not move in between):

    \b
        IMAGES_DIR/cam0/000000.png  000001.png ...
        IMAGES_DIR/cam1/000000.png  000001.png ...
        ...

    A camera may miss the board in any number of frames; every camera must see the board
    together with another camera at least once (cam_from_rig is chained through shared
    frames). A folder with images directly inside is a one-camera set named cam0. The rig
    frame is the first camera's (or --config's reference_camera). Translations are in the
    unit of the target's square_size (metres).

    Writes rig.yaml, calibration_report.json (RMS per camera and view, corners beyond 90 deg,
    rejected views, parameter standard deviations) and calibration_*.png next to it.
    """
    from mvba.calibration import CalibrationConfig
    from mvba.calibration.stage import calibrate, output_paths
    from mvba.config import load_config, override
    from mvba.io.manifest import check_output_path

    check_output_path(out, replaced=False)      # "" is a mistake, not "."
    default_model, per_camera = _parse_models(models)
    cfg = load_config(CalibrationConfig, config_path) if config_path else CalibrationConfig()
    cfg = override(cfg, {"model": default_model,
                         "camera_models": {**cfg.camera_models, **per_camera} if per_camera
                         else None}, source="--model")
    if cameras is not None:
        names = [c.strip() for c in cameras.split(",") if c.strip()]
        cfg = override(cfg, {"cameras": names}, source="--cameras")
    existed = output_paths(out, cfg.plots)["rig"].exists() and not overwrite

    def bar(it, total=None, desc=""):
        return progress(it, total=total, desc=desc, quiet=quiet)

    with disk_full_is_an_error(out):
        paths = calibrate(cfg, images_dir, target, out, overwrite=overwrite, progress=bar)
    if existed:
        click.echo(f"{out} exists; calibration skipped (pass --overwrite to recompute)")
        return
    if not quiet:
        import json

        rep = json.loads(paths["report"].read_text())
        s = rep["summary"]
        click.echo(f"calibrated {s['cameras']} camera(s) from {s['frames_used']} frames: "
                   f"{s['corners_used']} corners ({s['corners_beyond_90deg']} beyond 90 deg), "
                   f"RMS {s['rms_px']:.3f} px, {s['rejected_views']} view(s) rejected")
        blur = {b["camera"]: b for b in rep.get("image_blur", [])}
        for cam in rep["cameras"]:
            b = blur.get(cam["name"], {})
            seen = ("image blur not measured" if b.get("sigma_px") is None else
                    f"image blur {b['sigma_px']:.2f} px ({b['edges']} board edges)")
            click.echo(f"  {cam['name']}: {cam['model']} RMS {cam['rms_px']:.3f} px, "
                       f"{cam['views_used']} views, {seen}")
    click.echo("wrote " + ", ".join(str(p) for p in paths.values()))
