"""The tracks file: every observation of every track, written by `mvba track`, read by reconstruct.

Format (`tracks.npz`, version 1; numpy's npz, no pickles), one row per observation:

| key | shape, dtype | meaning |
| --- | --- | --- |
| `format` | () str | `"mvba-tracks"` |
| `version` | () int | `TRACKS_VERSION` |
| `frame` | (N,) int32 | frame-set index (0-based, row of `frame_names`) |
| `camera` | (N,) int16 | camera index in the rig (row of `camera_names`) |
| `track_id` | (N,) int64 | multi-camera track id: stereo-associated features share one id |
| `pixel` | (N, 2) float32 | measured pixel, mvba convention (centre of top-left pixel = 0,0) |
| `ray` | (N, 3) float32 | unit ray in the camera frame (from the rig's camera model) |
| `quality` | (N,) float32 | KLT/NCC quality in [0, 1] (1 best) |
| `camera_names` | (C,) str | names of the rig's cameras, in rig order |
| `frame_names` | (F,) str | image stem of each frame set (e.g. `000042`) |
| `timestamps` | (F,) float64 | seconds (frame index / rate when the sequence has none) |
| `rig_fingerprint` | () str | `rig_fingerprint(rig)`: which rig the rays were computed with |
| `frame_status` | (F, C) int8 | 0 ok, 1 image missing/unreadable, 2 image dark/textureless |
| `stats_json` | () str | per-frame statistics and run parameters as JSON |

Rows are sorted by (frame, camera, track_id).

`stats_json` of `mvba track` (additions keep version 1: readers ignore keys they do not know)
holds `per_frame`, `summary`, `config`, `image_sizes`, ... (docs/tracking.md) and `gaps`, a list
sorted by frame of records `{frame, camera, status, reason}`: `camera` names the camera of a
missing/unreadable (status 1) or dark/textureless (status 2) image; `camera` None with
`kind: "time_gap"` marks a frame set recorded after a hole in the timestamps (frame sets never
recorded: step `dt_s` > 1.5 x the median step `expected_dt_s`, about `missing_frame_sets`
missing); its images are fine and its `frame_status` stays 0.

Writers: `Tracks.save(path)` (everything in memory) or `write_tracks_streaming(path, chunks,
...)`, which writes the identical file from row chunks on disk without holding all rows at once
(used by `mvba track` so that memory stays flat with the sequence length).
"""
from __future__ import annotations

import errno
import hashlib
import io
import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mvba.errors import DiskFullError, InputError

TRACKS_FORMAT = "mvba-tracks"
TRACKS_VERSION = 1

FRAME_OK, FRAME_MISSING, FRAME_DARK = 0, 1, 2

#: per-observation columns and their on-disk dtypes / trailing shapes
ROW_COLUMNS = {"frame": (np.int32, ()), "camera": (np.int16, ()), "track_id": (np.int64, ()),
               "pixel": (np.float32, (2,)), "ray": (np.float32, (3,)),
               "quality": (np.float32, ())}


def rig_fingerprint(rig) -> str:
    """A short hash of everything in the rig that rays depend on (models, params, poses)."""
    h = hashlib.sha256()
    for c in rig.cameras:
        h.update(c.name.encode())
        h.update(c.camera.model_name.encode())
        h.update(np.asarray([c.camera.width, c.camera.height], np.int64).tobytes())
        h.update(np.round(np.asarray(c.camera.params, float), 9).tobytes())
        h.update(np.round(np.asarray(c.cam_from_rig.rotation_wxyz, float), 9).tobytes())
        h.update(np.round(np.asarray(c.cam_from_rig.translation, float), 9).tobytes())
    return h.hexdigest()[:16]


