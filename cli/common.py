"""Shared CLI helpers: error mapping, common options, progress bars."""
from __future__ import annotations

import contextlib
import errno
import os
import signal
import sys
from typing import Callable, Iterator

import click


INTERRUPTED = "mvba: interrupted; outputs of the interrupted stage were not written"
TERMINATED = "mvba: terminated ({name}); outputs of the interrupted stage were not written"
# SIGTERM and SIGHUP are handled as Ctrl-C (the same cleanup), with exit code 128 + signal
_STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n))
_received: list[int] = []      # the stop signals delivered to this process, in order
_main_pid: list[int] = []


def _stop_as_interrupt(signum, frame) -> None:
    """SIGTERM / SIGHUP handler: remember the signal and do what a Ctrl-C does now (the
    current SIGINT handler: KeyboardInterrupt, or recorded inside `sigint_deferred`, so a
    rename in progress completes first; KeyboardInterrupt when SIGINT is ignored). In a
    forked child (a worker process) the signal's default action, as if no handler were set:
    `multiprocessing` stops its workers with SIGTERM."""
    if not _main_pid or os.getpid() != _main_pid[0]:
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)
        return
    _received.append(signum)
    handler = signal.getsignal(signal.SIGINT)
    if callable(handler):
        handler(signal.SIGINT, frame)
    else:
        raise KeyboardInterrupt


def _handle_stop_signals() -> None:
    """Install `_stop_as_interrupt` for SIGTERM and SIGHUP (main thread, not when ignored)."""
    _main_pid[:] = [os.getpid()]
    for s in _STOP_SIGNALS:
        with contextlib.suppress(ValueError, OSError):
            if signal.getsignal(s) is not signal.SIG_IGN:
                signal.signal(s, _stop_as_interrupt)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def run_stage(group: click.Group, entry_point: bool = False) -> None:
    """Run the click group. Every failure the user can act on ends in ONE line on stderr:
    `MvbaError` -> 'mvba: error: ...', exit 1; a usage error (unknown option, bad choice,
    missing argument) -> 'mvba: error: ...; see 'mvba CMD --help'', exit 2; Ctrl-C -> 'mvba:
    interrupted; ...', exit 130 (also when it arrives while another message is printed).
    Anything else is a bug and keeps its traceback.

    The line goes to the stderr the process started with: descriptors 1 and 2 are saved first
    and put back before it is printed (a native library's output may have been redirected
    into a log file when the failure or the interrupt arrived, `mvba.io.colmap`). The outputs
    the command writes are locked until it ends (`mvba.io.atomic.command_locks`).

    `entry_point`: the command is the process (the console script, `cli.main.main` called
    from `__main__`): after a success SIGINT, SIGTERM and SIGHUP are ignored for the rest of
    the process (its shutdown), and after an interrupt they keep the system's default action.
    Otherwise (a library or test caller) the handlers are put back as they were.
    """
    from mvba.io.atomic import command_locks, hold_after_commit

    std = _save_std_fds()
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, *_STOP_SIGNALS)}
    _handle_stop_signals()
    previous_hook = sys.unraisablehook
    sys.unraisablehook = _redeliver_interrupt
    hold_after_commit(True)     # a Ctrl-C after the outputs are published: the run finishes
    try:
        try:
            with command_locks():
                code = _run(group, std)
            if code == 0 and entry_point:   # done, outputs complete: a Ctrl-C while Python
                hold_after_commit(False)    # shuts down (it resets its handler then) would
                _ignore_sigint()            # kill it silently
        except KeyboardInterrupt:
            code = _interrupted(std)
    finally:
        hold_after_commit(False)
        sys.unraisablehook = previous_hook
        if not entry_point:
            _restore_handlers(handlers)
        for fd in std:
            with contextlib.suppress(OSError):
                os.close(fd)
    sys.exit(code)


def _ignore_sigint() -> None:
    with contextlib.suppress(ValueError):          # not the main thread: nothing to do
        for s in (signal.SIGINT, *_STOP_SIGNALS):
            signal.signal(s, signal.SIG_IGN)


def _restore_handlers(handlers: dict) -> None:
    """Put back the signal handlers `handlers` ({signal: handler}) of an in-process caller."""
    with contextlib.suppress(ValueError, OSError, TypeError):   # (not the main thread)
        for s, h in handlers.items():
            if h is not None:                       # None: not installed from Python
                signal.signal(s, h)


