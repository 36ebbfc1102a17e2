"""Bad inputs of `mvba reconstruct`, `mvba compare-batch`, `mvba export` and `mvba run` (issue 7).

Every case runs the real CLI entry point (`cli.main.main`, in-process for speed; a few also in a
subprocess) on small synthetic inputs and requires:

- exit code 1 (2 for usage errors), stderr exactly one line `mvba: error: ...` (no traceback,
  no warnings before it);
- the message of the row in docs/bad_inputs.md (`<tmp>` = the test's temporary folder);
- **nothing written**: every file and folder under the test's folder (inputs, earlier complete
  results, the output path) is byte-identical afterwards (sha256), and no new entry (temporary
  folders included) appeared.

Inputs: a 30-frame-set geometric sequence of the uav4 rig (`simulate_observations`, 1.5 s) and
its reconstruction (`mvba reconstruct`, 3 s), copied into each case's folder.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from _cli import REPO, run_cli, snapshot
from mvba.model import SparseModel
from mvba.reconstruction import ReconstructConfig, reconstruct
from mvba.rig import Rig
from mvba.synthetic.observations import ObservationConfig, simulate_observations
from mvba.tracking.store import load_tracks

THIS = "tests/test_bad_inputs_stages.py"
UNWRITABLE = "/proc/mvba-no-such-dir/out"     # mkdtemp fails there even for root


# =============================================================================== inputs
@dataclasses.dataclass
class Data:
    seq: Path          # tracks.npz, rig.yaml, groundtruth.txt of a 30-frame-set flight
    ws: Path           # its complete reconstruction (model.npz, rig.yaml, report.json, ...)
    nostereo: Path     # tracks.npz, rig.yaml of a flight without stereo association


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Data:
    return make_data(tmp_path_factory.mktemp("stage_inputs"))


def make_data(root: Path) -> Data:
    """The shared inputs under `root` (about 5 s)."""
    seq = simulate_observations(ObservationConfig(frames=30, seed=9))
    paths = seq.write(root / "seq")
    reconstruct(ReconstructConfig(batch=False, plots=False), paths["tracks"], paths["rig"],
                root / "ws", groundtruth=paths["groundtruth"])
    ns = simulate_observations(ObservationConfig(frames=40, seed=10, no_stereo_frames=40))
    ns.write(root / "nostereo")
    return Data(root / "seq", root / "ws", root / "nostereo")


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst) if src.is_dir() else shutil.copy2(src, dst)
    return dst


def _write(path: Path, content: str | bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    return path


def _seq(tmp: Path, d: Data) -> Path:
    return _copy(d.seq, tmp / "seq")


def _ws(tmp: Path, d: Data, name: str = "ws") -> Path:
    return _copy(d.ws, tmp / name)


def _tracks_subset(tmp: Path, d: Data, name: str, keep: Callable, frames: int | None = None
                   ) -> Path:
    """tracks.npz of the sequence with the rows `keep(tracks)` (and the first `frames` frame
    sets only, when given)."""
    t = load_tracks(d.seq / "tracks.npz")
    t = t.select(np.flatnonzero(keep(t)))
    if frames is not None:
        t = dataclasses.replace(t, frame_names=t.frame_names[:frames],
                                timestamps=t.timestamps[:frames],
                                frame_status=None if t.frame_status is None
                                else t.frame_status[:frames])
    return t.save(tmp / name)


def _rig_variant(tmp: Path, d: Data, name: str, make: Callable[[Rig], Rig]) -> Path:
    return make(Rig.load(d.seq / "rig.yaml")).save(tmp / name)


def _model_edit(tmp: Path, d: Data, edit: Callable[[dict], None]) -> Path:
    """A copy of the workspace whose model.npz arrays were changed by `edit`."""
    ws = _ws(tmp, d)
    with np.load(ws / "model.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    edit(arrays)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    (ws / "model.npz").write_bytes(buf.getvalue())
    return ws


def _nan_point(a: dict) -> None:
    p = a["points"].copy()
    p[0, 0] = np.nan
    a["points"] = p


def _truncate(path: Path) -> Path:
    b = path.read_bytes()
    path.write_bytes(b[:len(b) // 2])
    return path


def _rec(tmp: Path, d: Data, *extra: str, tracks: str | Path | None = None,
         rig: str | Path | None = None, out: str | Path | None = None) -> list[str]:
    """argv of `mvba reconstruct` on a copy of the sequence (parts replaced as given)."""
    seq = _seq(tmp, d)
    return ["reconstruct", str(tracks or seq / "tracks.npz"), "--rig", str(rig or seq / "rig.yaml"),
            "--out", str(out or tmp / "out"), "--quiet", *extra]


def _cmp(ws: Path, *extra: str) -> list[str]:
    return ["compare-batch", str(ws), "--quiet", "--no-reference", *extra]


def _exp(ws: Path, fmt: str = "tum", out: str | Path | None = None, *extra: str) -> list[str]:
    return ["export", str(ws), "--format", fmt, "--out", str(out or ws.parent / "export.txt"),
            *extra]


def _exported(tmp: Path, d: Data) -> Path:
    """A workspace with an earlier complete export beside it (tmp/export.txt)."""
    ws = _ws(tmp, d)
    _write(tmp / "export.txt", "# mvba export of ws: an earlier complete export\n")
    return ws


# (id, bad input in words, expected exit code, argv builder)
CASES: list[tuple[str, str, int, Callable[[Path, Data], list[str]]]] = [
    # ------------------------------------------------------------------ mvba reconstruct
    ("cli-reconstruct-missing-tracks", "TRACKS does not exist", 1,
     lambda t, d: _rec(t, d, tracks=t / "nope.npz")),
    ("cli-reconstruct-tracks-folder-without-file", "TRACKS is a folder without tracks.npz", 1,
     lambda t, d: _rec(t, d, tracks=_write(t / "empty" / "x.txt", "x").parent)),
    ("cli-reconstruct-truncated-tracks", "tracks.npz cut in half", 1,
     lambda t, d: _rec(t, d, tracks=_truncate(_copy(d.seq / "tracks.npz", t / "cut.npz")))),
    ("cli-reconstruct-tracks-not-npz", "a rig.yaml passed as TRACKS", 1,
     lambda t, d: _rec(t, d, tracks=_copy(d.seq / "rig.yaml", t / "rig_as_tracks.npz"))),
    ("cli-reconstruct-empty-tracks", "a tracks file with 0 observations (empty sequence)", 1,
     lambda t, d: _rec(t, d, tracks=_tracks_subset(t, d, "empty.npz", lambda tr: tr.frame < 0))),
    ("cli-reconstruct-tracks-other-cameras", "tracks of a 4-camera rig, rig.yaml with 2 of them", 1,
     lambda t, d: _rec(t, d, rig=_rig_variant(t, d, "rig2.yaml",
                                              lambda r: Rig(r.cameras[:2], [(0, 1)])))),
    ("cli-reconstruct-tracks-other-image-size", "rig.yaml of the same cameras at 640 x 400", 1,
     lambda t, d: _rec(t, d, rig=_rig_variant(t, d, "rig_small.yaml", _scaled))),
    ("cli-reconstruct-missing-rig", "`--rig` file does not exist", 1,
     lambda t, d: _rec(t, d, rig=t / "nope.yaml")),
    ("cli-reconstruct-no-rig-option", "`--rig` left out (usage error)", 2,
     lambda t, d: _without(_rec(t, d), "--rig")),
    ("cli-reconstruct-rig-nan", "`--rig` file whose first `fx` is `.nan`", 1,
     lambda t, d: _rec(t, d, rig=_write(t / "rig_nan.yaml", _rig_nan(d)))),
    ("cli-reconstruct-tracks-as-rig", "tracks.npz passed as `--rig`", 1,
     lambda t, d: _rec(t, d, rig=_copy(d.seq / "tracks.npz", t / "tracks_as_rig.yaml"))),
    ("cli-reconstruct-missing-config", "`--config` file does not exist", 1,
     lambda t, d: _rec(t, d, "--config", str(t / "nope.yaml"))),
    ("cli-reconstruct-config-unknown-key", "`--config` holding `keyframe: {}`", 1,
     lambda t, d: _rec(t, d, "--config", str(_write(t / "c.yaml", "keyframe: {}\n")))),
    ("cli-reconstruct-config-misspelled-key", "`keyframes: {min_distanse: 2}`", 1,
     lambda t, d: _rec(t, d, "--config", str(_write(t / "c.yaml",
                                                    "keyframes: {min_distanse: 2}\n")))),
    ("cli-reconstruct-config-wrong-type", "`batch: maybe`", 1,
     lambda t, d: _rec(t, d, "--config", str(_write(t / "c.yaml", "batch: maybe\n")))),
    ("cli-reconstruct-config-bad-value", "`min_registered_fraction: 2`", 1,
     lambda t, d: _rec(t, d, "--config", str(_write(t / "c.yaml",
                                                    "min_registered_fraction: 2\n")))),
    ("cli-reconstruct-config-bad-ba-value", "`ba: {schur_merge: -1}`", 1,
     lambda t, d: _rec(t, d, "--config", str(_write(t / "c.yaml",
                                                    "ba: {schur_merge: -1}\n")))),
    ("cli-reconstruct-config-bad-ba-threads", "`ba: {refactor_threads: 0}`", 1,
     lambda t, d: _rec(t, d, "--config", str(_write(t / "c.yaml",
                                                    "ba: {refactor_threads: 0}\n")))),
    ("cli-reconstruct-no-stereo-overlap", "tracks without any stereo association (no map)", 1,
     lambda t, d: _rec(t, d, tracks=_copy(d.nostereo / "tracks.npz", t / "ns.npz"),
                       rig=_copy(d.nostereo / "rig.yaml", t / "ns.yaml"))),
    ("cli-reconstruct-too-few-frame-sets", "2 frame sets, rig without stereo pairs (no "
     "two-view initialisation)", 1,
     lambda t, d: _rec(t, d, tracks=_tracks_subset(t, d, "two.npz", lambda tr: tr.frame < 2, 2),
                       rig=_rig_variant(t, d, "rig_nopairs.yaml", lambda r: Rig(r.cameras, [])))),
    ("cli-reconstruct-tracking-lost", "observations in the first 3 of 30 frame sets only", 1,
     lambda t, d: _rec(t, d, tracks=_tracks_subset(t, d, "lost.npz", lambda tr: tr.frame < 3))),
    ("cli-reconstruct-lost-keeps-previous", "as above with `--overwrite` onto a complete "
     "workspace (kept unchanged)", 1,
     lambda t, d: _rec(t, d, "--overwrite", out=_ws(t, d),
                       tracks=_tracks_subset(t, d, "lost.npz", lambda tr: tr.frame < 3))),
    ("cli-reconstruct-groundtruth-missing", "`--groundtruth` file does not exist", 1,
     lambda t, d: _rec(t, d, "--groundtruth", str(t / "nope.txt"))),
    ("cli-reconstruct-groundtruth-garbage", "`--groundtruth` file with one word", 1,
     lambda t, d: _rec(t, d, "--groundtruth", str(_write(t / "gt.txt", "garbage\n")))),
    ("cli-reconstruct-groundtruth-other-sequence", "`--groundtruth` of 5 poses at other times",
     1, lambda t, d: _rec(t, d, "--groundtruth", str(_write(t / "gt.txt", _other_gt())))),
    ("cli-reconstruct-output-exists", "OUT exists (not a workspace), no `--overwrite`", 1,
     lambda t, d: _rec(t, d, out=_write(t / "out" / "keep.txt", "x").parent)),
    ("cli-reconstruct-out-is-input-folder", "`--out` the folder holding TRACKS, `--overwrite`", 1,
     lambda t, d: _rec(t, d, "--overwrite", out=t / "seq")),
    ("cli-reconstruct-out-below-file", "`--out` below a regular file", 1,
     lambda t, d: _rec(t, d, out=_write(t / "a_file", "x") / "out")),
    ("cli-reconstruct-out-not-writable", f"`--out {UNWRITABLE}` (cannot be created)", 1,
     lambda t, d: _rec(t, d, out=UNWRITABLE)),
    # --------------------------------------------------------------- mvba compare-batch
    ("cli-compare-batch-missing-workspace", "WORKSPACE does not exist", 1,
     lambda t, d: _cmp(t / "nope")),
    ("cli-compare-batch-empty-folder", "WORKSPACE is an empty folder", 1,
     lambda t, d: _cmp(_write(t / "empty" / ".keep", "").parent)),
    ("cli-compare-batch-workspace-is-file", "WORKSPACE is a file (usage error)", 2,
     lambda t, d: _cmp(_write(t / "a_file", "x"))),
    ("cli-compare-batch-no-rig", "workspace without rig.yaml", 1,
     lambda t, d: _cmp(_unlink(_ws(t, d), "rig.yaml"))),
    ("cli-compare-batch-old-version", "model.npz of version 0 (an older mvba)", 1,
     lambda t, d: _cmp(_model_edit(t, d, lambda a: a.__setitem__("version", np.array(0))))),
    ("cli-compare-batch-truncated-model", "model.npz cut in half", 1,
     lambda t, d: _cmp(_truncate(_ws(t, d) / "model.npz").parent)),
    ("cli-compare-batch-model-nan", "a NaN point coordinate in model.npz", 1,
     lambda t, d: _cmp(_model_edit(t, d, _nan_point))),
    ("cli-compare-batch-model-missing-key", "model.npz without `points`", 1,
     lambda t, d: _cmp(_model_edit(t, d, lambda a: a.pop("points")))),
    ("cli-compare-batch-rig-of-other-rig", "the workspace's rig.yaml replaced by a 2-camera rig",
     1, lambda t, d: _cmp(_other_rig_ws(t, d))),
    ("cli-compare-batch-missing-sequence", "`--sequence` folder does not exist", 1,
     lambda t, d: _cmp(_ws(t, d), "--sequence", str(t / "nope"))),
    ("cli-compare-batch-config-unknown-key", "`--config` holding `ceres: {bogus: 1}`", 1,
     lambda t, d: _cmp(_ws(t, d), "--config", str(_write(t / "c.yaml", "ceres: {bogus: 1}\n")))),
    ("cli-compare-batch-config-wrong-type", "`plots: sometimes`", 1,
     lambda t, d: _cmp(_ws(t, d), "--config", str(_write(t / "c.yaml", "plots: sometimes\n")))),
    ("cli-compare-batch-config-bad-value", "`rpe_delta: 0`, workspace with an earlier "
     "comparison and `--overwrite` (kept unchanged)", 1,
     lambda t, d: _cmp(_compared(t, d), "--overwrite", "--config",
                       str(_write(t / "c.yaml", "rpe_delta: 0\n")))),
    # --------------------------------------------------------------------- mvba export
    ("cli-export-missing-workspace", "WORKSPACE does not exist", 1,
     lambda t, d: _exp(t / "nope", out=t / "x.txt")),
    ("cli-export-empty-folder", "WORKSPACE is an empty folder", 1,
     lambda t, d: _exp(_write(t / "empty" / ".keep", "").parent)),
    ("cli-export-old-version", "model.npz of version 0", 1,
     lambda t, d: _exp(_model_edit(t, d, lambda a: a.__setitem__("version", np.array(0))))),
    ("cli-export-truncated-model", "model.npz cut in half", 1,
     lambda t, d: _exp(_truncate(_ws(t, d) / "model.npz").parent)),
    ("cli-export-model-nan", "a NaN point coordinate in model.npz", 1,
     lambda t, d: _exp(_model_edit(t, d, _nan_point), "ply", t / "p.ply")),
    ("cli-export-unknown-format", "`--format xyz` (usage error)", 2,
     lambda t, d: _exp(_ws(t, d), "xyz")),
    ("cli-export-no-out", "`--out` left out (usage error)", 2,
     lambda t, d: _without(_exp(_ws(t, d)), "--out")),
    ("cli-export-out-is-workspace", "`--format colmap --out WORKSPACE --overwrite`", 1,
     lambda t, d: _exp(_ws(t, d), "colmap", t / "ws", "--overwrite")),
    ("cli-export-out-is-model", "`--format ply --out WORKSPACE/model.npz --overwrite`", 1,
     lambda t, d: _exp(_ws(t, d), "ply", t / "ws" / "model.npz", "--overwrite")),
    ("cli-export-out-exists", "OUT exists, no `--overwrite`", 1,
     lambda t, d: _exp(_exported(t, d))),
    ("cli-export-out-is-folder", "`--format json --out` an existing folder, `--overwrite`", 1,
     lambda t, d: _exp(_ws(t, d), "json", _write(t / "dir" / "keep.txt", "x").parent,
                       "--overwrite")),
    ("cli-export-out-below-file", "OUT below a regular file", 1,
     lambda t, d: _exp(_ws(t, d), "json", _write(t / "a_file", "x") / "m.json")),
    ("cli-export-out-not-writable", f"`--out {UNWRITABLE}` (cannot be created)", 1,
     lambda t, d: _exp(_ws(t, d), "colmap", UNWRITABLE)),
    ("cli-export-config-unknown-key", "`--config` holding `frame: all`, earlier export and "
     "`--overwrite` (kept unchanged)", 1,
     lambda t, d: _exp(_exported(t, d), "tum", None, "--overwrite", "--config",
                       str(_write(t / "c.yaml", "frame: all\n")))),
    ("cli-export-config-bad-choice", "`frames: some` (allowed: registered, keyframes)", 1,
     lambda t, d: _exp(_ws(t, d), "colmap", t / "c", "--config",
                       str(_write(t / "c.yaml", "frames: some\n")))),
    # ------------------------------------------------------------------------ mvba run
    ("cli-run-missing-sequence", "SEQUENCE does not exist", 1,
     lambda t, d: ["run", str(t / "nope"), "--out", str(t / "o"), "-q"]),
    ("cli-run-empty-sequence", "SEQUENCE is an empty folder (no rig.yaml)", 1,
     lambda t, d: ["run", str(_write(t / "empty" / ".keep", "").parent), "--out", str(t / "o"),
                   "--no-calibrate", "-q"]),
    ("cli-run-no-camera-folders", "SEQUENCE with rig.yaml but no image folders", 1,
     lambda t, d: ["run", str(_seq(t, d)), "--out", str(t / "o"), "--no-calibrate", "-q"]),
    ("cli-run-config-unknown-key", "`--config` holding `compare: false`", 1,
     lambda t, d: ["run", str(_seq(t, d)), "--out", str(t / "o"), "--config",
                   str(_write(t / "c.yaml", "compare: false\n")), "-q"]),
    ("cli-run-stage-config-unknown-key", "`reconstruct_config:` naming a file with "
     "`keyframe: {}` (checked before tracking)", 1,
     lambda t, d: ["run", str(_seq(t, d)), "--out", str(t / "o"), "--no-calibrate", "--config",
                   str(_run_config_naming(t, "keyframe: {}\n")), "-q"]),
    ("cli-run-calibration-without-target", "`--calib` folder without truth/target.yaml", 1,
     lambda t, d: ["run", str(_seq(t, d)), "--out", str(t / "o"), "--calib",
                   str(_write(t / "calib" / ".keep", "").parent), "-q"]),
]


def _without(argv: list[str], option: str) -> list[str]:
    """argv without `option` and its value."""
    i = argv.index(option)
    return argv[:i] + argv[i + 2:]


def _run_config_naming(tmp: Path, reconstruct_yaml: str) -> Path:
    """A RunConfig YAML whose reconstruct_config is a file holding `reconstruct_yaml`."""
    rec = _write(tmp / "r.yaml", reconstruct_yaml)
    return _write(tmp / "c.yaml", f"reconstruct_config: {rec}\n")


def _scaled(rig: Rig) -> Rig:
    from mvba.synthetic.rigs import scale_rig

    return scale_rig(rig, 640, 400)


def _rig_nan(d: Data) -> str:
    text = (d.seq / "rig.yaml").read_text()
    i = text.index("params:")
    j = text.index("[", i)
    k = text.index(",", j)
    return text[:j + 1] + ".nan" + text[k:]


def _other_gt() -> str:
    return "".join(f"{100.0 + i} 0 0 0 0 0 0 1\n" for i in range(5))


def _unlink(ws: Path, name: str) -> Path:
    (ws / name).unlink()
    return ws


def _other_rig_ws(tmp: Path, d: Data) -> Path:
    ws = _ws(tmp, d)
    rig = Rig.load(ws / "rig.yaml")
    (ws / "rig.yaml").unlink()
    Rig(rig.cameras[:2], [(0, 1)]).save(ws / "rig.yaml")
    return ws


def _compared(tmp: Path, d: Data) -> Path:
    """A workspace with an earlier comparison.json (its content does not matter here: the
    bad config must be rejected before anything is read or written)."""
    ws = _ws(tmp, d)
    _write(ws / "comparison.json", json.dumps({"format": "mvba-comparison", "version": 1}))
    return ws


# =============================================================================== harness
def _documented() -> dict[str, str]:
    from test_fuzz_readers import doc_messages

    return doc_messages()


def _doc_row(case_id: str, what: str, msg: str) -> str:
    node = f"{THIS}::test_stage_bad_input[{case_id}]"
    return f"| `{case_id}` | {what} | `` {msg.replace('|', chr(92) + '|')} `` | `{node}` |"


@pytest.mark.parametrize("case_id, what, code, build", CASES, ids=[c[0] for c in CASES])
def test_stage_bad_input(tmp_path, data, case_id, what, code, build):
    """One line on stderr, the documented message, the exit code, and nothing written."""
    argv = build(tmp_path, data)
    before = snapshot(tmp_path)
    rc, err = run_cli(argv)
    line = err.strip().replace(str(tmp_path), "<tmp>")
    assert "Traceback" not in err, err
    assert rc == code, f"exit code {rc}, stderr: {err}"
    assert line.startswith("mvba: error: ") and "\n" not in line, f"not one line: {err!r}"
    assert snapshot(tmp_path) == before, "the failed command wrote or changed files"
    documented = _documented()
    row = _doc_row(case_id, what, line)
    assert case_id in documented, f"add this row to docs/bad_inputs.md:\n{row}"
    assert documented[case_id] == line, (f"{case_id}: bad_inputs.md says\n  {documented[case_id]}"
                                         f"\nthe CLI says\n  {line}")


def test_doc_rows_of_this_file_have_cases():
    """Every row of docs/bad_inputs.md pinned by this file still has its case."""
    from test_fuzz_readers import doc_tests

    ours = {c[0] for c in CASES}
    rows = {k: t for k, t in doc_tests().items() if THIS in t}
    stale = [k for k in rows if k not in ours]
    assert not stale, f"rows without a case in {THIS}: {stale}"
    wrong = [k for k, t in rows.items() if f"::test_stage_bad_input[{k}]" not in t]
    assert not wrong, f"rows naming another test: {wrong}"


SUBPROCESS_CASES = ["cli-reconstruct-truncated-tracks", "cli-reconstruct-no-rig-option",
                    "cli-compare-batch-model-nan", "cli-export-out-is-workspace",
                    "cli-run-empty-sequence"]


@pytest.mark.parametrize("case_id", SUBPROCESS_CASES)
def test_real_process_prints_one_line(tmp_path, data, case_id):
    """The same through a real process: the whole stderr is the one documented line."""
    case = next(c for c in CASES if c[0] == case_id)
    argv = case[3](tmp_path, data)
    before = snapshot(tmp_path)
    r = subprocess.run([sys.executable, "-c", "from cli.main import main; main()", *argv],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == case[2], r.stderr
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("mvba: error: "), r.stderr
    assert r.stderr.strip().replace(str(tmp_path), "<tmp>") == _documented()[case_id]
    assert snapshot(tmp_path) == before


def test_reference_failure_keeps_the_incremental_result(tmp_path, data):
    """pycolmap's reference pipeline registers nothing (uniform grey images): compare-batch
    records the failure with its reason, finishes (exit 0) and leaves model.npz / rig.yaml
    byte-identical."""
    pytest.importorskip("pycolmap")
    import cv2

    ws = _ws(tmp_path, data)
    model = SparseModel.load(ws)
    seq = tmp_path / "grey_seq"
    for cam in model.rig.cameras:
        (seq / cam.name).mkdir(parents=True)
        img = np.full((cam.camera.height, cam.camera.width), 128, np.uint8)
        for name in model.frame_names[:6]:
            cv2.imwrite(str(seq / cam.name / f"{name}.png"), img)
    cfg = _write(tmp_path / "c.yaml", "plots: false\nwrite_models: false\nmvba_batch: false\n")
    kept = {n: hashlib.sha256((ws / n).read_bytes()).hexdigest()
            for n in ("model.npz", "rig.yaml", "report.json", "trajectory.txt")}
    rc, err = run_cli(["compare-batch", str(ws), "--sequence", str(seq), "--config", str(cfg),
                       "--quiet"])
    assert rc == 0, err
    assert "Traceback" not in err
    d = json.loads((ws / "comparison.json").read_text())
    ref = d["solutions"]["pycolmap_reference"]
    assert ref["status"] == "failed" and "registered no images" in ref["error"], ref
    # the reason names the log where it was published, not the staging folder it was written to
    assert f"see {ws / 'reference' / 'colmap_reference.log'}" in ref["error"], ref
    assert (ws / "reference" / "colmap_reference.log").stat().st_size > 0
    assert [p.name for p in ws.glob(".*")] == [".mvba-output.json"], sorted(ws.glob(".*"))
    assert d["solutions"]["incremental"]["status"] == "ok"
    assert d["solutions"]["ceres_batch"]["status"] == "ok"
    assert {n: hashlib.sha256((ws / n).read_bytes()).hexdigest() for n in kept} == kept


@pytest.mark.parametrize("fmt, target", [("colmap", "."), ("colmap-text", "."),
                                         ("ply", "model.npz"), ("json", "rig.yaml")])
def test_export_library_refuses_its_own_workspace(tmp_path, data, fmt, target):
    """`mvba.compare.export` itself (not only the CLI) refuses an output that is the workspace
    or one of its inputs, with `overwrite=True`, before anything is written; the message is
    the CLI's documented one (row `cli-export-out-is-workspace`)."""
    from mvba.compare import export
    from mvba.errors import OutputError

    ws = _ws(tmp_path, data)
    out = ws if target == "." else ws / target
    before = snapshot(tmp_path)
    with pytest.raises(OutputError) as e:
        export(None, ws, fmt, out, overwrite=True)
    assert snapshot(tmp_path) == before
    held = ws / "model.npz" if target in (".", "model.npz") else ws / "rig.yaml"
    role = "model" if held.name == "model.npz" else "rig"
    assert str(e.value) == (f"{out}: output path holds the input {role} {held}; writing it "
                            "would replace the input, choose another output path")
    if target == ".":
        line = f"mvba: error: {e.value}".replace(str(tmp_path), "<tmp>")
        assert _documented()["cli-export-out-is-workspace"] == line


