"""Ownership markers and input fingerprints of mvba's outputs (docs/bad_inputs.md, "Outputs").

Every folder mvba writes as one output (a workspace, a simulated sequence, a COLMAP export)
holds ``.mvba-output.json``:

    {"written_by": "mvba", "version": "0.1.0", "kind": "workspace",
     "fingerprint": {"inputs": {role: {"path", "size", "sha256"}}, "config_sha256", "config"},
     "outputs": {name: {"size", "sha256"}}}

- **Ownership** (`check_replaceable`): `--overwrite` replaces a folder only when it is an mvba
  output of the same kind (its marker, or, for folders written by mvba before markers existed,
  the known layout of that kind with nothing else in it: `legacy_kind`), and a file only when
  its content is what mvba writes under that name (`_sniff_file`). Anything else is refused
  with one line naming what is there; the "pass --overwrite" hint is offered only for outputs
  mvba would replace.
- **Staleness** (`reuse_problem`): a finished output is reused only when its recorded
  fingerprint equals the one of the current inputs and config, and its recorded output files
  are present with their recorded sizes and hashes (a truncated model.npz is not "done").
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import zipfile
from pathlib import Path
from typing import Any

from mvba.errors import OutputError

logger = logging.getLogger(__name__)

MARKER = ".mvba-output.json"
_CHUNK = 1 << 20

# the entries each kind of output folder holds (hidden mvba entries aside): what a folder
# written by an earlier mvba (no marker) must consist of to be recognised as that kind
_WORKSPACE = {"model.npz", "rig.yaml", "trajectory.txt", "points.ply", "points_at_infinity.json",
              "report.json", "trajectory.png", "timing.png", "deviations.png", "colmap",
              "batch_ceres", "reference", "compare_deviations.png", "compare_trajectory.png",
              "compare_calibration.png", "compare_timings.png", "comparison.json"}
_COLMAP = {f"{n}.{e}" for n in ("cameras", "images", "points3D", "rigs", "frames")
           for e in ("bin", "txt")} | {"handover.json", "project.ini"}
_SEQUENCE = {"rig.yaml", "timestamps.txt", "groundtruth.txt", "truth"}
KIND_WORDS = {"workspace": "an mvba workspace (`mvba reconstruct`)",
              "sequence": "an mvba sequence (`mvba simulate`)",
              "colmap": "an mvba COLMAP export (`mvba export --format colmap`)",
              "georeference": "an mvba georeferenced model (`mvba georeference`)"}
_REQUIRED = {"workspace": {"model.npz", "report.json"}, "colmap": {"cameras", "images"},
             "sequence": {"rig.yaml", "timestamps.txt", "truth"}}


# ------------------------------------------------------------------------------ hashing
def file_sha256(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(_CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def _file_entry(path: Path) -> dict:
    return {"size": path.stat().st_size, "sha256": file_sha256(path)}


def config_digest(config: Any) -> tuple[dict | Any, str]:
    """(plain tree, SHA-256 of its canonical JSON) of a config dataclass / mapping / None."""
    from mvba.config import to_dict

    tree = to_dict(config) if config is not None else None
    text = json.dumps(tree, sort_keys=True, default=str, separators=(",", ":"))
    return tree, hashlib.sha256(text.encode("utf-8")).hexdigest()


def fingerprint(inputs: dict[str, str | Path | dict | None], config: Any = None) -> dict:
    """The fingerprint of a stage run: every input file hashed (a folder input: its path only,
    or pass `folder_fingerprint(folder)`; None: absent) and the effective config. Equal
    fingerprints mean the same result."""
    entries: dict[str, Any] = {}
    for role, p in sorted(inputs.items()):
        if p is None or isinstance(p, dict):    # absent, or an entry made already
            entries[role] = p
            continue
        p = Path(p)
        entry: dict[str, Any] = {"path": str(p)}
        if p.is_file():
            entry.update(_file_entry(p))
        entries[role] = entry
    tree, digest = config_digest(config)
    return {"inputs": entries, "config_sha256": digest, "config": tree}


def fingerprint_changes(old: dict | None, new: dict) -> list[str]:
    """Why fingerprint `old` differs from `new` (empty when equal), in words."""
    if not isinstance(old, dict):
        return ["no input fingerprint recorded (written by an earlier mvba)"]
    reasons = []
    old_in = old.get("inputs") if isinstance(old.get("inputs"), dict) else {}
    for role, entry in new["inputs"].items():
        before = old_in.get(role)
        if entry is None and before is None:
            continue
        if before is not None and not isinstance(before, dict):
            reasons.append(f"{role}: damaged record")
            continue
        if entry is None or before is None:
            reasons.append(f"{role} {'now given' if before is None else 'now absent'}")
        elif entry.get("sha256") != before.get("sha256"):
            reasons.append(f"other {role} {entry['path']}" if entry["path"] != before.get("path")
                           else f"{role} {entry['path']} changed")
    if old.get("config_sha256") != new["config_sha256"]:
        reasons.append("another config")
    return reasons


# ------------------------------------------------------------------------------ markers
def marker_text(kind: str, folder: Path, fp: dict | None = None,
                outputs: list[str] | None = None) -> str:
    """The marker JSON of an output `folder` of `kind` being written (its files hashed)."""
    from mvba import __version__

    files = {}
    for name in outputs or []:
        p = folder / name
        if p.is_file():
            files[name] = _file_entry(p)
    return json.dumps({"written_by": "mvba", "version": __version__, "kind": kind,
                       "fingerprint": fp, "outputs": files}, indent=1) + "\n"


def read_marker(folder: str | Path) -> dict | None:
    """The marker of `folder` (None: absent, unreadable or not an mvba marker)."""
    p = Path(folder) / MARKER
    try:
        if not p.is_file() or p.stat().st_size > 10_000_000:
            return None
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return None
    if not isinstance(data, dict) or data.get("written_by") != "mvba" \
            or not isinstance(data.get("kind"), str):
        return None
    return data


def _visible_entries(folder: Path) -> list[str]:
    """The entries of `folder` other than mvba's own hidden ones (marker, partials, locks)."""
    names = []
    for e in os.listdir(folder):
        if e == MARKER or (e.startswith(".") and e.endswith((".partial", ".old", ".lock",
                                                            ".probe", ".tmp"))):
            continue
        names.append(e)
    return sorted(names)


