"""`mvba` entry point: the click group, logging set-up and the one place errors become exit codes.

Every command module in `cli/` defines one click command and is registered below. Commands import
the library lazily inside their function body so that `mvba --help` stays instant.
"""
from __future__ import annotations

import os
import signal
import sys


def _interrupted_while_starting(signum, frame) -> None:
    """SIGINT while this module is imported (click and the commands, about 0.1 s; nothing is
    written yet): the one line and exit 130 at once (a KeyboardInterrupt there has no handler
    and would end in a traceback)."""
    what = "interrupted" if signum == signal.SIGINT else \
        f"terminated ({signal.Signals(signum).name})"
    os.write(2, f"mvba: {what}; outputs of the interrupted stage were not written\n".encode())
    os._exit(128 + signum)


_sigint_before_import = signal.getsignal(signal.SIGINT)
if _sigint_before_import is signal.default_int_handler:   # (not when ignored or owned)
    signal.signal(signal.SIGINT, _interrupted_while_starting)
_STOPS = [getattr(signal, n) for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n)]
_stops_before_import = {s: signal.getsignal(s) for s in _STOPS}
for _s, _h in _stops_before_import.items():       # SIGTERM / SIGHUP while importing: the same
    if _h is signal.SIG_DFL:
        signal.signal(_s, _interrupted_while_starting)

import logging  # noqa: E402

import click  # noqa: E402

from cli.common import run_stage  # noqa: E402


EPILOG = """\b
Examples:
  mvba run                          # every stage on the bundled sample_data/
  mvba track sample_data/uav --out tracks -v
  mvba rig import camchain.yaml --format kalibr --out rig.yaml
  mvba view mvba_out --save run.rrd  # the result as a rerun recording (or the viewer)
  mvba COMMAND --help               # each command's options and examples

-v / -q work before or after the command (mvba -v track ... = mvba track ... -v).
"""


@click.group(context_settings={"help_option_names": ["-h", "--help"]}, epilog=EPILOG)
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
@click.option("-q", "--quiet", is_flag=True, help="Less log output (errors only).")
@click.version_option(package_name="mvba")
def cli(verbose: int, quiet: bool) -> None:
    """mvba: calibration, tracking and incremental bundle adjustment for multi-camera
    fisheye rigs, with points at infinity."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s",
                        stream=sys.stderr)
    _set_log_level(verbose, quiet)


def _set_log_level(verbose: int, quiet: bool) -> None:
    level = logging.ERROR if quiet and not verbose else logging.WARNING - 10 * min(verbose, 2)
    logging.getLogger().setLevel(min(level, logging.WARNING))
    logging.getLogger("mvba").setLevel(level)
    # Python warnings of the libraries (numpy's RuntimeWarning on a NaN mean, ...) are log
    # records shown with -vv only: with fewer, stderr holds mvba's own lines (issue 14)
    logging.captureWarnings(False)      # (in-process re-runs: capture from this point on)
    logging.captureWarnings(True)
    logging.getLogger("py.warnings").setLevel(logging.DEBUG if verbose >= 2 else logging.ERROR)


def _verbose_after_command(ctx: click.Context, param: click.Parameter, value: int) -> int:
    """`-v` given after the command: added to the group's count (`mvba -v track -v` = -vv)."""
    if value:
        root = ctx.find_root()
        _set_log_level(root.params.get("verbose", 0) + value, False)
    return value


def _quiet_after_command(ctx: click.Context, param: click.Parameter, value: bool) -> bool:
    if value and not ctx.find_root().params.get("verbose"):
        _set_log_level(0, True)
    return value


def _accept_verbosity(command: click.Command) -> None:
    """Give `command` (and a group's subcommands) `-v` and, where it has no -q of its own,
    `-q`, both handled like the group's (a command's own --quiet keeps its meaning)."""
    opts = {o for p in command.params for o in getattr(p, "opts", [])}
    if "-v" not in opts:
        command.params.append(click.Option(
            ["-v", "--verbose"], count=True, expose_value=False, callback=_verbose_after_command,
            help="More log output (-v info, -vv debug); also accepted before the command."))
    if "-q" not in opts:
        command.params.append(click.Option(
            ["-q", "--quiet"], is_flag=True, expose_value=False, callback=_quiet_after_command,
            help="Less log output (errors only)."))
    for sub in getattr(command, "commands", {}).values():
        _accept_verbosity(sub)


def _register() -> None:
    import importlib
    import pkgutil

    import cli as cli_pkg

    for mod in sorted(m.name for m in pkgutil.iter_modules(cli_pkg.__path__)):
        if mod in ("main", "common", "__init__"):
            continue
        module = importlib.import_module(f"cli.{mod}")
        command = getattr(module, "command", None)
        if isinstance(command, click.Command):
            _accept_verbosity(command)
            cli.add_command(command)


_register()
if signal.getsignal(signal.SIGINT) is _interrupted_while_starting:
    signal.signal(signal.SIGINT, _sigint_before_import)     # imported: as before
for _s, _h in _stops_before_import.items():
    if signal.getsignal(_s) is _interrupted_while_starting:
        signal.signal(_s, _h)


def main() -> None:
    """Console-script entry: domain errors -> one line + exit 1; usage errors -> exit 2."""
    run_stage(cli, entry_point=sys._getframe(1).f_globals.get("__name__") == "__main__")


if __name__ == "__main__":
    main()