def _redeliver_interrupt(unraisable) -> None:
    """`sys.unraisablehook`: a Ctrl-C whose KeyboardInterrupt was raised inside a `__del__` or
    a weakref callback (seen in importlib's module-lock callback), where Python only prints
    "Exception ignored in ..." and goes on, is delivered again a millisecond later (SIGALRM),
    once the callback has returned: raised at once it would land in this hook, itself a place
    whose exceptions Python drops. Anything else goes to the default hook."""
    if isinstance(unraisable.exc_value, KeyboardInterrupt) and hasattr(signal, "setitimer"):
        try:
            signal.signal(signal.SIGALRM, _deliver_sigint)
            signal.setitimer(signal.ITIMER_REAL, 0.001)
            return
        except ValueError:                          # not the main thread
            pass
    sys.__unraisablehook__(unraisable)


def _deliver_sigint(signum, frame) -> None:
    """SIGALRM handler of `_redeliver_interrupt`: what a SIGINT arriving now would do (the
    current SIGINT handler: KeyboardInterrupt, or recorded inside `sigint_deferred`)."""
    handler = signal.getsignal(signal.SIGINT)
    if callable(handler):
        handler(signal.SIGINT, frame)


def _run(group: click.Group, std: tuple[int, ...]) -> int:
    """Run `group`; the exit code, after printing the one line of a failure.

    An exception raised while a Ctrl-C was being handled (cleanup code that the interrupt left
    in a broken state, e.g. numpy's `savez` closing a zip whose member is still open) counts
    as the interrupt: the interrupt is its cause.
    """
    from mvba.errors import MvbaError

    try:
        rc = group.main(standalone_mode=False, prog_name="mvba")
    except BaseException as e:  # noqa: BLE001 - mapped below, anything else re-raised
        if isinstance(e, click.exceptions.Abort) or _during_interrupt(e):
            return _interrupted(std)
        if isinstance(e, click.UsageError):
            hint = f"; see '{e.ctx.command_path} --help'" if e.ctx is not None else ""
            _say(std, f"mvba: error: {_one_line(e.format_message()).rstrip('.')}{hint}")
            return e.exit_code
        if isinstance(e, click.ClickException):
            _say(std, f"mvba: error: {_one_line(e.format_message())}")
            return e.exit_code
        if isinstance(e, MvbaError):
            _say(std, f"mvba: error: {_one_line(e)}")
            return 1
        raise
    return rc if isinstance(rc, int) else 0


def _during_interrupt(e: BaseException) -> bool:
    """True when `e` is a KeyboardInterrupt or was raised while one was handled (anywhere in
    its chain of causes and contexts)."""
    todo, seen = [e], set()
    while todo:
        x = todo.pop()
        if x is None or id(x) in seen:
            continue
        if isinstance(x, KeyboardInterrupt):
            return True
        seen.add(id(x))
        todo += [x.__cause__, x.__context__]
    return False


def _interrupted(std: tuple[int, ...]) -> int:
    """Print the interrupt line (further signals ignored meanwhile); 130 for Ctrl-C, 128 + N
    for SIGTERM / SIGHUP (143 / 129). A signal after it ends the process at once (the
    system's default action: no traceback, no second line)."""
    stops = (signal.SIGINT, *_STOP_SIGNALS)
    for s in stops:
        signal.signal(s, signal.SIG_IGN)
    signum = _received[0] if _received else signal.SIGINT
    try:
        _say(std, INTERRUPTED if signum == signal.SIGINT
             else TERMINATED.format(name=signal.Signals(signum).name))
    finally:
        for s in stops:
            signal.signal(s, signal.SIG_DFL)
    return 128 + int(signum)


def _save_std_fds() -> tuple[int, ...]:
    """Duplicates of descriptors 1 and 2 as the process started ((), when they are closed)."""
    try:
        out = os.dup(1)
    except OSError:
        return ()
    try:
        return out, os.dup(2)
    except OSError:
        os.close(out)
        return ()


def _say(std: tuple[int, ...], line: str) -> None:
    """`line` on stderr, with descriptors 1 and 2 put back to `std` first."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    for fd, saved in zip((1, 2), std):
        with contextlib.suppress(OSError):
            os.dup2(saved, fd)
    click.echo(line, err=True)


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
