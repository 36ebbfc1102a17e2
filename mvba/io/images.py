"""Reading image sequences: one image folder or one video per camera (docs/formats.md §2).

    seq = open_sequence("seq", ["cam0", "cam1"], frame_rate=20.0)
    for index, frames in seq.frames(start=0):     # streams; never holds more than a few sets
        for cam, f in enumerate(frames):          # f.image: (H, W) uint8 grey, or None
            ...                                   # f.problem: why it is None (unreadable, ...)

Layout: `<root>/<camera>/<stem>.png|jpg|...` (the same stems in every folder) or
`<root>/<camera>.mp4|avi|mkv|mov`; `<root>/timestamps.txt` optional (one number per frame set,
seconds; blank lines and `#` comments ignored). Colour images are converted to grey, 16-bit
images scaled to 8 bits. Missing folders, inconsistent frame names and bad timestamp files are
`InputError`s; an image that cannot be read in the middle of a sequence is reported per frame
(`Frame.problem`) so that the caller can record a gap and carry on.
"""
from __future__ import annotations

import logging
import os
import queue
import re
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from mvba.errors import InputError

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm")


def natural_key(name: str) -> tuple:
    """Sort key putting 'img2' before 'img10' (numbers compared as numbers)."""
    return tuple((0, int(p), "") if p.isdigit() else (1, 0, p)
                 for p in re.split(r"(\d+)", name) if p != "")


def png_significant_bits(path: str | Path | bytes) -> int | None:
    """The bit depth a PNG's `sBIT` chunk declares (the largest over its colour channels), or
    None (not a PNG, no sBIT before the image data, unreadable). Reads the chunk headers only.
    `path` may also be the PNG's bytes (a ROS CompressedImage)."""
    import io

    try:
        with io.BytesIO(path) if isinstance(path, bytes) else open(path, "rb") as f:
            if f.read(8) != b"\x89PNG\r\n\x1a\n":
                return None
            for _ in range(64):                     # sBIT comes before PLTE and IDAT
                head = f.read(8)
                if len(head) < 8:
                    return None
                length, kind = int.from_bytes(head[:4], "big"), head[4:]
                if kind == b"sBIT":
                    data = f.read(min(length, 4))
                    channels = data[:3] if len(data) >= 3 else data[:1]
                    bits = max(channels) if channels else 0
                    return bits if 1 <= bits <= 16 else None
                if kind in (b"IDAT", b"IEND"):
                    return None
                f.seek(length + 4, 1)               # the data and its CRC
    except OSError:
        return None
    return None


def _bits_in_use(image: np.ndarray) -> int:
    """The bit depth a 16-bit image's values fit (10, 12, 14 or 16; 8 at least): 12-bit
    sensor data stored right-aligned in 16-bit PNGs reads 0..4095."""
    hi = int(image.max()) if image.size else 0
    bits = max(8, int(hi).bit_length())
    return min(16, bits + (bits % 2))


def to_gray8(image: np.ndarray, bits: int | None = None) -> np.ndarray:
    """Any OpenCV-decoded image (grey/BGR/BGRA, 8/16-bit or float) as (H, W) uint8 grey.

    A 16-bit image is scaled from its real bit depth: `bits` (a PNG's sBIT,
    `png_significant_bits`) when given, else the depth its values fit (`_bits_in_use`; a
    12-bit image is shifted by 4, not 8, so it does not read as "dark").
    """
    if image.ndim == 3:
        if image.shape[2] == 1:
            image = image[:, :, 0]
        elif image.shape[2] == 4:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
        else:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype == np.uint8:
        return np.ascontiguousarray(image)
    if image.dtype == np.uint16:
        depth = bits if bits is not None and 8 <= bits <= 16 else _bits_in_use(image)
        return np.minimum(image >> (depth - 8), 255).astype(np.uint8)
    img = image.astype(np.float64)
    hi = float(np.nanmax(img)) if img.size else 1.0
    scale = 255.0 if hi <= 1.0 else 1.0
    return np.clip(np.nan_to_num(img) * scale, 0, 255).astype(np.uint8)


@dataclass
class Frame:
    """One camera's image of one frame set."""
    image: np.ndarray | None   # (H, W) uint8 grey; None when missing or unreadable
    problem: str | None = None  # why `image` is None (for logs and statistics)


