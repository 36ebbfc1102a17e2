"""Bit-for-bit check of a refactoring: run `mvba run` on the bundled sample with the code of one
git revision and write the sha256 of every output file; compare two such manifests.

    .venv/bin/python bench/check_outputs_identical.py run REV --out DIR [--no-reference]
        [--threads]
    .venv/bin/python bench/check_outputs_identical.py hash DIR [--src SRC]  # an existing mvba_out
    .venv/bin/python bench/check_outputs_identical.py compare A.json B.json

`run` exports REV (`git archive`, so uncommitted edits and later checkouts cannot leak in) into
DIR/src, runs `mvba run --out DIR/mvba_out` there with that source first on PYTHONPATH and writes
DIR/manifest.json: {relative path: sha256}. The calibrating Ceres batch and pycolmap's reference
run single-threaded (a run config DIR/check_run.yaml): multi-threaded, they are not reproducible
from run to run (measured on the sample: Ceres batch values differ at 1e-12 relative, pycolmap's
trajectory by cm), everything else is; `--threads` keeps the defaults. Only what legitimately
varies from one run to the next is normalised, never a whole output file skipped:
- JSON (report.json, run_summary.json, the .mvba-output.json markers, ...): values under keys
  that name a time, a duration or a rate (`timing`, `*_s`, `seconds`, `mtime`, `*per_second`,
  ...) are replaced by "<time>"; fingerprints (`*fingerprint*`, `config_sha256`: hashes of
  configs that name the run's folders and of inputs' mtimes) by "<fingerprint>"; the run's
  folders by "<out>" / "<src>"; then hashed compactly with the keys in their order (a
  refactoring that reorders report.json's keys is a difference). In the `.mvba-output.json` markers
  the recorded size and sha256 of each output are left out (every output is hashed itself,
  and those of report.json and the timing plot carry times).
- .npz: numpy stamps each member with the wall clock; the hash is over the members' names,
  dtypes, shapes and bytes, a JSON text member (`*_json`, e.g. tracks.npz's stats) normalised
  as above.
- text files (.txt, .yaml, .log, ...): the run's folders replaced; *.log files are not hashed
  (they carry wall-clock times and durations on every line): they are listed as "<log>";
- the two plots of measured times (`TIMING_PLOTS`: reconstruct's per-keyframe update times,
  compare-batch's stage times) are listed as "<timing plot>"; every other plot is hashed.
Exit status of `compare`: 0 when identical, 1 otherwise (the differing files are printed).
"""
from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# keys whose values are times, durations or clock readings (matched on the whole key, lowercase)
TIME_KEY = re.compile(
    r"(.*_)?(time|times|timing|timings|seconds|elapsed|duration|wall|cpu|created|modified|"
    r"mtime|mtime_ns|date|datetime|started|finished|load|load_average|rss_mb|peak_rss_mb)"
    r"|.*_(s|ms|sec)|t_.*|.*per_second.*|fps|.*_fps")
FINGERPRINT_KEY = re.compile(r".*fingerprint.*|config_sha256")
TIMING_PLOTS = {"timing.png", "compare_timings.png"}
TEXT_SUFFIXES = {".txt", ".yaml", ".yml", ".csv", ".md", ".log", ".ply_header"}


def _normalise_json(value, subst):
    if isinstance(value, dict):
        return {k: ("<time>" if TIME_KEY.fullmatch(k.lower()) else
                    "<fingerprint>" if FINGERPRINT_KEY.fullmatch(k.lower()) else
                    _normalise_json(v, subst)) for k, v in value.items()}
    if isinstance(value, list):
        return [_normalise_json(v, subst) for v in value]
    if isinstance(value, str):
        return subst(value)
    return value


def _npz_digest(path: Path, subst) -> str:
    import numpy as np

    h = hashlib.sha256()
    with zipfile.ZipFile(path) as z:
        for name in sorted(z.namelist()):
            arr = np.load(io.BytesIO(z.read(name)), allow_pickle=False)
            if name.endswith("_json.npy") and arr.ndim == 0:
                text = json.dumps(_normalise_json(json.loads(str(arr)), subst))
                arr = np.array(text)
            h.update(f"{name}|{arr.dtype.str}|{arr.shape}|".encode())
            h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


