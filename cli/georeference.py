"""`mvba georeference WORKSPACE --gnss gnss.csv`: the model in the local ENU frame of the GNSS
fixes and in a user CRS (docs/georeferencing.md)."""
from __future__ import annotations

import click

from cli.common import disk_full_is_an_error

EPILOG = """\b
Examples:
  mvba georeference ws --gnss gnss.csv --antenna 0,0,0.10 --crs EPSG:25832
  mvba georeference ws --gnss-images flight/cam0
  mvba georeference ws --gnss gnss.csv --antenna 0,0,0.10 --adjust
  mvba export ws/georeferenced --format colmap --out ws/georeferenced/colmap
"""


def _vector3(ctx, param, value: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in value.split(","))
    except ValueError:
        v = ()
    if len(v) != 3:
        raise click.BadParameter(f"expected three numbers X,Y,Z (m), found {value!r}")
    return v


@click.command("georeference", epilog=EPILOG)
@click.argument("workspace", type=click.Path(file_okay=False))
@click.option("--gnss", "gnss_path", type=click.Path(dir_okay=False), default=None,
              help="CSV of GNSS fixes: timestamp,lat,lon,height[,sigma_e,sigma_n,sigma_u] "
                   "(WGS84) or timestamp,x,y,z with a '# crs: EPSG:N' line.")
@click.option("--gnss-images", "gnss_images", type=click.Path(file_okay=False), default=None,
              help="Instead of --gnss: a camera folder whose JPEG/TIFF images carry EXIF GPS "
                   "tags (heights above sea level).")
@click.option("--antenna", "antenna", default="0,0,0", callback=_vector3, show_default=True,
              help="Antenna position in the rig frame X,Y,Z (m): the lever arm.")
@click.option("--time-offset", "time_offset", type=float, default=0.0, show_default=True,
              help="Seconds added to the GNSS timestamps to reach the sequence's clock.")
@click.option("--crs", "crs", default=None,
              help="Also write the trajectory in this CRS (e.g. EPSG:25832).")
@click.option("--out", "out", type=click.Path(file_okay=False), default=None,
              help="Folder to write (default WORKSPACE/georeferenced).")
@click.option("--adjust", is_flag=True,
              help="Then bundle-adjust the map with the fixes as position priors (Ceres; the "
                   "calibration held, the datum from the fixes).")
@click.option("--overwrite", is_flag=True, help="Replace an existing output.")
@click.option("--quiet", "-q", is_flag=True, help="No progress output.")
def command(workspace: str, gnss_path: str | None, gnss_images: str | None, antenna,
            time_offset: float, crs: str | None, out: str | None, adjust: bool,
            overwrite: bool, quiet: bool) -> None:
    """Georeference the model of WORKSPACE (an `mvba reconstruct` output) with GNSS fixes of
    the antenna: a robust rigid alignment (Huber weights, 5-sigma outlier rejection) of the
    antenna's path to the fixes; writes the model (ENU), trajectory_enu.txt,
    flight_path.geojson/.kml, trajectory_<crs>.txt and georeference.json."""
    from pathlib import Path

    from mvba.geo.stage import georeference
    from mvba.io.manifest import check_output_path

    target = Path(out) if out is not None else Path(workspace) / "georeferenced"
    check_output_path(target)
    with disk_full_is_an_error(target):
        result = georeference(workspace, gnss_path, target, antenna_in_rig=antenna,
                              time_offset_s=time_offset, crs=crs, overwrite=overwrite,
                              gnss_images=gnss_images, adjust=adjust)
    click.echo(str(result))
