"""`mvba view WORKSPACE`: the reconstruction in the rerun viewer, or as a `.rrd` recording."""
from __future__ import annotations

import click

from cli.common import disk_full_is_an_error

EPILOG = """\b
Examples:
  mvba view mvba_out                        # opens the rerun viewer (needs a display)
  mvba view mvba_out --save run.rrd         # headless: write a recording ...
  rerun run.rrd                             # ... and open it where there is a display
"""


@click.command("view", epilog=EPILOG)
@click.argument("workspace", type=click.Path(file_okay=False))
@click.option("--save", "save", type=click.Path(dir_okay=False), default=None,
              help="Write the recording to this .rrd file (no viewer unless --spawn).")
@click.option("--spawn", is_flag=True,
              help="Open the rerun viewer (the default without --save).")
@click.option("--overwrite", is_flag=True, help="Replace an existing .rrd written by mvba view.")
def command(workspace: str, save: str | None, spawn: bool, overwrite: bool) -> None:
    """Show the result of `mvba reconstruct` (or of `mvba run`: its reconstruction/) in rerun:
    the trajectory, every keyframe's camera frusta, the points coloured by their number of
    observations, the points at infinity as directions on a sky sphere, and a timeline over
    the frame sets with the rig and each frame set's status. See docs/viewing.md."""
    import os
    from pathlib import Path

    from mvba.errors import InputError, OutputError
    from mvba.io.atomic import lock_for_command
    from mvba.viewer import load_scene, recording_is_mvba, workspace_of, write_recording

    ws = workspace_of(workspace)                 # a wrong folder fails first
    spawn = spawn or save is None
    if spawn and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
                      or os.name == "nt" or os.uname().sysname == "Darwin"):
        raise InputError("no display to open the rerun viewer on ($DISPLAY is not set); pass "
                         "--save FILE.rrd and open it with `rerun FILE.rrd` where there is one")
    if save is not None:
        if not save.endswith(".rrd"):
            raise OutputError(f"{save}: a rerun recording is a .rrd file; pass --save NAME.rrd")
        path = Path(save)
        if path.exists() and not (overwrite and recording_is_mvba(path)):
            raise OutputError(f"{save}: exists" + (
                "; pass --overwrite to replace it" if recording_is_mvba(path) else
                " and was not written by mvba view; mvba never replaces what it did not "
                "write: choose another file"))
        lock_for_command(path)          # issue 14: a second run on this file fails at once
    scene = load_scene(ws)
    with disk_full_is_an_error(save or "."):
        written = write_recording(scene, save=save, spawn=spawn)
    n_reg = int(scene.registered.sum())
    click.echo(f"{n_reg} of {len(scene.frame_names)} frame sets, {len(scene.keyframes)} "
               f"keyframes, {len(scene.points)} points, {len(scene.sky_directions)} at infinity"
               + (f" -> {written} (open it with: rerun {written})" if written else
                  " -> rerun viewer"))
