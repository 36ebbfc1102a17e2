"""A full disk while a stage writes (issue 7): one line, exit 1, the previous result or nothing.

Two ways to fill the disk:

- **a real tiny file system** (tmpfs mounted in the test's folder, Linux and root only; skipped
  with the reason otherwise): every writer hits ENOSPC for real, mvba's own and the native
  ones (pycolmap, the tracker's zip stream);
- **a simulated one** (everywhere): `mvba.io.atomic._write_file`, through which every file
  content mvba writes itself passes, raises `OSError(ENOSPC)` after a byte budget.

Required: exit code 1, exactly one error line on stderr `mvba: error: disk full while writing
X: free space and re-run` (X the output being written; log records of the stage's work before
it, such as calibrate's correlation warning, are allowed), and the output absent or
byte-identical to the previous complete result; no temporary entries left.
"""
from __future__ import annotations

import errno
import hashlib
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from _cli import SAMPLE, message_lines, run_cli, run_process, snapshot, temp_entries

FULL = re.compile(r"^mvba: error: disk full while writing (?P<x>\S+): free space and re-run$")


# =============================================================================== harness
class TinyFS:
    """tmpfs file systems mounted under a test's folder (unmounted at teardown)."""

    def __init__(self, root: Path):
        self.root = root
        self.mounts: list[Path] = []

    def __call__(self, name: str, size_bytes: int) -> Path:
        d = self.root / name
        d.mkdir()
        size = max(4096, (size_bytes + 4095) // 4096 * 4096)
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},mode=0755", "tmpfs",
                            str(d)], capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs to fill ({r.stderr.strip() or r.returncode}); "
                        "the simulated disk-full tests cover mvba's own writers")
        self.mounts.append(d)
        return d

    def close(self) -> None:
        for d in reversed(self.mounts):
            subprocess.run(["umount", "-l", str(d)], capture_output=True)


@pytest.fixture()
def tiny_fs(tmp_path):
    if sys.platform != "linux" or not hasattr(os, "geteuid") or os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs Linux and root; the simulated disk-full tests "
                    "cover mvba's own writers")
    fs = TinyFS(tmp_path)
    yield fs
    fs.close()


def mvba(*argv, timeout: float = 600) -> subprocess.CompletedProcess:
    return run_process(list(argv), timeout=timeout)


def assert_disk_full(r: subprocess.CompletedProcess, output: Path, row: str | None = None,
                     tmp: Path | None = None, subst: dict[str, str] | None = None) -> str:
    """Exit 1, the one line, naming `output` or a file inside it; returns X.

    With `row`, the line (`tmp` written `<tmp>`, then `subst` replacements) must be that row's
    message in docs/bad_inputs.md.
    """
    assert r.returncode == 1, (r.returncode, r.stderr[-3000:])
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    # the stage's own log records before the failure (calibrate warns about correlated
    # parameters) are not part of the error; the error is one line
    lines = message_lines(r.stderr)
    assert len(lines) == 1, r.stderr[-3000:]
    m = FULL.match(lines[0])
    assert m, r.stderr
    x = m.group("x")
    assert x == str(output) or x.startswith(str(output) + "/"), (x, output)
    if row is not None:
        from test_fuzz_readers import doc_messages

        line = lines[0].replace(str(tmp), "<tmp>")
        for k, v in (subst or {}).items():
            line = line.replace(k, v)
        assert doc_messages().get(row) == line, (row, line)
    return x


