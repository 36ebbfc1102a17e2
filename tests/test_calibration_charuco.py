"""ChArUco corner accuracy on a small rendered set (stereo2 rig, 6x4 ChArUco, 16 frames, the
exact corner pixels in truth/corners.npz): detection + refinement against the truth, and the
calibration it gives.

Numbers measured on this set (docs/calibration.md, "Detection"): the bounds are two-sided
windows around them, so that a change of the refinement in either direction shows."""
from __future__ import annotations

import numpy as np
import pytest

from mvba.calibration import CalibrationConfig
from mvba.calibration.detect import list_images, read_gray, refine_corners
from mvba.calibration.pipeline import calibrate_detections, detect_board
from mvba.calibration.target import load_target
from mvba.config import override
from mvba.rig import Rig
from mvba.synthetic import load_simulate_config, simulate

pytestmark = pytest.mark.slow

FRAMES = 16


@pytest.fixture(scope="module")
def charuco_set(tmp_path_factory):
    cfg = override(load_simulate_config("sample_calib"), {
        "frames": FRAMES, "seed": 7, "rig.preset": "stereo2", "calibration.target": "charuco",
        "calibration.min_visible_fraction": 0.6})
    data = simulate(cfg, tmp_path_factory.mktemp("charuco") / "set")
    target = load_target(data / "truth" / "target.yaml")
    images = list_images(data)
    det, _ = detect_board(images, target, CalibrationConfig())
    return data, images, target, det


def _errors(data, det, pixel):
    """(N,) error norms and (N,) radial errors (px, outward positive) against the truth."""
    tr = np.load(data / "truth" / "corners.npz")
    truth = tr["pixels"][det.frame, det.camera, det.corner_id]
    rig = Rig.load(data / "rig.yaml")
    radial = np.zeros(len(truth))
    for c, rc in enumerate(rig.cameras):
        m = det.camera == c
        r = truth[m] - rc.camera.params[2:4]
        radial[m] = np.sum((pixel[m] - truth[m]) * r, 1) / np.linalg.norm(r, axis=1)
    return np.linalg.norm(pixel - truth, axis=1), radial


def test_charuco_corners_against_truth(charuco_set):
    data, _, _, det = charuco_set
    err, radial = _errors(data, det, det.pixel)
    assert 300 <= len(err) <= 420                       # measured 360 corners in 24 views
    assert 0.045 <= np.median(err) <= 0.075             # measured 0.058 px
    assert 0.12 <= np.percentile(err, 95) <= 0.25       # measured 0.174 px
    assert -0.01 <= np.mean(radial) <= 0.025            # measured +0.006 px


def test_narrow_window_beats_the_wide_one(charuco_set):
    """The corners of the same views, refined from the truth + 0.3 px noise with half windows
    of 0.15 (used) and 0.3 x the corner spacing: the wide window reaches the markers and is
    worse and biased outwards (measured median 0.058 vs 0.092 px, mean radial error +0.006 vs
    +0.042 px)."""
    data, images, _, det = charuco_set
    tr = np.load(data / "truth" / "corners.npz")
    truth = tr["pixels"][det.frame, det.camera, det.corner_id]
    rng = np.random.default_rng(0)
    start = truth + rng.normal(0.0, 0.3, truth.shape)
    out = {0.15: start.copy(), 0.3: start.copy()}
    for c, f in sorted({(int(c), int(f)) for c, f in zip(det.camera, det.frame)}):
        m = np.flatnonzero((det.camera == c) & (det.frame == f))
        g = read_gray(images.paths[c][f])
        for k in out:
            out[k][m] = refine_corners(g, start[m], 5, k)
    e15, r15 = _errors(data, det, out[0.15])
    e30, r30 = _errors(data, det, out[0.3])
    assert np.median(e15) < 0.8 * np.median(e30)
    assert abs(np.mean(r15)) < 0.5 * np.mean(r30)


def test_charuco_calibration_against_truth(charuco_set):
    data, _, target, det = charuco_set
    res = calibrate_detections(det, target, CalibrationConfig())
    truth = Rig.load(data / "rig.yaml")
    for a, b in zip(truth.cameras, res.rig.cameras):
        focal = 100 * np.abs(b.camera.params[:2] / a.camera.params[:2] - 1).max()
        pp = np.abs(b.camera.params[2:4] - a.camera.params[2:4]).max()
        # measured 0.096 / 0.111 % and 0.22 / 0.14 px: 16 frames of a 15-corner board do not
        # determine the focal length better (docs/calibration.md: exact corners + 0.06 px
        # noise give 0.01-0.12 % on the 60-frame set)
        assert 0.02 <= focal <= 0.3, a.name
        assert 0.04 <= pp <= 0.5, a.name
    assert 330 <= len(res.obs) <= 400                   # measured 357 corners used
