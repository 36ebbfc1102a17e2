"""mvba.io.images: image folders and videos per camera, streaming, timestamps, bad input."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from mvba.errors import InputError
from mvba.io.images import natural_key, open_sequence, to_gray8


def _frames(n=8, h=48, w=64):
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur((rng.random((h, w)) * 255).astype(np.uint8), (0, 0), 1.5)
    return [np.roll(base, i, axis=1) for i in range(n)]


def _folder(root, name, frames, ext=".png"):
    (root / name).mkdir(parents=True)
    for i, f in enumerate(frames):
        cv2.imwrite(str(root / name / f"{i:06d}{ext}"), f)


def _video(path, frames, fps=25.0):
    h, w = frames[0].shape
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h), False)
    assert vw.isOpened()
    for f in frames:
        vw.write(f)
    vw.release()


def test_natural_order_and_grey_conversion():
    names = ["img10", "img2", "img1", "img100"]
    assert sorted(names, key=natural_key) == ["img1", "img2", "img10", "img100"]
    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 2] = 200                                           # red
    g = to_gray8(bgr)
    assert g.shape == (4, 5) and g.dtype == np.uint8 and 55 <= g[0, 0] <= 65
    assert to_gray8(np.full((2, 2), 65535, np.uint16)).max() == 255
    assert to_gray8(np.full((2, 2, 4), 9, np.uint8)).shape == (2, 2)
    assert to_gray8(np.full((2, 2), 0.5, np.float32))[0, 0] == 127


def test_folder_and_video_cameras_stream_the_same_frames(tmp_path):
    frames = _frames()
    _folder(tmp_path, "cam0", frames)
    _video(tmp_path / "cam1.avi", frames)
    seq = open_sequence(tmp_path, ["cam0", "cam1"])
    assert len(seq) == 8 and seq.frame_names[0] == "000000"
    assert np.allclose(seq.timestamps, np.arange(8) / 25.0)         # the video's rate
    got = list(seq.frames())
    assert [i for i, _ in got] == list(range(8))
    for i, fr in got:
        assert np.array_equal(fr[0].image, frames[i])              # PNG: exact
        err = np.abs(fr[1].image.astype(int) - frames[i]).mean()    # MJPG: close
        assert err < 6
    # starting in the middle (resume) gives the same images, with or without prefetching
    late = list(open_sequence(tmp_path, ["cam0", "cam1"], prefetch=0).frames(start=5))
    assert [i for i, _ in late] == [5, 6, 7]
    for (_i, a), (_j, b) in zip(late, got[5:]):
        assert np.array_equal(a[0].image, b[0].image) and np.array_equal(a[1].image, b[1].image)


def test_stopping_early_releases_the_reader(tmp_path):
    _folder(tmp_path, "cam0", _frames(30))
    gen = open_sequence(tmp_path, ["cam0"], prefetch=2).frames()
    for i, _ in gen:
        if i == 3:
            break
    gen.close()                                                    # no hang, no exception
    import threading

    assert not any(t.name == "mvba-image-reader" and t.is_alive()
                   for t in threading.enumerate())


def test_timestamps_file_and_frame_rate(tmp_path):
    _folder(tmp_path, "cam0", _frames(4))
    assert np.allclose(open_sequence(tmp_path, ["cam0"], frame_rate=10).timestamps,
                       [0, 0.1, 0.2, 0.3])
    (tmp_path / "timestamps.txt").write_text("# seconds\n1.0\n1.5\n\n2.0\n2.5\n")
    assert np.allclose(open_sequence(tmp_path, ["cam0"]).timestamps, [1, 1.5, 2, 2.5])
    (tmp_path / "timestamps.txt").write_text("1\n2\nx\n4\n")
    with pytest.raises(InputError, match=r"timestamps.txt:3"):
        open_sequence(tmp_path, ["cam0"])
    (tmp_path / "timestamps.txt").write_text("1\n3\n2\n4\n")
    with pytest.raises(InputError, match="increasing"):
        open_sequence(tmp_path, ["cam0"])


def test_bad_sequences_are_clear_errors(tmp_path):
    with pytest.raises(InputError, match="sequence folder not found"):
        open_sequence(tmp_path / "nope", ["cam0"])
    _folder(tmp_path, "cam0", _frames(3))
    with pytest.raises(InputError, match=r"no image folder 'cam1/' or video 'cam1.mp4'.*cam0"):
        open_sequence(tmp_path, ["cam0", "cam1"])
    cv2.imwrite(str(tmp_path / "cam0" / "000001.jpg"), _frames(1)[0])
    with pytest.raises(InputError, match="share the frame name '000001'"):
        open_sequence(tmp_path, ["cam0"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no images"):
        open_sequence(tmp_path, ["empty"])
    (tmp_path / "camv.mp4").write_bytes(b"not a video at all")
    with pytest.raises(InputError, match="cannot open the video"):
        open_sequence(tmp_path, ["camv"])


def test_unreadable_image_is_reported_not_raised(tmp_path):
    _folder(tmp_path, "cam0", _frames(4))
    (tmp_path / "cam0" / "000002.png").write_bytes(b"garbage")
    frames = list(open_sequence(tmp_path, ["cam0"]).frames())
    assert frames[2][1][0].image is None and "000002.png" in frames[2][1][0].problem
    assert all(f[1][0].image is not None for k, f in enumerate(frames) if k != 2)


def test_tracking_a_video_sequence(tmp_path):
    """The stage on videos (one .avi per camera) with the rig beside them."""
    from test_tracking_helpers import MiniWorld, trajectory, write_sequence, yaw_rig

    from mvba.tracking import load_tracks, track

    rig = yaw_rig(188, 120)
    write_sequence(tmp_path / "png", MiniWorld(4), rig, trajectory(12, speed=0.04))
    for cam in rig.names:
        frames = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
                  for p in sorted((tmp_path / "png" / cam).glob("*.png"))]
        (tmp_path / "vid").mkdir(exist_ok=True)
        _video(tmp_path / "vid" / f"{cam}.avi", frames, fps=20.0)
    rig.save(tmp_path / "vid" / "rig.yaml")
    t = load_tracks(track({"outliers": {"long_gap": 6}}, tmp_path / "vid", None,
                          tmp_path / "out"))
    assert t.num_frames == 12 and t.frame_names[-1] == "000011"
    assert np.allclose(np.diff(t.timestamps), 0.05)
    assert len(t) > 500 and len(np.unique(t.frame)) == 12
