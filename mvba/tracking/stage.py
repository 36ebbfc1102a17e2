"""The `mvba track` stage: sequence + rig -> `<out>/tracks.npz` (resumable, bounded memory).

    track(config, sequence_dir, rig_path, out_dir, overwrite=False, progress=None) -> Path

Streaming: images are read a few frame sets ahead by a background thread and dropped after use.
With `processes` > 1 and a rig that splits at its stereo pairs, the tracking runs in worker
processes (`mvba.tracking.parallel`, same result) up to `lookahead` frame sets ahead of this
loop, and every worker reads and decodes its own cameras' images (its own reader thread,
checked by `read_frame_set` as here): this process decodes none and sends frame numbers only.
Finished observations are appended to numbered chunk files in `<out>/.tracks.partial/`; every
`checkpoint_every` frame sets the tracker's state (live features, last images, look-back window,
statistics so far) is written there too, atomically and after the chunks it refers to. A re-run
with the same inputs and settings continues after the last checkpoint (`overwrite=True` starts
over); at the end the chunks are streamed into `tracks.npz` (atomic) and the partial folder is
removed. A finished `tracks.npz` made with the same inputs and settings is not recomputed.
"""
from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvba.config import load_config, to_dict
from mvba.errors import InputError, OutputError
from mvba.io.atomic import atomic_write_bytes, atomic_write_text, output_lock
from mvba.io.images import open_sequence
from mvba.io.manifest import check_replaceable, file_kind
from mvba.rig import Rig
from mvba.tracking.config import TrackConfig, resolve_image_blur
from mvba.tracking.parallel import ProcessRigTracker, read_frame_set, split_rig
from mvba.tracking.store import (FRAME_MISSING, FRAME_OK, ROW_COLUMNS, load_tracks,
                                 rig_fingerprint, write_tracks_streaming)
from mvba.tracking.tracker import STAT_KEYS, RigTracker

logger = logging.getLogger(__name__)

PARTIAL = ".tracks.partial"
_MAX_GAP_RECORDS = 2000
# settings that do not change the result (excluded from the run fingerprint)
_NEUTRAL_KEYS = ("threads", "processes", "checkpoint_every", "preview_every")


def make_tracker(cfg: TrackConfig, rig, parallel: bool = True):
    """The tracker of a rig: `ProcessRigTracker` when `parallel`, `cfg.processes` > 1 and the
    rig splits at its stereo pairs into more than one part, else `RigTracker` in this process
    (with `cfg.threads` threads). Both give the same result."""
    cfg = resolve_image_blur(cfg, rig)
    R, t = rig.cam_from_rig_arrays()
    cams = [c.camera for c in rig.cameras]
    if parallel and cfg.processes > 1 and \
            len(split_rig(len(rig), rig.stereo_pairs, cfg.processes)) > 1:
        return ProcessRigTracker(cams, R, t, rig.stereo_pairs, cfg, seed=cfg.seed,
                                 processes=cfg.processes, camera_names=rig.names)
    return RigTracker(cams, R, t, rig.stereo_pairs, cfg, seed=cfg.seed)


def run_fingerprint(cfg: TrackConfig, rig, camera_names, frame_names,
                    content_stamp: list | None = None) -> str:
    """Hash of everything the tracks depend on: settings, rig, cameras, frame names and the
    images' names, sizes and modification times and the timestamps (`Sequence.content_stamp`)."""
    d = to_dict(cfg)
    for k in _NEUTRAL_KEYS:
        d.pop(k, None)
    h = hashlib.sha256()
    h.update(json.dumps(d, sort_keys=True).encode())
    h.update(rig_fingerprint(rig).encode())
    h.update(json.dumps([list(camera_names), list(frame_names)]).encode())
    if content_stamp is not None:
        h.update(json.dumps(content_stamp).encode())
    return h.hexdigest()[:16]


