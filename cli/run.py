"""`mvba run [SEQUENCE]`: every stage on a sequence (default: the bundled sample_data/)."""
from __future__ import annotations

import click

from cli.common import disk_full_is_an_error, progress


EPILOG = """\b
Examples:
  mvba run --out mvba_out
  mvba run my_sequence --calib my_calib --target board.yaml --out out
  mvba run run.bag --rig rig.yaml --topics cam0=/cam0/image_raw,cam1=/cam1/image_raw --out out

\b
ROS bags: SEQUENCE may be a ROS 1 .bag file or a ROS 2 bag folder, read as `mvba track` reads
it (--topics, bag_topics and bag_sync_tolerance in the track config; see `mvba track --help`).
A bag holds no rig.yaml: pass --rig, or --calib to calibrate one first. compare-batch then runs
without pycolmap's SIFT reference (it needs image files) and without ground truth.
"""


@click.command("run", epilog=EPILOG)
@click.argument("sequence", required=False, type=click.Path())
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="mvba_out",
              show_default=True, help="Output folder (one subfolder per stage).")
@click.option("--calib", "calibration_dir", type=click.Path(file_okay=False), default=None,
              help="Calibration image set to calibrate first; its rig is the rig of the "
                   "later stages (default for the sample: sample_data/calib).")
@click.option("--target", "target_path", type=click.Path(dir_okay=False), default=None,
              help="Board description of the calibration set (default: CALIB/truth/target.yaml).")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False), default=None,
              help="rig.yaml of the sequence when it is not calibrated here (default: "
                   "SEQUENCE/rig.yaml; needed for a ROS bag).")
@click.option("--topics", "topics", default=None, metavar="CAM=TOPIC,...",
              help="With a ROS bag: the image topic of each camera (as `mvba track`).")
@click.option("--no-calibrate", is_flag=True, help="Skip the calibration stage.")
@click.option("--no-compare", is_flag=True, help="Skip compare-batch.")
@click.option("--no-reference", is_flag=True,
              help="Skip pycolmap's own SIFT reconstruction inside compare-batch.")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="YAML RunConfig (stage config paths, which stages run).")
@click.option("--overwrite", is_flag=True, help="Recompute every stage.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bars.")
def command(sequence, out_dir, calibration_dir, target_path, rig_path, topics, no_calibrate,
            no_compare, no_reference, config_path, overwrite, quiet):
    """Run calibrate -> track -> reconstruct -> compare-batch on SEQUENCE (a folder or a ROS
    bag; default: the bundled sample_data/uav with its calibration set sample_data/calib) and
    print where the results are, then a quality table (also in OUT/run_summary.json): each
    figure with what it means, its threshold and a verdict (good / check / bad). The rig it
    calibrates is the rig of the later stages (without --calib or with --no-calibrate: --rig,
    else SEQUENCE/rig.yaml); with
    ground truth the table has the errors, the trajectories compared in the frame both rigs
    share (camera 0 where they differ).
    Finished stages are reused unless --overwrite."""
    from pathlib import Path

    from mvba.config import load_config, override
    from mvba.errors import ConfigError
    from mvba.io.atomic import lock_for_command
    from mvba.pipeline import RunConfig, run_all, run_summary

    if no_calibrate and (calibration_dir or target_path):
        given = "--calib" if calibration_dir else "--target"
        raise ConfigError(f"{given} names a calibration set but --no-calibrate skips the "
                          "calibration; drop one of the two")
    if calibration_dir and rig_path:
        raise ConfigError("--rig names the rig but --calib calibrates one; drop one of the two")
    bag_topics = None
    if topics is not None:
        from mvba.io.rosbag import parse_topics

        bag_topics = parse_topics(topics)
    cfg = load_config(RunConfig, config_path)
    if config_path:                 # stage configs named in the file are relative to it
        cfg = cfg.relative_to(Path(config_path).parent)
    cfg = override(cfg, {"calibrate": False if no_calibrate else None,
                         "compare_batch": False if no_compare else None,
                         "reference": False if no_reference else None})

    def bar(iterable, total=None, desc=""):
        return progress(iterable, total=total, desc=desc, quiet=quiet)

    def report(stage, path):
        click.echo(f"{stage:>14}: {path}")

    lock_for_command(out_dir)       # issue 14: a second run on this --out fails at once
    with disk_full_is_an_error(out_dir):
        results = run_all(sequence, out_dir, calibration_dir=calibration_dir,
                          target_path=target_path, config=cfg, overwrite=overwrite,
                          progress=bar, on_stage=report, rig_path=rig_path,
                          topics=bag_topics)
        summary = run_summary(results, out_dir)
    click.echo(str(summary))
    click.echo(f"results are in {out_dir}/ (look at them: mvba view {out_dir})")