class _FolderSource:
    """Images `<folder>/<stem>.<ext>`, looked up by stem."""

    def __init__(self, folder: Path):
        self.folder = folder
        files = {}
        for p in folder.iterdir():
            if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."):
                if p.stem in files:
                    raise InputError(f"{folder}: two images share the frame name '{p.stem}' "
                                     f"({files[p.stem].name}, {p.name}); keep one")
                files[p.stem] = p
        self.files = files
        self.names = sorted(files, key=natural_key)
        self.fps = None

    def describe(self) -> str:
        return f"{self.folder}/"

    def content_stamp(self) -> list:
        """[name, size, mtime_ns] of every image: what a re-run compares to decide reuse."""
        out = []
        for name in self.names:
            st = self.files[name].stat()
            out.append([self.files[name].name, st.st_size, st.st_mtime_ns])
        return out

    def reader(self, names: list[str], start: int) -> Iterator[Frame]:
        for name in names[start:]:
            path = self.files.get(name)
            if path is None:
                yield Frame(None, f"{self.folder.name}/{name}: no such image")
                continue
            try:
                img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            except cv2.error as e:  # pragma: no cover - imread rarely raises
                img, err = None, str(e)
            else:
                err = "cannot be decoded"
            if img is None or img.size == 0:
                yield Frame(None, f"{path}: {err}")
            else:
                bits = png_significant_bits(path) if img.dtype == np.uint16 else None
                yield Frame(to_gray8(img, bits))


class _VideoSource:
    """A video file; frames named by index (`000000`, ...)."""

    def __init__(self, path: Path):
        self.path = path
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise InputError(f"{path}: cannot open the video (unknown codec or not a video); "
                             "convert it or extract the frames into a folder")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        cap.release()
        if n <= 0:  # some containers do not store the count: count by decoding
            n = _count_video_frames(path)
        if n <= 0:
            raise InputError(f"{path}: the video holds no frames")
        self.names = [f"{i:06d}" for i in range(n)]
        self.fps = fps if np.isfinite(fps) and fps > 0 else None

    def describe(self) -> str:
        return str(self.path)

    def content_stamp(self) -> list:
        """[name, size, mtime_ns] of the video file."""
        st = self.path.stat()
        return [[self.path.name, st.st_size, st.st_mtime_ns]]

    def reader(self, names: list[str], start: int) -> Iterator[Frame]:
        index = {n: i for i, n in enumerate(self.names)}
        cap = cv2.VideoCapture(str(self.path))
        pos = 0
        try:
            for name in names[start:]:
                want = index.get(name)
                if want is None:
                    yield Frame(None, f"{self.path.name}: no frame {name}")
                    continue
                while pos < want:   # seeking by decoding is exact for every codec
                    if not cap.grab():
                        break
                    pos += 1
                ok, img = cap.read() if pos == want else (False, None)
                pos += 1
                if not ok or img is None:
                    yield Frame(None, f"{self.path.name}: frame {want} cannot be decoded")
                else:
                    yield Frame(to_gray8(img))
        finally:
            cap.release()


def _count_video_frames(path: Path) -> int:
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.grab():
        n += 1
    cap.release()
    return n


class Sequence:
    """A synchronised multi-camera image sequence (see the module docstring)."""

    def __init__(self, root: Path, camera_names: list[str], sources: list, frame_names: list[str],
                 timestamps: np.ndarray, prefetch: int = 2):
        self.root = root
        self.camera_names = camera_names
        self.sources = sources
        self.frame_names = frame_names
        self.timestamps = timestamps
        self.prefetch = prefetch

    def __len__(self) -> int:
        return len(self.frame_names)

    def content_stamp(self) -> list:
        """Per camera the [name, size, mtime_ns] of its image files, and the timestamps: a
        result made from this sequence is reused only while these are unchanged."""
        return [[s.content_stamp() for s in self.sources], self.timestamps.tolist()]

    def frames(self, start: int = 0) -> Iterator[tuple[int, list[Frame]]]:
        """Yield `(index, [Frame per camera])` from frame set `start` on.

        Images are decoded by a background thread at most `prefetch` frame sets ahead (cv2
        releases the GIL), so memory stays bounded whatever the sequence length.
        """
        readers = [s.reader(self.frame_names, start) for s in self.sources]
        if self.prefetch <= 0:
            for i in range(start, len(self.frame_names)):
                yield i, [next(r) for r in readers]
            return
        q: queue.Queue = queue.Queue(maxsize=self.prefetch)
        stop = threading.Event()
        _END = object()

        def work() -> None:
            try:
                for i in range(start, len(self.frame_names)):
                    item = (i, [next(r) for r in readers])
                    while not stop.is_set():
                        try:
                            q.put(item, timeout=0.1)
                            break
                        except queue.Full:
                            continue
                    if stop.is_set():
                        return
                q.put(_END)
            except BaseException as e:  # surfaced in the consumer
                q.put(e)

        thread = threading.Thread(target=work, name="mvba-image-reader", daemon=True)
        thread.start()
        try:
            while True:
                item = q.get()
                if item is _END:
                    return
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()
            while thread.is_alive():
                try:
                    q.get_nowait()
                except queue.Empty:
                    thread.join(timeout=0.05)
            for r in readers:
                r.close()