class _Partial:
    """The resumable partial output: chunk files + state checkpoint."""

    def __init__(self, folder: Path):
        self.folder = folder

    def chunk_path(self, i: int) -> Path:
        return self.folder / f"chunk_{i:06d}.npz"

    def write_chunk(self, i: int, rows: dict) -> None:
        import io

        buf = io.BytesIO()
        np.savez(buf, **{k: rows[k] for k in ROW_COLUMNS})
        atomic_write_bytes(self.chunk_path(i), buf.getvalue())

    def write_state(self, arrays: dict, meta: dict) -> None:
        import io

        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write_bytes(self.folder / "state.npz", buf.getvalue())
        atomic_write_text(self.folder / "state.json", json.dumps(meta))

    def read(self, fingerprint: str):
        """(meta, arrays) of a usable checkpoint, else None."""
        if not (self.folder / "state.json").is_file():
            return None
        try:
            meta = json.loads((self.folder / "state.json").read_text())
            if not isinstance(meta, dict) or not all(     # issue 14 hook (safety): `[]` etc.
                    isinstance(meta.get(k), t) for k, t in (
                        ("next_frame", int), ("chunks", int), ("serial", int),
                        ("per_frame", dict), ("gaps", list), ("status", list))):
                raise ValueError("state.json is not a checkpoint of `mvba track`")
            if meta.get("fingerprint") != fingerprint:
                logger.warning("%s: checkpoint of another run (inputs or settings changed); "
                               "starting over", self.folder)
                return None
            with np.load(self.folder / "state.npz", allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            if int(arrays.get("_state_serial", -1)) != int(meta.get("serial", -2)):
                logger.warning("%s: checkpoint files do not belong together; starting over",
                               self.folder)
                return None
            for i in range(int(meta["chunks"])):
                if not self.chunk_path(i).is_file():
                    logger.warning("%s: chunk %d missing; starting over", self.folder, i)
                    return None
        except (OSError, ValueError, KeyError, TypeError) as e:
            logger.warning("%s: unreadable checkpoint (%s); starting over", self.folder, e)
            return None
        return meta, arrays


def track(config, sequence_dir: str | Path, rig_path: str | Path | None, out_dir: str | Path,
          overwrite: bool = False, progress=None, preview_dir: str | Path | None = None,
          max_frames: int | None = None) -> Path:
    """Track features through a sequence and write `<out_dir>/tracks.npz`; returns its path.

    `config` is a `TrackConfig`, a YAML path, a mapping or None (defaults). `rig_path` None means
    `<sequence_dir>/rig.yaml`. `preview_dir` gets PNG pictures of tracks and associations every
    `preview_every` frame sets. `max_frames` stops after that many frame sets and leaves the
    resumable partial output instead of `tracks.npz` (for tests and benchmarks of resuming).
    """
    cfg = config if isinstance(config, TrackConfig) else load_config(TrackConfig, config)
    sequence_dir = Path(sequence_dir)
    rig_path = Path(rig_path) if rig_path is not None else sequence_dir / "rig.yaml"
    if not rig_path.is_file():
        raise InputError(f"{rig_path}: rig file not found; pass --rig PATH (a rig.yaml from "
                         "`mvba calibrate` or `mvba simulate`)")
    rig = Rig.load(rig_path)
    cfg = resolve_image_blur(cfg, rig)
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(f"{out_dir}: exists and is not a folder; choose an output folder")
    seq = open_sequence(sequence_dir, rig.names, frame_rate=cfg.frame_rate,
                        allow_missing_frames=cfg.allow_missing_frames,
                        bag_topics=cfg.bag_topics, bag_sync_tolerance=cfg.bag_sync_tolerance)
    fp = run_fingerprint(cfg, rig, rig.names, seq.frame_names, seq.content_stamp())
    out_path = out_dir / "tracks.npz"

    for own in (out_path, out_dir / "track_report.json"):   # issue 14 hook (safety): never
        check_replaceable(own, file_kind(own))              # replace what mvba did not write
    if out_path.exists() and not overwrite:
        try:
            old = load_tracks(out_path)
            same = old.stats.get("run_fingerprint") == fp
        except InputError:
            same = False
        if same:
            logger.info("%s: tracks of this sequence and settings exist; skipped (pass "
                        "--overwrite to recompute)", out_path)
            return out_path
        raise OutputError(f"{out_path}: exists (made from other inputs or settings); pass "
                          "--overwrite to replace it or choose another --out")

    # --- issue 14 hook (safety): one writer per --out (a second run fails at once instead of
    # writing into the same .tracks.partial)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{out_dir}: cannot create the output folder ({e.strerror}); "
                          "choose a writable --out") from None
    with output_lock(out_path):
        return _track_locked(cfg, sequence_dir, rig, seq, fp, out_dir, overwrite, progress,
                             preview_dir, max_frames)