def du(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


# =============================================================================== inputs
@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> dict:
    """A 30-frame-set sequence and its complete workspace (plots included)."""
    from mvba.reconstruction import ReconstructConfig, reconstruct
    from mvba.synthetic.observations import ObservationConfig, simulate_observations

    root = tmp_path_factory.mktemp("flight")
    paths = simulate_observations(ObservationConfig(frames=30, seed=9)).write(root / "seq")
    paths["ws"] = reconstruct(ReconstructConfig(batch=False), paths["tracks"], paths["rig"],
                              root / "ws")
    return paths


@pytest.fixture(scope="module")
def model_ws(tmp_path_factory) -> Path:
    pytest.importorskip("pycolmap")
    from mvba.evaluation.synthetic_model import make_sparse_model

    est, _ = make_sparse_model(seed=7, num_frames=8, num_points=500)
    return est.save(tmp_path_factory.mktemp("model") / "ws")


# =============================================================================== real disk full
def test_reconstruct_on_a_full_disk_writes_nothing(tiny_fs, flight):
    mnt = tiny_fs("mnt", 64 * 1024)
    r = mvba("reconstruct", flight["tracks"], "--rig", flight["rig"], "--out", mnt / "ws", "-q")
    assert_disk_full(r, mnt / "ws", "disk-full-reconstruct", tiny_fs.root)
    assert list(mnt.iterdir()) == []


def test_reconstruct_overwrite_on_a_full_disk_keeps_the_previous_workspace(tiny_fs, flight):
    prev = du(flight["ws"])
    assert prev > 128 * 1024          # the new workspace cannot fit in the margin below
    mnt = tiny_fs("mnt", prev + 64 * 1024)
    ws = shutil.copytree(flight["ws"], mnt / "ws")
    before = snapshot(mnt)
    r = mvba("reconstruct", flight["tracks"], "--rig", flight["rig"], "--out", ws,
             "--overwrite", "-q")
    assert_disk_full(r, ws)
    assert snapshot(mnt) == before


@pytest.mark.parametrize("fmt", ["colmap", "ply", "json"])
def test_export_on_a_full_disk(tiny_fs, model_ws, fmt):
    mnt = tiny_fs("mnt", 4096)
    out = mnt / f"export_{fmt}"
    r = mvba("export", model_ws, "--format", fmt, "--out", out)
    assert_disk_full(r, out, "disk-full-export", tiny_fs.root, {f"export_{fmt}": "export_FMT"})
    assert list(mnt.iterdir()) == []


def test_export_overwrite_on_a_full_disk_keeps_the_previous_export(tiny_fs, model_ws, tmp_path):
    first = tmp_path / "first.json"
    assert mvba("export", model_ws, "--format", "json", "--out", first).returncode == 0
    mnt = tiny_fs("mnt", first.stat().st_size + 8 * 1024)
    out = Path(shutil.copy2(first, mnt / "model.json"))
    before = snapshot(mnt)
    r = mvba("export", model_ws, "--format", "json", "--out", out, "--overwrite")
    assert_disk_full(r, out, "disk-full-export-overwrite", tiny_fs.root)
    assert snapshot(mnt) == before


def test_compare_batch_on_a_full_disk_keeps_the_incremental_result(tiny_fs, model_ws):
    mnt = tiny_fs("mnt", du(model_ws) + 16 * 1024)
    ws = shutil.copytree(model_ws, mnt / "ws")
    inputs = {n: hashlib.sha256((ws / n).read_bytes()).hexdigest()
              for n in ("model.npz", "rig.yaml")}
    r = mvba("compare-batch", ws, "--no-reference", "-q")
    assert_disk_full(r, ws, "disk-full-compare-batch", tiny_fs.root)
    assert not (ws / "comparison.json").exists()
    assert {n: hashlib.sha256((ws / n).read_bytes()).hexdigest() for n in inputs} == inputs
    assert not temp_entries(mnt)


def test_compare_batch_on_a_full_disk_leaves_nothing(tiny_fs, model_ws):
    mnt = tiny_fs("mnt", du(model_ws) + 16 * 1024)
    ws = shutil.copytree(model_ws, mnt / "ws")
    before = snapshot(mnt)
    r = mvba("compare-batch", ws, "--no-reference", "-q")
    assert r.returncode == 1
    assert snapshot(mnt) == before


@pytest.mark.slow
def test_track_on_a_full_disk(tiny_fs):
    """The tracker's resumable checkpoint folder (.tracks.partial/) may stay; no tracks.npz."""
    mnt = tiny_fs("mnt", 64 * 1024)
    seq = SAMPLE / "uav"
    r = mvba("track", seq, "--rig", seq / "rig.yaml", "--out", mnt / "tracks", "-q")
    assert_disk_full(r, mnt / "tracks", "disk-full-track", tiny_fs.root)
    assert not (mnt / "tracks" / "tracks.npz").exists()
    assert not temp_entries(mnt, allowed=(".tracks.partial",))


@pytest.mark.slow
def test_calibrate_on_a_full_disk(tiny_fs, tmp_path):
    """Two cameras of the sample calibration set (about 30 s): rig.yaml is never written."""
    images = tmp_path / "calib"
    for cam in ("cam0", "cam1"):
        shutil.copytree(SAMPLE / "calib" / cam, images / cam)
    mnt = tiny_fs("mnt", 64 * 1024)
    r = mvba("calibrate", images, "--target", SAMPLE / "calib" / "truth" / "target.yaml",
             "--out", mnt / "out" / "rig.yaml", "-q")
    assert_disk_full(r, mnt / "out", "disk-full-calibrate", tiny_fs.root)
    assert not (mnt / "out" / "rig.yaml").exists()
    assert not temp_entries(mnt)


# =============================================================================== simulated
def _disk_full_after(budget: int):
    """A replacement for mvba.io.atomic._write_file: ENOSPC once `budget` bytes are written."""
    state = {"left": budget}

    def write(f, data: bytes) -> None:
        if len(data) > state["left"]:
            f.write(data[:state["left"]])
            state["left"] = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        state["left"] -= len(data)
        f.write(data)
    return write


def _run_cli(argv: list[str]) -> tuple[int, str]:
    return run_cli([str(a) for a in argv])


@pytest.mark.parametrize("budget", [0, 3000, 200_000])
def test_simulated_full_disk_in_reconstruct(tmp_path, flight, monkeypatch, budget):
    """Full at the first file, after rig.yaml, in the middle of the workspace: nothing."""
    import mvba.io.atomic as atomic

    monkeypatch.setattr(atomic, "_write_file", _disk_full_after(budget))
    out = tmp_path / "ws"
    rc, err = _run_cli(["reconstruct", flight["tracks"], "--rig", flight["rig"], "--out", out,
                        "-q"])
    assert rc == 1 and err.count("\n") == 1, err
    m = FULL.match(err.strip())
    assert m and m.group("x").startswith(str(out)), err
    assert list(tmp_path.iterdir()) == []


def test_simulated_full_disk_in_overwrite_keeps_previous(tmp_path, flight, monkeypatch):
    import mvba.io.atomic as atomic

    ws = shutil.copytree(flight["ws"], tmp_path / "ws")
    before = snapshot(tmp_path)
    monkeypatch.setattr(atomic, "_write_file", _disk_full_after(100_000))
    rc, err = _run_cli(["reconstruct", flight["tracks"], "--rig", flight["rig"], "--out", ws,
                        "--overwrite", "-q"])
    assert rc == 1 and FULL.match(err.strip()), err
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("fmt", ["ply", "json", "tum"])
def test_simulated_full_disk_in_export(tmp_path, flight, monkeypatch, fmt):
    import mvba.io.atomic as atomic

    monkeypatch.setattr(atomic, "_write_file", _disk_full_after(100))
    out = tmp_path / f"out.{fmt}"
    rc, err = _run_cli(["export", flight["ws"], "--format", fmt, "--out", out])
    assert rc == 1 and err.strip() == f"mvba: error: disk full while writing {out}: free " \
                                      "space and re-run", err
    assert list(tmp_path.iterdir()) == []


def test_atomic_write_on_a_full_disk_keeps_the_previous_file(tmp_path, monkeypatch):
    import mvba.io.atomic as atomic
    from mvba.errors import DiskFullError

    p = atomic.atomic_write_text(tmp_path / "a.txt", "previous")
    monkeypatch.setattr(atomic, "_write_file", _disk_full_after(3))
    with pytest.raises(DiskFullError, match=f"^disk full while writing {p}: free space and "
                                            "re-run$"):
        atomic.atomic_write_text(p, "new content")
    assert p.read_text() == "previous" and [x.name for x in tmp_path.iterdir()] == ["a.txt"]
    # inside an atomic_dir the message names the final path, not the temporary folder
    with pytest.raises(DiskFullError) as e:
        with atomic.atomic_dir(tmp_path / "ws") as tmp:
            atomic.atomic_write_text(tmp / "model.txt", "x" * 100)
    assert e.value.path == tmp_path / "ws" / "model.txt"
    assert [x.name for x in tmp_path.iterdir()] == ["a.txt"]


def test_simulated_full_disk_in_calibrate_keeps_every_previous_output(tmp_path, monkeypatch):
    """The disk fills while calibrate writes its report, after the plots: with --overwrite
    onto a complete calibration every output stays byte-identical (they are published as one
    unit), on a first run nothing is written; one line naming the report."""
    import mvba.io.atomic as atomic
    from test_calibration_cli import NX, NY, SQ, write_set

    images = write_set(tmp_path / "imgs", range(8), range(8), n_frames=8)
    target = tmp_path / "board.yaml"
    target.write_text(f"type: chessboard\ninner_corners: [{NX}, {NY}]\nsquare_size: {SQ}\n")
    out = tmp_path / "out" / "rig.yaml"
    argv = [str(a) for a in ["calibrate", images, "--target", target, "--model", "PINHOLE",
                             "--out", out, "-q"]]
    real = atomic._write_file

    def full_at_the_report(f, data: bytes) -> None:
        if data.startswith(b"{"):              # the JSON report (plots: PNG, rig: YAML)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(f, data)

    monkeypatch.setattr(atomic, "_write_file", full_at_the_report)
    expected = (f"mvba: error: disk full while writing {out.parent / 'calibration_report.json'}"
                ": free space and re-run")
    rc, err = run_cli(argv, warnings=False)
    assert rc == 1 and message_lines(err) == [expected], err
    assert not out.parent.exists() or not any(out.parent.iterdir())
    monkeypatch.setattr(atomic, "_write_file", real)
    rc, err = run_cli(argv, warnings=False)
    assert rc == 0, err
    before = snapshot(tmp_path)
    monkeypatch.setattr(atomic, "_write_file", full_at_the_report)
    rc, err = run_cli(argv + ["--overwrite"], warnings=False)
    assert rc == 1 and message_lines(err) == [expected], err
    assert snapshot(tmp_path) == before and not temp_entries(tmp_path)
