"""Atomic outputs: write under a temporary name in the same folder, then rename.

A crash or Ctrl-C mid-write leaves either the previous complete result or nothing, never a
half-written file or folder that looks valid. The renames that swap a result into place run
with SIGINT blocked, so an interrupt cannot fall between "old result moved away" and "new
result moved in". A full disk (ENOSPC, EDQUOT) is reported as `DiskFullError`
("disk full while writing X: free space and re-run"), naming the final path, never the
temporary one.
"""
from __future__ import annotations

import contextlib
import errno
import glob
import json
import logging
import os
import re
import shutil
import signal
import stat
import tempfile
import threading
from pathlib import Path
from typing import Iterator

from mvba.errors import DiskFullError, OutputError
from mvba.io.manifest import (MARKER, check_output_path, check_replaceable, exists_error,
                              file_kind, marker_text)

try:
    import fcntl
except ImportError:         # not POSIX: no locks, and `recover` leaves staging folders alone
    fcntl = None

logger = logging.getLogger(__name__)

_FULL = {errno.ENOSPC, errno.EDQUOT}


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _write_error(path: Path, e: OSError) -> OutputError:
    """The one-line error for an OSError while writing `path` (disk full recognised)."""
    if e.errno in _FULL:
        return DiskFullError(path)
    return OutputError(f"{path}: cannot write output ({e.strerror or e}); "
                       "choose a writable location")