@dataclass
class _RunState:
    """What a track run carries from frame set to frame set (and into a checkpoint)."""
    per_frame: dict
    status: np.ndarray              # (F, C) int8 frame status per camera
    gaps: list
    start: int = 0                  # first frame set of this run (> 0 when resumed)
    n_chunks: int = 0               # committed row chunks in the partial folder
    serial: int = 0                 # checkpoint counter
    elapsed: float = 0.0            # tracking seconds of the earlier runs


def _open_partial(out_dir: Path, overwrite: bool) -> _Partial:
    """The resumable partial folder (emptied first with `overwrite`)."""
    partial = _Partial(out_dir / PARTIAL)
    if overwrite and partial.folder.exists():
        shutil.rmtree(partial.folder)
    try:
        partial.folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{out_dir}: cannot create the output folder ({e.strerror}); "
                          "choose a writable --out") from None
    return partial


def _start_state(partial: _Partial, fp: dict, seq, C: int, sequence_dir):
    """(run state, the checkpoint resumed or None): a fresh state, or the one of an earlier
    run of the same inputs; chunks of a later checkpoint than the state are removed."""
    F = len(seq)
    st = _RunState({k: [] for k in STAT_KEYS + ("model",)}, np.zeros((F, C), np.int8), [])
    resumed = partial.read(fp)
    if resumed is not None:
        meta = resumed[0]
        st.start, st.n_chunks = int(meta["next_frame"]), int(meta["chunks"])
        st.serial, st.per_frame, st.gaps = int(meta["serial"]), meta["per_frame"], meta["gaps"]
        st.elapsed = float(meta.get("seconds", 0.0))
        st.status[:st.start] = np.asarray(meta["status"], np.int8).reshape(st.start, C)
        logger.info("resuming %s at frame set %d of %d", sequence_dir, st.start, F)
    for stale in sorted(partial.folder.glob("chunk_*.npz")):
        if int(stale.stem.split("_")[1]) >= st.n_chunks:
            stale.unlink()
    if st.start == 0:
        st.gaps.extend(time_gaps(seq.timestamps))
        for g in st.gaps:
            logger.warning("frame set %d: %s", g["frame"], g["reason"])
    return st, resumed


def _write_result(cfg, rig, seq, fp, tracker, partial: _Partial, st: _RunState, sizes,
                  out_path: Path) -> dict:
    """tracks.npz from the committed chunks and the tracker's last rows; returns its stats."""
    rows = tracker.pop_committed()
    chunks: list = [partial.chunk_path(k) for k in range(st.n_chunks)]
    if rows is not None:
        chunks.append(rows)
    seen = np.zeros(max(tracker.next_id, 1), bool)
    n_obs = 0
    for ch in chunks:
        ids = _column(ch, "track_id")
        seen[ids] = True
        n_obs += len(ids)
    stats = _summary(cfg, rig, st.per_frame, st.status, st.gaps, sizes, tracker, fp,
                     st.elapsed, len(seq))
    stats["summary"]["tracks"] = int(seen.sum())
    stats["summary"]["observations"] = int(n_obs)
    write_tracks_streaming(out_path, chunks, rig.names, seq.frame_names, seq.timestamps,
                           rig_fingerprint(rig), st.status, stats)
    return stats


def _checkpoint(st: _RunState, partial: _Partial, tracker, fp: dict, next_frame: int,
                t_start: float) -> None:
    """Commit the tracker's finished rows as a chunk and save its state (resumable here)."""
    rows = tracker.pop_committed()
    if rows is not None:
        partial.write_chunk(st.n_chunks, rows)
        st.n_chunks += 1
    st.serial += 1
    arrays = tracker.state_dict()
    arrays["_state_serial"] = np.array(st.serial)
    partial.write_state(arrays, {
        "fingerprint": fp, "next_frame": next_frame, "chunks": st.n_chunks,
        "serial": st.serial, "per_frame": st.per_frame, "gaps": st.gaps,
        "status": st.status[:next_frame].tolist(),
        "seconds": st.elapsed + (time.perf_counter() - t_start)})


