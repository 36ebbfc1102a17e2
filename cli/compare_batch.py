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
        lines += _ceres_lines(cb)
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
    se = (gt.get("ceres_batch") or {}).get("scale_error") or {}
    if se.get("status") == "ok" and se.get("sigma_relative"):
        post = se.get("sigma_relative_a_posteriori")
        lines.append(f"  scale error (ceres_batch vs truth) {100 * se['relative']:+.3f} %, sigma "
                     f"{100 * se['sigma_relative']:.3f} % a priori"
                     + (f", {100 * post:.3f} % a posteriori" if post else ""))
    return "\n".join(lines)


def _ceres_lines(cb: dict) -> list[str]:
    """Ceres batch: final cost, observations used / left out, the self-calibration."""
    ho = cb["handover"]
    left = sum(ho["observations_left_out_total"].values())
    wide = sum(ho.get("observations_wide", {}).values())
    lines = [f"  ceres batch: final cost {cb['final_cost']:.6g} (Ceres, {cb['iterations']} "
             f"iterations, {cb['termination']}); observations used "
             f"{ho['observations_used_total']} ({wide} beyond {ho['max_ray_angle_deg']:g} deg "
             f"by mvba's camera model, {ho.get('observations_used_beyond_90deg', 0)} beyond "
             f"90 deg), left out {left}"
             + (": " + ", ".join(f"{k} {v}" for k, v in ho["observations_left_out_total"].items()
                                 if v) if left else "")]
    sc = cb.get("self_calibration") or {}
    params = sc.get("parameters") or []
    with_prior = [e for e in params if e.get("sigma_prior") is not None]
    if sc.get("status") == "ok" and (with_prior or sc.get("held")):
        lines.append(f"  self-calibration (determined: sigma_post <= {sc['determined_ratio']:.2f}"
                     " x sigma_prior; ratio in brackets):")
        groups: dict = {}
        for e in with_prior:
            groups.setdefault((e["camera"], e["group"]), []).append(e)
        for (cam, grp), es in groups.items():
            det = [f"{e['param']} ({e['sigma_ratio']:.2f})" for e in es if e["determined"]]
            und = [f"{e['param']} ({e['sigma_ratio']:.2f})" for e in es if not e["determined"]]
            lines.append(f"    {cam} {grp}: determined {' '.join(det) or '-'}; not determined "
                         f"(estimated with the prior) {' '.join(und) or '-'}")
        held = [f"{e['camera']}.{e['param']}"
                + (f" ({e['sigma_ratio_at_start']:.2f})" if e.get("sigma_ratio_at_start")
                   is not None else "") for e in sc.get("held", [])]
        if held:
            lines.append(f"    held at the calibration (not determined at the start): "
                         f"{' '.join(held)}")
        dropped = (cb.get("rig_prior") or {}).get("dropped") or []
        if dropped:
            lines.append(f"    prior dropped (contradicted by the data, |w| > "
                         f"{cb['rig_prior']['flag_threshold']:g}): {' '.join(dropped)}")
        free = [e for e in params if e.get("sigma_prior") is None]
        if free:
            lines.append(f"    {len(free)} parameters without a prior estimated from the data "
                         "alone (sigmas in comparison.json)")
    elif sc.get("status") == "ok":
        lines.append("  self-calibration: no calibration prior (rig.yaml has no sigma blocks): "
                     "every refined parameter estimated from the data alone")
    return lines