def file_digest(path: Path, subst) -> str:
    """sha256 of one output file after the normalisation described in the module docstring."""
    suffix = path.suffix.lower()
    if suffix == ".log":
        return "<log>"
    if path.name in TIMING_PLOTS:
        return "<timing plot>"
    if suffix == ".npz":
        return _npz_digest(path, subst)
    data = path.read_bytes()
    if suffix == ".json":
        doc = _normalise_json(json.loads(data), subst)
        if path.name == ".mvba-output.json" and isinstance(doc.get("outputs"), dict):
            doc["outputs"] = sorted(doc["outputs"])       # the names only
        data = json.dumps(doc, separators=(",", ":")).encode()       # key order counts
    elif suffix in TEXT_SUFFIXES:
        data = subst(data.decode("utf-8", errors="surrogateescape")).encode(
            "utf-8", errors="surrogateescape")
    return hashlib.sha256(data).hexdigest()


def hash_tree(out: Path, src: Path | None = None) -> dict[str, str]:
    """{path relative to `out`: digest} of every file under `out`."""
    folders = [(str(out.resolve()), "<out>"), (str(out), "<out>")]
    if src is not None:
        folders += [(str(src.resolve()), "<src>"), (str(src), "<src>")]

    def subst(text: str) -> str:
        for folder, token in folders:
            text = text.replace(folder, token)
        return text

    return {str(p.relative_to(out)): file_digest(p, subst)
            for p in sorted(out.rglob("*")) if p.is_file()}


def _single_thread_config(work: Path) -> Path:
    """A run config whose compare-batch runs Ceres and pycolmap on one thread."""
    compare = work / "check_compare.yaml"
    compare.write_text("ceres: {num_threads: 1}\nreference_pipeline: {num_threads: 1}\n")
    run = work / "check_run.yaml"
    run.write_text(f"compare_config: {compare.resolve()}\n")
    return run


def run_revision(rev: str, work: Path, extra: list[str], threads: bool) -> dict[str, str]:
    """Export `rev` into work/src, run `mvba run` there into work/mvba_out, hash the outputs."""
    src, out = work / "src", work / "mvba_out"
    if out.exists():
        sys.exit(f"{out} exists: give a new --out folder (stages would be reused)")
    src.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(src)], input=archive, check=True)
    env = dict(os.environ, PYTHONPATH=str(src))
    if not threads:
        extra = [*extra, "--config", str(_single_thread_config(work))]
    cmd = [sys.executable, "-c", "from cli.main import main; main()", "run", "--out", str(out),
           "-q", *extra]
    with open(work / "run.log", "w") as log:
        subprocess.run(cmd, cwd=src, env=env, check=True, stdout=log, stderr=subprocess.STDOUT)
    return hash_tree(out, src)


def compare(a: dict[str, str], b: dict[str, str]) -> list[str]:
    """The files that differ (or exist on one side only), one line each."""
    lines = []
    for name in sorted((set(a) | set(b)) - {"<revision>"}):
        if a.get(name) != b.get(name):
            da, db = a.get(name, "<missing>"), b.get(name, "<missing>")
            lines.append(f"{name}: {da[:12]} != {db[:12]}")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("rev")
    r.add_argument("--out", required=True, type=Path)
    r.add_argument("--no-reference", action="store_true")
    r.add_argument("--threads", action="store_true",
                   help="Ceres and pycolmap multi-threaded (not reproducible run to run)")
    h = sub.add_parser("hash")
    h.add_argument("folder", type=Path)
    h.add_argument("--src", type=Path, default=None, help="the source folder the run used")
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    args = ap.parse_args()

    if args.cmd == "compare":
        diff = compare(json.loads(args.a.read_text()), json.loads(args.b.read_text()))
        print("\n".join(diff) if diff else "identical")
        return 1 if diff else 0
    if args.cmd == "hash":
        manifest = hash_tree(args.folder, args.src)
        target = Path(str(args.folder).rstrip("/") + ".manifest.json")
    else:
        rev = subprocess.run(["git", "-C", str(REPO), "rev-parse", args.rev], check=True,
                             capture_output=True, text=True).stdout.strip()
        extra = ["--no-reference"] if args.no_reference else []
        manifest = run_revision(rev, args.out, extra, args.threads)
        manifest["<revision>"] = rev
        target = args.out / "manifest.json"
    target.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    print(f"{len(manifest)} files hashed -> {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