def test_compare_batch_on_a_read_only_workspace_fails_before_the_work(tmp_path, data,
                                                                      monkeypatch):
    """The staging folder of compare-batch cannot be created in a read-only workspace: one-line
    OutputError at the start (before the Ceres batch), nothing written. Needs a read-only bind
    mount (Linux, root; skipped otherwise: root ignores file modes)."""
    import os

    pytest.importorskip("pycolmap")
    import mvba.ba.colmap_batch as colmap_batch
    from mvba.compare import CompareConfig, compare_batch
    from mvba.errors import OutputError

    if sys.platform != "linux" or os.geteuid() != 0:
        pytest.skip("a read-only bind mount needs Linux and root")
    ws = _ws(tmp_path, data)
    before = snapshot(tmp_path)
    for args in (["--bind", str(ws), str(ws)], ["-o", "remount,ro,bind", str(ws)]):
        r = subprocess.run(["mount", *args], capture_output=True, text=True)
        if r.returncode != 0:
            subprocess.run(["umount", str(ws)], capture_output=True)
            pytest.skip(f"cannot bind-mount read-only: {r.stderr.strip()}")
    calls = []
    orig = colmap_batch.run_ceres_batch
    monkeypatch.setattr(colmap_batch, "run_ceres_batch",
                        lambda *a, **k: calls.append(1) or orig(*a, **k))
    try:
        with pytest.raises(OutputError) as e:
            compare_batch(CompareConfig(reference=False), ws)
    finally:
        subprocess.run(["umount", str(ws)], capture_output=True)
    assert str(e.value) == (f"{ws}: cannot write output (Read-only file system); choose a "
                            "writable location")
    assert calls == []
    assert snapshot(tmp_path) == before


