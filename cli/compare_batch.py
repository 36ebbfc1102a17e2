"""`mvba compare-batch DIR`: calibrating Ceres batch BA and the comparisons of a workspace."""
from __future__ import annotations

import functools

import click

from cli.common import common_options, disk_full_is_an_error, progress


EPILOG = """\b
Examples:
  mvba compare-batch ws --no-reference
"""


@click.command("compare-batch", epilog=EPILOG)
@click.argument("workspace", type=click.Path(file_okay=False))
@click.option("--sequence", "sequence", type=click.Path(file_okay=False), default=None,
              help="Sequence folder (images, groundtruth.txt); default: from report.json.")
@click.option("--no-reference", is_flag=True, help="Skip pycolmap's SIFT reference pipeline.")
@common_options
def command(workspace: str, sequence: str | None, no_reference: bool, config_path: str | None,
            overwrite: bool, quiet: bool) -> None:
    """Calibrating batch BA through Ceres (pycolmap) on the workspace DIR of `mvba reconstruct`,
    compared with the incremental solution, mvba's own batch mode, pycolmap's reference
    reconstruction and the ground truth. Writes DIR/comparison.json and DIR/compare_*.png."""
    from mvba.compare import CompareConfig, compare_batch
    from mvba.config import load_config, override

    cfg = load_config(CompareConfig, config_path)
    if no_reference:
        cfg = override(cfg, {"reference": False})
    with disk_full_is_an_error(workspace):
        path = compare_batch(cfg, workspace, sequence_dir=sequence, overwrite=overwrite,
                             progress=functools.partial(progress, quiet=quiet))
    click.echo(_summary(path))


def _summary(path) -> str:
    import json

    d = json.loads(open(path, encoding="utf-8").read())
    lines = [f"comparison -> {path}"]
    for name, s in d["solutions"].items():
        st = s.get("status")
        extra = s.get("error") or s.get("reason") or ""
        lines.append(f"  {name:20s} {st}{': ' + extra if extra and st != 'ok' else ''}")
    cb = d["solutions"].get("ceres_batch") or {}
    if cb.get("status") == "ok":
        from mvba.results import CeresBatchSummary

        lines += [f"  {x}" for x in str(CeresBatchSummary.from_dict(cb)).splitlines()]
    for name, dev in (d.get("incremental_vs_batch") or {}).items():
        sm = dev["summary"]
        pos = max((sm[k]["max_abs"] or 0.0) for k in ("dx", "dy", "dz"))
        lines.append(f"  incremental vs {name}: max |dpos| {1e3 * pos:.2f} mm, max angle "
                     f"{1e3 * (sm['angle_gon']['max_abs'] or 0):.2f} mgon")
    gt = d.get("ground_truth") or {}
    for name in ("incremental", "mvba_batch", "ceres_batch", "pycolmap_reference"):
        e = (gt.get(name) or {}).get("keyframes") or {}
        if e.get("status") == "ok":
            lines.append(f"  ATE (keyframes, SE3) {name:20s} {100 * e['ate_se3']['rmse']:.2f} cm")
    lines += _georeference_lines(d["solutions"], gt)
    se = (gt.get("ceres_batch") or {}).get("scale_error") or {}
    if se.get("status") == "ok" and se.get("sigma_relative"):
        post = se.get("sigma_relative_a_posteriori")
        lines.append(f"  scale error (ceres_batch vs truth) {100 * se['relative']:+.3f} %, sigma "
                     f"{100 * se['sigma_relative']:.3f} % a priori"
                     + (f", {100 * post:.3f} % a posteriori" if post else ""))
    return "\n".join(lines)


def _georeference_lines(solutions: dict, gt: dict) -> list[str]:
    """The batches' GNSS/INS priors and the absolute errors in ENU (issue 18)."""
    lines = []
    for name in ("mvba_batch", "ceres_batch"):
        g = (solutions.get(name) or {}).get("georeference")
        if g:
            held = "no keyframe fixed" if name == "mvba_batch" else "no frame set held"
            lines.append(f"  {name} georeferenced ({g['world_frame']}): "
                         f"{g['position_priors']} position priors ({g['fixes_used']} fixes, "
                         f"{g['fixes_rejected']} rejected), {g['attitude_priors']} attitude "
                         f"priors ({g['attitudes_used']} attitudes, {g['attitudes_rejected']} "
                         f"rejected); {held}")
    if not lines:
        return []
    for name in ("incremental", "mvba_batch", "ceres_batch"):
        e = ((gt.get(name) or {}).get("absolute_enu") or {}).get("keyframes") or {}
        if e.get("status") == "ok":
            lines.append(f"  absolute (keyframes, ENU, no alignment) {name:12s} "
                         f"{100 * e['position_rms_m']:.2f} cm RMS, "
                         f"{e['rotation_rms_deg']:.4f} deg RMS")
    return lines
