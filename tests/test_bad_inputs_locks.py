"""Issue 14: a lock on every output being written, and no lock left behind by a killed run.

Two runs on one output: the first runs in-process through the real CLI entry point, and at
a moment inside its computation or its publication (a stage function patched to do so) a
second, real `mvba` process is started on the same output: it must fail at once (exit 1, the
one line of docs/bad_inputs.md) and change nothing. A lock file left by a run killed with
SIGKILL (a real subprocess) is removed by the next run, also by one that only reuses the
finished output.
"""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from _cli import REPO, SAMPLE, run_cli, run_process
from test_bad_inputs_outputs import (CHESSBOARD, SAMPLE_CALIB, _recf, _small_seq, _track,
                                     make_fast_data)
from test_bad_inputs_stages import Data, _write, _ws

THIS = "tests/test_bad_inputs_locks.py"
BUSY = "another mvba run is writing this output"


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Data:
    """The inputs of tests/test_bad_inputs_outputs.py (`ws` made by the CLI with `FAST`)."""
    return make_fast_data(tmp_path_factory.mktemp("lock_inputs"))


def _second_run_inside(monkeypatch, target: str, argv2: list[str], seen: list) -> None:
    """Patch `target` ("module.attr") so that calling it runs `mvba ARGV2` in a real process
    (its exit code, stderr and duration into `seen`), then stops the first run."""
    import importlib

    module, attr = target.rsplit(".", 1)

    def second(*args, **kwargs):
        t0 = time.monotonic()
        r = run_process(argv2, timeout=300)
        seen.append((r.returncode, r.stderr, time.monotonic() - t0))
        from mvba.errors import OutputError
        raise OutputError("first run stopped by the test")

    monkeypatch.setattr(importlib.import_module(module), attr, second)


def _kalibr(tmp: Path) -> Path:
    """A Kalibr camchain of the sample rig (what `mvba rig import` reads)."""
    from mvba.rig import Rig
    from mvba.rig_io import export_rig

    export_rig(Rig.load(SAMPLE / "uav" / "rig.yaml"), "kalibr", tmp / "camchain.yaml")
    return tmp / "camchain.yaml"


def _cal(t: Path, d=None) -> list[str]:
    return ["calibrate", str(SAMPLE_CALIB), "--target", str(CHESSBOARD), "--out",
            str(t / "calib" / "rig.yaml"), "--quiet"]


def _exp(t: Path, d, fmt: str, out: str) -> list[str]:
    return ["export", str(_ws(t, d) if not (t / "ws").exists() else t / "ws"), "--format", fmt,
            "--out", str(t / out)]


def _run(t: Path, d=None) -> list[str]:
    return ["run", str(_small_seq(t) if not (t / "seq2").exists() else t / "seq2"),
            "--out", str(t / "run_out"), "--no-calibrate", "--no-compare", "--quiet"]


