"""Ctrl-C (SIGINT) in the middle of every stage (issue 7): the previous complete result or nothing.

Each test starts the real CLI in a subprocess on a small input, waits for a sign that the stage
is working (a log line of `-v`, a checkpoint file, the temporary folder of `mvba.io.atomic`),
sends SIGINT and requires:

- exit code 130 and, apart from the log records `-v` asked for, exactly one line on stderr:
  `mvba: interrupted; outputs of the interrupted stage were not written` (no traceback);
- the output is absent, or byte-identical (sha256 of every file) to the previous complete
  result when the run had `--overwrite` onto one;
- no temporary entry is left (`.*.partial`, `.*.tmp`, `.*.old`, `.*.probe`); the one
  documented exception is `mvba track`'s resumable checkpoint folder `.tracks.partial/`;
- re-running the same command completes normally.

The SIGINT goes to the process group, as a terminal's Ctrl-C does. A process that finished
before the sign of progress was seen fails the test (the interrupt would not have been
mid-stage); a sign must mean the state the test needs (the tracker's checkpoint is complete
once state.json is there, not at its first chunk).

Also here: Ctrl-C at seeded random moments of export and compare-batch (interrupted with the
previous result, or finished with the new one); the races found by stressing these tests
(SIGINT deferral with other threads alive, descriptors left swapped, an error raised while
the interrupt is handled, a KeyboardInterrupt lost in a weakref callback), each pinned by a
small deterministic test; SIGKILL during compare-batch's swap and calibrate's, recovered by
the next run; calibrate's outputs published as one unit.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import pytest

from _cli import REPO, SAMPLE, message_lines, snapshot, spawn, temp_entries
from _cli import run_process as run
from _cli import _default_sigint

pytestmark = pytest.mark.slow


@pytest.fixture(autouse=True)
def _sigint_as_in_a_terminal():
    """Python's own SIGINT handler for the in-process tests, as in a terminal: a test run
    started in the background by a non-interactive shell (CI) inherits SIGINT ignored, and
    then no KeyboardInterrupt would ever be raised."""
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)

INTERRUPTED = "mvba: interrupted; outputs of the interrupted stage were not written"


# =============================================================================== harness
def interrupt(argv: list[str], ready: Callable[[], bool], tmp: Path, timeout: float = 300,
              signum: int = signal.SIGINT) -> tuple[int, str]:
    """Run `mvba ARGV`, send SIGINT (or `signum`) to its process group as soon as `ready()`
    holds; (exit code, stderr)."""
    rc, text, _ = _interrupt_after(argv, ready, 0.0, tmp, timeout, signum)
    return rc, text


def _interrupt_after(argv: list[str], ready: Callable[[], bool], delay: float, tmp: Path,
                     timeout: float = 300, signum: int = signal.SIGINT
                     ) -> tuple[int, str, float]:
    """Run `mvba ARGV`; SIGINT to its process group (as a terminal's Ctrl-C) `delay` seconds
    after `ready()` holds (none when the process ends before); (exit code, stderr, seconds
    from `ready()` to the end). A process that ends before `ready()` fails the test."""
    t_ready = []

    def later() -> bool:
        if not t_ready and ready():
            t_ready.append(time.monotonic())
        return bool(t_ready) and time.monotonic() - t_ready[0] >= delay

    err_path = tmp / f"stderr_{time.monotonic_ns()}.txt"
    p = spawn(argv, err_path)
    t0 = time.monotonic()
    try:
        while not later():
            if p.poll() is not None:
                if not t_ready:
                    pytest.fail(f"mvba {' '.join(argv)} ended (exit {p.returncode}) before the "
                                f"sign of progress: {err_path.read_text()[-2000:]}")
                break                           # finished within the delay: no Ctrl-C
            if time.monotonic() - t0 > timeout:
                pytest.fail(f"no sign of progress within {timeout} s")
            time.sleep(0.002)
        if p.poll() is None:
            os.killpg(p.pid, signum)
        rc = p.wait(timeout=timeout)
        t_end = time.monotonic()
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)    # what is left of it (worker processes)
        p.wait()
    text = err_path.read_text()
    err_path.unlink()
    return rc, text, t_end - t_ready[0]


def assert_interrupted(rc: int, err: str) -> None:
    assert "Traceback" not in err, err
    assert message_lines(err) == [INTERRUPTED], err[-3000:]
    assert rc == 130, (rc, err[-3000:])


def partial_of(path: Path) -> Callable[[], bool]:
    """True once the temporary sibling folder of `atomic_dir(path)` exists."""
    return lambda: any(path.parent.glob(f".{path.name}.*.partial"))


def log_line(tmp: Path, needle: str) -> Callable[[], bool]:
    """True once the newest stderr capture under `tmp` contains `needle`."""
    def ready() -> bool:
        files = sorted(tmp.glob("stderr_*.txt"))
        return bool(files) and needle in files[-1].read_text(errors="replace")
    return ready


# =============================================================================== reconstruct
@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> dict:
    from mvba.synthetic.observations import ObservationConfig, simulate_observations

    root = tmp_path_factory.mktemp("flight")
    return simulate_observations(ObservationConfig(frames=150, seed=9)).write(root / "seq")


def test_reconstruct_interrupted_mid_computation_and_mid_write(tmp_path, flight):
    out = tmp_path / "ws"
    argv = ["-v", "reconstruct", str(flight["tracks"]), "--rig", str(flight["rig"]),
            "--out", str(out), "--quiet"]
    # 1. mid-computation (after the map initialisation): nothing written
    rc, err = interrupt(argv, log_line(tmp_path, "map initialised"), tmp_path)
    assert_interrupted(rc, err)
    assert not out.exists() and not temp_entries(tmp_path)
    # 2. the re-run completes
    r = run(argv)
    assert r.returncode == 0, r.stderr
    assert (out / "report.json").is_file() and (out / "model.npz").is_file()
    before = snapshot(out)
    # 3. --overwrite interrupted while the new workspace is being written: the old one stays
    rc, err = interrupt(argv + ["--overwrite"], partial_of(out), tmp_path)
    assert_interrupted(rc, err)
    assert snapshot(out) == before
    assert not temp_entries(tmp_path)


@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)],
                         ids=["SIGTERM", "SIGHUP"])
def test_reconstruct_terminated_like_interrupted(tmp_path, flight, signum, code):
    """SIGTERM and SIGHUP (issue 14: a hidden .ws.XXXX.partial was left and nothing printed)
    are handled as Ctrl-C: one line naming the signal, exit 128 + N, nothing half-written,
    the previous workspace kept."""
    out = tmp_path / "ws"
    argv = ["-v", "reconstruct", str(flight["tracks"]), "--rig", str(flight["rig"]),
            "--out", str(out), "--quiet"]
    line = (f"mvba: terminated ({signal.Signals(signum).name}); outputs of the interrupted "
            "stage were not written")
    rc, err = interrupt(argv, log_line(tmp_path, "map initialised"), tmp_path, signum=signum)
    assert "Traceback" not in err and message_lines(err) == [line] and rc == code, (rc, err)
    assert not out.exists() and not temp_entries(tmp_path)
    assert run(argv).returncode == 0
    before = snapshot(out)
    rc, err = interrupt(argv + ["--overwrite"], partial_of(out), tmp_path, signum=signum)
    assert message_lines(err) == [line] and rc == code, (rc, err)
    assert snapshot(out) == before and not temp_entries(tmp_path)


def test_track_workers_stop_on_sigterm(tmp_path):
    """A SIGTERM to the whole process group of a `mvba track` with worker processes: the
    workers end (their default action), the main process prints the one line, exit 143."""
    out = tmp_path / "tracks"
    cfg = tmp_path / "track.yaml"
    cfg.write_text("processes: 2\n")
    argv = ["track", str(SAMPLE / "uav"), "--out", str(out), "--config", str(cfg), "--quiet"]
    rc, err = interrupt(argv, lambda: (out / ".tracks.partial").is_dir(), tmp_path,
                        signum=signal.SIGTERM)
    assert "Traceback" not in err, err
    assert rc == 143 and message_lines(err) == [
        "mvba: terminated (SIGTERM); outputs of the interrupted stage were not written"], err


# =============================================================================== compare-batch
@pytest.fixture()
def small_workspace(tmp_path) -> Path:
    pytest.importorskip("pycolmap")
    from mvba.evaluation.synthetic_model import make_sparse_model

    est, _ = make_sparse_model(seed=7, num_frames=8, num_points=500, rig_radius=0.6,
                               pixel_sigma=0.3)
    return est.save(tmp_path / "ws")


def test_compare_batch_interrupted(tmp_path, small_workspace):
    ws = small_workspace
    inputs = {n: hashlib.sha256((ws / n).read_bytes()).hexdigest()
              for n in ("model.npz", "rig.yaml")}
    argv = ["compare-batch", str(ws), "--no-reference", "--quiet"]
    # the Ceres log in the staging folder is the first file the stage creates (its step is
    # under way)
    ceres_running = lambda: any(ws.glob(".compare.*.partial/ceres.log"))  # noqa: E731
    first = snapshot(ws)
    rc, err = interrupt(argv, ceres_running, tmp_path)
    assert_interrupted(rc, err)
    assert not (ws / "comparison.json").exists()
    assert {n: hashlib.sha256((ws / n).read_bytes()).hexdigest() for n in inputs} == inputs
    assert snapshot(ws) == first            # no log, no staging folder, nothing else
    assert not temp_entries(tmp_path)
    r = run(argv)
    assert r.returncode == 0, r.stderr
    assert (ws / "batch_ceres" / "ceres.log").is_file()
    before = snapshot(ws)
    rc, err = interrupt(argv + ["--overwrite"], ceres_running, tmp_path)
    assert_interrupted(rc, err)
    assert snapshot(ws) == before
    assert {n: hashlib.sha256((ws / n).read_bytes()).hexdigest() for n in inputs} == inputs
    assert not temp_entries(tmp_path)


def test_compare_batch_interrupt_after_batch_model_keeps_previous_result(tmp_path,
                                                                          small_workspace,
                                                                          monkeypatch):
    """Deterministic: Ctrl-C arrives while the last plot is drawn (after batch_ceres/ was
    written into the staging folder). Every output of the previous run must be unchanged."""
    from mvba.compare import CompareConfig, compare_batch
    from mvba.evaluation import plots

    ws = small_workspace
    compare_batch(CompareConfig(reference=False), ws)
    before = snapshot(ws)

    monkeypatch.setattr(plots, "plot_timings", _ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        compare_batch(CompareConfig(reference=False), ws, overwrite=True)
    assert snapshot(ws) == before


def _ctrl_c(*args, **kwargs):
    raise KeyboardInterrupt


def test_compare_batch_interrupt_after_batch_model_leaves_nothing(tmp_path, small_workspace,
                                                                  monkeypatch):
    """Deterministic: Ctrl-C while the last plot is drawn, first run: only the inputs remain."""
    from mvba.compare import CompareConfig, compare_batch
    from mvba.evaluation import plots

    ws = small_workspace
    before = snapshot(ws)
    monkeypatch.setattr(plots, "plot_timings", _ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        compare_batch(CompareConfig(reference=False), ws)
    assert snapshot(ws) == before


def test_compare_batch_interrupt_in_ceres_leaves_no_log(tmp_path, small_workspace, monkeypatch):
    """Deterministic: Ctrl-C while Ceres runs (after it opened its log)."""
    import mvba.ba.colmap_batch as colmap_batch
    from mvba.compare import CompareConfig, compare_batch

    def ceres_interrupted(model, cfg, log_path=None):
        if log_path is not None:
            Path(log_path).write_text("Ceres output so far\n")
        raise KeyboardInterrupt

    ws = small_workspace
    before = snapshot(ws)
    monkeypatch.setattr(colmap_batch, "run_ceres_batch", ceres_interrupted)
    with pytest.raises(KeyboardInterrupt):
        compare_batch(CompareConfig(reference=False), ws)
    assert snapshot(ws) == before


def test_publish_puts_the_previous_outputs_back_when_a_rename_fails(tmp_path, monkeypatch):
    """`mvba.io.atomic.publish`: a rename failing half-way through the swap (the new
    `a/` moved in, the marker not) restores every previous entry; `staging_dir` then removes
    the staging folder."""
    import errno
    import os

    import mvba.io.atomic as atomic
    from mvba.errors import OutputError

    folder = tmp_path / "ws"
    (folder / "a").mkdir(parents=True)
    (folder / "a" / "x.txt").write_text("old a")
    (folder / "stale.png").write_text("old plot, not produced by the new run")
    (folder / "done.json").write_text("old marker")
    before = snapshot(tmp_path)
    real = os.replace
    calls = []

    def failing_replace(src, dst):
        calls.append((src, dst))
        if len(calls) == 5:     # 3 old entries moved away, new a/ moved in, then the marker
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        return real(src, dst)

    with pytest.raises(OutputError, match="cannot write output"):
        with atomic.staging_dir(folder, "unit") as stage:
            (stage / "a").mkdir()
            (stage / "a" / "x.txt").write_text("new a")
            (stage / "done.json").write_text("new marker")
            monkeypatch.setattr(atomic.os, "replace", failing_replace)
            atomic.publish(stage, folder, ["a", "stale.png", "done.json"])
    monkeypatch.setattr(atomic.os, "replace", real)
    assert len(calls) > 5                   # the rollback ran
    assert snapshot(tmp_path) == before
    assert not temp_entries(tmp_path)


def test_publish_replaces_the_whole_previous_result(tmp_path):
    """After a successful swap only the new run's entries are there (a previous entry the new
    run did not produce is gone), and the staging folder is removed."""
    import mvba.io.atomic as atomic

    folder = tmp_path / "ws"
    folder.mkdir()
    (folder / "input.txt").write_text("not an output")
    (folder / "stale.png").write_text("old")
    (folder / "done.json").write_text("old marker")
    with atomic.staging_dir(folder, "unit") as stage:
        (stage / "done.json").write_text("new marker")
        assert atomic.publish(stage, folder, ["stale.png", "done.json"]) == ["done.json"]
    assert sorted(p.name for p in folder.iterdir()) == ["done.json", "input.txt"]
    assert (folder / "done.json").read_text() == "new marker"


# =============================================================================== export
@pytest.fixture(scope="module")
def big_workspace(tmp_path_factory) -> Path:
    """A model large enough to be caught while it is written: as COLMAP text its folder is
    written for about 1.0 s (binary: 0.08 s, too short a window on a loaded machine: the test
    process may not run again before it closed; measured at load 13)."""
    pytest.importorskip("pycolmap")
    from mvba.evaluation.synthetic_model import make_sparse_model

    est, _ = make_sparse_model(seed=3, num_frames=30, num_points=8000)
    return est.save(tmp_path_factory.mktemp("big") / "ws")


def test_export_interrupted(tmp_path, big_workspace):
    """COLMAP text export (its folder is written for about a second); the file formats are
    written in one atomic_write_bytes (milliseconds), covered by tests/test_atomic.py."""
    out = tmp_path / "model"
    argv = ["export", str(big_workspace), "--format", "colmap-text", "--out", str(out)]
    ready = partial_of(out)
    rc, err = interrupt(argv, ready, tmp_path)
    assert_interrupted(rc, err)
    assert not out.exists()
    assert not temp_entries(tmp_path) and not [p for p in tmp_path.iterdir() if p.is_dir()]
    r = run(argv)
    assert r.returncode == 0, r.stderr
    before = snapshot(tmp_path)
    rc, err = interrupt(argv + ["--overwrite"], ready, tmp_path)
    assert_interrupted(rc, err)
    assert snapshot(tmp_path) == before


# =============================================================================== track
def test_track_interrupted_resumes(tmp_path):
    """The tracker keeps a resumable checkpoint folder by design (.tracks.partial/): after
    Ctrl-C there is no tracks.npz, and the re-run continues from the checkpoint."""
    seq = SAMPLE / "uav"
    out = tmp_path / "tracks"
    cfg = tmp_path / "track.yaml"
    cfg.write_text("checkpoint_every: 5\n")
    argv = ["-v", "track", str(seq), "--rig", str(seq / "rig.yaml"), "--out", str(out),
            "--config", str(cfg), "--quiet"]
    partial = out / ".tracks.partial"
    # a complete checkpoint: state.json is written last (after the chunk and state.npz); a
    # chunk alone (the former sign) is not resumable, and the re-run then started over
    rc, err = interrupt(argv, lambda: (partial / "state.json").is_file(), tmp_path)
    assert_interrupted(rc, err)
    assert not (out / "tracks.npz").exists()
    assert not temp_entries(tmp_path, allowed=(".tracks.partial",))
    r = run(argv)
    assert r.returncode == 0, r.stderr
    assert "resuming" in r.stderr
    assert (out / "tracks.npz").is_file() and not partial.exists()
    assert not temp_entries(tmp_path)


# =============================================================================== calibrate
def test_calibrate_interrupted(tmp_path):
    """Two cameras of the sample calibration set (about 30 s on 2 shared cores)."""
    images = tmp_path / "calib"
    for cam in ("cam0", "cam1"):
        shutil.copytree(SAMPLE / "calib" / cam, images / cam)
    target = SAMPLE / "calib" / "truth" / "target.yaml"
    out = tmp_path / "out"
    argv = ["-v", "calibrate", str(images), "--target", str(target), "--out",
            str(out / "rig.yaml"), "--quiet"]
    # after the first camera's single-camera calibration: detection done, bundle to come
    rc, err = interrupt(argv, log_line(tmp_path, "single-camera"), tmp_path)
    assert_interrupted(rc, err)
    assert not out.exists() or not any(out.iterdir()), sorted(out.iterdir())
    assert not temp_entries(tmp_path)
    r = run(argv)
    assert r.returncode == 0, r.stderr
    assert (out / "rig.yaml").is_file()
    assert not temp_entries(tmp_path)


# =============================================================================== the deferral
def test_sigint_deferred_holds_while_other_threads_run():
    """`mvba.io.atomic.sigint_deferred` with other threads alive (as OpenBLAS's, OpenCV's and
    the pools' always are): a SIGINT sent inside the block arrives right after it. Blocking
    SIGINT in the main thread's mask (the former implementation) did not defer it: the kernel
    handed the signal to another thread and CPython raised KeyboardInterrupt inside the block
    (20 of 20 times in a process with numpy imported)."""
    import threading

    from mvba.io.atomic import sigint_deferred

    stop = threading.Event()
    workers = [threading.Thread(target=stop.wait, daemon=True) for _ in range(3)]
    for w in workers:
        w.start()
    handler = signal.getsignal(signal.SIGINT)
    try:
        for _ in range(20):
            where = []
            with pytest.raises(KeyboardInterrupt):
                with sigint_deferred():
                    with sigint_deferred():         # nested: the outermost block delivers
                        os.kill(os.getpid(), signal.SIGINT)
                        t0 = time.monotonic()
                        while time.monotonic() - t0 < 0.01:
                            pass                    # a signal not deferred is raised here
                        where.append("inner block finished")
                    where.append("outer block finished")
                time.sleep(0.05)                    # delivered before this at the latest
            assert where == ["inner block finished", "outer block finished"]
            assert signal.getsignal(signal.SIGINT) is handler
    finally:
        stop.set()


def test_ctrl_c_after_the_publication_is_held_not_reported_as_nothing_written(tmp_path):
    """The CI failure of compare-batch: a Ctrl-C that arrived while `publish` swapped the new
    outputs in (or while the staging folder was removed after it) was delivered after the
    swap, so the command exited 130 ("outputs ... were not written") with the new result in
    place. With `hold_after_commit` (the CLI's setting) the signal is held from the commit on
    and dropped when the command ends, or delivered by `release_held_interrupt` (the next
    stage of `mvba run`); before the commit it interrupts and nothing is published."""
    from mvba.io.atomic import (hold_after_commit, publish, release_held_interrupt,
                                staging_dir, sigint_deferred)

    handler = signal.getsignal(signal.SIGINT)
    ws = tmp_path / "ws"
    ws.mkdir()
    (ws / "result.json").write_text("previous")
    hold_after_commit(True)
    try:
        with staging_dir(ws, "t") as stage:         # Ctrl-C during the clean-up after publish
            (stage / "result.json").write_text("new")
            publish(stage, ws, ["result.json"])
            with sigint_deferred():
                os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)                        # not raised: held
        assert (ws / "result.json").read_text() == "new"
        assert signal.getsignal(signal.SIGINT) is not handler   # the recorder holds it
        with pytest.raises(KeyboardInterrupt):
            release_held_interrupt()                # the next stage: interrupted at its start
        assert signal.getsignal(signal.SIGINT) is handler
        with pytest.raises(KeyboardInterrupt):      # before the commit: interrupted, unchanged
            with staging_dir(ws, "t") as stage:
                (stage / "result.json").write_text("newer")
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.05)
                publish(stage, ws, ["result.json"])
        assert (ws / "result.json").read_text() == "new"
        with staging_dir(ws, "t") as stage:         # held, then dropped when the command ends
            (stage / "result.json").write_text("newest")
            publish(stage, ws, ["result.json"])
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
        hold_after_commit(False)
        assert signal.getsignal(signal.SIGINT) is handler
        release_held_interrupt()                    # nothing held any more
        assert (ws / "result.json").read_text() == "newest"
        assert sorted(p.name for p in ws.iterdir()) == ["result.json"]
    finally:
        hold_after_commit(False)
        signal.signal(signal.SIGINT, handler)


def test_interrupt_line_reaches_the_original_stderr_when_descriptors_are_swapped(tmp_path):
    """The CI failure (exit 130, empty stderr): a Ctrl-C arriving while a native library's
    output is redirected into a log (`mvba.io.colmap.native_output_captured`, if its restore
    never runs) still gives the one line on the stderr the process started with."""
    log = tmp_path / "native.log"
    script = f"""
import os, click
from cli.common import run_stage

@click.command()
def cmd():
    fd = os.open({str(log)!r}, os.O_WRONLY | os.O_CREAT)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    raise KeyboardInterrupt

run_stage(cmd)
"""
    r = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True,
                       timeout=120, preexec_fn=_default_sigint)
    assert_interrupted(r.returncode, r.stderr)
    assert r.stderr == INTERRUPTED + "\n"
    assert INTERRUPTED not in log.read_text()     # (click's own blank line went there)


# =============================================================================== killed outright
KILL_IN_PUBLISH = """
import os, signal, sys
from pathlib import Path
import mvba.io.atomic as atomic
from mvba.compare import CompareConfig, compare_batch

kill_at = sys.argv[2]             # the number of the rename inside publish, or "after"
real_publish, real_replace = atomic.publish, os.replace
calls = []

def replace(src, dst):
    calls.append(dst)
    if str(len(calls)) == kill_at:
        os.kill(os.getpid(), signal.SIGKILL)
    return real_replace(src, dst)

def publish(stage, folder, names):
    atomic.os.replace = replace
    out = real_publish(stage, folder, names)
    if kill_at == "after":        # published, the staging folder not yet removed
        os.kill(os.getpid(), signal.SIGKILL)
    return out

atomic.publish = publish
compare_batch(CompareConfig(reference=False), Path(sys.argv[1]), overwrite=True)
"""


@pytest.mark.parametrize("previous, kill_at", [(True, "2"), (True, "12"), (True, "after"),
                                                (False, "3")])
def test_compare_batch_killed_during_its_swap_is_recovered_by_the_next_run(
        tmp_path, small_workspace, previous, kill_at):
    """SIGKILL (no `finally` runs) while compare-batch moves its outputs into the workspace:
    after the first rename (the previous comparison.json moved away, the other previous
    outputs still in place), before the new comparison.json (the previous outputs away, every
    other new output in), after the swap (the staging folder with the previous outputs still
    there); and a first run killed half-way (two of its outputs in). The next run puts the
    previous complete outputs back (or removes the new ones), or keeps the complete new
    result, and removes the staging folder; without --overwrite it then skips the finished
    stage."""
    from mvba.compare import CompareConfig, compare_batch

    ws = small_workspace
    if previous:
        compare_batch(CompareConfig(reference=False), ws)
    before = snapshot(ws)
    script = tmp_path / "kill_in_publish.py"
    script.write_text(KILL_IN_PUBLISH)
    r = subprocess.run([sys.executable, str(script), str(ws), kill_at], cwd=REPO,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == -signal.SIGKILL, (r.returncode, r.stderr[-3000:])
    left = list(ws.glob(".compare.*.partial"))
    assert len(left) == 1 and (left[0] / ".previous").is_dir(), left   # what a kill leaves
    if kill_at != "after":          # killed inside the swap: no comparison.json in place
        assert not (ws / "comparison.json").exists()
    if kill_at == "12":             # every new output moved in but the done marker
        assert sorted(p.name for p in left[0].iterdir()) == [".previous", ".publish.json",
                                                              "comparison.json"]
    after_kill = snapshot(ws)
    if not previous:                # a first run: the moved-in outputs taken out again
        from mvba.io.atomic import recover

        assert recover(ws, "compare") == [left[0].name]
        assert snapshot(ws) == before
    r = run(["compare-batch", str(ws), "--no-reference", "--quiet"])
    assert r.returncode == 0, r.stderr
    assert not temp_entries(ws) and not list(ws.glob(".compare.*"))
    if kill_at == "after":          # the new result was complete: kept, and the run skipped
        assert snapshot(ws) == {k: v for k, v in after_kill.items()
                                if not k.startswith(left[0].name)} != before
    elif previous:                  # the previous complete outputs back, and the run skipped
        assert snapshot(ws) == before
    else:                           # nothing was there: the re-run computed the result
        assert (ws / "comparison.json").is_file() and (ws / "batch_ceres").is_dir()


# =============================================================================== calibrate's unit
@pytest.fixture()
def drawn_set(tmp_path):
    """A small drawn two-camera chessboard set (tests/test_calibration_cli.py) and its target."""
    from test_calibration_cli import NX, NY, SQ, write_set

    target = tmp_path / "board.yaml"
    target.write_text(f"type: chessboard\ninner_corners: [{NX}, {NY}]\nsquare_size: {SQ}\n")
    return write_set(tmp_path / "imgs", range(8), range(8), n_frames=8), target


def test_calibrate_outputs_are_published_as_one_unit(tmp_path, drawn_set, monkeypatch):
    """Ctrl-C after the plots were written, while the report is (the former stage wrote the
    plots beside rig.yaml one by one, then the report, then rig.yaml: an interrupt in between
    left new plots beside the previous report and rig.yaml): with --overwrite onto a complete
    calibration every output stays byte-identical; on a first run nothing is there. Then a
    complete run replaces them all, and a previous plot this run does not make is gone."""
    import mvba.calibration.stage as stage
    from mvba.calibration import CalibrationConfig

    images, target = drawn_set
    out = tmp_path / "out" / "rig.yaml"
    cfg = CalibrationConfig(model="PINHOLE")
    real_write_text = stage.atomic_write_text

    def interrupted_report(path, text):
        assert sorted(p.name for p in Path(path).parent.glob("calibration_*.png")) == [
            "calibration_coverage.png", "calibration_residuals.png",
            "calibration_view_rms.png"]          # the plots are written already
        raise KeyboardInterrupt

    monkeypatch.setattr(stage, "atomic_write_text", interrupted_report)
    with pytest.raises(KeyboardInterrupt):
        stage.calibrate(cfg, images, target, out)
    assert not out.parent.exists() or not any(out.parent.iterdir())
    monkeypatch.setattr(stage, "atomic_write_text", real_write_text)
    paths = stage.calibrate(cfg, images, target, out)
    assert sorted(p.name for p in out.parent.iterdir()) == sorted(
        p.name for p in paths.values())
    before = snapshot(tmp_path)
    monkeypatch.setattr(stage, "atomic_write_text", interrupted_report)
    with pytest.raises(KeyboardInterrupt):
        stage.calibrate(cfg, images, target, out, overwrite=True)
    assert snapshot(tmp_path) == before and not temp_entries(tmp_path)
    monkeypatch.setattr(stage, "atomic_write_text", real_write_text)
    stage.calibrate(CalibrationConfig(model="PINHOLE", plots=False), images, target, out,
                    overwrite=True)
    assert sorted(p.name for p in out.parent.iterdir()) == ["calibration_report.json",
                                                            "rig.yaml"]
    assert not temp_entries(tmp_path)


def test_recover_leaves_a_staging_folder_in_use_alone(tmp_path):
    """Another run's `recover` does not touch a staging folder whose process is alive (it
    holds the folder's lock); once that run ended, nothing is left to recover."""
    import mvba.io.atomic as atomic

    folder = tmp_path / "ws"
    folder.mkdir()
    with atomic.staging_dir(folder, "unit") as stage:
        (stage / "done.json").write_text("new")
        assert atomic.recover(folder, "unit") == []
        assert stage.is_dir() and (stage / "done.json").is_file()
        atomic.publish(stage, folder, ["done.json"])
    assert atomic.recover(folder, "unit") == []
    assert sorted(p.name for p in folder.iterdir()) == ["done.json"]


def test_an_error_raised_while_the_interrupt_is_handled_is_the_interrupt(tmp_path):
    """Seen in `mvba track` (its checkpoint's `np.savez`): the Ctrl-C arrived inside zipfile's
    `open`, and numpy's `finally: zipf.close()` then raised ValueError ("Can't close the ZIP
    file while there is an open writing handle"), which replaced the KeyboardInterrupt: a
    traceback and exit 1. An exception whose context is the interrupt is the interrupt."""
    script = """
import io, zipfile, click
from cli.common import run_stage

@click.command()
def cmd():
    z = zipfile.ZipFile(io.BytesIO(), "w")
    z.open("member.npy", "w")
    try:
        raise KeyboardInterrupt
    finally:
        z.close()       # ValueError: an open writing handle

run_stage(cmd)
"""
    r = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True,
                       timeout=120, preexec_fn=_default_sigint)
    assert_interrupted(r.returncode, r.stderr)


@pytest.mark.parametrize("at_call", [1, 2, 3, 4])
def test_native_output_captured_restores_the_descriptors_whatever_the_ctrl_c(tmp_path,
                                                                            monkeypatch, at_call):
    """A Ctrl-C arriving at any of the four descriptor swaps of
    `mvba.io.colmap.native_output_captured` (two in, two back; another thread alive, as
    OpenBLAS's always is) is delivered after the swap, and descriptors 1 and 2 point where
    they did before; the log holds only what was written while it was in place."""
    import os
    import threading

    import mvba.io.colmap as colmap

    def where(fd: int) -> tuple[int, int]:
        st = os.fstat(fd)
        return st.st_dev, st.st_ino

    stop = threading.Event()
    threading.Thread(target=stop.wait, daemon=True).start()
    before = (where(1), where(2))
    real, calls = os.dup2, []

    def dup2(a, b, *args):
        calls.append(b)
        if len(calls) == at_call:
            os.kill(os.getpid(), signal.SIGINT)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 0.01:
                pass                            # a signal not deferred is raised here
        return real(a, b, *args)

    log = tmp_path / "native.log"
    monkeypatch.setattr(colmap.os, "dup2", dup2)
    try:
        with pytest.raises(KeyboardInterrupt):
            with colmap.native_output_captured(log):
                os.write(1, b"native output\n")
                time.sleep(0.05)
            time.sleep(0.05)
    finally:
        monkeypatch.setattr(colmap.os, "dup2", real)
        stop.set()
    assert (where(1), where(2)) == before
    assert len(calls) == 4                      # every swap ran
    assert log.read_bytes() == (b"" if at_call <= 2 else b"native output\n")


def test_calibrate_rolls_back_a_publish_killed_half_way(tmp_path):
    """What a calibrate killed inside its swap leaves (the staging folder with its journal,
    the previous report and rig.yaml in `.previous/`, one new plot already beside them) is
    rolled back by the next `calibrate`: the previous outputs are back byte for byte and the
    finished calibration is skipped (the inputs are not even read; its report records their
    fingerprint, issue 14)."""
    import json

    from mvba.calibration import CalibrationConfig
    from mvba.calibration.detect import IMAGE_SUFFIXES
    from mvba.calibration.stage import calibrate, unit_names
    from mvba.io.manifest import fingerprint, folder_fingerprint

    out = tmp_path / "out" / "rig.yaml"
    out.parent.mkdir()
    fp = fingerprint({"images": folder_fingerprint(tmp_path / "no-images", IMAGE_SUFFIXES),
                      "target": tmp_path / "no-target.yaml"}, CalibrationConfig())
    previous = {"calibration_residuals.png": b"old plot",
                "calibration_report.json": json.dumps({"fingerprint": fp}).encode(),
                "rig.yaml": (SAMPLE / "calib" / "rig.yaml").read_bytes()}
    for n, data in previous.items():
        (out.parent / n).write_bytes(data)
    before = snapshot(tmp_path)
    stage = out.parent / ".calibrate.k1ll3d.partial"
    (stage / ".previous").mkdir(parents=True)
    names = unit_names(out)
    (stage / ".publish.json").write_text(json.dumps({"names": names, "new": names}))
    for n in ("rig.yaml", "calibration_report.json", "calibration_residuals.png"):
        os.replace(out.parent / n, stage / ".previous" / n)     # the previous ones away
    (out.parent / "calibration_coverage.png").write_bytes(b"new plot")  # a new one moved in
    for n in ("calibration_residuals.png", "calibration_view_rms.png",
              "calibration_report.json", "rig.yaml"):
        (stage / n).write_bytes(b"new")                         # the rest not yet
    paths = calibrate(CalibrationConfig(), tmp_path / "no-images", tmp_path / "no-target.yaml",
                      out)
    assert paths["rig"] == out
    assert snapshot(tmp_path) == before and not temp_entries(tmp_path)


def test_a_ctrl_c_inside_a_weakref_callback_is_not_lost(tmp_path):
    """Seen in `mvba reconstruct`: the KeyboardInterrupt of a Ctrl-C was raised inside
    importlib's module-lock weakref callback, where Python prints "Exception ignored in ..."
    with a traceback and goes on as if nothing happened. The CLI delivers it again: exit 130,
    the one line, and the command stops."""
    script = """
import time, weakref, click
from cli.common import run_stage

class Obj:
    pass

def callback(ref):
    raise KeyboardInterrupt            # as a Ctrl-C handled inside the callback

@click.command()
def cmd():
    o = Obj()
    r = weakref.ref(o, callback)
    del o                              # the callback runs, its exception is 'unraisable'
    t0 = time.monotonic()
    while time.monotonic() - t0 < 2:
        pass
    print("went on after the Ctrl-C")

run_stage(cmd)
"""
    r = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True,
                       timeout=120, preexec_fn=_default_sigint)
    assert_interrupted(r.returncode, r.stderr)
    assert "went on" not in r.stdout