# print the doc rows of every case: python tests/test_bad_inputs_stages.py
if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as root:
        d = make_data(Path(root) / "inputs")
        for case_id, what, code, build in CASES:
            tmp = Path(root) / case_id
            tmp.mkdir()
            rc, err = run_cli(build(tmp, d))
            line = err.strip().replace(str(tmp), "<tmp>")
            print(_doc_row(case_id, what, line if rc == code else f"EXIT {rc}: {line}"))


def test_simulate_checks_the_output_before_building_the_scene(tmp_path, monkeypatch):
    """An unwritable OUT fails at once, not after the scene was built (and rendered)."""
    import mvba.synthetic.stage as stage

    def build_scene(config):
        raise AssertionError("the scene was built before the output was checked")

    monkeypatch.setattr(stage, "build_scene", build_scene)
    blocker = _write(tmp_path / "a_file", "x")
    rc, err = run_cli(["simulate", "sample_uav", str(blocker / "out")])
    assert rc == 1, err
    assert err.strip() == (f"mvba: error: {blocker}: cannot create output folder (a file of "
                           "that name exists); choose another output path")
    rc, err = run_cli(["simulate", "sample_uav", UNWRITABLE])
    assert rc == 1 and err.strip().startswith(f"mvba: error: {UNWRITABLE}: cannot write"), err