# (ID, what, the first run's argv, the function it is inside when the second starts,
#  the second run's argv: None the same, ["--overwrite"] the same with it); argv builders
#  take (tmp, data)
TWO_RUNS = [
    ("lock-calibrate", "a second `mvba calibrate` on the `--out` a first one is calibrating",
     _cal, "mvba.calibration.stage.detect_board", _cal),
    ("lock-track", "a second `mvba track` while the first tracks (its track_report.json "
     "and tracks.npz written under the same lock)",
     lambda t, d: _track(_small_seq(t)), "mvba.tracking.stage._track_locked",
     lambda t, d: _track(t / "seq2")),
    ("lock-reconstruct", "a second `mvba reconstruct` on the `--out` a first one is computing",
     lambda t, d: _recf(t, d, out=t / "ws2"), "mvba.reconstruction.run_reconstruction",
     lambda t, d: None),
    ("lock-reconstruct-writing", "the same while the first writes its workspace",
     lambda t, d: _recf(t, d, out=t / "ws2"), "mvba.reconstruction.write_outputs",
     lambda t, d: ["--overwrite"]),
    ("lock-compare-batch", "a second `mvba compare-batch` on the workspace a first one adjusts",
     lambda t, d: ["compare-batch", str(_ws(t, d)), "--no-reference", "--quiet"],
     "mvba.compare._compare_staged",
     lambda t, d: ["compare-batch", str(t / "ws"), "--no-reference", "--quiet"]),
    ("lock-reconstruct-into-compared", "`mvba reconstruct --out WS --overwrite` while "
     "`mvba compare-batch WS` runs",
     lambda t, d: ["compare-batch", str(_ws(t, d)), "--no-reference", "--quiet"],
     "mvba.compare._compare_staged",
     lambda t, d: _recf(t, d, "--overwrite", out=t / "ws")),
    ("lock-export-colmap", "a second `mvba export --format colmap` on one `--out`",
     lambda t, d: _exp(t, d, "colmap", "colmap"), "mvba.io.colmap.write_colmap",
     lambda t, d: _exp(t, d, "colmap", "colmap") + ["--overwrite"]),
    ("lock-export-ply", "a second `mvba export --format ply` on one `--out`",
     lambda t, d: _exp(t, d, "ply", "points.ply"), "mvba.io.ply.write_ply",
     lambda t, d: _exp(t, d, "ply", "points.ply") + ["--overwrite"]),
    ("lock-rig-import", "a second `mvba rig import` on one `--out`",
     lambda t, d: ["rig", "import", str(_kalibr(t)), "--format", "kalibr", "--out",
                   str(t / "rig.yaml")], "mvba.rig_io.import_rig",
     lambda t, d: ["rig", "import", str(t / "camchain.yaml"), "--format", "kalibr", "--out",
                   str(t / "rig.yaml")]),
    ("lock-rig-export", "a second `mvba rig export` on one `--out`",
     lambda t, d: ["rig", "export", str(SAMPLE / "uav" / "rig.yaml"), "--format", "basalt",
                   "--out", str(t / "calib.json")], "mvba.io.atomic.atomic_write_text",
     lambda t, d: ["rig", "export", str(SAMPLE / "uav" / "rig.yaml"), "--format", "basalt",
                   "--out", str(t / "calib.json"), "--overwrite"]),
    ("lock-simulate", "a second `mvba simulate` on the OUT a first one renders",
     lambda t, d: ["simulate", str(REPO / "configs/simulate/uav4_short.yaml"), str(t / "sim"),
                   "--quiet"], "mvba.synthetic.stage.build_scene",
     lambda t, d: ["simulate", str(REPO / "configs/simulate/uav4_short.yaml"), str(t / "sim"),
                   "--quiet", "--overwrite"]),
    ("lock-run", "a second `mvba run` on the `--out` of a running one",
     _run, "mvba.pipeline.run_all", _run),
    ("lock-view", "a second `mvba view --save` on the file a first one records",
     lambda t, d: ["view", str(_ws(t, d)), "--save", str(t / "run.rrd")],
     "mvba.viewer.write_recording", lambda t, d: None),
]


def _rig_export_first_write(monkeypatch, argv2, seen):
    """`rig export` writes with `atomic_write_text`: the second run starts at its call."""
    from mvba.io import atomic

    original = atomic.atomic_write_text
    _second_run_inside(monkeypatch, "mvba.io.atomic.atomic_write_text", argv2, seen)
    patched = atomic.atomic_write_text

    def first_call_only(path, text):
        if seen:
            return original(path, text)
        return patched(path, text)
    monkeypatch.setattr(atomic, "atomic_write_text", first_call_only)


def _row(case_id: str, what: str, msg: str) -> str:
    node = f"{THIS}::test_a_second_run_on_the_same_output_fails_at_once[{case_id}]"
    return f"| `{case_id}` | {what} | `` {msg} `` | `{node}` |"


@pytest.mark.parametrize("case_id, what, first, target, second", TWO_RUNS,
                         ids=[c[0] for c in TWO_RUNS])
def test_a_second_run_on_the_same_output_fails_at_once(tmp_path, data, monkeypatch, case_id,
                                                       what, first, target, second):
    """The second run (a real process started while the first holds the output) exits 1
    within seconds with the documented line; the first run's lock is gone when it ends."""
    from test_fuzz_readers import doc_messages

    from mvba.io import atomic

    monkeypatch.chdir(tmp_path)
    argv1 = first(tmp_path, data)
    argv2 = second(tmp_path, data)
    if argv2 is None or argv2 == ["--overwrite"]:   # the same command (again with that)
        argv2 = argv1 + (argv2 or [])
    seen: list = []
    if case_id == "lock-rig-export":
        _rig_export_first_write(monkeypatch, argv2, seen)
    else:
        _second_run_inside(monkeypatch, target, argv2, seen)
    rc1, err1 = run_cli(argv1)
    assert seen, f"the first run never reached {target}: {rc1} {err1}"
    rc, err, seconds = seen[0]
    line = err.strip().replace(str(tmp_path), "<tmp>")
    assert "Traceback" not in err and rc == 1, (rc, err)
    assert "\n" not in line and BUSY in line, err
    assert seconds < 60, seconds                    # at once: imports only (load permitting)
    assert doc_messages().get(case_id) == line, \
        f"docs/bad_inputs.md should hold:\n{_row(case_id, what, line)}"
    assert "first run stopped by the test" in err1, err1
    assert not atomic._locks.held and atomic._locks.command is None
    assert not list(tmp_path.rglob(".*.lock")), list(tmp_path.rglob(".*.lock"))


