"""ROS bags as `mvba track` input (issue 16 item 2): a ROS 2 and a ROS 1 bag written with the
rosbags writer from sample_data/uav's images (four topics: mono8, rgb8, png CompressedImage,
12-bit mono16; one dropped frame; stamp jitter) track exactly like the same images as folders;
bad bags are one-line errors."""
from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from _cli import SAMPLE, message_lines, run_cli
from mvba.errors import InputError
from mvba.io.images import open_sequence
from mvba.io.rosbag import group_stamps, parse_topics
from mvba.tracking import load_tracks
from mvba.tracking.store import FRAME_MISSING, FRAME_OK

UAV = SAMPLE / "uav"
CAMS = ["cam0", "cam1", "cam2", "cam3"]
N_SETS = 8
DROPPED = (2, 5)                    # camera 2 has no image in frame set 5
PERIOD_NS = 71_428_571              # 14 Hz, as sample_data/uav
JITTER_NS = (0, 1_000_000, -700_000, 2_500_000)   # per camera; well inside the tolerance
ENCODING = {"cam0": "mono8", "cam1": "rgb8", "cam2": "png", "cam3": "mono16"}


def _grey(cam: str, i: int) -> np.ndarray:
    return cv2.imread(str(UAV / cam / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)


def _message(ts, cam: str, i: int, stamp_ns: int, ros1: bool, encoding: str | None = None):
    """The sensor_msgs message of camera `cam`'s image `i` in typestore `ts`."""
    t = ts.types
    time = t["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    header = (t["std_msgs/msg/Header"](seq=i, stamp=time, frame_id=cam) if ros1 else
              t["std_msgs/msg/Header"](stamp=time, frame_id=cam))
    enc = encoding or ENCODING[cam]
    if enc == "png":
        data = np.frombuffer((UAV / cam / f"{i:06d}.png").read_bytes(), np.uint8)
        return "sensor_msgs/msg/CompressedImage", t["sensor_msgs/msg/CompressedImage"](
            header=header, format="png", data=data)
    img = _grey(cam, i)
    if enc == "rgb8":
        img = np.dstack([img, img, img])
    elif enc == "mono16":
        img = img.astype(np.uint16) << 4           # 12-bit sensor data in 16-bit words
    h, w = img.shape[:2]
    data = np.frombuffer(img.tobytes(), np.uint8)
    return "sensor_msgs/msg/Image", t["sensor_msgs/msg/Image"](
        header=header, height=h, width=w, encoding=enc, is_bigendian=0,
        step=w * (img.shape[2] if img.ndim == 3 else 1) * img.itemsize, data=data)


def write_bag(path, ros1: bool, cams=CAMS, n_sets=N_SETS, dropped=DROPPED, encoding=None,
              mcap=False):
    """A bag with one image topic `/<cam>/image_raw` per camera (ROS 2: sqlite3 or mcap)."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:
        from rosbags.rosbag1 import Writer
        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        writer = Writer(path, version=9,
                        storage_plugin=StoragePlugin.MCAP if mcap else StoragePlugin.SQLITE3)
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    with writer:
        conns = {}
        for cam in cams:
            msgtype, _ = _message(ts, cam, 0, 0, ros1, encoding)
            conns[cam] = writer.add_connection(f"/{cam}/image_raw", msgtype, typestore=ts)
        for i in range(n_sets):
            for c, cam in enumerate(cams):
                if (c, i) == dropped:
                    continue
                stamp = 10**9 + i * PERIOD_NS + JITTER_NS[c]
                msgtype, msg = _message(ts, cam, i, stamp, ros1, encoding)
                writer.write(conns[cam], stamp + 3_000_000, serialize(msg, msgtype))


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    write_bag(root / "ros2", ros1=False)
    write_bag(root / "run.bag", ros1=True)
    write_bag(root / "mcap", ros1=False, mcap=True)
    return root


def _folder_copy(root, timestamps):
    """The same images as a folder sequence, the dropped one removed."""
    seq = root / "folders"
    for c, cam in enumerate(CAMS):
        (seq / cam).mkdir(parents=True)
        for i in range(N_SETS):
            if (c, i) != DROPPED:
                shutil.copy(UAV / cam / f"{i:06d}.png", seq / cam / f"{i:06d}.png")
    (seq / "timestamps.txt").write_text("".join(f"{float(t)!r}\n" for t in timestamps))
    return seq


def test_bag_frames_are_the_folder_images_and_the_dropped_frame_is_missing(bags):
    seqs = [open_sequence(bags / name, CAMS, allow_missing_frames=True, prefetch=p)
            for name, p in (("ros2", 2), ("run.bag", 0), ("mcap", 1))]
    want_t = (10**9 + np.arange(N_SETS) * PERIOD_NS) / 1e9
    n_in = np.array([4] * N_SETS)
    n_in[DROPPED[1]] = 3
    jitter = np.array([np.mean([j for c, j in enumerate(JITTER_NS) if (c, i) != DROPPED])
                       for i in range(N_SETS)]) / 1e9
    for seq in seqs:
        assert len(seq) == N_SETS
        np.testing.assert_allclose(seq.timestamps, want_t + jitter, atol=1e-9)
        for i, frames in seq.frames():
            for c, f in enumerate(frames):
                if (c, i) == DROPPED:
                    assert f.image is None and "dropped" in f.problem
                else:                 # mono8, rgb8, png and 12-bit mono16 all read exactly
                    assert f.problem is None
                    np.testing.assert_array_equal(f.image, _grey(CAMS[c], i))
    with pytest.raises(InputError, match=r"cameras hold different frames \(cam0: 8, cam1: 8, "
                                         r"cam2: 7, cam3: 8\)"):
        open_sequence(bags / "ros2", CAMS)


def test_group_stamps_tolerance_drops_and_duplicates():
    p = 100_000_000
    cam0 = np.arange(6) * p
    cam1 = np.delete(np.arange(6) * p + 3_000_000, 2)        # drops set 2, 3 ms late
    means, index, tol = group_stamps([cam0, cam1], None)
    assert tol == pytest.approx(0.25 * p)
    assert len(means) == 6 and list(index[1]) == [0, 1, -1, 2, 3, 4]
    assert means[0] == pytest.approx(1_500_000) and means[2] == pytest.approx(2 * p)
    means, index, _ = group_stamps([cam0, cam1], 0.001)       # 1 ms: nothing pairs up
    assert len(means) == 11
    means, index, _ = group_stamps([np.array([0, 10, p])], None)  # two images in one window
    assert list(index[0]) == [0, 1, 2]


@pytest.mark.slow
def test_track_on_a_bag_equals_track_on_the_folders(bags, tmp_path):
    _track_bags_and_folders(bags, tmp_path)


def _track_bags_and_folders(bags, tmp_path):
    """`mvba track` on the folders and on both bags: the same tracks; returns the folders'."""
    cfg = tmp_path / "track.yaml"
    cfg.write_text("allow_missing_frames: true\nprocesses: 1\n")
    rig = str(UAV / "rig.yaml")
    times = open_sequence(bags / "ros2", CAMS, allow_missing_frames=True).timestamps
    folders = _folder_copy(tmp_path, times)
    outs = {}
    for name, seq, extra in (("folders", folders, []), ("ros2", bags / "ros2", []),
                             ("ros1", bags / "run.bag",
                              ["--topics", ",".join(f"{c}=/{c}/image_raw" for c in CAMS)])):
        outs[name] = tmp_path / f"out_{name}"
        code, err = run_cli(["track", str(seq), "--rig", rig, "--out", str(outs[name]),
                             "--config", str(cfg), "-q", *extra])
        assert code == 0, err
    ref = np.load(outs["folders"] / "tracks.npz")
    for name in ("ros2", "ros1"):
        got = np.load(outs[name] / "tracks.npz")
        assert set(got.files) == set(ref.files) and len(ref["frame"]) > 1000
        for key in ref.files:
            if key == "stats_json":                 # holds paths and run times
                continue
            np.testing.assert_array_equal(got[key], ref[key], err_msg=f"{name}: {key}")
        t = load_tracks(outs[name] / "tracks.npz")
        assert t.frame_status[DROPPED[1], DROPPED[0]] == FRAME_MISSING
        assert (t.frame_status == FRAME_OK).sum() == 4 * N_SETS - 1
        assert not np.any((t.frame == DROPPED[1]) & (t.camera == DROPPED[0]))
    return ref


@pytest.mark.slow
def test_mvba_run_on_a_ros1_bag_tracks_and_reconstructs_like_track(bags, tmp_path):
    """`mvba run BAG --rig --topics` (issue 16): the same tracks as `mvba track` on the
    folders, then a reconstruction and a COLMAP export; no compare-batch here (no images)."""
    (tmp_path / "track").mkdir()
    ref = _track_bags_and_folders(bags, tmp_path / "track")
    (tmp_path / "track.yaml").write_text("allow_missing_frames: true\nprocesses: 1\n")
    (tmp_path / "run.yaml").write_text("track_config: track.yaml\n")
    code, err = run_cli(["run", str(bags / "run.bag"), "--rig", str(UAV / "rig.yaml"),
                         "--topics", ",".join(f"{c}=/{c}/image_raw" for c in CAMS),
                         "--out", str(tmp_path / "out"), "--config", str(tmp_path / "run.yaml"),
                         "--no-compare", "-q"])
    assert code == 0, err
    got = np.load(tmp_path / "out" / "tracks" / "tracks.npz")
    for key in ref.files:
        if key != "stats_json":
            np.testing.assert_array_equal(got[key], ref[key], err_msg=key)
    assert (tmp_path / "out" / "reconstruction" / "colmap" / "points3D.bin").is_file()


@pytest.mark.parametrize("case_id, extra", [
    ("cli-run-bag-without-rig", []),
    ("cli-run-rig-missing", ["--rig", "<tmp>/nope.yaml"]),
    ("cli-run-rig-and-calib", ["--rig", "<tmp>/nope.yaml", "--calib", "<tmp>"]),
    ("cli-run-topics-malformed", ["--topics", "cam0"]),
])
def test_mvba_run_bag_errors_before_any_work(case_id, extra, tmp_path):
    """`mvba run` with a ROS bag: the rows of docs/bad_inputs.md, one line, nothing written."""
    from test_fuzz_readers import doc_messages

    (tmp_path / "run.bag").write_bytes(b"not read before the rig is known")
    args = [a.replace("<tmp>", str(tmp_path)) for a in extra]
    code, err = run_cli(["run", str(tmp_path / "run.bag"), "--out", str(tmp_path / "out"),
                         "--no-compare", *args])
    lines = message_lines(err)
    assert code == 1 and len(lines) == 1, err
    assert lines[0].replace(str(tmp_path), "<tmp>") == doc_messages()[case_id]
    assert not (tmp_path / "out").exists()


BAD_BAGS = [   # id in docs/bad_inputs.md, what to build under <tmp>, extra arguments
    ("bag-missing-topic", "ros2", ["--topics", "cam0=/nope"]),
    ("bag-not-a-bag", "junk.bag", []),
    ("bag-bad-metadata", "junk2", []),
    ("bag-unknown-encoding", "bayer", []),
    ("bag-topics-malformed", "ros2", ["--topics", "cam0"]),
    ("bag-topics-unknown-camera", "ros2", ["--topics", "cam9=/cam0/image_raw"]),
]


def _build(tmp, what):
    if what == "ros2":
        write_bag(tmp / what, ros1=False, n_sets=2)
    elif what == "bayer":
        write_bag(tmp / what, ros1=False, n_sets=2, encoding="bayer_rggb8")
    elif what == "junk.bag":
        (tmp / what).write_bytes(b"not a bag")
    else:
        (tmp / what).mkdir()
        (tmp / what / "metadata.yaml").write_text("rosbag2_bagfile_information: 3\n")
    return tmp / what


@pytest.mark.parametrize("case_id, what, extra", BAD_BAGS, ids=[c[0] for c in BAD_BAGS])
def test_bad_bags_are_one_line_errors(case_id, what, extra, tmp_path):
    from test_fuzz_readers import doc_messages

    before = sorted(p.name for p in tmp_path.iterdir())
    seq = _build(tmp_path, what)
    code, err = run_cli(["track", str(seq), "--rig", str(UAV / "rig.yaml"),
                         "--out", str(tmp_path / "out"), *extra])
    lines = message_lines(err)
    assert code == 1 and len(lines) == 1, err
    assert lines[0].replace(str(tmp_path), "<tmp>") == doc_messages()[case_id]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(before + [what])  # no --out


def test_parse_topics():
    assert parse_topics(" cam0=/a , cam1=/b/c,") == {"cam0": "/a", "cam1": "/b/c"}
    with pytest.raises(InputError, match="expected CAMERA=TOPIC"):
        parse_topics("cam0=")


def _frames_of_bag(path, messages):
    """The frames `open_sequence` reads from a ROS 2 bag whose one camera topic `/cam0/image`
    holds `messages` (msgtype, field dict), one per frame set."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    t = ts.types
    with Writer(path, version=9) as writer:
        conn = writer.add_connection("/cam0/image", messages[0][0], typestore=ts)
        for i, (msgtype, fields) in enumerate(messages):
            stamp = 10**9 + i * PERIOD_NS
            header = t["std_msgs/msg/Header"](
                stamp=t["builtin_interfaces/msg/Time"](sec=stamp // 10**9,
                                                       nanosec=stamp % 10**9), frame_id="cam0")
            msg = t[msgtype](header=header, **fields)
            writer.write(conn, stamp, ts.serialize_cdr(msg, msgtype))
    seq = open_sequence(path, ["cam0"], allow_missing_frames=True, prefetch=0)
    return [fs[0] for _, fs in seq.frames()]


def _raw(img, enc, big=False, pad=0):
    """sensor_msgs/Image fields of `img` as `enc`, big-endian words, `pad` bytes per row."""
    h, w = img.shape[:2]
    rows = img.astype(img.dtype.newbyteorder(">" if big else "<")).reshape(h, -1).view(np.uint8)
    rows = np.hstack([rows, np.zeros((h, pad), np.uint8)])
    return "sensor_msgs/msg/Image", dict(encoding=enc, height=h, width=w, is_bigendian=int(big),
                                         step=rows.shape[1], data=rows.ravel())


def _compressed(fmt, data):
    return "sensor_msgs/msg/CompressedImage", dict(format=fmt, data=np.frombuffer(data, np.uint8))


def test_raw_encodings_padding_big_endian_and_jpeg(tmp_path):
    """What `open_sequence` reads from bags of bgr8 / rgb8 with row padding, 12-bit mono16
    big-endian, a jpeg CompressedImage and a too short mono8 message (a frame problem)."""
    grey = _grey("cam1", 3)
    bgr = np.dstack([grey, (grey // 2), 255 - grey])

    def frame(name, msg):
        f = _frames_of_bag(tmp_path / name, [msg])[0]
        assert f.problem is None, f.problem
        return f.image

    want = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    np.testing.assert_array_equal(frame("bgr", _raw(bgr, "bgr8", pad=6)), want)
    np.testing.assert_array_equal(frame("rgb", _raw(bgr[:, :, ::-1].copy(), "rgb8")), want)
    twelve = grey.astype(np.uint16) << 4
    twelve[0, 0] = 4095                                  # 12 bits in use: shifted by 4
    got = frame("mono16", _raw(twelve, "mono16", big=True, pad=2))
    np.testing.assert_array_equal(got[1:], grey[1:])
    ok, jpg = cv2.imencode(".jpg", grey)
    np.testing.assert_array_equal(frame("jpeg", _compressed("mono8; jpeg compressed",
                                                            jpg.tobytes())),
                                  cv2.imdecode(jpg, cv2.IMREAD_UNCHANGED))
    msgtype, short = _raw(grey, "mono8")
    short["data"] = short["data"][:-10]
    f = _frames_of_bag(tmp_path / "short", [(msgtype, short)])[0]
    assert f.image is None and "bytes for a 752x480 mono8 image" in f.problem


@pytest.mark.parametrize("name, data", [("run.bag", "run.bag"), ("ros2", "ros2/ros2.db3"),
                                        ("mcap", "mcap/mcap.mcap")])
def test_damaged_bags_are_input_errors_or_missing_frames(bags, name, data, tmp_path):
    """Truncated bags and bags with flipped bytes: an `InputError` or frames with a problem,
    never another exception (a traceback)."""
    rng = np.random.default_rng(7)
    whole = (bags / data).read_bytes()
    outcomes = []
    for k in range(12):
        dst = tmp_path / str(k) / name
        if (bags / name).is_dir():
            shutil.copytree(bags / name, dst)
        else:
            dst.parent.mkdir()
            shutil.copy(bags / name, dst)
        b = bytearray(whole[:int(len(whole) * (0.2 + 0.15 * k))] if k < 5 else whole)
        for pos in (rng.integers(0, len(b), 20 if k < 9 else 2000) if k >= 5 else ()):
            b[pos] ^= 0xFF
        (dst.parent / data).write_bytes(bytes(b))
        try:
            seq = open_sequence(dst, CAMS, allow_missing_frames=True, prefetch=0)
            problems = [f.problem for _, fs in seq.frames() for f in fs if f.problem]
            outcomes.append(f"read, {len(problems)} problems")
        except InputError as e:
            assert "\n" not in str(e) and str(dst) in str(e)
            outcomes.append("InputError")
    assert outcomes[:5] == ["InputError"] * 5               # every truncation found at open


def test_compressed_16_bit_png_uses_its_sbit_like_a_folder_png(tmp_path):
    """A dark 12-bit image in a 16-bit PNG: without sBIT its values (< 2048) read as 11 -> 12
    bits in use; with sBIT 16 it is not brightened, with sBIT 12 it is shifted by 4 — the
    same as `open_sequence` reads the file from a folder."""
    from test_bad_inputs_images import _with_sbit

    grey = _grey("cam0", 0)
    dark = (grey // 2).astype(np.uint16) << 4
    ok, png = cv2.imencode(".png", dark)
    for bits, want in ((16, grey // 2 >> 4), (12, grey // 2)):
        data = _with_sbit(png.tobytes(), bits)
        f = _frames_of_bag(tmp_path / str(bits), [_compressed("png", data)])[0]
        np.testing.assert_array_equal(f.image, want)


def test_a_dark_frame_of_a_12_bit_topic_keeps_the_topic_depth(tmp_path):
    """mono16 topic of 12-bit data whose second image is dark (values < 512): it is scaled by
    the topic's depth (12 bits: >> 4), not brightened by its own (10 bits: >> 2)."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    t = ts.types
    grey = _grey("cam0", 0)
    images = [grey, grey // 8, grey]
    with Writer(tmp_path / "b", version=9) as writer:
        conn = writer.add_connection("/cam0/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        for i, img in enumerate(images):
            stamp = t["builtin_interfaces/msg/Time"](sec=1, nanosec=i * PERIOD_NS)
            words = img.astype(np.uint16) << 4
            msg = t["sensor_msgs/msg/Image"](
                header=t["std_msgs/msg/Header"](stamp=stamp, frame_id="cam0"),
                height=words.shape[0], width=words.shape[1], encoding="mono16",
                is_bigendian=0, step=2 * words.shape[1],
                data=np.frombuffer(words.tobytes(), np.uint8))
            writer.write(conn, 10**9 + i * PERIOD_NS,
                         ts.serialize_cdr(msg, "sensor_msgs/msg/Image"))
    assert int(grey.max()) >= 128 and int((grey // 8).max()) < 32      # 12 vs 10 bits in use
    seq = open_sequence(tmp_path / "b", ["cam0"])
    got = [fs[0].image for _, fs in seq.frames()]
    for g, want in zip(got, images):
        np.testing.assert_array_equal(g, want)