def _collect(st: _RunState, pending: deque, tracker, rig, cfg, preview) -> None:
    """Record the statistics of the oldest submitted frame set (in frame order)."""
    i, images, missing = pending.popleft()
    out = tracker.collect()
    if missing is None:          # read by the workers: their problems come back with out
        missing = _missing_records(i, rig.names, out["read_problem"])
    for g in missing:
        if len(st.gaps) < _MAX_GAP_RECORDS:
            st.gaps.append(g)
    st.status[i] = out["status"]
    for k in st.per_frame:
        st.per_frame[k].append(out[k])
    for c in range(len(rig)):
        if out["status"][c] not in (FRAME_OK, FRAME_MISSING) and \
                len(st.gaps) < _MAX_GAP_RECORDS:
            st.gaps.append({"frame": i, "camera": rig.names[c], "status": int(out["status"][c]),
                            "reason": out["image_check"][c]})
    if preview is not None and i % cfg.preview_every == 0:
        preview.write(i, images)


def _feed(cfg, rig, seq, st: _RunState, partial: _Partial, tracker, fp: dict, frames,
          in_workers: bool, stop: int, sizes, preview, t_start: float) -> None:
    """Submit the frame sets of `frames` up to `stop` to the tracker, collect their results in
    order (at most `tracker.lookahead` in flight) and checkpoint every `checkpoint_every`."""
    F = len(seq)
    pending: deque = deque()             # frame sets submitted to the tracker, not yet collected
    seen_size = [st.start > 0] * len(rig)
    for item in frames:
        if in_workers:
            i = item
            if i >= stop:
                break
            tracker.submit_next(i)
            pending.append((i, None, None))
        else:
            i, cam_frames = item
            if i >= stop:
                break
            images, problems, fatal = read_frame_set(cam_frames, rig.names, sizes,
                                                     seen_size, seq.frame_names[i])
            if fatal is not None:
                raise fatal[1]
            tracker.submit(i, images)
            pending.append((i, images if preview is not None else None,
                            _missing_records(i, rig.names, problems)))
        while len(pending) > tracker.lookahead:
            _collect(st, pending, tracker, rig, cfg, preview)
        if (i + 1) % cfg.checkpoint_every == 0 and i + 1 < F:
            while pending:
                _collect(st, pending, tracker, rig, cfg, preview)
            _checkpoint(st, partial, tracker, fp, i + 1, t_start)
    while pending:
        _collect(st, pending, tracker, rig, cfg, preview)


def _track_locked(cfg, sequence_dir, rig, seq, fp, out_dir, overwrite, progress, preview_dir,
                  max_frames) -> Path:
    """The body of `track` once the inputs are checked and the output is locked."""
    F, C = len(seq), len(rig)
    partial = _open_partial(out_dir, overwrite)
    st, resumed = _start_state(partial, fp, seq, C, sequence_dir)
    sizes = [[c.camera.width, c.camera.height] for c in rig.cameras]
    stop = F if max_frames is None else min(F, st.start + max_frames)
    # the tracker (worker processes, if any) starts before any image reader thread
    tracker = make_tracker(cfg, rig, parallel=preview_dir is None)
    in_workers = isinstance(tracker, ProcessRigTracker)
    frames = it = preview = None
    try:
        if resumed is not None:
            tracker.load_state_dict(resumed[1])
        if preview_dir is not None:
            from mvba.tracking.preview import PreviewWriter

            preview = PreviewWriter(Path(preview_dir), rig, tracker)
        t_start = time.perf_counter()
        if in_workers:               # every worker decodes the images of its own cameras
            tracker.read_from(seq, st.start, sizes)
            frames = range(st.start, F)
        else:                        # one reader thread of this process decodes them all
            frames = seq.frames(st.start)
        it = progress(frames, total=F - st.start, desc="track") if progress else frames
        _feed(cfg, rig, seq, st, partial, tracker, fp, it, in_workers, stop, sizes, preview,
              t_start)
        if stop < F:
            _checkpoint(st, partial, tracker, fp, stop, t_start)
            logger.info("stopped after frame set %d of %d (partial output kept)", stop, F)
            return partial.folder
        tracker.flush()
        st.elapsed += time.perf_counter() - t_start
        stats = _write_result(cfg, rig, seq, fp, tracker, partial, st, sizes,
                              out_dir / "tracks.npz")
    finally:
        if it is not frames and hasattr(it, "close"):
            it.close()
        if hasattr(frames, "close"):
            frames.close()
        tracker.close()
    shutil.rmtree(partial.folder, ignore_errors=True)
    atomic_write_text(out_dir / "track_report.json", json.dumps(
        {k: stats[k] for k in ("summary", "image_sizes", "run_fingerprint")}, indent=2))
    return out_dir / "tracks.npz"