def test_doc_rows_of_this_file_have_cases():
    from test_fuzz_readers import doc_tests

    ours = {c[0] for c in TWO_RUNS} | {c[0] for c in COMPARE_CASES}
    stale = [k for k, t in doc_tests().items() if THIS in t and k not in ours]
    assert not stale, f"rows without a case in {THIS}: {stale}"


# ======================================================================= stale lock files
def killed_holding(path: Path) -> Path:
    """Run a process that takes the output lock of `path` and is killed (SIGKILL) while
    holding it; returns the lock file it left."""
    script = ("import os, signal, sys\nfrom mvba.io.atomic import output_lock\n"
              "with output_lock(sys.argv[1]):\n"
              "    os.kill(os.getpid(), signal.SIGKILL)\n")
    r = subprocess.run([sys.executable, "-c", script, str(path)], cwd=REPO, timeout=120)
    assert r.returncode == -signal.SIGKILL
    lock = path.with_name(f".{path.name}.lock")
    assert lock.is_file() and lock.read_text().startswith("mvba output lock: pid ")
    return lock


def test_stale_lock_of_a_skipping_reconstruct_is_removed(tmp_path, data, monkeypatch):
    """A reconstruct killed while holding its lock; the re-run reuses the workspace (exit 0)
    and removes the lock."""
    monkeypatch.chdir(tmp_path)
    ws = _ws(tmp_path, data)
    argv = _recf(tmp_path, data, out=ws)
    rc, err = run_cli(argv)
    assert rc == 0, err                             # reused (the same inputs)
    lock = killed_holding(ws)
    rc, err = run_cli(argv)
    assert rc == 0, err
    assert not lock.exists()


def test_stale_lock_of_a_skipping_compare_batch_and_track_is_removed(tmp_path, data):
    """compare-batch and track re-runs that only find their finished output (skipped)
    remove the lock a killed run left."""
    ws = _ws(tmp_path, data)
    rc, err = run_cli(["compare-batch", str(ws), "--no-reference", "--quiet"])
    assert rc == 0, err
    lock = killed_holding(ws)
    rc, err = run_cli(["compare-batch", str(ws), "--no-reference", "--quiet"])
    assert rc == 0 and not lock.exists(), err
    seq = _small_seq(tmp_path)
    rc, err = run_cli(_track(seq))
    assert rc == 0, err
    lock = killed_holding(tmp_path / "tracks" / "tracks.npz")
    rc, err = run_cli(_track(seq))
    assert rc == 0, err
    assert not lock.exists()
    assert (tmp_path / "tracks" / "tracks.npz").is_file()


def test_stale_lock_checks_are_safe_with_a_live_holder(tmp_path):
    """While a live process holds the lock, nothing removes it and every check refuses with
    one line; once it is killed (SIGKILL) the next check removes the file. A file of the
    lock's name that mvba did not write is left alone (and refused as a lock)."""
    from mvba.errors import OutputError
    from mvba.io.atomic import check_no_writer, output_lock
    from mvba.io.manifest import calibration_reusable, check_output_path, check_replaceable

    out = tmp_path / "out.json"
    out.write_text('{"written_by": "mvba"}')
    script = ("import sys, time\nfrom mvba.io.atomic import output_lock\n"
              "with output_lock(sys.argv[1]):\n"
              "    print('ready', flush=True)\n    time.sleep(120)\n")
    p = subprocess.Popen([sys.executable, "-c", script, str(out)], cwd=REPO,
                         stdout=subprocess.PIPE, text=True)
    lock = tmp_path / ".out.json.lock"
    try:
        assert p.stdout.readline().strip() == "ready"
        for check in (lambda: check_no_writer(out), lambda: check_output_path(out),
                      lambda: check_replaceable(out, "json"), lambda: output_lock(out).__enter__()):
            with pytest.raises(OutputError, match=BUSY):
                check()
            assert lock.is_file()
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=30)
    assert lock.is_file()                           # left by the killed holder
    check_output_path(out)                          # e.g. `mvba simulate` finding OUT done
    assert not lock.exists()
    rig, report = tmp_path / "rig.yaml", tmp_path / "calibration_report.json"
    rig.write_text((SAMPLE / "uav" / "rig.yaml").read_text())
    report.write_text('{"written_by": "mvba", "fingerprint": null}')
    killed_holding(rig)
    with pytest.raises(OutputError, match="not reused"):    # the calibrate re-run's check
        calibration_reusable(rig, report, {"inputs": {}, "config_sha256": "x"}, False)
    assert not (tmp_path / ".rig.yaml.lock").exists()
    foreign = _write(tmp_path / ".notes.txt.lock", "my notes\n")
    check_no_writer(tmp_path / "notes.txt")
    assert foreign.read_text() == "my notes\n"
    with pytest.raises(OutputError, match="was not written by mvba"):
        with output_lock(tmp_path / "notes.txt"):
            pass
    assert foreign.read_text() == "my notes\n"


