"""`mvba rig import|export`: a rig from / to Kalibr, Basalt, COLMAP or ROS camera_info files."""
from __future__ import annotations

import click

FORMATS = ("kalibr", "basalt", "colmap", "ros")
MODELS = ("OPENCV_FISHEYE", "EUCM", "PINHOLE", "OPENCV", "DOUBLE_SPHERE")

IMPORT_EPILOG = """\b
Examples:
  mvba rig import camchain.yaml --format kalibr --out rig.yaml
  mvba rig import calibration.json --format basalt --stereo-pairs cam0:cam1 --out rig.yaml
  mvba rig import rig_config.json --cameras sparse/cameras.txt --format colmap --out rig.yaml
  mvba rig import left.yaml right.yaml --format ros --out rig.yaml
"""
EXPORT_EPILOG = """\b
Examples:
  mvba rig export rig.yaml --format kalibr --out camchain.yaml
  mvba rig export rig.yaml --format colmap --out colmap/rig_config.json   # + cameras.txt
  mvba rig export rig.yaml --format ros --cameras cam0,cam1 --out ros_info/
"""


def _pairs(value: str | None) -> tuple[tuple[str, str], ...] | None:
    if value is None:
        return None
    out = []
    for item in filter(None, (v.strip() for v in value.split(","))):
        a, sep, b = item.partition(":")
        if not sep or not a or not b:
            raise click.BadParameter(f"'{item}': expected CAM:CAM pairs separated by commas, "
                                     "e.g. cam0:cam1,cam2:cam3", param_hint="--stereo-pairs")
        out.append((a, b))
    return tuple(out)


GROUP_EPILOG = """\b
Examples:
  mvba rig import camchain.yaml --format kalibr --out rig.yaml
  mvba rig export rig.yaml --format basalt --out calibration.json
  mvba rig import --help
"""


@click.group("rig", context_settings={"help_option_names": ["-h", "--help"]},
             epilog=GROUP_EPILOG)
def command() -> None:
    """Bring a calibrated rig in from other tools, or hand mvba's rig.yaml to them.

    Formats: kalibr (camchain.yaml), basalt (calibration JSON), colmap (rig_config.json +
    cameras.txt), ros (camera_info YAML, one camera or a stereo pair). Each camera's model
    is mapped to mvba's (or fitted where the models differ) and the conversion error in
    pixels over the field of view is printed. docs/formats.md describes the formats.
    """


@command.command("import", epilog=IMPORT_EPILOG)
@click.argument("files", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--format", "fmt", type=click.Choice(FORMATS), required=True,
              help="Format of FILES (ros: one file per camera, left first).")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="rig.yaml to write.")
@click.option("--cameras", "colmap_cameras", type=click.Path(dir_okay=False), default=None,
              help="colmap: cameras.txt holding the rig's cameras in order (sizes, models).")
@click.option("--max-ray-angle-deg", type=click.FloatRange(0, 180, min_open=True),
              default=None, help="Half field of view of the lenses (default: what the model "
                                 "and image size allow).")
@click.option("--model", type=click.Choice(MODELS, case_sensitive=False), default=None,
              help="mvba model to fit for every camera (default: the exact one, else the "
                   "best fitting).")
@click.option("--stereo-pairs", default=None, metavar="A:B,C:D",
              help="Stereo pairs by camera name (default: from the file, where it has them).")
@click.option("--pixel-sigma", type=click.FloatRange(0, min_open=True), default=0.5,
              show_default=True, help="Std of a measured image point (px) for rig.yaml.")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out.")
@click.option("--quiet", "-q", is_flag=True, help="Print only the path written.")
def import_command(files, fmt, out, colmap_cameras, max_ray_angle_deg, model, stereo_pairs,
                   pixel_sigma, overwrite, quiet) -> None:
    """Read a rig from FILES (in --format) and write mvba's rig.yaml to --out."""
    import math

    from mvba.io.atomic import check_not_over_inputs, check_writable
    from mvba.rig_io import ImportOptions, import_rig

    inputs = {f"file {i}": f for i, f in enumerate(files)}
    if colmap_cameras:
        inputs["cameras"] = colmap_cameras
    check_not_over_inputs(out, inputs)
    check_writable(out, overwrite)
    opts = ImportOptions(
        max_ray_angle=None if max_ray_angle_deg is None else math.radians(max_ray_angle_deg),
        model=model.upper() if model else None, stereo_pairs=_pairs(stereo_pairs),
        pixel_sigma=pixel_sigma)
    result = import_rig(fmt, list(files), opts, colmap_cameras)
    path = result.rig.save(out)
    if not quiet:
        for line in result.lines():
            click.echo(line)
    click.echo(f"imported {len(result.rig)} cameras from {fmt} -> {path}")


@command.command("export", epilog=EXPORT_EPILOG)
@click.argument("rig_yaml", type=click.Path(dir_okay=False))
@click.option("--format", "fmt", type=click.Choice(FORMATS), required=True,
              help="Format to write.")
@click.option("--out", required=True, type=click.Path(),
              help="File to write (colmap: the rig config, cameras.txt goes beside it; ros: a "
                   "folder with CAMERA.yaml per camera).")
@click.option("--cameras", "names", default=None, metavar="A,B",
              help="Export only these cameras, in this order (ros takes one or two).")
@click.option("--overwrite", is_flag=True, help="Replace existing outputs.")
@click.option("--quiet", "-q", is_flag=True, help="Print only the paths written.")
def export_command(rig_yaml, fmt, out, names, overwrite, quiet) -> None:
    """Write the rig of RIG_YAML (mvba's rig.yaml) in --format to --out."""
    from mvba.io.atomic import check_not_over_inputs
    from mvba.rig import Rig
    from mvba.rig_io import export_rig, subset

    rig = Rig.load(rig_yaml)
    if names:
        rig = subset(rig, [n.strip() for n in names.split(",") if n.strip()])
    check_not_over_inputs(out, {"rig": rig_yaml})
    report = export_rig(rig, fmt, out, overwrite=overwrite)
    if not quiet:
        for line in report.lines():
            click.echo(line)
    click.echo(f"exported {len(rig)} cameras as {fmt} -> {out}")