def legacy_kind(folder: str | Path) -> str | None:
    """The kind of a folder written by an earlier mvba (no marker), recognised conservatively:
    every entry is one that kind writes and its essential entries are there; else None."""
    folder = Path(folder)
    try:
        names = set(_visible_entries(folder))
    except OSError:
        return None
    if not names:
        return None
    if names <= _WORKSPACE and _REQUIRED["workspace"] <= names:
        return "workspace"
    stems = {n.rsplit(".", 1)[0] for n in names}
    if names <= _COLMAP and _REQUIRED["colmap"] <= stems:
        return "colmap"
    if _REQUIRED["sequence"] <= names and (folder / "truth" / "simulate.yaml").is_file():
        cams = names - _SEQUENCE
        if all(_only_pngs(folder / c) for c in cams):
            return "sequence"
    return None


def _only_pngs(folder: Path) -> bool:
    if folder.is_symlink() or not folder.is_dir():
        return False
    return all(n.endswith(".png") for n in os.listdir(folder))


def folder_kind(folder: str | Path) -> str | None:
    """The kind of output mvba wrote as `folder` (marker, else `legacy_kind`); None: not one."""
    m = read_marker(folder)
    return m["kind"] if m is not None else legacy_kind(folder)


def _what_is_there(path: Path) -> str:
    """A few words on what `path` holds, for the refusal message."""
    if path.is_symlink():
        return f"a symbolic link to {os.readlink(path)}"
    if not path.is_dir():
        return f"a file of {path.stat().st_size} bytes"
    try:
        names = _visible_entries(path) or sorted(os.listdir(path))
    except OSError as e:
        return f"a folder that cannot be listed ({e.strerror})"
    shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
    return f"a folder of {len(names)} {'entry' if len(names) == 1 else 'entries'} ({shown})"


def replaceable(path: str | Path, kind: str) -> bool:
    """True when `path` is absent, an empty folder, or an mvba output of `kind` (a folder
    kind: marker or legacy layout; a file kind: its content sniffed)."""
    path = Path(path)
    if not os.path.lexists(path):
        return True
    if path.is_symlink():
        return False
    if kind not in FILE_KINDS:
        if not path.is_dir():
            return False
        try:
            if not os.listdir(path):
                return True
        except OSError:
            return False
        return folder_kind(path) == kind
    return path.is_file() and _sniff_file(path, kind)


def refusal(path: str | Path, kind: str) -> OutputError:
    """The one-line error for an existing `path` that is not an mvba output of `kind`."""
    path = Path(path)
    found = _what_is_there(path)
    other = folder_kind(path) if path.is_dir() and not path.is_symlink() else None
    if other is not None:
        found = f"{KIND_WORDS[other]}, not {KIND_WORDS.get(kind, kind)}"
    return OutputError(f"{path}: exists and was not written by mvba as this output ({found}); "
                       "mvba never replaces what it did not write: choose another output path")


