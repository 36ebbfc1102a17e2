"""ROS 1 and ROS 2 bags as image sequences (issue 16; read with the `rosbags` package).

    bag = open_bag("run.bag", ["cam0", "cam1"], topics={"cam0": "/cam0/image_raw"})
    bag.sources        # one source per camera, the kind `open_sequence` takes from folders
    bag.times          # {frame set name: seconds}

A bag is a ROS 1 `.bag` file or a ROS 2 bag folder (its `metadata.yaml`; sqlite3 or mcap).
Each camera reads one topic of `sensor_msgs/Image` (mono8, mono16, 8UC1, 16UC1, bgr8, rgb8,
bgra8, rgba8) or `sensor_msgs/CompressedImage` (png, jpeg). Frame sets are formed from the
header stamps: an image joins the current set when its stamp is within `tolerance` seconds of
the set's first stamp and its camera is not in the set yet (default tolerance: a quarter of the
median frame period). The set's time is the mean of its stamps. A camera absent from a set is a
missing frame, as a missing image in a folder sequence is (see `allow_missing_frames`).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from mvba.errors import InputError

logger = logging.getLogger(__name__)

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
RAW_ENCODINGS = {   # encoding: (dtype, channels, cv2 conversion to BGR or None)
    "mono8": (np.uint8, 1, None), "8UC1": (np.uint8, 1, None),
    "mono16": (np.uint16, 1, None), "16UC1": (np.uint16, 1, None),
    "bgr8": (np.uint8, 3, None), "8UC3": (np.uint8, 3, None),
    "rgb8": (np.uint8, 3, cv2.COLOR_RGB2BGR),
    "bgra8": (np.uint8, 4, None), "rgba8": (np.uint8, 4, cv2.COLOR_RGBA2BGRA),
}
COMPRESSED_FORMATS = ("png", "jpeg", "jpg")
DEFAULT_TOLERANCE_OF_PERIOD = 0.25


def is_bag(path: str | Path) -> bool:
    """A ROS 1 bag file (`.bag`) or a ROS 2 bag folder (holding `metadata.yaml`)."""
    p = Path(path)
    return (p.is_file() and p.suffix.lower() == ".bag") or (p / "metadata.yaml").is_file()


def check_run_inputs(sequence: Path, rig_path: str | Path | None, calibrating: bool) -> bool:
    """`mvba run`'s SEQUENCE (a folder or a ROS bag) and rig checked before any work: True for a
    bag. `InputError` (one line) when SEQUENCE is neither, or when no rig is known (not
    calibrating, and neither `rig_path` nor SEQUENCE/rig.yaml; a bag has no rig.yaml)."""
    bag = is_bag(sequence)
    if not bag and not sequence.is_dir():
        raise InputError(f"{sequence}: sequence folder not found; expected a folder with "
                         "one image folder per camera (cam0/, cam1/, ...) and rig.yaml")
    if calibrating:
        return bag
    rig = Path(rig_path) if rig_path is not None else sequence / "rig.yaml"
    if rig_path is not None and not rig.is_file():
        raise InputError(f"{rig}: rig file not found; pass --rig a rig.yaml (written by "
                         "`mvba calibrate`, `mvba rig import` or `mvba simulate`)")
    if bag and not rig.is_file():
        raise InputError(f"{sequence}: a ROS bag holds no rig.yaml; pass --rig RIG.yaml or "
                         "--calib CALIBRATION_SET to calibrate one first")
    if not rig.is_file():
        raise InputError(f"{rig}: rig file not found; `mvba run` reads the rig from "
                         "SEQUENCE/rig.yaml (written by `mvba calibrate` or `mvba simulate`)")
    return bag


def parse_topics(text: str) -> dict[str, str]:
    """`cam0=/cam0/image_raw,cam1=/cam1/image_raw` -> {camera: topic}; `InputError` if malformed."""
    out: dict[str, str] = {}
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        cam, sep, topic = item.partition("=")
        if not sep or not cam.strip() or not topic.strip():
            raise InputError(f"--topics: expected CAMERA=TOPIC items separated by commas "
                             f"(cam0=/cam0/image_raw,...), found {item!r}")
        out[cam.strip()] = topic.strip()
    return out


@dataclass
class BagIndex:
    """What `open_bag` found: one source per camera and the time of every frame set."""
    sources: list
    times: dict[str, float]   # frame set name -> seconds (mean header stamp)


def _frame_of(msg, msgtype: str, where: str, bits: int | None = None):
    """The `Frame` (grey uint8) of an image message; `bits`: the bit depth of a 16-bit raw
    topic (`_topic_bits`; None: the depth this image's values fit, as `to_gray8`)."""
    from mvba.io.images import Frame, png_significant_bits, to_gray8

    if msgtype.endswith("CompressedImage"):
        data = bytes(msg.data)
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None or img.size == 0:
            return Frame(None, f"{where}: the {msg.format} image cannot be decoded")
        bits = png_significant_bits(data) if img.dtype == np.uint16 else None
        return Frame(to_gray8(img, bits))       # a 16-bit PNG's sBIT as in a folder
    dtype, channels, conversion = RAW_ENCODINGS[msg.encoding]
    itemsize = np.dtype(dtype).itemsize
    data = np.frombuffer(bytes(msg.data), np.uint8)
    row = msg.width * channels * itemsize
    if msg.step < row or len(data) < msg.step * msg.height or msg.height * msg.width == 0:
        return Frame(None, f"{where}: {len(data)} bytes for a {msg.width}x{msg.height} "
                           f"{msg.encoding} image with step {msg.step}")
    rows = data[:msg.step * msg.height].reshape(msg.height, msg.step)[:, :row]
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    img = np.ascontiguousarray(rows).view(dt).astype(dtype)
    img = img.reshape(msg.height, msg.width, channels) if channels > 1 else \
        img.reshape(msg.height, msg.width)
    if conversion is not None:
        img = cv2.cvtColor(img, conversion)
    return Frame(to_gray8(img, bits))


def _check_encoding(msg, msgtype: str, where: str) -> None:
    if msgtype.endswith("CompressedImage"):
        fmt = str(msg.format).lower()
        if not any(f in fmt for f in COMPRESSED_FORMATS):
            raise InputError(f"{where}: unknown compressed image format {msg.format!r} "
                             f"(expected {', '.join(COMPRESSED_FORMATS)}); recompress the "
                             "topic as png or jpeg")
    elif msg.encoding not in RAW_ENCODINGS:
        raise InputError(f"{where}: unknown image encoding {msg.encoding!r} (expected one of "
                         f"{', '.join(RAW_ENCODINGS)}); convert the topic (e.g. debayer it)")


def _bag_errors() -> tuple:
    """The exceptions `rosbags` raises on damaged bags."""
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error
    from rosbags.serde import SerdeError

    import sqlite3

    try:
        import apsw                     # rosbags' sqlite3 storage uses apsw where installed
        storage: tuple = (apsw.Error, sqlite3.Error)
    except ImportError:                 # pragma: no cover
        storage = (sqlite3.Error,)
    return (AnyReaderError, Reader1Error, Reader2Error, SerdeError, OSError, ValueError,
            KeyError, IndexError, AssertionError, *storage)


def _damaged(path: Path, e: BaseException) -> InputError:
    detail = str(e).splitlines()[0].rstrip(".") if str(e) else type(e).__name__
    return InputError(f"{path}: damaged bag ({detail}); re-record it or repair it (rosbag "
                      "reindex / ros2 bag reindex)")


def _reader(path: Path):
    """An open `rosbags` AnyReader of `path`; `InputError` when it is not a readable bag."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
    try:
        reader.open()
    except _bag_errors() as e:
        kind = "ROS 1 bag (.bag)" if path.is_file() else "ROS 2 bag folder (metadata.yaml)"
        detail = str(e).splitlines()[0].rstrip(".") if str(e) else type(e).__name__
        raise InputError(f"{path}: not a readable {kind} ({detail}); pass a bag written by "
                         "rosbag/ros2 bag record, or a folder of images per camera") from None
    return reader


def _choose_topics(reader, path: Path, camera_names: list[str],
                   topics: dict[str, str]) -> dict[str, str]:
    """Camera -> topic: `topics` where given, else the one image topic naming the camera."""
    images = {c.topic: c.msgtype for c in reader.connections if c.msgtype in IMAGE_TYPES}
    listed = ", ".join(sorted(images)) or "none"
    unknown = sorted(set(topics) - set(camera_names))
    if unknown:
        raise InputError(f"{path}: topics given for {', '.join(unknown)}, which the rig does not "
                         f"have (cameras: {', '.join(camera_names)}); use the rig's camera names")
    chosen = {}
    for cam in camera_names:
        if cam in topics:
            topic = topics[cam]
            if topic not in images:
                raise InputError(f"{path}: no image topic {topic} for camera {cam} (image "
                                 f"topics: {listed}); fix --topics / bag_topics")
        else:
            cands = [t for t in images if cam in t.strip("/").split("/")]
            if len(cands) != 1:
                raise InputError(f"{path}: {len(cands)} image topics name camera {cam} "
                                 f"(image topics: {listed}); say which with --topics "
                                 f"{cam}=TOPIC,... (or bag_topics in the track config)")
            topic = cands[0]
        chosen[cam] = topic
    return chosen


def _header_stamps(reader, path: Path, topic: str) -> tuple[np.ndarray, int | None]:
    """(N,) int64 header stamps (ns) of `topic`'s messages in bag order and the topic's bit
    depth (`_topic_bits`); checks every message's encoding."""
    conns = [c for c in reader.connections if c.topic == topic]
    stamps, high = [], -1
    for i, (conn, _, raw) in enumerate(reader.messages(connections=conns)):
        msg = reader.deserialize(raw, conn.msgtype)
        _check_encoding(msg, conn.msgtype, f"{path}:{topic} message {i}")
        stamps.append(int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec))
        if not conn.msgtype.endswith("CompressedImage") and msg.encoding in ("mono16", "16UC1"):
            words = np.frombuffer(bytes(msg.data)[:len(msg.data) // 2 * 2],
                                  ">u2" if msg.is_bigendian else "<u2")
            high = max(high, int(words.max()) if words.size else 0)
    stamps = np.asarray(stamps, np.int64)
    if len(stamps) == 0:
        raise InputError(f"{path}: topic {topic} holds no messages")
    back = np.flatnonzero(np.diff(stamps) <= 0)
    if len(back):
        raise InputError(f"{path}:{topic}: header stamps do not increase at message "
                         f"{back[0] + 1}; re-record or reorder the topic by header stamp")
    return stamps, _topic_bits(high)


def _topic_bits(high: int) -> int | None:
    """A 16-bit raw topic's bit depth from its largest value over all messages (10, 12, 14 or
    16, as `_bits_in_use` per image): one depth for the topic, so a dark frame of a 12-bit
    camera is not brightened. None for 8-bit topics (`high` < 0)."""
    if high < 0:
        return None
    bits = max(8, high.bit_length())
    return min(16, bits + (bits % 2))


def group_stamps(stamps: list[np.ndarray], tolerance_s: float | None):
    """Frame sets from per-camera stamps (ns): (S,) mean stamp per set and, per camera, (S,)
    message index in that set or -1 (missing)."""
    periods = [np.median(np.diff(s)) for s in stamps if len(s) > 1]
    period = float(np.median(periods)) if periods else 1e9
    tol = (tolerance_s * 1e9 if tolerance_s is not None
           else DEFAULT_TOLERANCE_OF_PERIOD * period)
    events = sorted((int(t), cam, i) for cam, s in enumerate(stamps) for i, t in enumerate(s))
    sets: list[dict[int, tuple[int, int]]] = []
    first = None
    for t, cam, i in events:
        if not sets or t - first > tol or cam in sets[-1]:
            sets.append({})
            first = t
        sets[-1][cam] = (i, t)
    means = np.array([np.mean([t for _, t in s.values()]) for s in sets], np.float64)
    index = [np.array([s[c][0] if c in s else -1 for s in sets], np.int64)
             for c in range(len(stamps))]
    return means, index, tol


def open_bag(path: str | Path, camera_names: list[str], topics: dict[str, str] | None = None,
             tolerance_s: float | None = None) -> BagIndex:
    """Index the bag at `path` for cameras `camera_names` (rig order); see the module
    docstring. `InputError` for a non-bag, a missing topic, an unknown encoding."""
    path = Path(path)
    reader = _reader(path)
    try:
        chosen = _choose_topics(reader, path, camera_names, dict(topics or {}))
        stamps, bits = zip(*(_header_stamps(reader, path, chosen[c]) for c in camera_names))
    except _bag_errors() as e:
        raise _damaged(path, e) from None
    finally:
        reader.close()
    means, index, tol = group_stamps(stamps, tolerance_s)
    names = [f"{i:06d}" for i in range(len(means))]
    sources = [_TopicSource(path, chosen[c], {names[s]: int(k) for s, k in enumerate(idx)
                                              if k >= 0}, b)
               for c, idx, b in zip(camera_names, index, bits)]
    for cam, src, s in zip(camera_names, sources, stamps):
        if len(src.names) < len(s):
            logger.warning("%s: %d images of camera %s share a frame set with another of its "
                           "images (tolerance %.3g s); the later ones are extra frame sets",
                           src.describe(), len(s) - len(src.names), cam, tol / 1e9)
    logger.info("%s: %d frame sets from %s (tolerance %.3g s)", path, len(names),
                ", ".join(chosen.values()), tol / 1e9)
    return BagIndex(sources, dict(zip(names, (means / 1e9).tolist())))


class _TopicSource:
    """One camera's topic of a bag; frame sets named by index, looked up like a folder's stems."""

    def __init__(self, path: Path, topic: str, message_of: dict[str, int], bits: int | None):
        self.path, self.topic, self.message_of, self.bits = path, topic, message_of, bits
        self.names = list(message_of)
        self.fps = None

    def describe(self) -> str:
        return f"{self.path}:{self.topic}"

    def content_stamp(self) -> list:
        """[name, size, mtime_ns] of the bag's files (a ROS 2 bag is a folder), and the topic."""
        files = sorted(self.path.iterdir()) if self.path.is_dir() else [self.path]
        return [self.topic] + [[f.name, f.stat().st_size, f.stat().st_mtime_ns]
                               for f in files if f.is_file()]

    def reader(self, names: list[str], start: int) -> Iterator:
        from mvba.io.images import Frame

        reader = _reader(self.path)
        try:
            conns = [c for c in reader.connections if c.topic == self.topic]
            messages = enumerate(reader.messages(connections=conns))
            for name in names[start:]:
                want = self.message_of.get(name)
                if want is None:
                    yield Frame(None, f"{self.describe()}: no image in frame set {name} "
                                      "(dropped)")
                    continue
                try:
                    item = next((m for i, m in messages if i == want), None)
                except _bag_errors() as e:
                    raise _damaged(self.path, e) from None
                if item is None:
                    yield Frame(None, f"{self.describe()}: message {want} not found")
                    continue
                yield _decode(reader, item, f"{self.describe()} message {want}", self.bits)
        finally:
            reader.close()


def _decode(reader, item, where: str, bits: int | None):
    """The `Frame` of one bag message `(connection, time, raw)`; a problem instead of raising."""
    from rosbags.highlevel import AnyReaderError

    from mvba.io.images import Frame

    conn, _, raw = item
    try:
        msg = reader.deserialize(raw, conn.msgtype)
    except AnyReaderError as e:
        return Frame(None, f"{where}: cannot be deserialised ({e})")
    return _frame_of(msg, conn.msgtype, where, bits)
