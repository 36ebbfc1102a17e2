"""The solver-only case of `bench_reconstruct.py` for two versions of the code side by side:
a baseline commit and the working tree, one process per core, in the same minutes, and the
per-update CPU ratios of the pair. On a shared or throttled machine the absolute times of two
runs taken one after the other can differ by 2-3x; the ratio of two runs taken together, update
by update (the same keyframes, the same work counts), is what survives
(docs/incremental_ba.md 3.9).

    .venv/bin/python bench/bench_paired.py --baseline REV \
        -- --keyframes 1200 --pattern lawnmower --reidentify

The baseline's tree is exported with `git archive REV` into a temporary folder (nothing in the
repository changes); both runs get `OPENBLAS_NUM_THREADS=1` and their own `--out` folder.
Prints, per third of the run, the median of the per-update ratios new / baseline, the ratio of
the summed CPU, of the maxima, of the updates over `--large` seconds, the two processes' minor
page faults and system time, and checks that the work counts and the ATE agree.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def export_tree(rev: str, dest: Path) -> None:
    """The tree of commit `rev` into `dest` (git archive; the repository is not touched)."""
    try:
        blob = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", rev],
                              check=True, capture_output=True).stdout
    except subprocess.CalledProcessError as e:
        raise SystemExit(f"--baseline {rev!r}: git archive failed: "
                         f"{(e.stderr.decode().strip().splitlines() or ['?'])[-1]}") from None
    except FileNotFoundError:
        raise SystemExit(f"--baseline {rev!r}: needs git on the PATH (git archive)") from None
    with tarfile.open(fileobj=BytesIO(blob)) as tf:
        tf.extractall(dest, filter="data")


def run_pair(trees: dict[str, Path], args: list[str], out: Path) -> dict[str, dict]:
    """Both benches at once; per name its summary JSON (the one this run wrote: an --out
    folder may hold earlier runs' cases) and its process's resource usage."""
    started = time.time()
    procs = {}
    for name, tree in trees.items():
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(tree))
        log = open(out / f"{name}.log", "w")
        procs[name] = (subprocess.Popen(
            [sys.executable, str(tree / "bench" / "bench_reconstruct.py"), *args,
             "--out", str(out / name)], cwd=tree, env=env, stdout=log,
            stderr=subprocess.STDOUT), log)
    usage = {}
    while len(usage) < len(procs):
        pid, status, ru = os.wait4(-1, 0)
        for name, (p, log) in procs.items():
            if p.pid == pid:
                log.close()
                code = os.waitstatus_to_exitcode(status)
                if code:
                    raise SystemExit(f"the {name} run failed (exit {code}): see "
                                     f"{out / (name + '.log')}")
                usage[name] = dict(minflt=ru.ru_minflt, stime=ru.ru_stime, utime=ru.ru_utime,
                                   maxrss_mb=ru.ru_maxrss / 1024)
    result = {}
    for name in trees:
        files = sorted((out / name).glob("solver_*.json"))
        files = [f for f in files if not f.name.endswith("_progress.json")
                 and f.stat().st_mtime >= started]
        if len(files) != 1:
            raise SystemExit(f"expected one solver_*.json in {out / name}, found {len(files)}: "
                             f"bench_paired compares the solver-only case (--keyframes N)")
        result[name] = dict(json.loads(files[0].read_text()), usage=usage[name])
    return result


def compare(old: dict, new: dict, large: float) -> list[tuple[str, str, str, str]]:
    """Rows (figure, baseline, new, new / baseline) of the paired comparison."""
    o, n = np.asarray(old["update_cpu_s"]), np.asarray(new["update_cpu_s"])
    if len(o) != len(n):
        raise SystemExit(f"the runs differ in length ({len(o)} vs {len(n)} updates)")
    r = n / np.maximum(o, 1e-9)
    thirds = np.array_split(np.arange(len(o)), 3)

    def ms(v: float) -> str:
        return f"{1e3 * v:.1f}"

    rows = [("CPU per update, median per third (ms)",
             " / ".join(ms(np.median(o[t])) for t in thirds),
             " / ".join(ms(np.median(n[t])) for t in thirds),
             "paired " + " / ".join(f"{np.median(r[t]):.3f}" for t in thirds)),
            ("CPU max per update (ms)", ms(o.max()), ms(n.max()), f"{n.max() / o.max():.3f}"),
            ("CPU of all updates (s)", f"{o.sum():.1f}", f"{n.sum():.1f}",
             f"{n.sum() / o.sum():.3f}")]
    big = o > large
    if big.any():
        rows.append((f"updates over {large} s in the baseline ({int(big.sum())})", "", "",
                     f"paired median {np.median(r[big]):.3f}"))
    for phase in sorted(set(old["phases_last_third_median_s"]) &
                        set(new["phases_last_third_median_s"])):
        a, b = old["phases_last_third_median_s"][phase], new["phases_last_third_median_s"][phase]
        if a > 0.01 * o.max():
            rows.append((f"phase {phase}, last third median (ms)", ms(a), ms(b), f"{b / a:.3f}"))
    uo, un = old["usage"], new["usage"]
    rows += [("minor page faults", f"{uo['minflt']:,}", f"{un['minflt']:,}",
              f"{un['minflt'] / max(uo['minflt'], 1):.3f}"),
             ("system time (s)", f"{uo['stime']:.1f}", f"{un['stime']:.1f}",
              f"{un['stime'] / max(uo['stime'], 1e-9):.3f}"),
             ("peak RSS (MB)", f"{uo['maxrss_mb']:.0f}", f"{un['maxrss_mb']:.0f}",
              f"{un['maxrss_mb'] / uo['maxrss_mb']:.3f}"),
             ("keyframe ATE / path (%)", f"{old['ate']['percent']:.4f}",
              f"{new['ate']['percent']:.4f}", "")]
    return rows


def same_work(old: dict, new: dict) -> bool:
    return old["counts_thirds_median_max"] == new["counts_thirds_median_max"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", required=True, help="commit (any git revision) to compare with")
    ap.add_argument("--large", type=float, default=0.4, help="seconds: 'large' updates")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "paired")
    ap.add_argument("bench_args", nargs=argparse.REMAINDER,
                    help="-- then bench_reconstruct.py's arguments (with --keyframes N)")
    a = ap.parse_args()
    args = a.bench_args[1:] if a.bench_args[:1] == ["--"] else a.bench_args
    if "--keyframes" not in args:
        raise SystemExit("give bench_reconstruct.py's solver-only case after --, e.g. "
                         "-- --keyframes 600 --pattern loop --reidentify")
    a.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as td:
        base = Path(td) / "baseline"
        export_tree(a.baseline, base)
        print(f"baseline {a.baseline} vs the working tree {ROOT}, side by side "
              f"(load average {os.getloadavg()[0]:.1f}): bench_reconstruct.py {' '.join(args)}",
              flush=True)
        res = run_pair({"baseline": base, "new": ROOT}, args, a.out)
    rows = compare(res["baseline"], res["new"], a.large)
    w = max(len(r[0]) for r in rows)
    print(f"{'':{w}}  {'baseline':>24}  {'new':>24}  new / baseline")
    for name, x, y, z in rows:
        print(f"{name:{w}}  {x:>24}  {y:>24}  {z}")
    ok = same_work(res["baseline"], res["new"])
    print("work counts per third (re-linearised variables, refactored rows, affected points): "
          + ("identical" if ok else "DIFFERENT: the two versions do not do the same work"))
    (a.out / "paired.json").write_text(json.dumps(
        dict(baseline=a.baseline, args=args, rows=rows, same_work=ok), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
