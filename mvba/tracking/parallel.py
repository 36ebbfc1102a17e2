"""Process-level parallelism of `mvba track`: the rig split at its stereo pairs.

Cameras interact only through stereo association, so the connected components of the rig's
stereo-pair graph (a camera in no pair is a component of its own) can be tracked independently.
`ProcessRigTracker` gives every worker process whole components (`split_rig`) and runs one
`RigTracker` over their cameras there; the GIL is then no longer shared and the wall time per
frame set is about the largest worker's CPU time. Only small things cross between processes:
in, the frame set's number (`read_from` + `submit_next`: the worker decodes its own cameras'
images, as `mvba track` does) or its images (`submit`: through a shared-memory ring), and out
the frame's statistics, the id blocks it allocated and the observations it committed (a few
thousand rows).

Exact result: every worker's tracker gets the rig's camera indices (the MSAC random seeds) and
pair indices (the association bits); track ids are allocated per worker in blocks and renumbered
by the main process in the order one whole-rig `RigTracker` allocates them (per frame set, by
camera). Observations, statistics and checkpoints (`state_dict`) are therefore those of
`RigTracker` over the whole rig, element by element (tests/test_tracking_parallel.py), and a
checkpoint of either can be resumed by the other.

Interface (as `RigTracker`): `process(t, images) -> stats`, or pipelined `submit(t, images)` ...
`collect() -> stats` of the oldest submitted frame set (or `read_from(seq, start, sizes)`, then
`submit_next(t)` ... `collect()`, the workers reading the images); `pop_committed()`, `flush()`,
`state_dict()`, `load_state_dict(d)`, `close()`, `next_id`, `usable`. Errors raised in a
worker are raised again in the main process (same type and message: an `MvbaError` stays one
line); a worker that dies is an `MvbaError`. Workers ignore SIGINT: Ctrl-C reaches the main
process, whose `close()` ends them.
"""
from __future__ import annotations

import copy
import logging
import os
import pickle
import re
import signal
import sys
import traceback
from collections import deque
from pathlib import Path

import numpy as np

from mvba.errors import InputError, MvbaError

logger = logging.getLogger(__name__)

#: environment variables set to 1 in a worker: its numpy's OpenBLAS (and an OpenMP build's
#: pool) would otherwise start a thread per core whose spinning competes with the other
#: workers (its OpenCV runs one thread too, `_serve`)
WORKER_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

_CAM_KEY = re.compile(r"^cam(\d+)_(.+)$")
_WIN_KEY = re.compile(r"^win(\d+)_(\d+)_(.+)$")


def camera_groups(n_cameras: int, stereo_pairs) -> list[list[int]]:
    """Connected components of the stereo-pair graph: lists of camera indices (sorted), ordered
    by their first camera. A camera in no pair is a group of its own."""
    parent = list(range(n_cameras))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in stereo_pairs:
        ra, rb = root(int(a)), root(int(b))
        parent[max(ra, rb)] = min(ra, rb)
    groups: dict[int, list[int]] = {}
    for c in range(n_cameras):
        groups.setdefault(root(c), []).append(c)
    return sorted(groups.values(), key=lambda g: g[0])


def split_rig(n_cameras: int, stereo_pairs, processes: int) -> list[list[int]]:
    """Cameras of each worker (sorted lists): the `camera_groups` spread over at most
    `processes` workers, largest group first onto the worker with the fewest cameras
    (deterministic). One list means: no split (run in this process)."""
    groups = camera_groups(n_cameras, stereo_pairs)
    n = max(1, min(int(processes), len(groups)))
    parts: list[list[int]] = [[] for _ in range(n)]
    for g in sorted(groups, key=lambda g: (-len(g), g[0])):
        k = min(range(n), key=lambda w: (len(parts[w]), w))
        parts[k].extend(g)
    parts = [sorted(p) for p in parts if p]
    return sorted(parts, key=lambda p: p[0])


