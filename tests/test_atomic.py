"""Atomic outputs: an exception inside the block leaves the previous result or nothing."""
from __future__ import annotations

import os

import pytest

from mvba.errors import OutputError
from mvba.io.atomic import atomic_dir, atomic_write_text


def test_atomic_dir_success_and_refusal(tmp_path):
    out = tmp_path / "ws"
    with atomic_dir(out) as tmp:
        (tmp / "a.txt").write_text("1")
        assert not out.exists()
    assert (out / "a.txt").read_text() == "1"
    with pytest.raises(OutputError, match="--overwrite"):
        with atomic_dir(out):
            pass
    with atomic_dir(out, overwrite=True) as tmp:
        (tmp / "b.txt").write_text("2")
    assert sorted(os.listdir(out)) == [".mvba-output.json", "b.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["ws"]


def test_atomic_dir_failure_keeps_previous(tmp_path):
    out = tmp_path / "ws"
    with atomic_dir(out) as tmp:
        (tmp / "a.txt").write_text("old")
    for exc in (RuntimeError("boom"), KeyboardInterrupt()):
        with pytest.raises(type(exc)):
            with atomic_dir(out, overwrite=True) as tmp:
                (tmp / "a.txt").write_text("new")
                raise exc
        assert (out / "a.txt").read_text() == "old"
        assert [p.name for p in tmp_path.iterdir()] == ["ws"]


def test_atomic_write_text(tmp_path):
    p = tmp_path / "sub" / "f.txt"
    atomic_write_text(p, "hello")
    assert p.read_text() == "hello"
    assert [x.name for x in p.parent.iterdir()] == ["f.txt"]


def test_unwritable_location_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")  # a file where a folder should be: fails even for root
    with pytest.raises(OutputError, match="cannot create output folder"):
        atomic_write_text(blocker / "sub" / "x.txt", "1")
    with pytest.raises(OutputError, match="cannot create output folder"):
        with atomic_dir(blocker / "ws"):
            pass


def test_partial_folder_of_a_killed_run_is_removed_by_the_next_one(tmp_path):
    """A process killed (SIGKILL: no cleanup runs) while writing into `atomic_dir`'s
    temporary folder leaves `.out.XXXXXXXX.partial`; the next `atomic_dir(out)` removes it.
    A second writer of `out` while the first lives is refused (the output lock); the folder
    of a live writer (flock held) is left alone, and so is a staging folder of
    `staging_dir` (its journal: `recover` owns it) and another output's temporary folder."""
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    from mvba.io import atomic

    out = tmp_path / "out"
    script = ("import sys, time\nfrom mvba.io.atomic import atomic_dir\n"
              "with atomic_dir(sys.argv[1]) as tmp:\n"
              "    (tmp / 'half.bin').write_bytes(b'x' * 1000)\n"
              "    print(tmp, flush=True)\n"
              "    time.sleep(60)\n")
    p = subprocess.Popen([sys.executable, "-c", script, str(out)], stdout=subprocess.PIPE,
                         text=True)
    try:
        live = Path(p.stdout.readline().strip())
        assert live.is_dir() and live.parent == tmp_path
        with atomic.atomic_dir(tmp_path / "other"):       # a live writer's folder: kept
            pass
        with pytest.raises(OutputError, match="another mvba run is writing this output"):
            with atomic.atomic_dir(out, overwrite=True):  # a second writer of out: refused
                pass
        assert live.is_dir()                              # held by the live process
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    staging = tmp_path / f".out.{'s' * 8}.partial"        # looks like one, but has a journal
    staging.mkdir()
    (staging / atomic.JOURNAL).write_text("{}")
    foreign = tmp_path / ".out.b.abcdefgh.partial"        # the temporary folder of `out.b`
    foreign.mkdir()
    time.sleep(0.05)
    with atomic.atomic_dir(out, overwrite=True) as tmp3:
        (tmp3 / "a").write_text("2")
    assert not live.exists()
    assert staging.is_dir() and foreign.is_dir()
    assert (out / "a").read_text() == "2"