def find_camera_source(root: Path, name: str):
    """The folder or video of camera `name` under `root`; `InputError` when there is none."""
    folder = root / name
    if folder.is_dir():
        return _FolderSource(folder)
    for suffix in VIDEO_SUFFIXES:
        for cand in (root / f"{name}{suffix}", root / f"{name}{suffix.upper()}"):
            if cand.is_file():
                return _VideoSource(cand)
    if folder.is_symlink():
        raise InputError(f"{folder}: the image folder of camera {name} is a symbolic link that "
                         f"cannot be followed (to {os.readlink(folder)}: a loop or a missing "
                         "target); point it at the camera's image folder")
    if os.path.lexists(folder):
        raise InputError(f"{folder}: expected the image folder of camera {name}, found a "
                         "file; put the camera's images into a folder of that name")
    others = sorted(p.name for p in root.iterdir() if p.is_dir() or
                    p.suffix.lower() in VIDEO_SUFFIXES) if root.is_dir() else []
    raise InputError(f"{root}: no image folder '{name}/' or video '{name}.mp4' for camera "
                     f"{name} of the rig (found: {', '.join(others) or 'nothing'}); "
                     "name the folders after the rig's cameras")


def read_timestamps(path: Path, n: int) -> np.ndarray:
    """`timestamps.txt`: one number (seconds) per frame set; `InputError` if malformed."""
    values = []
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read timestamps ({e})") from None
    for lineno, line in enumerate(lines, 1):
        s = line.split("#", 1)[0].strip()
        if not s:
            continue
        try:
            values.append(float(s))
        except ValueError:
            raise InputError(f"{path}:{lineno}: expected one number (seconds) per line, found "
                             f"{line.strip()!r}") from None
    ts = np.asarray(values, np.float64)
    if len(ts) != n:
        raise InputError(f"{path}: {len(ts)} timestamps for {n} frame sets; write one line per "
                         "frame set (or delete the file to use frame index / frame_rate)")
    if not np.all(np.isfinite(ts)) or np.any(np.diff(ts) <= 0):
        raise InputError(f"{path}: timestamps must be finite and strictly increasing")
    return ts


def open_sequence(root: str | Path, camera_names: list[str], frame_rate: float = 20.0,
                  allow_missing_frames: bool = False, prefetch: int = 2,
                  bag_topics: dict[str, str] | None = None,
                  bag_sync_tolerance: float | None = None) -> Sequence:
    """Open the sequence at `root` for cameras `camera_names` (rig order).

    `root` is a folder (one image folder or video per camera) or a ROS bag (`mvba.io.rosbag`:
    one image topic per camera, `bag_topics` {camera: topic}; frame sets by header stamp
    within `bag_sync_tolerance` seconds). Every camera must hold the same frame names;
    otherwise `InputError` naming the first difference, unless `allow_missing_frames` (then
    frame sets are the union and absent images are reported as missing frames).
    """
    from mvba.io import rosbag

    root = Path(root)
    bag_times = None
    if rosbag.is_bag(root):
        bag = rosbag.open_bag(root, list(camera_names), bag_topics, bag_sync_tolerance)
        sources, bag_times = bag.sources, bag.times
    elif not root.is_dir():
        raise InputError(f"{root}: sequence folder not found; pass a folder with one image "
                         "folder (or video) per camera")
    else:
        sources = [find_camera_source(root, name) for name in camera_names]
    names0 = sources[0].names
    if not names0:
        raise InputError(f"{sources[0].describe()}: no images ({', '.join(IMAGE_SUFFIXES)})")
    sets = [set(s.names) for s in sources]
    if all(s == sets[0] for s in sets[1:]):
        frame_names = list(names0)
    elif allow_missing_frames:
        frame_names = sorted(set().union(*sets), key=natural_key)
        for name, s, src in zip(camera_names, sets, sources):
            if len(s) < len(frame_names):
                logger.warning("%s: %d of %d frame sets have no image of camera %s",
                               src.describe(), len(frame_names) - len(s), len(frame_names), name)
    else:
        counts = ", ".join(f"{n}: {len(s.names)}" for n, s in zip(camera_names, sources))
        detail = ""
        for s, src in zip(sets[1:], sources[1:]):
            only0 = sorted(sets[0] - s, key=natural_key)
            only1 = sorted(s - sets[0], key=natural_key)
            if only0 or only1:
                detail = (f"; {src.describe()} lacks {only0[0]}" if only0 else
                          f"; {src.describe()} has {only1[0]} that {camera_names[0]} lacks")
                break
        raise InputError(f"{root}: cameras hold different frames ({counts}){detail}; every "
                         "camera needs the same frame names (set allow_missing_frames: true "
                         "to track with gaps)")
    ts_path = root / "timestamps.txt"
    if bag_times is not None:
        timestamps = np.array([bag_times[n] for n in frame_names], np.float64)
    elif ts_path.is_file():
        timestamps = read_timestamps(ts_path, len(frame_names))
    else:
        fps = next((s.fps for s in sources if s.fps), None) or frame_rate
        timestamps = np.arange(len(frame_names), dtype=np.float64) / float(fps)
    return Sequence(root, list(camera_names), sources, frame_names, timestamps, prefetch)
