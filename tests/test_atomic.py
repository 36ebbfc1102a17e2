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
    assert sorted(os.listdir(out)) == ["b.txt"]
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
