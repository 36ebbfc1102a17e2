"""Test helpers shared by the CLI tests (bad inputs, fuzzed readers, disk full, interrupts).

- `run_cli(argv)`: `mvba ARGV` in-process through the real entry point (`cli.main.main`):
  (exit code, stderr);
- `run_process(argv)` / `spawn(argv, err_path)`: the same in a real Python process (finished /
  running, SIGINT at its default as in a terminal);
- `snapshot(root)`, `temp_entries(root)`: what a failed or interrupted command may not change
  or leave behind;
- `LOG_RECORD`, `message_lines(stderr)`: the lines of stderr that are not log records of `-v`.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import logging
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_data"
ENTRY = [sys.executable, "-c", "from cli.main import main; main()"]
# a log record as the CLI prints it (`logging.basicConfig` format of cli/main.py)
LOG_RECORD = re.compile(r"^(DEBUG|INFO|WARNING) [\w.]+: ")
# temporary names of mvba.io.atomic: .NAME.XXXX.partial, .NAME.XXXX.tmp, .NAME.old, .probe
# what a terminal delivers to mvba: the CLI handles these, an in-process run changes them
_STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP")
                      if hasattr(signal, n))
TEMP_ENTRY = re.compile(r"^\..*\.(partial|tmp|old|probe|lock)(\..*)?$")


def run_cli(argv: list[str], warnings: bool = True) -> tuple[int, str]:
    """`mvba ARGV` in-process through the real entry point: (exit code, stderr).

    With `warnings`, mvba's log records of level WARNING and above (as the CLI prints them) go
    to the same stderr. The SIGINT, SIGTERM and SIGHUP handlers are put back afterwards (the
    CLI installs its own, and ignores them once a command has succeeded: a child process
    started later would inherit them ignored).
    """
    from cli.main import main

    err = io.StringIO()
    handler = logging.StreamHandler(err)
    handler.setLevel(logging.WARNING)
    log = logging.getLogger("mvba")
    old_argv = sys.argv
    old_handlers = {s: signal.getsignal(s) for s in _STOP_SIGNALS}
    sys.argv = ["mvba", *map(str, argv)]
    if warnings:
        log.addHandler(handler)
    try:
        with contextlib.redirect_stderr(err):
            try:
                main()
                code = 0
            except SystemExit as e:
                code = e.code
    finally:
        sys.argv = old_argv
        log.removeHandler(handler)
        for s, h in old_handlers.items():
            signal.signal(s, h)
    return code, err.getvalue()


def run_process(argv: list[str], timeout: float = 600) -> subprocess.CompletedProcess:
    """`mvba ARGV` in a new process (text stdout/stderr captured)."""
    return subprocess.run([*ENTRY, *map(str, argv)], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


def spawn(argv: list[str], err_path: Path) -> subprocess.Popen:
    """Start `mvba ARGV` with stderr into `err_path` (stdout discarded), in a process group of
    its own (its pid is the group's id: `os.killpg(p.pid, SIGINT)` is a terminal's Ctrl-C,
    which reaches mvba's worker processes too).

    SIGINT, SIGTERM and SIGHUP back to their defaults in the child, as in a terminal: a test
    run started in the background by a non-interactive shell inherits SIGINT ignored, and an
    in-process CLI run before may have left the others ignored; so would mvba.
    """
    err = open(err_path, "w")
    try:
        return subprocess.Popen([*ENTRY, *map(str, argv)], cwd=REPO, stdout=subprocess.DEVNULL,
                                stderr=err, text=True, preexec_fn=_default_sigint,
                                start_new_session=True)
    finally:
        err.close()                 # the child has its own copy


def _default_sigint() -> None:
    """Child-process set-up: SIGINT, SIGTERM and SIGHUP at their defaults, as in a terminal."""
    for s in _STOP_SIGNALS:
        signal.signal(s, signal.SIG_DFL)


def message_lines(stderr: str) -> list[str]:
    """The non-blank lines of `stderr` that are not log records."""
    return [ln for ln in stderr.splitlines() if ln.strip() and not LOG_RECORD.match(ln)]


def snapshot(root: Path) -> dict[str, str]:
    """{relative path: sha256 of the file, 'dir', or 'link -> TARGET'} of everything under
    `root` (hidden too; symbolic links not followed)."""
    def entry(p: Path) -> str:
        if p.is_symlink():
            return f"link -> {os.readlink(p)}"
        return "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return {str(p.relative_to(root)): entry(p) for p in sorted(root.rglob("*"))}


def temp_entries(root: Path, allowed: tuple[str, ...] = ()) -> list[str]:
    """Temporary names of mvba.io.atomic anywhere under `root`, except inside (or named as)
    an entry of `allowed`."""
    return [str(p.relative_to(root)) for p in root.rglob(".*")
            if TEMP_ENTRY.match(p.name) and not set(p.relative_to(root).parts) & set(allowed)]
