"""bench/bench_paired.py: the side-by-side solver bench runs both versions and checks that they
did the same work (no timing is asserted here: speed belongs to the benchmark's output)."""
from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("bench_paired",
                                                  ROOT / "bench" / "bench_paired.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_paired_ratios_are_per_update_and_per_third():
    bp = _module()
    o = np.r_[np.full(30, 0.1), np.full(30, 0.2), np.full(30, 0.5)]
    n = o * np.r_[np.full(30, 1.0), np.full(30, 0.5), np.full(30, 0.8)]
    base = dict(update_cpu_s=o.tolist(), phases_last_third_median_s={"solve": 0.3},
                usage=dict(minflt=1000, stime=2.0, maxrss_mb=100.0), ate=dict(percent=0.01),
                counts_thirds_median_max={"a": [[1, 2]]})
    new = dict(base, update_cpu_s=n.tolist(), phases_last_third_median_s={"solve": 0.15},
               usage=dict(minflt=100, stime=1.0, maxrss_mb=90.0))
    rows = {r[0]: r for r in bp.compare(base, new, large=0.4)}
    assert rows["CPU per update, median per third (ms)"][3] == "paired 1.000 / 0.500 / 0.800"
    assert rows["CPU max per update (ms)"][3] == "0.800"
    assert rows["CPU of all updates (s)"][3] == f"{n.sum() / o.sum():.3f}"
    assert rows["updates over 0.4 s in the baseline (30)"][3] == "paired median 0.800"
    assert rows["phase solve, last third median (ms)"][3] == "0.500"
    assert rows["minor page faults"][3] == "0.100"
    assert bp.same_work(base, new)
    assert not bp.same_work(base, dict(new, counts_thirds_median_max={"a": [[1, 3]]}))
    with pytest.raises(SystemExit, match="differ in length"):
        bp.compare(base, dict(new, update_cpu_s=n[:-1].tolist()), large=0.4)


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(),
                    reason="needs a git checkout of mvba (git archive of the baseline)")
def test_the_same_commit_on_both_sides_does_the_same_work(tmp_path):
    out = tmp_path / "paired"
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_paired.py"), "--baseline",
                        "HEAD", "--out", str(out), "--", "--keyframes", "24"],
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "work counts per third" in p.stdout and "identical" in p.stdout, p.stdout
    got = json.loads((out / "paired.json").read_text())
    assert got["same_work"] is True and got["baseline"] == "HEAD"
    ate = [r for r in got["rows"] if r[0].startswith("keyframe ATE")][0]
    assert ate[1] == ate[2]                     # the same code: the same trajectory


def test_an_unknown_baseline_is_one_clear_line(tmp_path):
    p = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_paired.py"), "--baseline",
                        "no-such-revision", "--out", str(tmp_path), "--", "--keyframes", "24"],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode != 0
    assert p.stderr.strip().splitlines()[-1].startswith("--baseline 'no-such-revision'"), p.stderr
