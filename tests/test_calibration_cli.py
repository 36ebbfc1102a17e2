"""`mvba calibrate` through the CLI: a small drawn two-camera set end to end, and bad input (one
line on stderr, exit code 1, nothing written)."""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from cli.main import cli
from mvba.errors import InputError, OutputError
from mvba.geometry import so3_exp
from mvba.rig import Rig

NX, NY, SQ = 9, 6, 0.03
K = np.array([[420.0, 0, 319.5], [0, 420.0, 239.5], [0, 0, 1]])
CAM1_FROM_CAM0_R = so3_exp(np.array([0.01, 0.15, -0.02]))
CAM1_FROM_CAM0_T = np.array([-0.12, 0.004, 0.01])


def board_texture(px_per_square: int = 24, margin: int = 1) -> tuple[np.ndarray, float]:
    """Chessboard texture (white margin) and the texture coordinate of corner (0, 0)."""
    n = px_per_square
    W, H = (NX + 1 + 2 * margin) * n, (NY + 1 + 2 * margin) * n
    tex = np.full((H, W), 235, np.uint8)
    for b in range(NY + 1):
        for a in range(NX + 1):
            if (a + b) % 2 == 0:
                y, x = (b + margin) * n, (a + margin) * n
                tex[y:y + n, x:x + n] = 25
    return tex, (margin + 1) * n - 0.5


def draw(R: np.ndarray, t: np.ndarray, size=(640, 480)) -> np.ndarray:
    """Pinhole image of the board with cam_from_board (R, t)."""
    tex, u0 = board_texture()
    k = SQ / 24.0
    A = np.array([[k, 0, -k * u0], [0, k, -k * u0], [0, 0, 1.0]])
    H = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ A
    return cv2.warpPerspective(tex, H, size, flags=cv2.INTER_LINEAR, borderValue=120)


def board_poses(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    centre = np.array([NX - 1, NY - 1, 0.0]) * SQ / 2
    out = []
    for _ in range(n):
        R = so3_exp(np.r_[rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.3, 0.3)])
        c = np.array([rng.uniform(-0.06, 0.06), rng.uniform(-0.04, 0.04), rng.uniform(0.45, 0.6)])
        out.append((R, c - R @ centre))
    return out


def write_set(root, frames_cam0, frames_cam1, n_frames=10, blank=False, seed=0):
    """Two pinhole cameras; camera c sees the board in frames_c (blank images elsewhere)."""
    poses = board_poses(n_frames, seed)
    for c, frames in enumerate([frames_cam0, frames_cam1]):
        d = root / f"cam{c}"
        d.mkdir(parents=True, exist_ok=True)
        for f in range(n_frames):
            R, t = poses[f]
            if c == 1:
                R, t = CAM1_FROM_CAM0_R @ R, CAM1_FROM_CAM0_R @ t + CAM1_FROM_CAM0_T
            img = draw(R, t) if (f in frames and not blank) else np.full((480, 640), 120, np.uint8)
            cv2.imwrite(str(d / f"{f:06d}.png"), img)
    return root


@pytest.fixture
def target(tmp_path):
    p = tmp_path / "board.yaml"
    p.write_text(f"type: chessboard\ninner_corners: [{NX}, {NY}]\nsquare_size: {SQ}\n")
    return p


def run(args):
    return CliRunner().invoke(cli, args, catch_exceptions=False)


def test_help_explains_the_folder_layout():
    res = run(["calibrate", "--help"])
    assert res.exit_code == 0
    for text in ("IMAGES_DIR/cam0/000000.png", "same file name", "--model", "cam2=EUCM",
                 "--overwrite", "calibration_report.json"):
        assert text in res.output