def _missing_records(i: int, names: list[str], problems: list) -> list[dict]:
    """Gap records (`stats['gaps']`) of frame set i's missing images; logs each problem."""
    out = []
    for c, problem in enumerate(problems):
        if problem is not None:
            logger.warning("frame set %d: %s", i, problem)
            out.append({"frame": i, "camera": names[c], "status": FRAME_MISSING,
                        "reason": problem})
    return out


#: a frame set whose time step exceeds this multiple of the median step follows a time gap
TIME_GAP_FACTOR = 1.5


def time_gaps(timestamps) -> list[dict]:
    """Gap records (see `store.py`, `stats['gaps']`) for frame sets after a hole in time.

    timestamps (F,) s, strictly increasing. A frame set i whose step `t[i] - t[i-1]` exceeds
    `TIME_GAP_FACTOR` times the median step follows frame sets that were never recorded (dropped
    by the camera or the recorder): one record with `camera` None (all cameras), `status`
    FRAME_MISSING, the step `dt_s`, the median `expected_dt_s` and the estimated number
    `missing_frame_sets`. The frame set itself is fine (its `frame_status` stays 0).
    """
    t = np.asarray(timestamps, np.float64)
    if len(t) < 3:
        return []
    dt = np.diff(t)
    med = float(np.median(dt))
    if not med > 0:
        return []
    out = []
    for i in np.flatnonzero(dt > TIME_GAP_FACTOR * med)[:_MAX_GAP_RECORDS]:
        missing = max(1, int(round(dt[i] / med)) - 1)
        out.append({"frame": int(i + 1), "camera": None, "status": FRAME_MISSING,
                    "kind": "time_gap", "dt_s": round(float(dt[i]), 6),
                    "expected_dt_s": round(med, 6), "missing_frame_sets": missing,
                    "reason": f"time gap: {dt[i]:.3f} s since the previous frame set (median "
                              f"step {med:.3f} s), about {missing} frame sets not recorded"})
    return out


def _column(chunk, key: str) -> np.ndarray:
    if isinstance(chunk, Path):
        with np.load(chunk, allow_pickle=False) as z:
            return z[key]
    return chunk[key]


def _summary(cfg, rig, per_frame, status, gaps, sizes, tracker, fp, seconds, F) -> dict:
    """The tracks file's `stats`: per-frame columns, gaps, totals, parameters."""
    arr = {k: np.asarray(per_frame[k], np.int64).reshape(F, -1) for k in STAT_KEYS}
    usable = [int(u.sum()) for u in tracker.usable]
    ok = status == FRAME_OK
    summary = {
        "frame_sets": F,
        "seconds": round(seconds, 3),
        "frame_sets_per_second": round(F / seconds, 2) if seconds > 0 else None,
        "track_ids_allocated": int(tracker.next_id),
        "mean_features_per_camera": [round(float(arr["features"][ok[:, c], c].mean()), 1)
                                     if ok[:, c].any() else 0.0 for c in range(len(rig))],
        "mean_occupied_cells": [round(float(arr["occupied_cells"][ok[:, c], c].mean()), 1)
                                if ok[:, c].any() else 0.0 for c in range(len(rig))],
        "usable_cells": usable,
        **{k: arr[k].sum(0).tolist() for k in STAT_KEYS
           if k not in ("features", "tracked", "associated", "occupied_cells")},
        "frames_missing": (status == FRAME_MISSING).sum(0).tolist(),
        "frames_dark": (status == 2).sum(0).tolist(),
        "time_gaps": sum(1 for g in gaps if g.get("kind") == "time_gap"),
    }
    return {
        "per_frame": {k: per_frame[k] for k in per_frame},
        "summary": summary,
        "gaps": sorted(gaps, key=lambda g: g["frame"]),      # stable: per frame as recorded
        "image_sizes": sizes,
        "stereo_pairs": [[rig.names[a], rig.names[b]] for a, b in rig.stereo_pairs],
        "grid": list(cfg.detect.grid),
        "config": to_dict(cfg),
        "run_fingerprint": fp,
    }
