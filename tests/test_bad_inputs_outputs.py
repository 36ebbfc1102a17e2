"""Issue 14: nothing lost, nothing stale. Outputs mvba did not write are never replaced, and a
finished output is reused only when its recorded input fingerprint matches.

Same rules as tests/test_bad_inputs_stages.py (whose inputs this file shares): the real CLI
entry point, exit 1, exactly one line `mvba: error: ...` equal to the row of
docs/bad_inputs.md, and every file under the test's folder byte-identical afterwards. Every
case runs with the current folder set to the test's folder (so `--out .` points there).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from _cli import REPO, SAMPLE, run_cli, snapshot
from test_bad_inputs_stages import (Data, _copy, _rec, _tracks_subset, _truncate, _write, _ws,
                                    make_data)

THIS = "tests/test_bad_inputs_outputs.py"


FAST = "batch: false\nplots: false\n"      # the config of every run here (a few seconds)


def make_fast_data(root: Path) -> Data:
    """The inputs of tests/test_bad_inputs_stages.py in `root`; `ws` made by the CLI with
    `FAST`."""
    d = make_data(root)
    fast = _write(root / "fast.yaml", FAST)
    rc, err = run_cli(["reconstruct", str(d.seq / "tracks.npz"), "--rig", str(d.seq / "rig.yaml"),
                       "--out", str(root / "wsf"), "--config", str(fast), "--quiet"])
    assert rc == 0, err
    return Data(d.seq, root / "wsf", d.nostereo)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Data:
    return make_fast_data(tmp_path_factory.mktemp("output_inputs"))


def _recf(tmp: Path, d: Data, *extra: str, **kw) -> list[str]:
    """`_rec` with the config `FAST` (the one the shared workspace was made with)."""
    if "--config" not in extra:
        extra = ("--config", str(_write(tmp / "fast.yaml", FAST)), *extra)
    return _rec(tmp, d, *extra, **kw)


def _user_docs(tmp: Path) -> Path:
    """A folder of the user's own files (2 notes and a picture)."""
    d = tmp / "mydocs"
    _write(d / "thesis.txt", "chapter 1\n")
    _write(d / "notes.md", "# notes\n")
    _write(d / "photo.png", b"\x89PNG\r\n\x1a\n" + bytes(100))
    return d


def _image_sequence(tmp: Path, d: Data) -> Path:
    """A sequence folder of images (cam0/*.png, rig.yaml), as a user records one."""
    s = tmp / "recording"
    for c in ("cam0", "cam1"):
        for i in range(3):
            _write(s / c / f"{i:06d}.png", b"\x89PNG\r\n\x1a\n" + bytes(200))
    _copy(d.seq / "rig.yaml", s / "rig.yaml")
    return s


def _exp(ws: Path, fmt: str, out: str | Path, *extra: str) -> list[str]:
    return ["export", str(ws), "--format", fmt, "--out", str(out), *extra]


def _legacy_ws(tmp: Path, d: Data) -> Path:
    """A workspace as an earlier mvba wrote it (no marker)."""
    ws = _ws(tmp, d)
    (ws / ".mvba-output.json").unlink()
    return ws


def _colmap_export(tmp: Path, d: Data) -> Path:
    ws = _ws(tmp, d)
    rc, err = run_cli(_exp(ws, "colmap", tmp / "colmap"))
    assert rc == 0, err
    return tmp / "colmap"