@dataclass
class Tracks:
    """All observations; arrays of equal length N (see the module docstring for the format)."""
    frame: np.ndarray
    camera: np.ndarray
    track_id: np.ndarray
    pixel: np.ndarray
    ray: np.ndarray
    quality: np.ndarray
    camera_names: list[str]
    frame_names: list[str]
    timestamps: np.ndarray
    rig_fingerprint: str
    frame_status: np.ndarray | None = None
    stats: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.frame)
        self.frame = np.asarray(self.frame, np.int32)
        self.camera = np.asarray(self.camera, np.int16)
        self.track_id = np.asarray(self.track_id, np.int64)
        self.pixel = np.asarray(self.pixel, np.float32).reshape(n, 2)
        self.ray = np.asarray(self.ray, np.float32).reshape(n, 3)
        self.quality = np.asarray(self.quality, np.float32).reshape(n)
        self.timestamps = np.asarray(self.timestamps, np.float64)
        if self.frame_status is None:
            self.frame_status = np.zeros((len(self.frame_names), len(self.camera_names)), np.int8)
        self.frame_status = np.asarray(self.frame_status, np.int8)
        for name in ("camera", "track_id", "pixel", "ray", "quality"):
            if len(getattr(self, name)) != n:
                raise InputError(f"tracks: '{name}' has {len(getattr(self, name))} rows, "
                                 f"'frame' has {n}")

    def __len__(self) -> int:
        return len(self.frame)

    @property
    def num_frames(self) -> int:
        return len(self.frame_names)

    def sorted(self) -> "Tracks":
        """Rows sorted by (frame, camera, track_id)."""
        order = np.lexsort((self.track_id, self.camera, self.frame))
        return self.select(order)

    def select(self, rows: np.ndarray) -> "Tracks":
        """A Tracks with only `rows` (index or boolean mask) kept; metadata shared."""
        return Tracks(self.frame[rows], self.camera[rows], self.track_id[rows],
                      self.pixel[rows], self.ray[rows], self.quality[rows],
                      list(self.camera_names), list(self.frame_names), self.timestamps,
                      self.rig_fingerprint, self.frame_status, dict(self.stats))

    def frame_slices(self) -> np.ndarray:
        """(F+1,) row offsets: rows of frame f are [off[f], off[f+1]) (requires sorted rows)."""
        return np.searchsorted(self.frame, np.arange(self.num_frames + 1), side="left")

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.savez_compressed(
            buf, format=np.array(TRACKS_FORMAT), version=np.array(TRACKS_VERSION),
            frame=self.frame, camera=self.camera, track_id=self.track_id, pixel=self.pixel,
            ray=self.ray, quality=self.quality, camera_names=np.array(self.camera_names, dtype=str),
            frame_names=np.array(self.frame_names, dtype=str), timestamps=self.timestamps,
            rig_fingerprint=np.array(self.rig_fingerprint), frame_status=self.frame_status,
            stats_json=np.array(json.dumps(self.stats)))
        return buf.getvalue()

    def save(self, path: str | Path) -> Path:
        """Write atomically (never a half-written tracks file)."""
        from mvba.io.atomic import atomic_write_bytes

        return atomic_write_bytes(path, self.to_bytes())


def read_npz(path: Path, what: str, rerun: str) -> dict[str, np.ndarray]:
    """Every array of an `.npz` archive (no pickles); any damage is an `InputError`.

    `what` names the file kind ("tracks file"), `rerun` says what to do ("re-run `mvba track`").
    """
    with open(path, "rb") as f:
        head = f.read(6)
    if head[:4] not in (b"PK\x03\x04", b"PK\x05\x06"):  # zip local header / empty archive
        found = ("an empty file" if not head else "a single .npy array"
                 if head == b"\x93NUMPY" else f"a file starting with {head!r}")
        raise InputError(f"{path}: expected a {what} (an .npz archive), found {found}; {rerun}")
    from mvba.io.validate import check_npz_sizes

    check_npz_sizes(path, what, rerun)     # a zip bomb or a lying .npy header: before loading
    try:  # our own handle: numpy leaks it when the archive is damaged
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - only the archive is read here: any failure
        # (truncation, CRC/zlib errors, pickled object arrays, bad .npy headers) means damage
        brief = (str(e).splitlines() or [""])[0][:120] or "no details"
        raise InputError(f"{path}: damaged {what} ({type(e).__name__}: {brief}); {rerun}") \
            from None


def _kind_name(kinds: str) -> str:
    return {"iu": "an integer", "iuf": "a numeric", "U": "a string"}[kinds]


def npz_field(data: dict, key: str, kinds: str, shape: tuple, path: Path, rerun: str) -> np.ndarray:
    """`data[key]` checked for dtype kind and shape (None in `shape`: any length)."""
    a = data[key]
    if a.dtype.kind not in kinds or len(a.shape) != len(shape) or any(
            want is not None and got != want for got, want in zip(a.shape, shape)):
        want = "(" + ", ".join("n" if d is None else str(d) for d in shape) + \
            ("," if len(shape) == 1 else "") + ")"
        raise InputError(f"{path}: '{key}' must be {_kind_name(kinds)} array of shape {want}, "
                         f"found {a.dtype} of shape {a.shape}; {rerun}")
    return a