# =============================================================================== random moments
@pytest.mark.parametrize("kind", ["export", "compare-batch"])
def test_ctrl_c_at_random_moments_gives_the_previous_result_or_the_new_one(tmp_path, kind,
                                                                          big_workspace):
    """Ctrl-C at seeded random moments from the first sign of progress to past the end of
    the run (the computation, the writing, the swap, the clean-up, Python's shutdown; the span
    is measured by a first, uninterrupted run, so that it follows the machine's load): every
    run ends either interrupted (exit 130, the one line, the previous result byte-identical)
    or finished (exit 0, no line, the complete new result); never anything else, never a
    temporary entry left."""
    import random

    from mvba.evaluation.synthetic_model import make_sparse_model

    if kind == "export":
        ws, out = big_workspace, tmp_path / "model"
        argv = ["export", str(ws), "--format", "colmap-text", "--out", str(out)]
        ready, runs = partial_of(out), 8
        watched = tmp_path
    else:
        est, _ = make_sparse_model(seed=7, num_frames=8, num_points=500, rig_radius=0.6,
                                   pixel_sigma=0.3)
        ws = est.save(tmp_path / "ws")
        argv = ["compare-batch", str(ws), "--no-reference", "--quiet"]
        ready, runs = (lambda: any(ws.glob(".compare.*.partial/ceres.log"))), 5
        watched = ws
    # the first run, not interrupted: how long it works after the sign (on this machine now)
    rc, err, span = _interrupt_after(argv, ready, math.inf, tmp_path)
    assert rc == 0, err
    rng = random.Random(20261212)
    outcomes = []
    for i in range(runs):                       # one moment in each 1/runs of the span
        before = snapshot(watched)
        delay = 1.2 * span * (i + rng.random()) / runs
        rc, err, _ = _interrupt_after(argv + ["--overwrite"], ready, delay, tmp_path)
        assert not temp_entries(tmp_path), temp_entries(tmp_path)
        if rc == 0:                             # finished before the Ctrl-C took effect
            assert "Traceback" not in err and not message_lines(err), err[-3000:]
            if kind == "export":
                assert sorted(p.name for p in out.iterdir()) == [
                    ".mvba-output.json", "cameras.txt", "far_points.json", "frames.txt",
                    "images.txt", "points3D.txt", "rigs.txt"]
            else:
                assert (ws / "comparison.json").is_file() and (ws / "batch_ceres").is_dir()
                assert json.loads((ws / "comparison.json").read_text())["format"] == \
                    "mvba-comparison"
            outcomes.append("finished")
        else:
            assert_interrupted(rc, err)
            assert snapshot(watched) == before
            outcomes.append("interrupted")
    assert "interrupted" in outcomes, (outcomes, span)  # the moments did reach into the run