@contextlib.contextmanager
def sigint_deferred() -> Iterator[None]:
    """Defer SIGINT while the block runs (main thread; elsewhere a no-op).

    A Ctrl-C arriving inside is delivered (the previous handler is called: KeyboardInterrupt
    by default) right after the block. The Python-level handler is swapped for one that only
    records the signal; blocking SIGINT in the thread's mask is not enough: the kernel then
    hands a process-directed SIGINT to any other thread (OpenBLAS, OpenCV, Ceres, a pool's
    workers) and CPython still raises KeyboardInterrupt in the main thread inside the block.
    Nested blocks defer to the outermost one.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.getsignal(signal.SIGINT)
    if not callable(old):               # SIG_IGN (ignored anyway), SIG_DFL, or not from Python
        yield
        return
    pending: list[int] = []
    signal.signal(signal.SIGINT, _recorder(pending))
    try:
        yield
    finally:
        if _hold.active and not getattr(old, "records_sigint", False):    # the outermost block
            _hold.start(old, pending)       # after a commit: held on (`hold_after_commit`)
        else:
            signal.signal(signal.SIGINT, old)
            if pending:
                old(signal.SIGINT, None)


def _recorder(pending: list[int]):
    """A SIGINT handler that only appends the signal to `pending`."""
    def record(signum, frame):
        pending.append(signum)
    record.records_sigint = True
    return record


class _Hold:
    """A Ctrl-C held from a stage's commit (its outputs published as one unit) on: the stage
    has finished, so the interrupt may no longer undo it or claim nothing was written."""

    def __init__(self):
        self.enabled = False        # set by the CLI (`hold_after_commit`)
        self.active = False         # a commit happened; the recorder is (or will be) installed
        self.previous = None        # the SIGINT handler to put back on `release`
        self.pending: list[int] = []

    def commit(self) -> None:
        if self.enabled and threading.current_thread() is threading.main_thread():
            self.active = True

    def start(self, previous, pending: list[int]) -> None:
        self.previous = previous
        self.pending = list(pending)
        signal.signal(signal.SIGINT, _recorder(self.pending))

    def release(self, deliver: bool) -> None:
        if not self.active:
            return
        self.active = False
        if self.previous is not None and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self.previous)
            if deliver and self.pending:
                self.previous(signal.SIGINT, None)
        self.previous, self.pending = None, []


_hold = _Hold()


def hold_after_commit(enabled: bool = True) -> None:
    """For a command-line process: once a stage has published its outputs (`publish`,
    `atomic_dir`), a Ctrl-C (or SIGTERM/SIGHUP routed to it) is held instead of delivered, so
    the command finishes with exit 0 and the new result, or goes on to `release_held_interrupt`
    (the next stage of a pipeline). Disabling drops a held interrupt and restores the handler.
    A library caller without it gets the KeyboardInterrupt right after the publication."""
    if not enabled:
        _hold.release(deliver=False)
    _hold.enabled = enabled


def release_held_interrupt() -> None:
    """Between two stages of one command: deliver a Ctrl-C held since the previous stage's
    commit (KeyboardInterrupt by default: the next stage is the interrupted one)."""
    _hold.release(deliver=True)


def _check_parent(path: Path) -> None:
    parent = path.parent if str(path.parent) else Path(".")
    if parent.exists() and not parent.is_dir():
        raise OutputError(f"{parent}: cannot create output folder (a file of that name "
                          "exists); choose another output path")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        if e.errno in _FULL:
            raise DiskFullError(parent) from None
        raise OutputError(f"{parent}: cannot create output folder ({e.strerror}); "
                          "choose a writable location") from None
    if not os.access(parent, os.W_OK):
        raise OutputError(f"{parent}: output folder is not writable; choose a writable location")


def check_writable(path: str | Path, overwrite: bool = False, kind: str | None = None) -> Path:
    """Fail early (before a long computation) when `path` cannot be written later.

    Raises `OutputError` when `path` is empty or the current folder (`check_output_path`),
    when `path` exists and `overwrite` is False, when it exists and is not an mvba output of
    `kind` (`mvba.io.manifest.check_replaceable`; None: the file kind from its name), when a
    parent of it is a file, when a temporary entry cannot be created in its nearest existing
    parent folder (a read-only or full file system; `os.access` alone is not trusted: it says
    yes to root), or when another process is writing `path` (its lock). Inside a command
    (`command_locks`) the output's lock is then taken until the command ends
    (`lock_for_command`: a second run fails here, not after its computation); otherwise it
    creates nothing and leaves nothing behind. Returns `path`.
    """
    path = check_output_path(path)
    if os.path.lexists(path):
        kind = kind or ("output" if path.is_dir() else file_kind(path))
        if not overwrite:
            raise exists_error(path, kind)
        check_replaceable(path, kind)
    parent = Path(os.path.abspath(path)).parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"{parent}: cannot create output folder (a file of that name "
                          "exists); choose another output path")
    try:
        with sigint_deferred():     # an interrupt in between would leave the probe behind
            os.rmdir(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".probe", dir=parent))
    except OSError as e:
        raise _write_error(path, e) from None
    lock_for_command(path)
    return path


def check_not_over_inputs(out: str | Path, inputs: dict[str, str | Path]) -> None:
    """`OutputError` when the output path `out` is one of the inputs or a folder holding one.

    Writing `out` (replacing it with --overwrite) would delete that input. An output *inside*
    an input's folder (`seq/ws`, `ws/colmap`) is fine. `inputs`: {role: path}.
    """
    o = check_output_path(out).resolve()
    for role, p in inputs.items():
        q = Path(p).resolve()
        if q == o or o in q.parents:
            raise OutputError(f"{out}: output path holds the input {role} {p}; writing it would "
                              "replace the input, choose another output path")


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write `data` to `path` atomically; returns the path."""
    path = Path(path)
    _check_parent(path)
    tmp = None
    try:
        # created and named with Ctrl-C deferred: an interrupt in between would leave it behind
        with sigint_deferred():
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            f = os.fdopen(fd, "wb")
        with f:
            os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual file mode
            _write_file(f, data)
        with sigint_deferred():
            os.replace(tmp, path)
            tmp = None
    except OSError as e:
        _remove(tmp)
        raise _write_error(path, e) from None
    except BaseException:
        _remove(tmp)
        raise
    return path


