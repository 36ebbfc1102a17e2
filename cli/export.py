"""`mvba export DIR --format F --out PATH`: a workspace's model as COLMAP, PLY, JSON or TUM."""
from __future__ import annotations

import click

from cli.common import common_options, disk_full_is_an_error

FORMATS = ("colmap", "colmap-text", "ply", "json", "tum")


EPILOG = """\b
Examples:
  mvba export ws --format colmap --out ws/colmap_model
  mvba export ws --format tum --out trajectory.txt
"""


@click.command("export", epilog=EPILOG)
@click.argument("workspace", type=click.Path(file_okay=False))
@click.option("--format", "fmt", type=click.Choice(FORMATS), required=True,
              help="colmap / colmap-text: a COLMAP sparse model folder (pycolmap-readable); "
                   "ply: point cloud (far points on a sphere, flagged); json: poses, points, "
                   "points at infinity with uncertainty; tum: trajectory (world_from_rig).")
@click.option("--out", "out", type=click.Path(), required=True, help="Output file or folder.")
@common_options
def command(workspace: str, fmt: str, out: str, config_path: str | None, overwrite: bool,
            quiet: bool) -> None:
    """Export the model of an mvba workspace DIR (model.npz + rig.yaml; also DIR/batch_ceres)."""
    from pathlib import Path

    from mvba.compare import ExportConfig, export, export_kind
    from mvba.config import load_config
    from mvba.errors import OutputError
    from mvba.io.atomic import check_not_over_inputs, check_writable
    from mvba.io.manifest import check_output_path

    check_output_path(out)             # "", "." or a parent: before any work

    cfg = load_config(ExportConfig, config_path)
    ws = Path(workspace)
    check_not_over_inputs(out, {"model": ws / "model.npz", "rig": ws / "rig.yaml"})
    if not fmt.startswith("colmap") and Path(out).is_dir():
        raise OutputError(f"{out}: is a folder, format {fmt} writes a file; pass a file path "
                          "to --out")
    check_writable(out, overwrite, kind=export_kind(fmt))
    with disk_full_is_an_error(out):
        path, info = export(cfg, workspace, fmt, out, overwrite=overwrite)
    msg = f"exported {fmt} -> {path}"
    if fmt.startswith("colmap"):
        left = sum(info["observations_left_out_total"].values())
        points = info.get("points_written", info["points_handed_over"])
        obs = info.get("observations_written", info["observations_used_total"])
        msg += (f" ({info['frames_handed_over']} frames, {points} points, "
                f"{obs} observations; {left} left out: "
                + ", ".join(f"{k} {v}" for k, v in info["observations_left_out_total"].items()
                            if v) + ")")
        if "far_points" in info:
            where = ("left out, listed in" if info["far_points"] == "leave_out"
                     else "on the sphere, flagged in")
            msg += (f"; mean reprojection error {info['mean_reprojection_error_px']:.3f} px; "
                    f"{info['far_points_at_infinity']} points at infinity and "
                    f"{info['far_points_finite']} far points {where} "
                    f"{info['far_points_sidecar']}"
                    + (f" (their {info['observations_of_far_points_left_out']} observations "
                       "out too)" if info["far_points"] == "leave_out" else "") + "; "
                    f"{info['frames_without_observations']} "
                    "non-keyframe frame sets have poses but no keypoints (model.npz keeps "
                    "keyframe observations only)")
    click.echo(msg)
