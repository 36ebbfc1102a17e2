"""`mvba simulate CONFIG OUT`: render a synthetic rig sequence or calibration set."""
from __future__ import annotations

import functools

import click

from cli.common import common_options, disk_full_is_an_error, progress


EPILOG = """\b
Examples:
  mvba simulate sample_uav sim_seq --frames 40 --seed 1
"""


@click.command("simulate", epilog=EPILOG)
@click.argument("config", metavar="CONFIG")
@click.argument("out", type=click.Path(file_okay=False))
@click.option("--frames", type=int, default=None, help="Number of frame sets (overrides CONFIG).")
@click.option("--seed", type=int, default=None, help="Random seed (overrides CONFIG).")
@common_options
def command(config: str, out: str, frames: int | None, seed: int | None,
            config_path: str | None, overwrite: bool, quiet: bool) -> None:
    """Render a rig sequence (images, rig.yaml, groundtruth.txt, truth/) into OUT.

    CONFIG is a YAML file or a preset name from configs/simulate/ (e.g. uav4_paper,
    sample_uav, sample_calib); --config FILE overrides some of its keys.
    """
    from mvba.config import override
    from mvba.io.manifest import check_output_path
    from mvba.synthetic.stage import load_simulate_config, simulate

    check_output_path(out)             # "", "." or a parent: before any work
    cfg = load_simulate_config(config, extra=config_path)
    cfg = override(cfg, {"frames": frames, "seed": seed})
    with disk_full_is_an_error(out):
        path = simulate(cfg, out, overwrite=overwrite,
                        progress=functools.partial(progress, quiet=quiet))
    click.echo(f"simulated {cfg.frames} frame sets of {cfg.kind} -> {path}")
