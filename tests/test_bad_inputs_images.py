"""Issue 14: images of more than 8 bits read with their real bit depth (12-bit data in 16-bit
PNGs read as "dark" before: `to_gray8` shifted every 16-bit image by 8 bits)."""
from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from _cli import SAMPLE
from mvba.io.images import open_sequence, png_significant_bits, to_gray8


def _with_sbit(png: bytes, bits: int) -> bytes:
    """`png` with an sBIT chunk (grey: one byte) right after IHDR."""
    ihdr_end = 8 + 8 + 13 + 4
    body = b"sBIT" + bytes([bits])
    chunk = struct.pack(">I", 1) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    return png[:ihdr_end] + chunk + png[ihdr_end:]


@pytest.fixture(scope="module")
def gray8() -> np.ndarray:
    img = cv2.imread(str(SAMPLE / "uav" / "cam0" / "000000.png"), cv2.IMREAD_UNCHANGED)
    return to_gray8(img)


@pytest.mark.parametrize("bits", [10, 12, 14, 16])
def test_high_bit_depth_png_reads_like_the_8_bit_image(tmp_path, gray8, bits):
    """The sample image stored right-aligned with `bits` bits in a 16-bit PNG (no sBIT) reads
    back as the 8-bit image (exactly: the low bits are the 8-bit value's shifted copy)."""
    data = (gray8.astype(np.uint16) << (bits - 8)) | ((1 << (bits - 8)) - 1)
    cam = tmp_path / "seq" / "cam0"
    cam.mkdir(parents=True)
    assert cv2.imwrite(str(cam / "000000.png"), data)
    seq = open_sequence(tmp_path / "seq", ["cam0"])
    (_, frames), = list(seq.frames(0))
    np.testing.assert_array_equal(frames[0].image, gray8)


def test_sbit_chunk_sets_the_depth(tmp_path, gray8):
    """A dark 16-bit image whose sBIT says 16 is not brightened (values < 4096 would otherwise
    read as 12-bit); an sBIT of 12 gives the 12-bit scaling."""
    dark = (gray8.astype(np.uint16) << 4)               # 12-bit values ...
    ok, png = cv2.imencode(".png", dark)
    p16 = tmp_path / "a16.png"
    p16.write_bytes(_with_sbit(png.tobytes(), 16))       # ... declared as 16 significant bits
    p12 = tmp_path / "a12.png"
    p12.write_bytes(_with_sbit(png.tobytes(), 12))
    assert png_significant_bits(p16) == 16 and png_significant_bits(p12) == 12
    img = cv2.imread(str(p16), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.dtype == np.uint16
    np.testing.assert_array_equal(to_gray8(img, png_significant_bits(p16)), gray8 >> 4)
    np.testing.assert_array_equal(to_gray8(img, png_significant_bits(p12)), gray8)
    assert png_significant_bits(SAMPLE / "uav" / "cam0" / "000000.png") is None
    assert png_significant_bits(tmp_path / "absent.png") is None
    (tmp_path / "x.png").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    assert png_significant_bits(tmp_path / "x.png") is None


def test_12_bit_sequence_is_tracked_not_dark(tmp_path, gray8):
    """`mvba track` on 2 frame sets of 12-bit PNGs: no frame reported dark (issue 14 trial)."""
    from _cli import run_cli
    from mvba.tracking import load_tracks

    seq = tmp_path / "seq"
    src = SAMPLE / "uav"
    (seq).mkdir()
    (seq / "rig.yaml").write_bytes((src / "rig.yaml").read_bytes())
    for cam in ("cam0", "cam1", "cam2", "cam3"):
        (seq / cam).mkdir()
        for name in ("000000.png", "000001.png"):
            img = to_gray8(cv2.imread(str(src / cam / name), cv2.IMREAD_UNCHANGED))
            cv2.imwrite(str(seq / cam / name), img.astype(np.uint16) << 4)
    rc, err = run_cli(["track", str(seq), "--out", str(tmp_path / "t"), "--quiet"])
    assert rc == 0, err
    t = load_tracks(tmp_path / "t" / "tracks.npz")
    assert (t.frame_status == 0).all(), t.frame_status
    assert len(t) > 100


def test_to_gray8_keeps_8_bit_and_float(gray8):
    np.testing.assert_array_equal(to_gray8(gray8), gray8)
    np.testing.assert_array_equal(to_gray8(gray8.astype(np.float32) / 255.0),
                                  (gray8.astype(np.float64) / 255.0 * 255).astype(np.uint8))
    assert to_gray8(np.zeros((4, 4), np.uint16)).max() == 0
    full = np.full((2, 2), 65535, np.uint16)
    assert to_gray8(full).max() == 255 and to_gray8(full, 12).max() == 255   # clipped