def _write_file(f, data: bytes) -> None:
    """Write `data` to the open binary file `f` and flush it to the disk (every file content
    mvba writes itself passes here; tests/test_disk_full.py makes it fail like a full disk)."""
    f.write(data)
    f.flush()
    os.fsync(f.fileno())


def _remove(tmp: str | None) -> None:
    if tmp is not None:
        with sigint_deferred(), contextlib.suppress(OSError):
            os.unlink(tmp)


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write `text` (UTF-8) to `path` atomically; returns the path."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def _disk_full_after_writing(folder: Path) -> bool:
    """True when the file system holding `folder` has no free block left.

    Writers outside Python (pycolmap, open3d, OpenCV) do not all report a failed write; a file
    system left without a single free block after writing a result means one of them may have
    been cut short, so the result is not trusted.
    """
    try:
        st = os.statvfs(folder)
    except OSError:
        return False
    free = st.f_bfree if hasattr(os, "geteuid") and os.geteuid() == 0 else st.f_bavail
    return st.f_blocks > 0 and free == 0


def _map_inner_path(e: DiskFullError, tmp: Path, path: Path) -> DiskFullError:
    """A DiskFullError raised for a file inside the temporary folder, renamed to its final path."""
    try:
        inner = Path(e.path).relative_to(tmp)
    except ValueError:
        return e
    return DiskFullError(path / inner if str(inner) != "." else path)


@contextlib.contextmanager
def atomic_dir(path: str | Path, overwrite: bool = False, kind: str = "output",
               fingerprint: dict | None = None) -> Iterator[Path]:
    """Yield a temporary sibling folder; on success it replaces `path` in one rename.

    Raises `OutputError` when `path` is empty or the current folder, when `path` exists and
    `overwrite` is False, when it exists and is not an mvba output of `kind` (marker or known
    layout: `mvba.io.manifest`), or when another process is writing it (`output_lock`). The
    marker ``.mvba-output.json`` (`kind`, `fingerprint`, the top-level files' sizes and hashes)
    is written last into the folder. On any exception the temporary folder is removed and
    `path` is untouched. A previous result left aside by a killed swap (``.NAME.old`` without
    ``NAME``) is put back first.
    """
    path = check_output_path(path)
    _check_parent(path)
    with output_lock(path):
        _recover_swap(path)
        _remove_stale_partials(path)
        if os.path.lexists(path):
            if not overwrite:
                raise exists_error(path, kind)
            check_replaceable(path, kind)
        with _atomic_dir_locked(path, kind, fingerprint) as tmp:
            yield tmp


@contextlib.contextmanager
def _atomic_dir_locked(path: Path, kind: str, fingerprint: dict | None) -> Iterator[Path]:
    """The body of `atomic_dir` (checks done, lock held)."""
    tmp = lock = None
    try:
        with sigint_deferred():     # created and named at once: an interrupt cannot leave it
            tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial",
                                        dir=path.parent))
            lock = _lock(tmp)       # held while this process lives: not stale for others
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700; give the usual folder mode
        yield tmp
        files = sorted(e.name for e in tmp.iterdir() if e.is_file() and e.name != MARKER)
        try:
            atomic_write_text(tmp / MARKER, marker_text(kind, tmp, fingerprint, files))
        except DiskFullError:
            raise DiskFullError(tmp) from None      # reported for the output, not the marker
        if _disk_full_after_writing(tmp):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        _swap_in(tmp, path)
    except DiskFullError as e:
        _rmtree(tmp)
        raise _map_inner_path(e, tmp, path) from None
    except OSError as e:
        _rmtree(tmp)
        raise _write_error(path, e) from None
    except BaseException:
        _rmtree(tmp)
        raise
    finally:
        _unlock(lock)