# (id, bad input in words, argv builder)
CASES: list[tuple[str, str, Callable[[Path, Data], list[str]]]] = [
    # ------------------------------------------------------------ never replace the user's
    ("out-export-colmap-over-user-folder", "`export --format colmap --out mydocs --overwrite`, "
     "mydocs/ holding the user's files",
     lambda t, d: _exp(_ws(t, d), "colmap", _user_docs(t), "--overwrite")),
    ("out-export-colmap-user-folder-no-overwrite", "the same without `--overwrite` (no "
     "\"pass --overwrite\" hint)",
     lambda t, d: _exp(_ws(t, d), "colmap", _user_docs(t))),
    ("out-export-ply-over-user-file", "`export --format ply --out scan.ply --overwrite`, "
     "scan.ply not written by mvba",
     lambda t, d: _exp(_ws(t, d), "ply", _write(t / "scan.ply", "ply\nformat ascii 1.0\n"),
                       "--overwrite")),
    ("out-export-json-over-user-file", "`--format json --out data.json --overwrite`, the "
     "user's JSON",
     lambda t, d: _exp(_ws(t, d), "json", _write(t / "data.json", '{"a": 1}'), "--overwrite")),
    ("out-export-tum-over-user-file", "`--format tum --out poses.txt --overwrite`, the user's "
     "text file",
     lambda t, d: _exp(_ws(t, d), "tum", _write(t / "poses.txt", "my poses\n"), "--overwrite")),
    ("out-reconstruct-over-sequence-folder", "`reconstruct --out SEQUENCE_FOLDER --overwrite` "
     "(a folder of images)",
     lambda t, d: _rec(t, d, "--overwrite", out=_image_sequence(t, d))),
    ("out-reconstruct-over-colmap-export", "`reconstruct --out` an mvba COLMAP export, "
     "`--overwrite` (another kind of output)",
     lambda t, d: _rec(t, d, "--overwrite", out=_colmap_export(t, d))),
    ("out-reconstruct-out-dot", "`reconstruct --out . --overwrite` (the current folder)",
     lambda t, d: _rec(t, d, "--overwrite", out=".")),
    ("out-reconstruct-out-empty", "`reconstruct --out \"\" --overwrite`",
     lambda t, d: _with_out(_rec(t, d, "--overwrite"), "")),
    ("out-export-out-dot", "`export --format colmap --out . --overwrite`",
     lambda t, d: _exp(_ws(t, d), "colmap", ".", "--overwrite")),
    ("out-export-out-parent", "`export --format colmap --out .. --overwrite` (holds the "
     "current folder)",
     lambda t, d: _exp(_ws(t, d), "colmap", "..", "--overwrite")),
    # ------------------------------------------------------------ never reuse a stale result
    ("out-reconstruct-other-tracks", "a workspace of other tracks at `--out` (no `--overwrite`)",
     lambda t, d: _recf(t, d, out=_ws(t, d), tracks=_tracks_subset(
         t, d, "fewer.npz", lambda tr: tr.track_id % 10 != 0))),
    ("out-reconstruct-other-config", "the workspace, re-run with another `--config`",
     lambda t, d: _recf(t, d, "--config", str(_write(t / "c.yaml", FAST + "resection: "
                                                     "{min_inliers: 13}\n")), out=_ws(t, d))),
    ("out-reconstruct-truncated-model", "the workspace with model.npz cut in half",
     lambda t, d: _recf(t, d, out=_truncated_model_ws(t, d))),
    ("gt-other-time-span", "`--groundtruth` with as many poses as frame sets, 100 s later "
     "(was matched by count)",
     lambda t, d: _recf(t, d, "--groundtruth", str(_shifted_gt(t, d, 100.0)))),
    ("gt-half-covered", "`--groundtruth` covering the last 40 % of the frame sets",
     lambda t, d: _recf(t, d, "--groundtruth", str(_shifted_gt(t, d, 0.0, keep=0.4)))),
    # ------------------------------------------------------------ tracebacks and unclear cases
    ("track-cam0-symlink-loop", "SEQUENCE/cam0 a symbolic link to itself (was \"no image "
     "folder\")", lambda t, d: _track(_small_seq(t, cam0=lambda p: os.symlink("cam0", p)))),
    ("track-cam0-plain-file", "SEQUENCE/cam0 a plain file",
     lambda t, d: _track(_small_seq(t, cam0=lambda p: p.write_text("x")))),
    ("track-preview-into-camera-folder", "`--preview SEQUENCE/cam0` (its PNGs broke the next "
     "track)", lambda t, d: _track(_small_seq(t), "--preview", str(t / "seq2" / "cam0"))),
    ("track-preview-not-writable", "`--preview` where no folder can be created (was a "
     "traceback)", lambda t, d: _track(_small_seq(t), "--preview", "/proc/mvba-no-such-dir/p")),
    ("calib-no-board", "calibration images showing no board (was an IndexError)",
     lambda t, d: _calibrate(_noise_set(t), d)),
    ("calib-inner-corners-huge", "target `inner_corners: [1000000, 1000000]` (was a "
     "MemoryError of 14.6 TiB)",
     lambda t, d: _calibrate(_noise_set(t), d, _write(t / "t.yaml", (
         CHESSBOARD.read_text().replace(
             "inner_corners: [9, 6]", "inner_corners: [1000000, 1000000]"))))),
    ("out-reconstruct-damaged-report", "the workspace with report.json overwritten by `{oops` "
     "(was a traceback printing the summary)",
     lambda t, d: _recf(t, d, out=_edited(_ws(t, d), "report.json", "{oops"))),
    ("out-reconstruct-legacy-workspace", "a workspace of an earlier mvba (no marker), no "
     "`--overwrite`",
     lambda t, d: _recf(t, d, out=_legacy_ws(t, d))),
]


