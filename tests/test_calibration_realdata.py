"""Calibration on real fisheye images in ../shared/data (beside the repository; skipped where it
is absent). References, from ../shared/data/README.md:

- CamOdoCal 185 deg set (1280x960, 9x6 inner corners, 120 mm): an OpenCV KB4 fit gives
  c ~ (639.4, 477.4), fx ~ 383.
- OCamCalib set (748x480, 6x8 inner corners, 117 mm): OCamCalib's own centre in
  calib_results.txt is row 241.0, col 385.8 (C convention, i.e. mvba's pixel convention).

"Same detections" comparison: cv2.fisheye.calibrate runs on exactly the views and corners that
mvba detected (views it cannot initialise are dropped from both, as its error message names
them), and mvba then calibrates those views without robust loss or rejection, so both minimise
the same pixel cost; with its defaults (robust, rejections) mvba's RMS is reported as well.
"""
from __future__ import annotations

import re

import cv2
import numpy as np
import pytest

from mvba.calibration.config import CalibrationConfig
from mvba.calibration.detect import list_images
from mvba.calibration.pipeline import calibrate_detections, detect_board
from mvba.calibration.target import target_from_dict

pytestmark = [pytest.mark.realdata, pytest.mark.slow]


def cv2_fisheye_reference(det, target):
    """cv2.fisheye.calibrate on the detections of camera 0: (rms over corners of |e| in px,
    K, D, frame indices used). Views cv2 cannot initialise are dropped (named in its error)."""
    obj = target.object_points()
    frames = list(np.flatnonzero(det.found[0]))
    while True:
        sel = [(det.camera == 0) & (det.frame == f) for f in frames]
        op = [obj[det.corner_id[s]].reshape(-1, 1, 3).astype(np.float64) for s in sel]
        ip = [det.pixel[s].reshape(-1, 1, 2).astype(np.float64) for s in sel]
        try:
            _, K, D, rv, tv = cv2.fisheye.calibrate(
                op, ip, det.image_sizes[0], np.zeros((3, 3)), np.zeros(4),
                flags=cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
                | cv2.fisheye.CALIB_CHECK_COND,
                criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12))
            break
        except cv2.error as e:
            m = re.search(r"input array (\d+)", str(e))
            if not m:
                raise
            frames.pop(int(m.group(1)))
    err = np.concatenate([(cv2.fisheye.projectPoints(o, r, t, K, D)[0] - i).reshape(-1, 2)
                          for o, i, r, t in zip(op, ip, rv, tv)])
    return float(np.sqrt(np.mean(np.sum(err ** 2, axis=1)))), K, D, frames


def _rms(res):
    return float(np.sqrt(np.mean(np.sum(res.pixel_residual ** 2, axis=1))))


@pytest.fixture(scope="module")
def camodocal(request):
    shared = request.getfixturevalue("shared_data")
    folder = shared / "fisheye185_mono_camodocal" / "images"
    if not folder.is_dir():
        pytest.skip(f"{folder} is absent")
    target = target_from_dict({"type": "chessboard", "inner_corners": [9, 6],
                               "square_size": 0.12})
    det, _ = detect_board(list_images(folder), target, CalibrationConfig())
    return det, target


@pytest.fixture(scope="module")
def ocamcalib(request):
    shared = request.getfixturevalue("shared_data")
    folder = shared / "fisheye_mono_ocamcalib"
    if not folder.is_dir():
        pytest.skip(f"{folder} is absent")
    target = target_from_dict({"type": "chessboard", "inner_corners": [6, 8],
                               "square_size": 0.117})
    det, _ = detect_board(list_images(folder), target, CalibrationConfig())
    return det, target