def _portable(exc: BaseException) -> BaseException:
    """exc if it survives pickling, else a RuntimeError with its type and message."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        return RuntimeError(f"{type(exc).__name__}: {exc}")


def _worker_main(fd: int) -> None:
    """A worker process: one `RigTracker` over its cameras, driven by messages on socket fd."""
    from multiprocessing.connection import Connection

    signal.signal(signal.SIGINT, signal.SIG_IGN)      # Ctrl-C is the main process' business
    conn = Connection(fd)
    try:
        _serve(conn)
    except (EOFError, OSError):                       # the main process is gone
        pass
    # nothing is left to write: end without the interpreter's teardown of numpy, OpenCV and
    # the tracker's arrays (~0.1 s per worker, which the main process' close() waits for)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(0)


def _serve(conn) -> None:
    cameras, R, t, pairs, cfg, seed, cam_index, pair_bits, ring = conn.recv()
    try:
        import cv2

        if ring is not None:                          # (sizes, slots, fd) of the image ring
            ring = _ImageRing(*ring)

        from mvba.tracking.tracker import RigTracker

        cv2.setNumThreads(1)                          # the workers already fill the cores
        tracker = RigTracker(cameras, R, t, pairs, cfg, seed=seed, cam_index=cam_index,
                             pair_bits=pair_bits)
        tracker.allocations = []                      # record the id blocks for the main
        conn.send(("ok", tracker.usable))
    except BaseException as e:                        # noqa: BLE001 (reported to the main)
        conn.send(("error", _portable(e), traceback.format_exc()))
        return
    import time

    waited = 0.0                                      # wall seconds spent waiting for work
    reader = None                                     # _Reader of this worker's cameras
    try:
        while True:
            w0 = time.perf_counter()
            msg = conn.recv()
            waited += time.perf_counter() - w0
            if msg[0] == "open":
                if reader is not None:
                    reader.close()
                reader = None
            try:
                reply = _handle(msg, tracker, ring, reader, waited)
            except (EOFError, OSError):
                raise
            except _Fatal as f:                       # a bad input of one camera
                conn.send(("fatal", f.camera, _portable(f.error)))
                continue
            except BaseException as e:                # noqa: BLE001
                conn.send(("error", _portable(e), traceback.format_exc()))
                continue
            if msg[0] == "open":
                reader, reply = reply, None
            conn.send(("ok", reply))
            if msg[0] == "stop":
                return
    finally:
        if reader is not None:
            reader.close()


class _Fatal(Exception):
    """A worker's bad input: error (an `MvbaError`) of the rig's camera `camera`."""

    def __init__(self, camera: int, error: BaseException):
        super().__init__(str(error))
        self.camera, self.error = camera, error


def read_frame_set(frames: list, names: list[str], sizes: list, seen: list[bool],
                   frame_name: str) -> tuple[list, list, tuple | None]:
    """The images of one frame set as the tracker takes them, from `mvba.io.images` frames.

    frames: one `Frame` per camera; names, sizes ([width, height] px) and seen (updated: has
    the camera given an image of the rig's size yet) of the same cameras. An image whose size
    is not the rig's becomes missing, with its reason, unless it is the camera's first image:
    then `fatal` is (k, InputError) for the first such camera k (the caller raises it).
    Returns (images, problems, fatal): images[k] (H, W) uint8 or None, problems[k] why it is
    None (str) or None. Used by the stage and by the worker processes that decode images.
    """
    images, problems = [], []
    for k, fr in enumerate(frames):
        img, problem = fr.image, fr.problem
        if img is not None and [img.shape[1], img.shape[0]] != list(sizes[k]):
            msg = (f"{names[k]}/{frame_name}: image is {img.shape[1]}x{img.shape[0]}, the "
                   f"rig's {names[k]} is {sizes[k][0]}x{sizes[k][1]}")
            if not seen[k]:
                return images, problems, (k, InputError(
                    f"{msg}; pass the rig.yaml of this camera (--rig)"))
            img, problem = None, msg
        if img is not None:
            seen[k] = True
        images.append(img)
        problems.append(None if img is not None else (problem or "no image"))
    return images, problems, None


class _Reader:
    """A worker's reading of its cameras' images: `mvba.io.images.Sequence.frames` over them
    (its background thread decodes at most `prefetch` frame sets ahead of the tracker), checked
    as the stage checks them (`read_frame_set`)."""

    def __init__(self, seq, start: int, sizes: list, cam_index: list[int]):
        self.seq, self.sizes, self.cam_index = seq, sizes, cam_index
        self.seen = [start > 0] * len(sizes)          # as the stage's seen_size
        self.frames = seq.frames(start)

    def read(self, t: int) -> tuple[list, list]:
        """(images, problems) of frame set t (the next one); raises _Fatal for a bad input."""
        i, frames = next(self.frames, (None, None))
        if i != t:
            raise RuntimeError(f"tracking worker: asked for frame set {t}, read {i}")
        images, problems, fatal = read_frame_set(frames, self.seq.camera_names, self.sizes,
                                                 self.seen, self.seq.frame_names[t])
        if fatal is not None:
            raise _Fatal(self.cam_index[fatal[0]], fatal[1])
        return images, problems

    def close(self) -> None:
        self.frames.close()


def _handle(msg: tuple, tracker, ring, reader, waited: float):
    """A worker's reply to one message (see `_serve`)."""
    op = msg[0]
    if op in ("process", "read"):
        if op == "read":
            if reader is None:
                raise RuntimeError("tracking worker: 'read' before 'open'")
            images, problems = reader.read(msg[1])
        else:
            images = msg[3] if ring is None else ring.get(msg[2], msg[3])
        st = tracker.process(msg[1], images)
        if op == "read":
            st["read_problem"] = problems
        return st, tracker.take_allocations(), tracker.pop_committed()
    if op == "open":                                  # (sequence of my cameras, start, sizes)
        return _Reader(msg[1], msg[2], msg[3], tracker.cam_index)
    if op == "flush":
        tracker.flush()
        return tracker.pop_committed()
    if op == "state":
        return tracker.state_dict()
    if op == "load":
        tracker.load_state_dict(msg[1])
        return None
    if op == "cpu":
        tms = os.times()
        return tms.user + tms.system, waited
    tracker.close()                                   # "stop"
    return None


class _ImageRing:
    """A worker's images of `slots` frame sets in shared memory (a Linux memfd that the worker
    maps too): a frame set crosses as a slot number instead of ~0.4 MB per image through the
    socket, so sending never waits for a busy worker. Frame set t uses slot t % slots; the
    caller keeps at most slots - 1 frame sets uncollected, so a slot is rewritten only after the
    worker has copied it out. Without memfd (not Linux), images go through the socket."""

    def __init__(self, sizes: list[tuple[int, int]], slots: int, fd: int | None = None):
        import mmap

        self.sizes = [(int(h), int(w)) for h, w in sizes]
        self.slots = int(slots)
        self.offsets = np.concatenate([[0], np.cumsum([h * w for h, w in self.sizes])])
        self.slot_bytes = int(self.offsets[-1])
        total = max(1, self.slot_bytes * self.slots)
        if fd is None:
            fd = os.memfd_create("mvba-track-images", os.MFD_CLOEXEC)   # (passed on by fd)
            os.ftruncate(fd, total)
        self.fd = fd
        self.buf = mmap.mmap(fd, total)

    @classmethod
    def create(cls, sizes, slots: int):
        """A new ring, or None where shared memory is not available."""
        if not hasattr(os, "memfd_create"):
            return None
        try:
            return cls(sizes, slots)
        except OSError:
            return None

    def _view(self, slot: int, k: int) -> np.ndarray:
        h, w = self.sizes[k]
        return np.ndarray((h, w), np.uint8, buffer=self.buf,
                          offset=slot * self.slot_bytes + int(self.offsets[k]))

    def put(self, slot: int, images: list) -> list:
        """Write images (H, W) uint8 into the slot; returns what the message carries per image:
        None (missing), True (in the slot) or the image itself (another shape or type)."""
        out = []
        for k, img in enumerate(images):
            if img is None:
                out.append(None)
            elif isinstance(img, np.ndarray) and img.dtype == np.uint8 and \
                    img.shape == self.sizes[k]:
                np.copyto(self._view(slot, k), img)
                out.append(True)
            else:
                out.append(img)
        return out

    def get(self, slot: int, carried: list) -> list:
        """The images of a message (copies: the tracker keeps the last image)."""
        return [self._view(slot, k).copy() if c is True else c for k, c in enumerate(carried)]


def _start_worker(spec: tuple, pass_fds: tuple = ()):
    """Start a worker: a fresh `python -c` in its own process group (a terminal's Ctrl-C reaches
    only the main process), connected by a socket pair; returns (Popen, Connection).

    Not `multiprocessing`'s fork: a fork of a process whose OpenCV thread pool has run can hang
    in the child's first OpenCV call (seen here); not its spawn/forkserver either: they import
    the caller's main script again. The import costs ~0.25 s CPU per worker."""
    import socket
    import subprocess
    from multiprocessing.connection import Connection

    import mvba

    ours, theirs = socket.socketpair()
    env = dict(os.environ)
    root = str(Path(mvba.__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in [env.get("PYTHONPATH")] if p])
    for var in WORKER_THREAD_VARS:        # one BLAS thread: the workers already fill the cores
        env[var] = "1"
    # the same mvba as this process: `python -c` puts the working directory first on the path,
    # which would load another checkout's mvba from there (e.g. the bench's --code runs)
    code = (f"import sys; sys.path.insert(0, {root!r}); "
            "from mvba.tracking.parallel import _worker_main; _worker_main(int(sys.argv[1]))")
    try:
        proc = subprocess.Popen([sys.executable, "-c", code, str(theirs.fileno())],
                                pass_fds=(theirs.fileno(),) + tuple(pass_fds),
                                stdin=subprocess.DEVNULL, env=env, process_group=0)
    finally:
        theirs.close()
    conn = Connection(ours.detach())
    conn.send(spec)
    return proc, conn


class ProcessRigTracker:
    """`RigTracker` over a rig split at its stereo pairs into worker processes (module doc)."""

    #: frame sets a caller may `submit` ahead of `collect`: a worker that is faster on some
    #: frame sets runs ahead instead of waiting for the other one
    lookahead = 3

    def __init__(self, cameras: list, cam_from_rig_R: np.ndarray, cam_from_rig_t: np.ndarray,
                 stereo_pairs, cfg, seed: int = 0, processes: int = 2,
                 camera_names: list[str] | None = None):
        self.C = len(cameras)
        self.cfg = cfg
        pairs = [tuple(int(v) for v in p) for p in stereo_pairs]
        self.parts = split_rig(self.C, pairs, processes)
        names = camera_names or [f"camera {c}" for c in range(self.C)]
        self._part_names = [", ".join(names[c] for c in p) for p in self.parts]
        wcfg = copy.deepcopy(cfg)
        wcfg.threads = 1
        self._conns, self._procs = [], []
        self._busy = [0] * len(self.parts)            # replies each worker still owes
        self._cam_arrays = [np.asarray(p, np.int16) for p in self.parts]
        self._rings: list = []
        try:
            for w, cams in enumerate(self.parts):
                local = {c: i for i, c in enumerate(cams)}
                wpairs = [(local[a], local[b]) for a, b in pairs if a in local and b in local]
                bits = [p for p, (a, b) in enumerate(pairs) if a in local and b in local]
                sizes = [(cameras[c].height, cameras[c].width) for c in cams]
                ring = _ImageRing.create(sizes, self.lookahead + 2)
                self._rings.append(ring)
                proc, conn = _start_worker(
                    ([cameras[c] for c in cams], np.asarray(cam_from_rig_R)[cams],
                     np.asarray(cam_from_rig_t)[cams], wpairs, wcfg, seed, cams, bits,
                     None if ring is None else (sizes, ring.slots, ring.fd)),
                    pass_fds=() if ring is None else (ring.fd,))
                self._conns.append(conn)
                self._procs.append(proc)
                self._busy[w] += 1
            self.usable: list = [None] * self.C
            for w, cams in enumerate(self.parts):
                for lc, u in enumerate(self._recv(w)):
                    self.usable[cams[lc]] = u
        except BaseException:
            self.close()
            raise
        self.next_id = 0
        self._reset_blocks()
        self._pending: deque[int] = deque()
        self._committed: list[dict] = []

    # ------------------------------------------------------------------ messaging
    def _send(self, w: int, msg: tuple) -> None:
        try:
            self._conns[w].send(msg)
        except (BrokenPipeError, EOFError, OSError):
            self._died(w)
        self._busy[w] += 1

    def _recv(self, w: int):
        return self._unwrap(w, self._recv_raw(w))

    def _recv_raw(self, w: int) -> tuple:
        """Worker w's next message: ("ok", reply), ("error", exception, traceback) or ("fatal",
        rig camera, exception)."""
        try:
            reply = self._conns[w].recv()
        except (EOFError, OSError):
            self._died(w)
        self._busy[w] -= 1
        return reply

    def _unwrap(self, w: int, reply: tuple):
        if reply[0] == "fatal":
            raise reply[2]
        if reply[0] == "error":
            logger.debug("tracking worker %d (%s) failed:\n%s", w, self._part_names[w], reply[2])
            raise reply[1]
        return reply[1]

    def _died(self, w: int):
        try:
            code = self._procs[w].wait(timeout=1.0)
        except Exception:                             # still running: no answer on its socket
            code = None
        raise MvbaError(f"tracking worker for {self._part_names[w]} stopped unexpectedly "
                        f"(exit code {code}); re-run the same command (it resumes "
                        "from the last checkpoint), or set 'processes: 1' to track in one "
                        "process")

    def _ask(self, msg: tuple) -> list:
        """Send msg to every worker, then gather their replies (the workers run in parallel)."""
        for w in range(len(self.parts)):
            self._send(w, msg)
        return [self._recv(w) for w in range(len(self.parts))]

    # ------------------------------------------------------------------ track ids
    def _reset_blocks(self) -> None:
        """Per worker: id blocks (first local id, first rig id), sorted; below the first
        allocated block, local ids are the rig's (what a checkpoint holds)."""
        self._blocks = [([0], [0]) for _ in self.parts]

    def _allocate(self, allocations: list[list[tuple[int, int, int]]]) -> None:
        """Rig ids for this frame set's id blocks, in rig camera order (as `RigTracker`)."""
        rows = sorted((int(self.parts[w][lc]), w, start, n)
                      for w, al in enumerate(allocations) for lc, start, n in al)
        for _, w, start, n in rows:
            self._blocks[w][0].append(int(start))
            self._blocks[w][1].append(self.next_id)
            self.next_id += int(n)

    def _to_rig_ids(self, w: int, ids: np.ndarray) -> np.ndarray:
        local, rig = (np.asarray(v, np.int64) for v in self._blocks[w])
        k = np.searchsorted(local, ids, side="right") - 1
        return (rig[k] + (np.asarray(ids, np.int64) - local[k])).astype(np.int64)

    def _merge_rows(self, parts: list) -> None:
        """Committed rows of the workers -> rig ids and cameras, (frame, camera) order."""
        rows = []
        for w, r in enumerate(parts):
            if r is None:
                continue
            r = dict(r)
            r["track_id"] = self._to_rig_ids(w, r["track_id"])
            r["camera"] = self._cam_arrays[w][r["camera"]]
            rows.append(r)
        if not rows:
            return
        merged = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
        if len(rows) > 1:
            key = merged["frame"].astype(np.int64) * self.C + merged["camera"]
            order = np.argsort(key, kind="stable")
            merged = {k: v[order] for k, v in merged.items()}
        self._committed.append(merged)

    # ------------------------------------------------------------------ tracking
    @property
    def pending(self) -> int:
        return len(self._pending)

    def submit(self, t: int, images: list) -> None:
        """Hand frame set t (images[c]: (H, W) uint8 or None) to the workers; returns at once."""
        if len(self._pending) > self.lookahead:
            raise RuntimeError(f"submit: more than {self.lookahead} frame sets not collected")
        for w, cams in enumerate(self.parts):
            ring, mine = self._rings[w], [images[c] for c in cams]
            slot = int(t) % ring.slots if ring is not None else 0
            self._send(w, ("process", int(t), slot, mine if ring is None else ring.put(slot, mine)))
        self._pending.append(int(t))

    def read_from(self, seq, start: int, sizes: list) -> None:
        """Let every worker decode its own cameras' images of `seq` (an
        `mvba.io.images.Sequence` of the rig's cameras) from frame set `start` on, checked
        against the rig's `sizes` ([width, height] per camera) as `mvba.tracking.stage` checks
        them; then `submit_next(t)` for t = start, start + 1, ... instead of `submit`."""
        from mvba.io.images import Sequence

        self._need_idle("read_from")
        for w, cams in enumerate(self.parts):
            mine = Sequence(seq.root, [seq.camera_names[c] for c in cams],
                            [seq.sources[c] for c in cams], seq.frame_names, seq.timestamps,
                            seq.prefetch)
            self._send(w, ("open", mine, int(start), [list(sizes[c]) for c in cams]))
        for w in range(len(self.parts)):
            self._recv(w)

    def submit_next(self, t: int) -> None:
        """Frame set t, read by the workers (`read_from`); returns at once. Its `collect()`
        statistics hold `read_problem` too: per camera None or why its image is missing (an
        image of the wrong size raises the stage's `InputError` there, for the first camera)."""
        if len(self._pending) > self.lookahead:
            raise RuntimeError(f"submit: more than {self.lookahead} frame sets not collected")
        for w in range(len(self.parts)):
            self._send(w, ("read", int(t)))
        self._pending.append(int(t))

    def collect(self) -> dict:
        """Statistics of the oldest submitted frame set (waits for it); as `RigTracker.process`.
        A bad input of several workers' cameras is raised for the first camera."""
        self._pending.popleft()
        raw = [self._recv_raw(w) for w in range(len(self.parts))]
        fatal = sorted((r[1], w) for w, r in enumerate(raw) if r[0] == "fatal")
        if fatal:
            raise raw[fatal[0][1]][2]
        replies = [self._unwrap(w, r) for w, r in enumerate(raw)]
        stats: dict = {}
        for w, (st, _, _) in enumerate(replies):
            for k, v in st.items():
                col = stats.setdefault(k, [None] * self.C)
                for lc, c in enumerate(self.parts[w]):
                    col[c] = v[lc]
        self._allocate([r[1] for r in replies])
        self._merge_rows([r[2] for r in replies])
        return stats

    def process(self, t: int, images: list) -> dict:
        """Advance to frame set t (no frame set may be pending) and return its statistics."""
        self.submit(t, images)
        return self.collect()

    def pop_committed(self) -> dict | None:
        """Committed observations since the last call (rig ids), as `RigTracker.pop_committed`."""
        if not self._committed:
            return None
        rows, self._committed = self._committed, []
        return {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}

    def flush(self) -> None:
        """End of sequence: commit the look-back window (after every pending frame set)."""
        self._need_idle("flush")
        self._merge_rows(self._ask(("flush",)))

    def cpu_seconds(self) -> float:
        """User + system CPU seconds of the worker processes so far (all workers)."""
        return float(sum(c for c, _ in self.worker_clocks()))

    def worker_clocks(self) -> list[tuple[float, float]]:
        """Per worker: (CPU seconds so far, wall seconds it waited for work)."""
        self._need_idle("worker_clocks")
        return [tuple(v) for v in self._ask(("cpu",))]

    def _need_idle(self, what: str) -> None:
        if self._pending:
            raise RuntimeError(f"{what}: {len(self._pending)} frame sets not collected")

    # ------------------------------------------------------------------ resume
    def state_dict(self) -> dict:
        """The whole rig's tracker state, exactly as `RigTracker.state_dict` would give it."""
        self._need_idle("state_dict")
        d: dict = {"next_id": np.array(self.next_id), "C": np.array(self.C)}
        frames = None
        for w, sd in enumerate(self._ask(("state",))):
            cams = self.parts[w]
            if frames is not None and not np.array_equal(frames, sd["window_frames"]):
                raise RuntimeError("tracking workers hold different look-back windows")
            frames = sd["window_frames"]
            for k, v in sd.items():
                m, n = _CAM_KEY.match(k), _WIN_KEY.match(k)
                if m:
                    key, name = f"cam{cams[int(m.group(1))]}_{m.group(2)}", m.group(2)
                elif n:
                    key = f"win{n.group(1)}_{cams[int(n.group(2))]}_{n.group(3)}"
                    name = n.group(3)
                else:
                    continue
                if name == "ids":
                    v = self._to_rig_ids(w, v)
                elif name == "pend" and len(v):     # (track id, frame, pair, first) rows
                    v = np.concatenate([self._to_rig_ids(w, v[:, 0])[:, None], v[:, 1:]], 1)
                d[key] = v
        d["window_frames"] = frames
        return d

    def load_state_dict(self, d: dict) -> None:
        """Continue from a `state_dict` (of this class or of `RigTracker` over the same rig)."""
        self._need_idle("load_state_dict")
        if int(d["C"]) != self.C:
            raise ValueError("checkpoint is for another number of cameras")
        for w, cams in enumerate(self.parts):
            local = {c: i for i, c in enumerate(cams)}
            sub = {"next_id": d["next_id"], "C": np.array(len(cams)),
                   "window_frames": d["window_frames"]}
            for k, v in d.items():
                m, n = _CAM_KEY.match(k), _WIN_KEY.match(k)
                if m and int(m.group(1)) in local:
                    sub[f"cam{local[int(m.group(1))]}_{m.group(2)}"] = v
                elif n and int(n.group(2)) in local:
                    sub[f"win{n.group(1)}_{local[int(n.group(2))]}_{n.group(3)}"] = v
            self._send(w, ("load", sub))
        for w in range(len(self.parts)):
            self._recv(w)
        self.next_id = int(d["next_id"])
        self._reset_blocks()

    def close(self) -> None:
        """Stop the workers (at once when they are busy, e.g. after Ctrl-C)."""
        import subprocess

        stopping = []
        for w, proc in enumerate(self._procs):        # all are told first: they end together
            try:
                if proc.poll() is None and self._busy[w] == 0:
                    self._conns[w].send(("stop",))
                    stopping.append(w)
            except (EOFError, OSError):
                pass
        for w, proc in enumerate(self._procs):
            conn = self._conns[w]
            try:
                if w in stopping and conn.poll(5.0):
                    conn.recv()
            except (EOFError, OSError):
                pass
            conn.close()                              # an idle worker ends on EOF too
            try:
                proc.wait(timeout=2.0 if self._busy[w] == 0 else 0.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self._procs, self._conns = [], []
        self._pending = deque()
        for ring in self._rings:
            if ring is not None:
                ring.buf.close()
                os.close(ring.fd)
        self._rings = []