def _shifted_gt(tmp: Path, d: Data, dt: float, keep: float = 1.0) -> Path:
    """The sequence's groundtruth.txt with every timestamp + `dt` s (only the last `keep` of
    its lines)."""
    lines = [ln for ln in (d.seq / "groundtruth.txt").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    lines = lines[int(round(len(lines) * (1 - keep))):]
    out = []
    for ln in lines:
        v = ln.split()
        out.append(" ".join([f"{float(v[0]) + dt:.6f}", *v[1:]]))
    return _write(tmp / "gt_shifted.txt", "\n".join(out) + "\n")


SAMPLE_CALIB = SAMPLE / "calib"
CHESSBOARD = REPO / "configs" / "targets" / "chessboard.yaml"     # a 9x6 board, 50 mm squares


def _small_seq(tmp: Path, cam0: Callable[[Path], None] | None = None) -> Path:
    """2 frame sets of the sample flight (cam0 made by `cam0(path)` when given)."""
    seq = tmp / "seq2"
    seq.mkdir()
    _copy(SAMPLE / "uav" / "rig.yaml", seq / "rig.yaml")
    for cam in ("cam0", "cam1", "cam2", "cam3"):
        if cam == "cam0" and cam0 is not None:
            cam0(seq / cam)
            continue
        (seq / cam).mkdir()
        for name in ("000000.png", "000001.png"):
            _copy(SAMPLE / "uav" / cam / name, seq / cam / name)
    return seq


def _track(seq: Path, *extra: str) -> list[str]:
    return ["track", str(seq), "--out", str(seq.parent / "tracks"), "--quiet", *extra]


def _noise_set(tmp: Path) -> Path:
    """2 cameras x 3 frames of noise (no board anywhere)."""
    import cv2

    for c in ("cam0", "cam1"):
        (tmp / "imgs" / c).mkdir(parents=True)
        for i in range(3):
            rng = np.random.default_rng(i)
            cv2.imwrite(str(tmp / "imgs" / c / f"{i:06d}.png"),
                        (rng.random((240, 320)) * 255).astype(np.uint8))
    return tmp / "imgs"


def _calibrate(images: Path, d: Data, target: Path | None = None) -> list[str]:
    return ["calibrate", str(images), "--target", str(target or CHESSBOARD),
            "--out", str(images.parent / "calib" / "rig.yaml"), "--quiet"]


def _edited(ws: Path, name: str, text: str) -> Path:
    _write(ws / name, text)
    return ws


def _with_out(argv: list[str], out: str) -> list[str]:
    i = argv.index("--out")
    return argv[:i + 1] + [out] + argv[i + 2:]


def _truncated_model_ws(tmp: Path, d: Data) -> Path:
    ws = _ws(tmp, d)
    _truncate(ws / "model.npz")
    return ws


def _doc_row(case_id: str, what: str, msg: str) -> str:
    node = f"{THIS}::test_output_case[{case_id}]"
    return f"| `{case_id}` | {what} | `` {msg.replace('|', chr(92) + '|')} `` | `{node}` |"


@pytest.mark.parametrize("case_id, what, build", CASES, ids=[c[0] for c in CASES])
def test_output_case(tmp_path, data, monkeypatch, case_id, what, build):
    """One line, exit 1, the documented message, nothing under the test's folder changed."""
    from test_fuzz_readers import doc_messages

    monkeypatch.chdir(tmp_path)
    argv = build(tmp_path, data)
    before = snapshot(tmp_path)
    rc, err = run_cli(argv)
    line = err.strip().replace(str(tmp_path), "<tmp>")
    assert "Traceback" not in err, err
    assert rc == 1, f"exit code {rc}, stderr: {err}"
    assert line.startswith("mvba: error: ") and "\n" not in line, f"not one line: {err!r}"
    assert snapshot(tmp_path) == before, "the failed command wrote or changed files"
    documented = doc_messages()
    assert documented.get(case_id) == line, \
        f"docs/bad_inputs.md should hold:\n{_doc_row(case_id, what, line)}"


def test_doc_rows_of_this_file_have_cases():
    from test_fuzz_readers import doc_tests

    ours = {c[0] for c in CASES} | {"out-track-two-runs"}
    stale = [k for k, t in doc_tests().items() if THIS in t and k not in ours]
    assert not stale, f"rows without a case in {THIS}: {stale}"


def test_second_track_run_on_the_same_out_is_refused(tmp_path, monkeypatch):
    """While one run writes --out (its lock held), a second `mvba track` on the same --out
    fails at once with one line, and leaves the first run's files alone."""
    from test_fuzz_readers import doc_messages

    out = tmp_path / "tracks"
    out.mkdir()
    script = ("import sys\nfrom mvba.io.atomic import output_lock\n"
              "with output_lock(sys.argv[1]):\n"
              "    print('ready', flush=True)\n    sys.stdin.readline()\n")
    holder = subprocess.Popen([sys.executable, "-c", script, str(out / "tracks.npz")],
                              cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:                                # another process writes --out (holds its lock)
        assert holder.stdout.readline().strip() == "ready"
        before = snapshot(tmp_path)
        rc, err = run_cli(["track", str(SAMPLE / "uav"), "--out", str(out), "--quiet"])
        assert snapshot(tmp_path) == before
    finally:
        holder.communicate("done\n", timeout=60)      # the holder finishes: its lock removed
    line = err.strip().replace(str(tmp_path), "<tmp>")
    assert rc == 1 and "\n" not in line, err
    assert doc_messages()["out-track-two-runs"] == line, line
    assert not (out / ".tracks.npz.lock").exists()       # removed by its holder


def test_track_checkpoint_state_that_is_not_an_object_starts_over(tmp_path):
    """`.tracks.partial/state.json` holding `[]` (was a traceback): a warning, the tracking
    starts over and completes."""
    seq = _small_seq(tmp_path)
    partial = _write(tmp_path / "tracks" / ".tracks.partial" / "state.json", "[]")
    rc, err = run_cli(_track(seq))
    assert rc == 0 and "Traceback" not in err, err
    assert "unreadable checkpoint" in err and (tmp_path / "tracks" / "tracks.npz").is_file()
    assert not partial.exists()


def test_library_warnings_are_shown_with_vv_only(tmp_path, data, monkeypatch):
    """A numpy RuntimeWarning raised inside a command (compare-batch and export printed
    them) is not on stderr by default; with -vv it is a log record."""
    import warnings

    import mvba.compare

    def noisy_export(workspace, fmt, out, cfg=None, overwrite=False):
        np.mean(np.array([]))                       # RuntimeWarning: Mean of empty slice
        return Path(out), {}

    monkeypatch.setattr(mvba.compare, "export", noisy_export)
    ws = _ws(tmp_path, data)
    import io
    import logging

    seen = io.StringIO()
    handler = logging.StreamHandler(seen)
    logging.getLogger("py.warnings").addHandler(handler)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("always")
            rc, err = run_cli(_exp(ws, "tum", tmp_path / "a.txt"))
            assert rc == 0 and "RuntimeWarning" not in err and "Mean of empty" not in err, err
            assert "Mean of empty slice" not in seen.getvalue()
            rc, err = run_cli(["-vv", *_exp(ws, "tum", tmp_path / "b.txt")])
            assert rc == 0 and "Mean of empty slice" in seen.getvalue(), err
    finally:
        logging.getLogger("py.warnings").removeHandler(handler)
        logging.captureWarnings(False)


# ------------------------------------------------------------------ what --overwrite does
def test_overwrite_recomputes_a_stale_workspace_and_reuses_a_fresh_one(tmp_path, data):
    """With --overwrite the workspace of other tracks is recomputed (its marker records the new
    tracks' hash); a second run with the same inputs is a reuse (model.npz untouched)."""
    from mvba.io.manifest import file_sha256, read_marker

    ws = _ws(tmp_path, data)
    fewer = _tracks_subset(tmp_path, data, "fewer.npz", lambda tr: tr.track_id % 10 != 0)
    argv = _recf(tmp_path, data, out=ws, tracks=fewer)
    rc, err = run_cli(argv + ["--overwrite"])
    assert rc == 0, err
    m = read_marker(ws)
    assert m["kind"] == "workspace"
    assert m["fingerprint"]["inputs"]["tracks"]["sha256"] == file_sha256(fewer)
    assert m["outputs"]["model.npz"]["sha256"] == file_sha256(ws / "model.npz")
    mtime = (ws / "model.npz").stat().st_mtime_ns
    rc, err = run_cli(argv)
    assert rc == 0, err
    assert (ws / "model.npz").stat().st_mtime_ns == mtime


def test_legacy_workspace_is_replaced_with_overwrite(tmp_path, data):
    """A workspace of an earlier mvba (the known layout, no marker) is recognised: --overwrite
    replaces it; one with an extra file of the user is not."""
    ws = _legacy_ws(tmp_path, data)
    rc, err = run_cli(_recf(tmp_path, data, "--overwrite", out=ws))
    assert rc == 0, err
    assert (ws / ".mvba-output.json").is_file()
    ws2 = _legacy_ws(tmp_path / "b", data)
    _write(ws2 / "my_notes.txt", "keep me")
    rc, err = run_cli(_recf(tmp_path / "b", data, "--overwrite", out=ws2))
    assert rc == 1 and "never replaces what it did not write" in err, err
    assert (ws2 / "my_notes.txt").read_text() == "keep me"


def test_export_replaces_its_own_outputs(tmp_path, data):
    """What mvba exported (colmap folder, ply, json, tum) is replaced with --overwrite."""
    ws = _ws(tmp_path, data)
    for fmt, out in (("colmap", tmp_path / "c"), ("ply", tmp_path / "p.ply"),
                     ("json", tmp_path / "m.json"), ("tum", tmp_path / "t.txt")):
        assert run_cli(_exp(ws, fmt, out))[0] == 0
        rc, err = run_cli(_exp(ws, fmt, out))
        assert rc == 1 and "pass --overwrite" in err, err
        rc, err = run_cli(_exp(ws, fmt, out, "--overwrite"))
        assert rc == 0, (fmt, err)


def test_marker_kinds_and_sniffing(tmp_path):
    """Unit checks of mvba.io.manifest: markers, empty folders, file sniffing."""
    from mvba.io import manifest

    empty = tmp_path / "empty"
    empty.mkdir()
    assert manifest.replaceable(empty, "workspace")
    assert manifest.replaceable(tmp_path / "absent", "workspace")
    f = _write(tmp_path / "x" / manifest.MARKER, json.dumps({"written_by": "mvba",
                                                              "kind": "colmap"}))
    assert manifest.folder_kind(f.parent) == "colmap"
    assert not manifest.replaceable(f.parent, "workspace")
    _write(f, "{not json")
    assert manifest.read_marker(f.parent) is None
    link = tmp_path / "link"
    os.symlink(empty, link)
    assert not manifest.replaceable(link, "workspace")
    with pytest.raises(Exception, match="output path is empty"):
        manifest.check_output_path("")
    assert manifest.fingerprint_changes(None, manifest.fingerprint({}, None))
    a = manifest.fingerprint({"t": _write(tmp_path / "t1", "a")}, {"x": 1})
    b = manifest.fingerprint({"t": _write(tmp_path / "t2", "b")}, {"x": 1})
    c = manifest.fingerprint({"t": tmp_path / "t1"}, {"x": 2})
    assert manifest.fingerprint_changes(a, a) == []
    assert manifest.fingerprint_changes(a, b) == [f"other t {tmp_path / 't2'}"]
    assert manifest.fingerprint_changes(a, c) == ["another config"]
    shutil.rmtree(f.parent)


def test_calibration_is_reused_only_for_the_same_images(tmp_path):
    """`mvba run --calib OTHER` kept the old calibration: `calibrate` now compares the images'
    fingerprint recorded in calibration_report.json (the unit test of its reuse decision)."""
    from mvba.errors import OutputError
    from mvba.io.manifest import calibration_reusable, fingerprint, folder_fingerprint

    def images(name: str, content: bytes) -> Path:
        _write(tmp_path / name / "cam0" / "000000.png", content)
        return tmp_path / name

    a, b = images("a", b"one"), images("b", b"two")
    fp_a = fingerprint({"images": folder_fingerprint(a, (".png",))}, {"x": 1})
    fp_b = fingerprint({"images": folder_fingerprint(b, (".png",))}, {"x": 1})
    out = tmp_path / "calib"
    rig = _copy(SAMPLE_CALIB / "rig.yaml", _write(out / "rig.yaml", "").parent / "rig.yaml")
    report = _write(out / "calibration_report.json",
                    json.dumps({"written_by": "mvba", "fingerprint": fp_a}))
    assert calibration_reusable(rig, report, fp_a, overwrite=False)
    assert not calibration_reusable(rig, report, fp_a, overwrite=True)
    with pytest.raises(OutputError, match=r"not reused \(its inputs differ: other images "):
        calibration_reusable(rig, report, fp_b, overwrite=False)
    assert not calibration_reusable(rig, report, fp_b, overwrite=True)      # recomputed
    _write(report, "{oops")
    with pytest.raises(OutputError, match="calibration_report.json is missing or damaged"):
        calibration_reusable(rig, report, fp_a, overwrite=False)
    _write(rig, "my own notes\n")                   # not a rig mvba wrote: never replaced
    with pytest.raises(OutputError, match="never replaces what it did not write"):
        calibration_reusable(rig, report, fp_a, overwrite=True)