def test_camodocal_matches_cv2_fisheye_and_reference_centre(camodocal):
    det, target = camodocal
    assert 60 <= det.found.sum() <= 63          # README: OpenCV's classic finder gets 60/63
    rms_cv, K, _, frames = cv2_fisheye_reference(det, target)
    same = det.select(np.isin(det.frame, frames))
    plain = calibrate_detections(same, target, CalibrationConfig(loss="none",
                                                                 max_rejection_rounds=0))
    assert _rms(plain) <= 1.05 * rms_cv
    assert _rms(plain) >= 0.95 * rms_cv        # the same cost: not better by much either
    cam = plain.rig.cameras[0].camera
    np.testing.assert_allclose(cam.params[:2], K[[0, 1], [0, 1]], rtol=2e-3)
    robust = calibrate_detections(det, target, CalibrationConfig())
    assert _rms(robust) <= 1.05 * rms_cv
    c = robust.rig.cameras[0].camera.params[2:4]
    assert np.all(np.abs(c - [639.4, 477.4]) < 2.0), c
    assert 375 < robust.rig.cameras[0].camera.params[0] < 392
    # the report's uncertainty is small but not zero
    sd = np.sqrt(np.diag(robust.solution.covariance))
    assert 0.01 < sd[robust.solution.param_names.index("cam0.cx")] < 0.5


def test_ocamcalib_matches_cv2_fisheye_and_reference_centre(ocamcalib):
    det, target = ocamcalib
    assert det.found.sum() >= 14
    rms_cv, K, _, frames = cv2_fisheye_reference(det, target)
    same = det.select(np.isin(det.frame, frames))
    plain = calibrate_detections(same, target, CalibrationConfig(loss="none",
                                                                 max_rejection_rounds=0))
    assert 0.95 * rms_cv <= _rms(plain) <= 1.05 * rms_cv
    robust = calibrate_detections(det, target, CalibrationConfig())
    assert _rms(robust) <= 1.05 * rms_cv
    c = robust.rig.cameras[0].camera.params[2:4]
    # OCamCalib: centre row 241.0, col 385.8 (C convention = mvba's)
    assert abs(c[0] - 385.8) < 2.0 and abs(c[1] - 241.0) < 2.0, c


def test_eucm_on_camodocal_is_close_to_kb4(camodocal):
    """A second model on the same detections: EUCM fits this 185 deg lens nearly as well."""
    det, target = camodocal
    kb = calibrate_detections(det, target, CalibrationConfig())
    eu = calibrate_detections(det, target, CalibrationConfig(model="EUCM"))
    assert _rms(eu) < 1.5 * _rms(kb)
    assert np.all(np.abs(eu.rig.cameras[0].camera.params[2:4]
                         - kb.rig.cameras[0].camera.params[2:4]) < 2.0)


@pytest.mark.parametrize("case", ["camodocal", "ocamcalib"])
def test_image_blur_of_real_lenses_is_stable(case, request):
    """The board-edge blur (`mvba.calibration.blur`) of two real fisheye lenses. No reference
    blur is shipped with these sets, so the check is consistency: a physical value (between
    a pixel's own box, 0.29 px, and 2 px), the same from the even and the odd images within
    0.06 px, and not sharper off-axis than at the centre (a lens's PSF grows off-axis).
    Measured: CamOdoCal 0.98 px (0.76 within 30 deg, 1.04 at 30-60 deg), OCamCalib 0.61 px
    (0.57 / 0.65 / 0.72 px at 0-30 / 30-60 / 60-90 deg)."""
    from mvba.calibration.blur import measure_blur
    from mvba.calibration.detect import read_gray

    det, target = request.getfixturevalue(case)
    cam = calibrate_detections(det, target, CalibrationConfig()).rig.cameras[0].camera
    folder = request.getfixturevalue("shared_data") / {
        "camodocal": "fisheye185_mono_camodocal/images",
        "ocamcalib": "fisheye_mono_ocamcalib"}[case]
    images = list_images(folder)

    def read(c, f):
        return read_gray(images.paths[c][f])

    (whole,) = measure_blur(read, det, [cam], target)
    halves = [measure_blur(read, det.select(det.frame % 2 == k), [cam], target)[0]
              for k in (0, 1)]
    assert 0.29 < whole.sigma_px < 2.0
    assert all(h.edges > 100 for h in halves)
    assert abs(halves[0].sigma_px - halves[1].sigma_px) < 0.06, [h.sigma_px for h in halves]
    bands = {tuple(b["ray_angle_deg"]): b["sigma_px"] for b in whole.by_ray_angle}
    assert bands[(30, 60)] >= bands[(0, 30)]