def in_range(a: np.ndarray, lo: int, hi: int) -> bool:
    return a.size == 0 or (int(a.min()) >= lo and int(a.max()) < hi)


def check_npz_header(data: dict, path: Path, fmt_name: str, version_expected: int, kind: str,
                     stage: str, what_to_pass: str, version_label: str | None = None) -> None:
    """`InputError` unless `data` has `format == fmt_name` and `version == version_expected`.

    Messages: "not an mvba {kind} ...; pass {what_to_pass}" and "{version_label} version N, ...;
    re-run `{stage}`" (`version_label` defaults to `kind`).
    """
    fmt = data.get("format")
    if fmt is None or fmt.shape != () or fmt.dtype.kind != "U" or str(fmt) != fmt_name:
        found = "no format key" if fmt is None else f"format {str(fmt)[:40]!r}"
        raise InputError(f"{path}: not an mvba {kind} (expected format {fmt_name!r}, "
                         f"found {found}); pass {what_to_pass}")
    v = data.get("version")
    version = int(v) if v is not None and v.shape == () and v.dtype.kind in "iu" else None
    if version != version_expected:
        found = version if version is not None else "none" if v is None else \
            repr(v.tolist())[:40] if v.size <= 4 else f"{v.dtype} {v.shape}"
        raise InputError(f"{path}: {version_label or kind} version {found}, this mvba reads "
                         f"version {version_expected}; re-run `{stage}` with this version")


def load_tracks(path: str | Path) -> Tracks:
    """Read a tracks file (a `tracks.npz`, or a folder containing one); `InputError` if invalid."""
    path = Path(path)
    if path.is_dir():
        path = path / "tracks.npz"
    if not path.is_file():
        raise InputError(f"{path}: tracks file not found; run `mvba track` first "
                         "(it writes <out>/tracks.npz)")
    rerun = "re-run `mvba track`"
    data = read_npz(path, "tracks file", rerun)
    check_npz_header(data, path, TRACKS_FORMAT, TRACKS_VERSION, "tracks file", "mvba track",
                     "the tracks.npz written by `mvba track`")
    required = ("frame", "camera", "track_id", "pixel", "ray", "quality", "camera_names",
                "frame_names", "timestamps", "rig_fingerprint")
    missing = [k for k in required if k not in data]
    if missing:
        raise InputError(f"{path}: tracks file lacks {', '.join(missing)}; re-run `mvba track`")
    n = len(npz_field(data, "frame", "iu", (None,), path, rerun))
    camera_names = [str(s) for s in npz_field(data, "camera_names", "U", (None,), path, rerun)]
    frame_names = [str(s) for s in npz_field(data, "frame_names", "U", (None,), path, rerun)]
    F, C = len(frame_names), len(camera_names)
    cols = {k: npz_field(data, k, kinds, shape, path, rerun) for k, kinds, shape in [
        ("frame", "iu", (n,)), ("camera", "iu", (n,)), ("track_id", "iu", (n,)),
        ("pixel", "iuf", (n, 2)), ("ray", "iuf", (n, 3)), ("quality", "iuf", (n,)),
        ("timestamps", "iuf", (F,)), ("rig_fingerprint", "U", ())]}
    if not in_range(cols["frame"], 0, F) or not in_range(cols["camera"], 0, C):
        raise InputError(f"{path}: frame or camera index out of range (expected frame in "
                         f"[0, {F}), camera in [0, {C})); re-run `mvba track`")
    if not in_range(cols["track_id"], -2 ** 63, 2 ** 63):
        raise InputError(f"{path}: track ids beyond the int64 range; re-run `mvba track`")
    if not (np.all(np.isfinite(cols["pixel"])) and np.all(np.isfinite(cols["ray"]))):
        raise InputError(f"{path}: tracks file holds non-finite pixels or rays; {rerun}")
    _check_rows(cols, path, rerun)
    status = None
    if "frame_status" in data:
        status = npz_field(data, "frame_status", "iu", (F, C), path, rerun)
        if not in_range(status, 0, 128):
            raise InputError(f"{path}: frame_status values must be in 0..127; {rerun}")
    stats = {}
    if "stats_json" in data:
        try:
            stats = json.loads(str(npz_field(data, "stats_json", "U", (), path, rerun)))
        except ValueError as e:
            raise InputError(f"{path}: stats_json is not valid JSON ({e}); {rerun}") from None
        if not isinstance(stats, dict):
            raise InputError(f"{path}: stats_json must hold a JSON object, found "
                             f"{type(stats).__name__}; {rerun}")
    return Tracks(cols["frame"], cols["camera"], cols["track_id"], cols["pixel"], cols["ray"],
                  cols["quality"], camera_names, frame_names, cols["timestamps"],
                  str(cols["rig_fingerprint"]), status, stats)