def test_in_process_cli_leaves_the_signal_handlers_as_they_were():
    """The CLI called from a library or a test (not the process's entry point) puts SIGINT,
    SIGTERM and SIGHUP back after a successful command (it used to ignore them); the real
    entry point still ignores them for its shutdown after a success."""
    from cli.main import main

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    old_argv = sys.argv
    sys.argv = ["mvba", "rig", "--help"]
    try:
        with pytest.raises(SystemExit) as e:
            main()
    finally:
        sys.argv = old_argv
    assert e.value.code == 0
    assert {s: signal.getsignal(s) for s in before} == before
    script = ("import atexit, signal\nfrom cli.main import main\n"
              "atexit.register(lambda: print(int(signal.getsignal(signal.SIGINT)),"
              " int(signal.getsignal(signal.SIGTERM)), flush=True))\nmain()\n")
    r = subprocess.run([sys.executable, "-c", script, "rig", "--help"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    ignored = int(signal.SIG_IGN)
    assert r.stdout.strip().splitlines()[-1] == f"{ignored} {ignored}"     # SIG_IGN


# ================================================================ compare-batch's fingerprint
COMPARE_CASES = [
    ("out-compare-other-config", "`mvba compare-batch WS --config OTHER` where WS holds a "
     "comparison made with another config (was silently reused)",
     lambda ws: ["--config", str(_write(ws.parent / "other.yaml", "plots: false\n"))]),
    ("out-compare-other-model", "the workspace's model.npz replaced since the comparison "
     "was made (was reused)", None),
    ("out-compare-damaged", "comparison.json overwritten by `{oops` (was a traceback printing "
     "the summary)", None),
]


def test_compare_batch_reuses_only_a_comparison_of_the_same_inputs(tmp_path):
    """comparison.json records the fingerprint of compare-batch's inputs (model.npz, rig.yaml,
    groundtruth.txt) and config: the same re-run reuses it (exit 0, unchanged), another config,
    another model or a damaged file is refused with the reason (exit 1, one documented line,
    nothing changed), and --overwrite recomputes."""
    pytest.importorskip("pycolmap")
    from test_fuzz_readers import doc_messages

    from _cli import snapshot
    from mvba.compare import CompareConfig, compare_batch
    from mvba.evaluation.synthetic_model import make_sparse_model

    est, _ = make_sparse_model(seed=7, num_frames=8, num_points=300, rig_radius=0.6,
                               pixel_sigma=0.3)
    ws = est.save(tmp_path / "ws")
    argv = ["compare-batch", str(ws), "--no-reference", "--quiet"]
    compare_batch(CompareConfig(reference=False), ws)
    before = snapshot(tmp_path)
    rc, err = run_cli(argv)
    assert rc == 0 and snapshot(tmp_path) == before, err            # reused
    documented = doc_messages()
    for case_id, what, extra in COMPARE_CASES:
        saved = {n: (ws / n).read_bytes() for n in ("model.npz", "comparison.json")}
        if case_id == "out-compare-other-model":
            other, _ = make_sparse_model(seed=8, num_frames=8, num_points=300, rig_radius=0.6,
                                         pixel_sigma=0.3)
            other.save(tmp_path / "other")
            (ws / "model.npz").write_bytes((tmp_path / "other" / "model.npz").read_bytes())
        if case_id == "out-compare-damaged":
            _write(ws / "comparison.json", "{oops")
        argv_case = argv + (extra(ws) if extra else [])
        before = snapshot(tmp_path)
        rc, err = run_cli(argv_case)
        line = err.strip().replace(str(tmp_path), "<tmp>")
        assert rc == 1 and "\n" not in line and "Traceback" not in err, err
        assert snapshot(tmp_path) == before
        assert documented.get(case_id) == line, \
            f"docs/bad_inputs.md should hold:\n| `{case_id}` | {what} | `` {line} `` | " \
            f"`{THIS}::test_compare_batch_reuses_only_a_comparison_of_the_same_inputs` |"
        for n, data in saved.items():
            (ws / n).write_bytes(data)
    rc, err = run_cli(argv + ["--overwrite", "--config",
                              str(_write(tmp_path / "other.yaml", "plots: false\n"))])
    assert rc == 0, err