def test_two_camera_set_end_to_end(tmp_path, target):
    imgs = write_set(tmp_path / "imgs", range(10), range(10), n_frames=10)
    out = tmp_path / "out" / "rig.yaml"
    res = run(["calibrate", str(imgs), "--target", str(target), "--model", "PINHOLE",
               "--model", "cam1=OPENCV", "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    rig = Rig.load(out)
    assert [c.camera.model_name for c in rig.cameras] == ["PINHOLE", "OPENCV"]
    for c in rig.cameras:
        assert abs(c.camera.params[0] / 420.0 - 1) < 3e-3
        assert np.all(np.abs(c.camera.params[2:4] - [319.5, 239.5]) < 1.5)
    R1 = rig.cameras[1].cam_from_rig.rotation_matrix
    ang = math.degrees(np.linalg.norm(cv2.Rodrigues(R1 @ CAM1_FROM_CAM0_R.T)[0]))
    assert ang < 0.1
    assert np.linalg.norm(rig.cameras[1].cam_from_rig.translation - CAM1_FROM_CAM0_T) < 2e-3
    rep = json.loads((out.parent / "calibration_report.json").read_text())
    assert rep["summary"]["cameras"] == 2 and rep["summary"]["frames_used"] == 10
    assert 0.0 < rep["summary"]["rms_px"] < 0.3
    assert {v["camera"] for v in rep["views"]} == {"cam0", "cam1"}
    assert rep["cameras"][1]["sigma"]["fx"] > 0
    assert rep["cameras"][1]["cam_from_rig"]["sigma_rotation_deg"][0] > 0
    # rig.yaml carries the same a-priori precision (compare-batch's calibration prior); the
    # reference camera's pose was held: unknown
    for c, rc in zip(rep["cameras"], rig.cameras):
        np.testing.assert_allclose(rc.sigma.params, [c["sigma"][n] for n in
                                                     rc.camera.param_names], rtol=1e-9)
        if c["cam_from_rig"].get("fixed"):
            assert np.isnan(rc.sigma.rotation).all() and np.isnan(rc.sigma.translation).all()
        else:
            np.testing.assert_allclose(np.degrees(rc.sigma.rotation),
                                       c["cam_from_rig"]["sigma_rotation_deg"], rtol=1e-9)
            np.testing.assert_allclose(1e3 * rc.sigma.translation,
                                       c["cam_from_rig"]["sigma_translation_mm"], rtol=1e-9)
    assert rig.cameras[0].sigma is not None and rig.cameras[1].sigma is not None
    for name in ("residuals", "coverage", "view_rms"):
        png = out.parent / f"calibration_{name}.png"
        img = cv2.imread(str(png))
        assert img is not None and img.shape[0] > 300 and img.std() > 5
    # a second run skips the finished calibration unless --overwrite
    mtime = out.stat().st_mtime_ns
    res = run(["calibrate", str(imgs), "--target", str(target), "--model", "PINHOLE",
               "--model", "cam1=OPENCV", "--out", str(out)])
    assert res.exit_code == 0 and "skipped" in res.output and out.stat().st_mtime_ns == mtime
    # another config (other camera models): not reused, the reason given (issue 14)
    with pytest.raises(OutputError, match=r"not reused \(its inputs differ: another config\)"):
        run(["calibrate", str(imgs), "--target", str(target), "--out", str(out)])


def _assert_one_line_error(res, out_dir, *fragments):
    assert res.exit_code == 1, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mvba: error: "), res.stderr
    for f in fragments:
        assert f in lines[0], lines[0]
    assert not out_dir.exists() or not any(out_dir.iterdir())


@pytest.fixture
def invoke():
    """Invoke `mvba` as the console script does (MvbaError -> one line, exit 1)."""
    import subprocess
    import sys

    def _run(args):
        return subprocess.run([sys.executable, "-c", "from cli.main import main; main()", *args],
                              capture_output=True, text=True)
    return _run


class _Res:
    def __init__(self, p):
        self.exit_code, self.stderr, self.output = p.returncode, p.stderr, p.stdout + p.stderr


def test_folder_without_images(tmp_path, target, invoke):
    (tmp_path / "imgs" / "cam0").mkdir(parents=True)
    out = tmp_path / "out"
    res = _Res(invoke(["calibrate", str(tmp_path / "imgs"), "--target", str(target),
                       "--out", str(out / "rig.yaml")]))
    _assert_one_line_error(res, out, "no images found", "IMAGES_DIR/cam0/*.png")


def test_images_of_different_sizes(tmp_path, target, invoke):
    imgs = write_set(tmp_path / "imgs", range(4), range(4), n_frames=4)
    cv2.imwrite(str(imgs / "cam1" / "000002.png"), np.zeros((240, 320), np.uint8))
    out = tmp_path / "out"
    res = _Res(invoke(["calibrate", str(imgs), "--target", str(target),
                       "--out", str(out / "rig.yaml")]))
    _assert_one_line_error(res, out, "cam1", "images of different sizes", "640x480: 3 images",
                           "320x240: 1 images")


def test_board_never_found(tmp_path, target, invoke):
    imgs = write_set(tmp_path / "imgs", range(6), [], n_frames=6)
    out = tmp_path / "out"
    res = _Res(invoke(["calibrate", str(imgs), "--target", str(target),
                       "--out", str(out / "rig.yaml")]))
    _assert_one_line_error(res, out, "cam1: the board (chessboard 9x6 inner corners, 30 mm "
                                     "squares) was not found in any of its 6 images")


def test_unknown_target_key(tmp_path, invoke):
    imgs = write_set(tmp_path / "imgs", range(2), range(2), n_frames=2)
    bad = tmp_path / "bad.yaml"
    bad.write_text("type: chessboard\ninner_corners: [9, 6]\nsquare_size: 0.03\ncolour: red\n")
    out = tmp_path / "out"
    res = _Res(invoke(["calibrate", str(imgs), "--target", str(bad),
                       "--out", str(out / "rig.yaml")]))
    _assert_one_line_error(res, out, "bad.yaml: unknown key 'colour' for a chessboard target")


def test_camera_never_connected(tmp_path, target, invoke):
    imgs = write_set(tmp_path / "imgs", range(0, 6), range(6, 12), n_frames=12)
    out = tmp_path / "out"
    res = _Res(invoke(["calibrate", str(imgs), "--target", str(target), "--model", "PINHOLE",
                       "--out", str(out / "rig.yaml")]))
    _assert_one_line_error(res, out, "camera cam1 never sees the board at the same time as cam0")


def test_bad_model_is_a_usage_error(tmp_path, target):
    res = CliRunner().invoke(cli, ["calibrate", str(tmp_path), "--target", str(target),
                                   "--model", "FISHEYE", "--out", str(tmp_path / "rig.yaml")])
    assert res.exit_code == 2 and "unknown camera model 'FISHEYE'" in res.output


def test_unknown_camera_in_model_override(tmp_path, target, invoke):
    imgs = write_set(tmp_path / "imgs", range(6), range(6), n_frames=6)
    out = tmp_path / "out"
    res = _Res(invoke(["calibrate", str(imgs), "--target", str(target), "--model", "cam7=EUCM",
                       "--out", str(out / "rig.yaml")]))
    _assert_one_line_error(res, out, "camera_models names camera 'cam7'", "cam0, cam1")


def test_calibrate_names_an_empty_camera_folder_and_takes_only_the_listed_cameras(tmp_path):
    """An empty camera folder was dropped silently and any image sub-folder was taken for a
    camera (issue 14): now the empty folder is an error, and --cameras picks the folders."""
    from _cli import message_lines, run_cli

    from mvba.calibration.detect import list_images

    root = tmp_path / "imgs"
    for cam in ("cam0", "cam1", "preview"):
        (root / cam).mkdir(parents=True)
        for i in range(2):
            (root / cam / f"{i:06d}.png").write_bytes(b"")
    (root / "cam2").mkdir()
    code, err = run_cli(["calibrate", str(root), "--target", "configs/targets/chessboard.yaml",
                         "--out", str(tmp_path / "o" / "rig.yaml")])
    lines = message_lines(err)
    assert code == 1 and len(lines) == 1 and "cam2: empty folder" in lines[0], err
    assert not (tmp_path / "o").exists()
    assert list_images(root, ["cam1", "cam0"]).camera_names == ["cam1", "cam0"]
    with pytest.raises(InputError, match="cam3.*no such folder"):
        list_images(root, ["cam0", "cam3"])
    (root / "cam2").rmdir()
    assert list_images(root).camera_names == ["cam0", "cam1", "preview"]   # all image folders