def check_replaceable(path: str | Path, kind: str) -> None:
    """`OutputError` (one line) unless `replaceable(path, kind)`, or when another process is
    writing `path` (a lock a killed run left is removed: `mvba.io.atomic.check_no_writer`)."""
    from mvba.io.atomic import check_no_writer

    check_no_writer(path)
    if not replaceable(path, kind):
        raise refusal(path, kind)


def exists_error(path: str | Path, kind: str) -> OutputError:
    """The error for an existing output without --overwrite: the --overwrite hint only when
    mvba would replace it."""
    if replaceable(path, kind):
        return OutputError(f"{path}: output already exists; pass --overwrite to replace it "
                           "or choose another output path")
    return refusal(path, kind)


def check_output_path(path: str | Path, replaced: bool = True) -> Path:
    """`OutputError` when the output path is empty, or (`replaced`: the output replaces what is
    at the path) the current folder, the file system root or a folder holding the current
    folder (writing it would replace the user's work), or when another process is writing it
    (a lock a killed run left is removed: `mvba.io.atomic.check_no_writer`)."""
    from mvba.io.atomic import check_no_writer

    text = str(path)
    if not text.strip():
        raise OutputError("output path is empty (\"\"); pass --out NEW_FOLDER_OR_FILE")
    p = Path(path)
    if not replaced:
        check_no_writer(p)
        return p
    resolved = Path(os.path.abspath(p))
    cwd = Path(os.getcwd())
    if resolved == cwd or resolved in cwd.parents or resolved == Path(resolved.anchor):
        raise OutputError(f"{path}: output path is the current folder or holds it; mvba writes "
                          "an output as a new entry: pass --out NEW_FOLDER_OR_FILE")
    check_no_writer(p)
    return p


# ------------------------------------------------------------------------------ reuse
def reuse_problem(folder: str | Path, kind: str, fp: dict) -> str | None:
    """None when `folder` is a complete output of `kind` made with fingerprint `fp`; else why
    it cannot be reused (no marker, other inputs or config, an output file changed)."""
    folder = Path(folder)
    m = read_marker(folder)
    if m is None:
        return ("made by an earlier mvba without an input fingerprint"
                if legacy_kind(folder) == kind else "not a complete mvba output")
    if m["kind"] != kind:
        return f"it is {KIND_WORDS.get(m['kind'], m['kind'])}"
    reasons = fingerprint_changes(m.get("fingerprint"), fp)
    if reasons:
        return "its inputs differ: " + ", ".join(reasons)
    outputs = m.get("outputs") if isinstance(m.get("outputs"), dict) else {}
    for name, entry in sorted(outputs.items()):
        if not isinstance(name, str) or not name or "/" in name or "\\" in name \
                or name.startswith(".") or "\0" in name:
            return f"its marker {MARKER} is damaged (output name {name!r:.40})"
        p = folder / name
        if not p.is_file():
            return f"{name} is missing"
        if not isinstance(entry, dict) or p.is_symlink() or p.stat().st_size != entry.get("size") \
                or file_sha256(p) != entry.get("sha256"):
            return f"{name} changed since it was written (damaged or edited)"
    return None


# ------------------------------------------------------------------------------ file sniffing
_NPZ_MEMBERS = {"tracks": {"format.npy", "camera_names.npy", "frame_names.npy"}}
FILE_KINDS = ("ply", "tum", "png", "json", "yaml", "tracks")


def _head(path: Path, n: int = 4096) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(n)
    except OSError:
        return b""


def _sniff_file(path: Path, kind: str) -> bool:
    """True when the file at `path` looks like what mvba writes as `kind` (ply, json, tum,
    yaml (a rig), npz (tracks), png)."""
    head = _head(path)
    if kind == "ply":
        return head.startswith(b"ply") and b"comment Created by mvba" in head
    if kind == "tum":
        return head.startswith(b"# mvba") or head.startswith(b"# timestamp")
    if kind == "png":
        return head.startswith(b"\x89PNG\r\n\x1a\n") and (b"matplotlib" in head
                                                         or b"mvba" in head)
    if kind == "json":
        try:
            data = json.loads(path.read_text(encoding="utf-8")) \
                if path.stat().st_size < 200_000_000 else None
        except (OSError, UnicodeDecodeError, ValueError, RecursionError):
            return False
        return isinstance(data, dict) and _json_is_mvba(data)
    if kind == "yaml":
        from mvba.errors import MvbaError
        from mvba.rig import Rig

        try:
            Rig.load(path)
        except MvbaError:
            return False
        return True
    if kind in _NPZ_MEMBERS:
        try:
            with zipfile.ZipFile(path) as z:
                names = set(z.namelist())
        except (OSError, zipfile.BadZipFile, ValueError):
            return False
        return _NPZ_MEMBERS[kind] <= names
    return False