def _remove_stale_partials(path: Path) -> None:
    """Remove the ``.NAME.*.partial`` folders of `atomic_dir(path)` that a killed run (SIGKILL,
    power cut: its cleanup never ran) left and no live process holds (`_held`)."""
    name = re.compile(rf"\.{re.escape(path.name)}\.[a-z0-9_]{{8}}\.partial")  # mkdtemp's
    for tmp in path.parent.glob(f".{glob.escape(path.name)}.*.partial"):
        if (name.fullmatch(tmp.name) and tmp.is_dir() and not tmp.is_symlink()
                and not (tmp / JOURNAL).exists() and not _held(tmp)):   # not a staging_dir
            _rmtree(tmp)
            logger.warning("%s: removed %s left by an interrupted run", path.parent, tmp.name)


def _swap_in(tmp: Path, path: Path) -> None:
    """Rename `tmp` to `path`, replacing an existing `path` (SIGINT deferred meanwhile)."""
    with sigint_deferred():
        if not path.exists():
            os.replace(tmp, path)
            _hold.commit()
            return
        old = path.with_name(f".{path.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(path, old)
        try:
            os.replace(tmp, path)
        except OSError:
            os.replace(old, path)           # put the previous result back
            raise
        _hold.commit()
        shutil.rmtree(old, ignore_errors=True)


def _recover_swap(path: Path) -> None:
    """After a process was killed (SIGKILL, power cut) inside `_swap_in`: ``.NAME.old`` is the
    previous result; put it back when `path` is missing, else remove it."""
    old = path.with_name(f".{path.name}.old")
    if not os.path.lexists(old):
        return
    with sigint_deferred():
        if os.path.lexists(path):
            shutil.rmtree(old, ignore_errors=True)
            return
        logger.warning("%s: put back the previous result that an interrupted run left aside "
                       "as %s", path, old.name)
        try:
            os.replace(old, path)
        except OSError as e:
            raise OutputError(f"{old}: cannot put back the previous result an interrupted "
                              f"run left ({e.strerror}); rename it to {path.name} by "
                              "hand") from None


def _rmtree(tmp: Path | None) -> None:
    """Remove a temporary folder (Ctrl-C deferred: an interrupted removal would leave half)."""
    if tmp is not None:
        with sigint_deferred():
            shutil.rmtree(tmp, ignore_errors=True)


# ---------------------------------------------------------------- several outputs as one unit
JOURNAL = ".publish.json"   # in a staging folder: what `publish` moves (written before it does)


def _lock(folder: Path) -> int | None:
    """An exclusive flock on `folder`, held until the descriptor is closed or the process
    dies (also by SIGKILL); None where flock is unavailable."""
    if fcntl is None:
        return None
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


LOCK_TEXT = "mvba output lock"   # the first words of every lock file mvba writes


class _Locks:
    """The output locks this process holds, and those kept until the command ends."""

    def __init__(self):
        self.held: dict[str, list] = {}     # {lock path: [fd, users, kept for the command]}
        self.command: list[str] | None = None   # lock paths kept (`command_locks`), or None
        self.made: list[Path] = []          # folders created to hold a command's locks


_locks = _Locks()


def _lock_path(path: Path) -> Path | None:
    """``.NAME.lock`` beside `path` (absolute); None for the file system root."""
    path = Path(os.path.abspath(path))
    return path.with_name(f".{path.name}.lock") if path.name else None


def _busy(path: Path, lock_path: Path) -> OutputError:
    return OutputError(f"{path}: another mvba run is writing this output (lock "
                       f"{lock_path.name} held); wait for it to finish or choose another "
                       "output path")


def _is_mvba_lock(fd: int) -> bool:
    """True when the open lock file `fd` is empty or written by mvba (`LOCK_TEXT`)."""
    head = os.pread(fd, len(LOCK_TEXT), 0)
    return not head or head == LOCK_TEXT.encode()


def _acquire(path: Path) -> str:
    """Take the flock of ``.NAME.lock`` beside `path` (or count one more user of it when this
    process holds it already); returns its key for `_release`. `OutputError` when another
    process holds it or the file cannot be created."""
    lock_path = _lock_path(path)
    key = str(lock_path)
    if key in _locks.held:
        _locks.held[key][1] += 1
        return key
    fd = None
    try:
        for _ in range(20):     # the file may be unlinked by its holder right after we open it
            with sigint_deferred():
                fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0),
                             0o666 & ~_umask())
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                raise _busy(path, lock_path) from None
            if _same_file(fd, lock_path):
                break
            os.close(fd)
            fd = None
        if fd is None:
            raise OSError(errno.EAGAIN, "the lock file keeps being replaced")
        if not _is_mvba_lock(fd):
            os.close(fd)
            raise OutputError(f"{lock_path}: exists and was not written by mvba (mvba "
                              f"locks {path.name} with a file of that name); move it away")
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{LOCK_TEXT}: pid {os.getpid()} writes {path.name}\n".encode(), 0)
    except OSError as e:
        raise _write_error(path, e) from None
    _locks.held[key] = [fd, 1, False]
    return key