def _check_rows(cols: dict, path: Path, rerun: str) -> None:
    """Values of the tracks columns: timestamps finite and increasing, unit rays, qualities in
    [0, 1], no observation twice (issue 14)."""
    from mvba.io.validate import (check_quality, check_timestamps, check_unique_observations,
                                  check_unit_rays)

    check_timestamps(np.asarray(cols["timestamps"], float), path, "tracks file", rerun)
    check_unit_rays(cols["ray"], path, rerun)
    check_quality(cols["quality"], path, rerun)
    check_unique_observations(cols["frame"], cols["camera"], cols["track_id"], path, rerun)


def check_tracks_match_rig(tracks: Tracks, rig, source: str = "tracks") -> bool:
    """`InputError` when the tracks belong to another rig (other cameras or image sizes).

    Returns True when the rays were computed with exactly this calibration; False when only the
    calibration differs (then the caller recomputes rays from the pixels with `rig`).
    """
    if list(tracks.camera_names) != rig.names:
        raise InputError(f"{source}: tracks are for cameras {tracks.camera_names}, the rig has "
                         f"{rig.names}; pass the rig.yaml the tracks were made with")
    sizes = tracks.stats.get("image_sizes")
    if sizes is not None:
        rig_sizes = [[c.camera.width, c.camera.height] for c in rig.cameras]
        if not isinstance(sizes, (list, tuple)) or not all(
                isinstance(s, (list, tuple)) for s in sizes):
            raise InputError(f"{source}: stats 'image_sizes' must be a list of [width, height], "
                             f"found {str(sizes)[:60]}; re-run `mvba track`")
        if [list(s) for s in sizes] != rig_sizes:
            raise InputError(f"{source}: tracks were made on images of sizes {sizes}, the rig's "
                             f"cameras are {rig_sizes}; pass the matching rig.yaml")
    return tracks.rig_fingerprint == rig_fingerprint(rig)


def _metadata_arrays(camera_names, frame_names, timestamps, rig_fingerprint, frame_status,
                     stats) -> dict:
    F, C = len(frame_names), len(camera_names)
    status = np.zeros((F, C), np.int8) if frame_status is None else \
        np.asarray(frame_status, np.int8)
    return {"format": np.array(TRACKS_FORMAT), "version": np.array(TRACKS_VERSION),
            "camera_names": np.array(list(camera_names), dtype=str),
            "frame_names": np.array(list(frame_names), dtype=str),
            "timestamps": np.asarray(timestamps, np.float64),
            "rig_fingerprint": np.array(rig_fingerprint), "frame_status": status,
            "stats_json": np.array(json.dumps(stats))}


def write_tracks_streaming(path: str | Path, chunks, camera_names, frame_names, timestamps,
                           rig_fingerprint: str, frame_status=None, stats=None) -> Path:
    """Write a tracks file (same format as `Tracks.save`) from row chunks, atomically.

    `chunks` is a sequence of `.npz` paths or mappings, each holding the `ROW_COLUMNS` arrays of
    consecutive rows (already in (frame, camera, track_id) order). Only one column of one chunk
    is in memory at a time.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    def column(chunk, key):
        if isinstance(chunk, (str, Path)):
            with np.load(chunk, allow_pickle=False) as z:
                return z[key]
        return chunk[key]

    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
            for key, arr in _metadata_arrays(camera_names, frame_names, timestamps,
                                             rig_fingerprint, frame_status,
                                             stats or {}).items():
                with zf.open(f"{key}.npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.asanyarray(arr), allow_pickle=False)
            lengths = None
            for key, (dtype, tail) in ROW_COLUMNS.items():
                parts_len = [len(column(c, key)) for c in chunks]
                if lengths is None:
                    lengths = parts_len
                elif parts_len != lengths:
                    raise InputError(f"{path}: chunk columns of different lengths ({key})")
                header = {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)),
                          "fortran_order": False, "shape": (int(sum(lengths)),) + tail}
                with zf.open(f"{key}.npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array_header_2_0(f, header)
                    for c in chunks:
                        a = np.ascontiguousarray(column(c, key), dtype=dtype)
                        f.write(a.reshape((len(a),) + tail).tobytes())
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
            raise DiskFullError(path) from None
        raise
    return path
