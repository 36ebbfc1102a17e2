"""Shared CLI helpers: error mapping, common options, progress bars."""
from __future__ import annotations

import contextlib
import errno
import sys
from typing import Callable, Iterator

import click


INTERRUPTED = "mvba: interrupted; outputs of the interrupted stage were not written"


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def run_stage(group: click.Group) -> None:
    """Run the click group. Every failure the user can act on ends in ONE line on stderr:
    `MvbaError` -> 'mvba: error: ...', exit 1; a usage error (unknown option, bad choice,
    missing argument) -> 'mvba: error: ...; see 'mvba CMD --help'', exit 2; Ctrl-C -> 'mvba:
    interrupted; ...', exit 130. Anything else is a bug and keeps its traceback."""
    from mvba.errors import MvbaError

    try:
        rc = group.main(standalone_mode=False, prog_name="mvba")
    except (click.exceptions.Abort, KeyboardInterrupt):
        click.echo(INTERRUPTED, err=True)
        sys.exit(130)
    except click.UsageError as e:
        hint = f"; see '{e.ctx.command_path} --help'" if e.ctx is not None else ""
        click.echo(f"mvba: error: {_one_line(e.format_message()).rstrip('.')}{hint}", err=True)
        sys.exit(e.exit_code)
    except click.ClickException as e:
        click.echo(f"mvba: error: {_one_line(e.format_message())}", err=True)
        sys.exit(e.exit_code)
    except MvbaError as e:
        click.echo(f"mvba: error: {_one_line(e)}", err=True)
        sys.exit(1)
    sys.exit(rc if isinstance(rc, int) else 0)


@contextlib.contextmanager
def disk_full_is_an_error(output) -> Iterator[None]:
    """A full disk (ENOSPC, EDQUOT) met by any writer inside the block -> `DiskFullError`
    naming the stage's `output`: "disk full while writing OUTPUT: free space and re-run".

    `mvba.io.atomic` already reports it for what it writes; this catches the writers that do
    not go through it (zip streams, native libraries' files, logs).
    """
    from mvba.errors import DiskFullError

    try:
        yield
    except OSError as e:
        if e.errno in (errno.ENOSPC, errno.EDQUOT):
            raise DiskFullError(output) from None
        raise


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