def _same_file(fd: int, path: Path) -> bool:
    """True when the open descriptor `fd` is the file at `path` (not unlinked or replaced)."""
    try:
        a, b = os.fstat(fd), os.stat(path, follow_symlinks=False)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _release(key: str) -> None:
    """One user less of the lock `key`; the last one removes the file and closes it (unless
    the lock is kept for the command)."""
    entry = _locks.held[key]
    entry[1] -= 1
    if entry[1] > 0 or entry[2]:
        return
    del _locks.held[key]
    with sigint_deferred():
        with contextlib.suppress(OSError):
            os.unlink(key)                  # still ours: only its holder replaces it
        os.close(entry[0])


@contextlib.contextmanager
def output_lock(path: str | Path) -> Iterator[None]:
    """Hold ``.NAME.lock`` beside the output `path` while it is written: a second mvba run
    writing the same output gets a one-line `OutputError` at once instead of interleaving.

    The lock is an flock (released by the kernel if the process dies, also by SIGKILL; the
    file such a run leaves is removed by the next run: `check_no_writer`); the lock file
    (text "mvba output lock: pid N ...") is removed on exit. Re-entrant within a process
    (a stage's write inside the command that locked its output). Without flock (not POSIX)
    this is a no-op.
    """
    if fcntl is None or _lock_path(Path(path)) is None:
        yield
        return
    key = _acquire(Path(path))
    try:
        yield
    finally:
        _release(key)