def _json_is_mvba(data: dict) -> bool:
    fmt = data.get("format")
    return ((isinstance(fmt, str) and fmt.startswith("mvba")) or data.get("written_by") == "mvba"
            or {"summary", "config", "target", "cameras"} <= data.keys()   # calibration report
            or {"summary", "run_fingerprint"} <= data.keys())              # track report


def file_kind(path: str | Path) -> str:
    """The sniffing kind of an output file, from its name (export formats, tracks, plots)."""
    name = Path(path).name.lower()
    if name == "tracks.npz":
        return "tracks"
    for ext, kind in ((".ply", "ply"), (".json", "json"), (".png", "png"), (".yaml", "yaml"),
                      (".yml", "yaml"), (".npz", "tracks")):
        if name.endswith(ext):
            return kind
    return "tum"


def reuse_existing(path: str | Path, kind: str, fp: dict, overwrite: bool) -> bool:
    """Whether a stage may return the existing output `path` of `kind` instead of running.

    True: a complete output made with fingerprint `fp` and not `overwrite`. False: nothing
    there, or `overwrite` (the output is recomputed; why is logged). `OutputError` (one line)
    when `path` is not an mvba output of `kind` (never replaced), or, without `overwrite`,
    when it cannot be reused (the reason, and "pass --overwrite").
    """
    path = Path(path)
    if not os.path.lexists(path):
        return False
    check_replaceable(path, kind)
    return _reuse_decision(path, reuse_problem(path, kind, fp), overwrite, "output")


def _reuse_decision(path: Path, why: str | None, overwrite: bool, what: str) -> bool:
    """True (reuse `path`) when there is no reason `why` against it and not `overwrite`;
    False with `overwrite` (the reason logged); else the `OutputError` naming the reason."""
    if overwrite:
        if why is not None:
            logger.info("%s: recomputed (%s)", path, why)
        return False
    if why is None:
        return True
    raise OutputError(f"{path}: existing {what} not reused ({why}); pass --overwrite to "
                      "recompute it or choose another output path")


def folder_fingerprint(folder: str | Path, suffixes: tuple[str, ...] = ()) -> dict:
    """A fingerprint entry of every file under `folder` (recursively; only `suffixes` when
    given): {relative path: [size, sha256]} hashed into one SHA-256."""
    folder = Path(folder)
    h = hashlib.sha256()
    n = 0
    for p in sorted(folder.rglob("*")):
        if not p.is_file() or (suffixes and not p.name.lower().endswith(suffixes)):
            continue
        rel = p.relative_to(folder).as_posix()
        h.update(f"{rel}\0{p.stat().st_size}\0{file_sha256(p)}\n".encode("utf-8"))
        n += 1
    return {"path": str(folder), "files": n, "sha256": h.hexdigest()}


def check_unit_replaceable(folder: str | Path, names: list[str]) -> None:
    """`OutputError` when an entry `names` of a unit published into `folder` (`publish`)
    exists and is not what mvba writes under that name."""
    for n in names:
        p = Path(folder) / n
        if os.path.lexists(p):
            check_replaceable(p, file_kind(p))


def calibration_reusable(rig_path: Path, report_path: Path, fp: dict, overwrite: bool) -> bool:
    """`reuse_existing` for the unit of `mvba calibrate` (rig.yaml + its report beside it,
    whose "fingerprint" key records the inputs)."""
    check_replaceable(rig_path, "yaml")
    return recorded_reusable(rig_path, report_path, fp, overwrite, "calibration")


def recorded_reusable(path: Path, record: Path, fp: dict, overwrite: bool, what: str) -> bool:
    """`reuse_existing` for an output `path` whose fingerprint is the "fingerprint" key of the
    JSON file `record` (calibration_report.json, comparison.json); `what` names it in the
    refusal ("existing WHAT not reused (...)")."""
    why = None
    try:
        data = json.loads(record.read_text(encoding="utf-8"))
        old = data.get("fingerprint") if isinstance(data, dict) else None
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        old, why = None, f"{record.name} is missing or damaged"
    if why is None:
        changes = fingerprint_changes(old, fp)
        why = "its inputs differ: " + ", ".join(changes) if changes else None
    return _reuse_decision(path, why, overwrite, what)
