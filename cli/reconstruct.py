"""`mvba reconstruct TRACKS --rig rig.yaml --out DIR`: keyframes + incremental BA with points at
infinity (Schneider, Läbe & Förstner 2013); see docs/incremental_ba.md."""
from __future__ import annotations

import functools

import click

from cli.common import common_options, disk_full_is_an_error, progress


EPILOG = """\b
Examples:
  mvba reconstruct tracks --rig sample_data/uav/rig.yaml --groundtruth \\
      sample_data/uav/groundtruth.txt --images sample_data/uav --out ws
"""


@click.command("reconstruct", epilog=EPILOG)
@click.argument("tracks", type=click.Path())
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False), required=True,
              help="rig.yaml the tracks were made with.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True,
              help="Workspace folder to write (model.npz, trajectory.txt, points.ply, ...).")
@click.option("--groundtruth", "groundtruth", type=click.Path(dir_okay=False), default=None,
              help="TUM file (world_from_rig per frame set) to evaluate against.")
@click.option("--images", "images", type=click.Path(), default=None,
              help="The sequence (folder, video or bag) the tracks were made from: points.ply "
                   "takes its colours from its images (else grey by height).")
@common_options
def command(tracks: str, rig_path: str, out_dir: str, groundtruth: str | None,
            images: str | None, config_path: str | None, overwrite: bool, quiet: bool) -> None:
    """Reconstruct rig poses and a sparse map (points may lie at infinity) from TRACKS (a
    tracks.npz or the folder of `mvba track`): map initialisation from stereo rays, robust
    resection of every frame set, keyframes, forward intersection and incremental bundle
    adjustment. Writes DIR atomically; an existing workspace is kept unless --overwrite."""
    from mvba.config import load_config
    from mvba.io.manifest import check_output_path
    from mvba.reconstruction import ReconstructConfig, reconstruct

    check_output_path(out_dir)             # "", "." or a parent: before any work
    cfg = load_config(ReconstructConfig, config_path)
    if images is not None:
        cfg.images = images
    with disk_full_is_an_error(out_dir):
        path = reconstruct(cfg, tracks, rig_path, out_dir, groundtruth=groundtruth,
                           overwrite=overwrite,
                           progress=functools.partial(progress, quiet=quiet))
    click.echo(_summary(path))


def _summary(path) -> str:
    import json
    from pathlib import Path

    from mvba.results import BatchComparison, ReconstructionCounts

    rep = json.loads((Path(path) / "report.json").read_text(encoding="utf-8"))
    lines = [f"reconstruction -> {path}"]
    lines += [f"  {x}" for x in str(ReconstructionCounts.from_dict(rep["counts"])).splitlines()]
    if rep.get("batch"):
        lines.append(f"  {BatchComparison.from_dict(rep['batch'])}")
    e = rep.get("evaluation") or {}
    if e.get("ate_rmse_m") is not None:
        lines.append(f"  vs ground truth ({e['align']}): ATE rmse {100 * e['ate_rmse_m']:.2f} cm = "
                     f"{e['ate_rmse_percent_of_path']:.3f}% of {e['path_length_m']:.0f} m")
    segs = rep.get("segments") or []
    if len(segs) > 1:
        main = next((s for s in segs if s.get("in_model")), segs[0])
        lines.append(f"  {len(segs)} map segments (map lost, new map started): the model holds "
                     f"segment {main['segment']} (frame sets {main['first_frame']}.."
                     f"{main['last_frame']}); " + ", ".join(
                         f"segment {s['segment']}: {s['registered']} registered"
                         + ("" if s.get("kept") else " (dropped)")
                         for s in segs if not s.get("in_model")))
    if rep.get("scale_arbitrary"):
        lines.append("  WARNING: scale is arbitrary (rig without stereo pairs)")
    for w in rep.get("warnings", [])[:5]:
        lines.append(f"  warning: {w}")
    return "\n".join(lines)
