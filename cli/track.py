"""`mvba track SEQUENCE --out DIR`: KLT tracks per fisheye camera + stereo association."""
from __future__ import annotations

import click

from cli.common import common_options, disk_full_is_an_error, progress


EPILOG = """\b
Examples:
  mvba track sample_data/uav --out tracks
  mvba track my_sequence --rig rig.yaml --out tracks --preview previews
  mvba track run.bag --rig rig.yaml --out tracks --topics cam0=/cam0/image,cam1=/cam1/image

\b
ROS bags: SEQUENCE may be a ROS 1 .bag file or a ROS 2 bag folder (metadata.yaml; sqlite3 or
mcap) of sensor_msgs/Image (mono8, mono16, bgr8, rgb8, ...) or CompressedImage (png, jpeg)
topics. --topics (or bag_topics in --config) says which topic is which camera; without it each
camera takes the one image topic whose name has the camera's name as a part (/cam0/image_raw).
Frame sets are formed by header stamp within bag_sync_tolerance seconds (default: a quarter of
the median frame period); a camera missing from a set is a missing frame (allow_missing_frames).
See docs/formats.md.
"""


@click.command("track", epilog=EPILOG)
@click.argument("sequence", type=click.Path())
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False), default=None,
              help="rig.yaml (default: SEQUENCE/rig.yaml).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True,
              help="Output folder; tracks.npz is written there.")
@click.option("--preview", "preview_dir", type=click.Path(file_okay=False), default=None,
              help="Write PNG pictures of tracks and associations into this folder.")
@click.option("--topics", "topics", default=None, metavar="CAM=TOPIC,...",
              help="With a ROS bag: the image topic of each camera (overrides bag_topics).")
@common_options
def command(sequence, rig_path, out_dir, preview_dir, topics, config_path, overwrite, quiet):
    """Track features through SEQUENCE (one image folder or video per camera, or a ROS bag)
    and associate
    them across the rig's stereo pairs; writes OUT/tracks.npz (resumable: a re-run continues)."""
    from mvba.config import load_config, override
    from mvba.io.manifest import check_output_path
    from mvba.tracking import TrackConfig, track

    check_output_path(out_dir, replaced=False)      # "" is a mistake, not "."
    if preview_dir is not None:
        _check_preview(preview_dir, sequence)
    cfg = load_config(TrackConfig, config_path)
    if topics is not None:
        from mvba.io.rosbag import parse_topics

        cfg = override(cfg, {"bag_topics": parse_topics(topics)}, source="--topics")

    def bar(iterable, total=None, desc=""):
        return progress(iterable, total=total, desc=desc, quiet=quiet)

    with disk_full_is_an_error(out_dir):
        path = track(cfg, sequence, rig_path, out_dir, overwrite=overwrite, progress=bar,
                     preview_dir=preview_dir)
    from mvba.results import TrackSummary

    click.echo(f"{path}: {TrackSummary.load(path)}")


def _check_preview(preview_dir: str, sequence: str) -> None:
    """--preview: writable, and not inside SEQUENCE (its PNGs would be read as images by the
    next `mvba track`); one line before any work (issue 14)."""
    from pathlib import Path

    from mvba.errors import OutputError
    from mvba.io.atomic import check_writable
    from mvba.io.manifest import check_output_path

    check_output_path(preview_dir, replaced=False)
    p, seq = Path(preview_dir).resolve(), Path(sequence).resolve()
    if p == seq or seq in p.parents:
        raise OutputError(f"{preview_dir}: --preview is inside the sequence folder {sequence}; "
                          "its pictures would be read as images by the next `mvba track`: "
                          "choose a folder outside it")
    if p.exists() and not p.is_dir():
        raise OutputError(f"{preview_dir}: --preview exists and is not a folder; choose a "
                          "folder")
    check_writable(p / ".mvba-preview" if p.is_dir() else p, overwrite=False)