def check_no_writer(path: str | Path) -> None:
    """`OutputError` when another live process is writing the output `path` (holds its lock);
    a lock file no live process holds (its run was killed: SIGKILL, power cut) is removed.

    Safe against a live writer: the file is removed only while this process holds its flock
    and it is still the file at that path, and a writer re-checks after its flock that the
    file it locked is still the one at the path (`_acquire`). A file that is not an mvba
    lock (`LOCK_TEXT`, or empty) is left alone.
    """
    path = Path(path)
    lock_path = _lock_path(path)
    if fcntl is None or lock_path is None or str(lock_path) in _locks.held:
        return                              # (no locks here, or this process is the writer)
    try:
        fd = os.open(lock_path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except OSError:
        return                              # no lock (or not readable: the writer says so)
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return                          # a folder of that name: not a lock of mvba
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise _busy(path, lock_path) from None
        if _same_file(fd, lock_path) and _is_mvba_lock(fd):
            with sigint_deferred(), contextlib.suppress(OSError):
                os.unlink(lock_path)
            logger.info("%s: removed the lock %s left by an interrupted run", path.parent,
                        lock_path.name)
    finally:
        os.close(fd)                        # also releases the flock just taken


@contextlib.contextmanager
def command_locks() -> Iterator[None]:
    """For one command (the CLI's `run_stage`): the output locks `lock_for_command` takes
    are held until the block ends, so that a second run writing the same output fails at
    the start, not after its computation. Folders created to hold them are removed at the
    end when still empty (the command failed before writing)."""
    if _locks.command is not None:          # nested: the outer command holds them
        yield
        return
    _locks.command = []
    try:
        yield
    finally:
        keys, _locks.command = _locks.command, None
        made, _locks.made = _locks.made, []
        for key in reversed(keys):
            _locks.held[key][2] = False
            _locks.held[key][1] += 1        # (released as one user)
            _release(key)
        for folder in reversed(made):
            with contextlib.suppress(OSError):
                folder.rmdir()


def lock_for_command(path: str | Path) -> None:
    """Lock the output `path` until the command ends (inside `command_locks`; its missing
    parent folders are created for the lock file). Outside a command only check that no
    other process writes it (`check_no_writer`). `OutputError` when another process does."""
    path = check_output_path(path, replaced=False)     # (checks `check_no_writer` too)
    if fcntl is None or _locks.command is None or _lock_path(path) is None:
        return
    key = str(_lock_path(path))
    if key in _locks.held and _locks.held[key][2]:
        return                              # kept already
    _make_parents(path)
    key = _acquire(path)
    _locks.held[key][2] = True
    _locks.held[key][1] -= 1                # kept by the command, not by a user
    _locks.command.append(key)


def _make_parents(path: Path) -> None:
    """Create the missing parent folders of `path` (noted for `command_locks` to remove them
    when still empty); `OutputError` when impossible."""
    missing = []
    parent = Path(os.path.abspath(path)).parent
    while not parent.exists() and parent != parent.parent:
        missing.append(parent)
        parent = parent.parent
    for folder in reversed(missing):
        try:
            folder.mkdir()
        except FileExistsError:
            continue
        except OSError as e:
            raise _write_error(path, e) from None
        _locks.made.append(folder)


def _held(folder: Path) -> bool:
    """True when a live process holds `folder`'s lock (or the lock cannot be checked)."""
    if fcntl is None:
        return True
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    finally:
        os.close(fd)                        # also releases the lock just taken
    return False


def _unlock(fd: int | None) -> None:
    if fd is not None:
        with contextlib.suppress(OSError):
            os.close(fd)


def recover(folder: str | Path, name: str) -> list[str]:
    """Clean up after a run of a `staging_dir(folder, name)` stage that was killed (SIGKILL,
    power cut: no `finally` ran): every ``folder/.NAME.*.partial`` no live process holds.

    When the run was killed inside `publish` (its journal and ``.previous/`` exist and the
    done marker is not in `folder`), the previous entries are put back and the new ones
    taken out again, the done marker last, so `folder` holds the previous complete result
    (or none); when the marker is in place the new result is complete. Then the staging
    folder is removed. Safe to repeat if itself interrupted. Returns the folders removed.
    """
    folder = Path(folder)
    removed = []
    for stage in sorted(folder.glob(f".{name}.*.partial")):
        if not stage.is_dir() or _held(stage):
            continue
        with sigint_deferred():
            try:
                rolled_back = _roll_back(stage, folder)
                shutil.rmtree(stage)
            except (OSError, ValueError, KeyError, TypeError) as e:
                raise OutputError(f"{stage}: cannot clean up what an interrupted run left "
                                  f"({getattr(e, 'strerror', None) or e}); check {folder} and "
                                  "remove it by hand") from None
        logger.warning("%s: removed %s left by an interrupted run%s", folder, stage.name,
                       " (its previous outputs put back)" if rolled_back else "")
        removed.append(stage.name)
    return removed


def _roll_back(stage: Path, folder: Path) -> bool:
    """Undo an unfinished `publish` from `stage` into `folder` (see `recover`); True when
    entries were moved."""
    backup = stage / ".previous"
    if not backup.is_dir() or not (stage / JOURNAL).is_file():
        return False                        # publish had not started moving: nothing to undo
    journal = json.loads((stage / JOURNAL).read_text())
    names, new = list(journal["names"]), set(journal["new"])
    if os.path.lexists(folder / names[-1]):
        return False                        # done marker in place: complete (or not begun)
    moved = False
    for n in names:                         # the done marker last
        if os.path.lexists(backup / n):     # the previous entry: what is at its place is new
            if os.path.lexists(folder / n):
                os.replace(folder / n, stage / n)
            os.replace(backup / n, folder / n)
            moved = True
        elif n in new and not os.path.lexists(stage / n) and os.path.lexists(folder / n):
            os.replace(folder / n, stage / n)   # a new entry without a previous one
            moved = True
    return moved


@contextlib.contextmanager
def staging_dir(folder: str | Path, name: str) -> Iterator[Path]:
    """Yield a hidden temporary folder ``folder/.NAME.XXXX.partial`` for a stage's outputs.

    The folder is always removed on exit (after `publish`, what is left in it is the previous
    result). On any exception nothing in `folder` is touched. `OutputError` (one line) when
    the folder cannot be created (read-only or full file system). A `DiskFullError` for a file
    inside it, or an ENOSPC/EDQUOT `OSError`, is reported for its final path under `folder`.
    What a killed earlier run left is cleaned up first (`recover`); the folder is locked
    (flock) while in use so that another run's `recover` leaves it alone.
    """
    folder = Path(folder)
    recover(folder, name)
    tmp = lock = None
    try:
        with sigint_deferred():     # created, named and locked at once
            tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".partial", dir=folder))
            lock = _lock(tmp)
    except OSError as e:                  # read-only or full: one line, before any work
        _rmtree(tmp)
        raise _write_error(folder, e) from None
    try:
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700; give the usual folder mode
        yield tmp
    except DiskFullError as e:
        raise _map_inner_path(e, tmp, folder) from None
    except OSError as e:
        if e.errno in _FULL:
            raise DiskFullError(folder) from None
        raise
    finally:
        _rmtree(tmp)
        _unlock(lock)