def test_atomic_dir_puts_back_the_previous_result_a_killed_swap_left_aside(tmp_path):
    """Killed (SIGKILL) inside `atomic_dir`'s swap, between "previous result moved aside to
    .NAME.old" and "new one moved in": the next `atomic_dir` on that path puts the previous
    result back first (so it exists again, and without overwrite is kept); with the result in
    place a stale .NAME.old is removed."""
    import mvba.io.atomic as atomic
    from mvba.errors import OutputError

    from mvba.io.manifest import MARKER, marker_text

    ws = tmp_path / "ws"
    (tmp_path / ".ws.old").mkdir()
    (tmp_path / ".ws.old" / "model.npz").write_text("previous")
    (tmp_path / ".ws.old" / MARKER).write_text(marker_text("output", tmp_path / ".ws.old"))
    before = {"ws": "dir", "ws/model.npz": snapshot(tmp_path)[".ws.old/model.npz"],
              f"ws/{MARKER}": snapshot(tmp_path)[f".ws.old/{MARKER}"]}
    with pytest.raises(OutputError, match="output already exists"):
        with atomic.atomic_dir(ws):
            pass
    assert snapshot(tmp_path) == before
    (tmp_path / ".ws.old").mkdir()
    with atomic.atomic_dir(ws, overwrite=True) as tmp:
        (tmp / "model.npz").write_text("new")
    assert (ws / "model.npz").read_text() == "new" and not temp_entries(tmp_path)
