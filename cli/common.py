"""Shared CLI helpers: error mapping, common options, progress bars."""
from __future__ import annotations

import sys
from typing import Callable

import click


def run_stage(group: click.Group) -> None:
    """Run the click group; `MvbaError` -> 'mvba: error: ...' on stderr and exit 1."""
    from mvba.errors import MvbaError

    try:
        rc = group.main(standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("mvba: interrupted; outputs of the interrupted stage were not written",
                   err=True)
        sys.exit(130)
    except click.ClickException as e:  # usage errors
        e.show()
        sys.exit(e.exit_code)
    except MvbaError as e:
        click.echo(f"mvba: error: {e}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        click.echo("mvba: interrupted; outputs of the interrupted stage were not written",
                   err=True)
        sys.exit(130)
    sys.exit(rc if isinstance(rc, int) else 0)


def common_options(f: Callable) -> Callable:
    """--config, --overwrite, --quiet: accepted by every stage command."""
    f = click.option("--quiet", "-q", is_flag=True, help="No progress bars.")(f)
    f = click.option("--overwrite", is_flag=True, help="Replace existing outputs.")(f)
    f = click.option("--config", "config_path", type=click.Path(dir_okay=False),
                     default=None, help="YAML config overriding the stage defaults.")(f)
    return f


def progress(iterable=None, total=None, desc: str = "", quiet: bool = False):
    """A tqdm progress bar on a terminal (stderr), silent with --quiet or when not a tty."""
    from tqdm import tqdm

    disable = quiet or not sys.stderr.isatty()
    return tqdm(iterable, total=total, desc=desc, disable=disable, leave=False,
                dynamic_ncols=True)