def publish(stage: Path, folder: Path, names: list[str]) -> list[str]:
    """Move the entries `names` of `stage` into `folder` as one unit; the last name is the
    "done" marker (it appears last, and the previous one disappears first).

    Every existing ``folder/NAME`` (the previous result, also the names this run did not
    produce) is first moved into ``stage/.previous/``, then the new entries are moved in, all
    with SIGINT deferred. On an `OSError` the previous entries are put back. Before anything
    moves, a file system left without a free block counts as full (`_disk_full_after_writing`),
    and the journal ``stage/.publish.json`` (names, and those this run produced) is written
    for `recover`, should the process be killed half-way. Returns the names published.
    """
    stage, folder = Path(stage), Path(folder)
    if _disk_full_after_writing(stage):
        raise DiskFullError(folder)
    backup = stage / ".previous"
    old: list[str] = []
    new: list[str] = []
    with sigint_deferred():
        try:
            _write_journal(stage, names)
            backup.mkdir()                                  # after the complete journal
            for n in reversed(names):                       # the done marker first
                if os.path.lexists(folder / n):
                    os.replace(folder / n, backup / n)
                    old.append(n)
            for n in names:                                 # the done marker last
                if os.path.lexists(stage / n):
                    os.replace(stage / n, folder / n)
                    new.append(n)
            _hold.commit()
        except OSError as e:
            for n in reversed(new):
                os.replace(folder / n, stage / n)
            for n in reversed(old):
                os.replace(backup / n, folder / n)
            raise _write_error(folder / names[-1], e) from None
    return new


def _write_journal(stage: Path, names: list[str]) -> None:
    """``stage/.publish.json``: {"names": names, "new": the names present in `stage`}, synced."""
    text = json.dumps({"names": list(names),
                       "new": [n for n in names if os.path.lexists(stage / n)]})
    with open(stage / JOURNAL, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
