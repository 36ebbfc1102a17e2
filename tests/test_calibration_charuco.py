"""ChArUco calibration on a rendered set (stereo2 rig, the 10x7 board of
configs/targets/charuco_10x7.yaml, 60 frames, the exact corner pixels in truth/corners.npz):
detection + refinement against the truth, and the calibration it gives against issue 3's
targets (focal <= 0.05 %, principal point <= 0.1 px, cam_from_rig <= 0.01 deg, <= 0.5 mm).

The set is rendered with `seed: 3`: of seeds 1-8 (docs/calibration.md, "ChArUco corners") the
one with the largest cam_from_rig error before the one-sided edge model (0.0077 deg; with it
and 0.45 x bands 0.0036 deg, every seed meeting every target). Numbers measured on this set: the
bounds are two-sided windows around them, so that a change of the detection in either direction
shows."""
from __future__ import annotations

import math

import numpy as np
import pytest

from mvba.calibration import CalibrationConfig
from mvba.calibration.detect import (CHARUCO_SPACING_FACTOR, list_images, read_gray,
                                     refine_charuco_edges, refine_corners)
from mvba.calibration.pipeline import calibrate_detections, detect_board
from mvba.calibration.target import load_target
from mvba.config import override
from mvba.geometry import so3_log
from mvba.rig import Rig
from mvba.synthetic import load_simulate_config, simulate

pytestmark = pytest.mark.slow

FRAMES = 60
SEED = 3


@pytest.fixture(scope="module")
def charuco_set(tmp_path_factory):
    cfg = override(load_simulate_config("calib_chessboard"), {
        "frames": FRAMES, "seed": SEED, "rig.preset": "stereo2",
        "calibration.target": "charuco_10x7", "calibration.min_visible_fraction": 0.6})
    data = simulate(cfg, tmp_path_factory.mktemp("charuco") / "set")
    target = load_target(data / "truth" / "target.yaml")
    images = list_images(data)
    det, info = detect_board(images, target, CalibrationConfig())
    return data, images, target, det, info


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
    data, _, _, det, info = charuco_set
    err, radial = _errors(data, det, det.pixel)
    # cornerSubPix alone (before the edge refinement): 4906 corners, median 0.098 px, 95th
    # percentile 0.354 px, mean radial +0.008 px
    assert 4400 <= len(err) <= 5400                      # measured 4920 corners in 116 views
    assert 105 <= det.found.sum() <= 120                 # of 120 images
    assert info["charuco_views"] >= 100                  # measured 114 in the fisheye images
    assert 0.019 <= np.median(err) <= 0.036              # measured 0.026 px (0.3 x: 0.035)
    assert 0.075 <= np.percentile(err, 95) <= 0.14       # measured 0.103 px (0.3 x: 0.122)
    # the straight one-sided edges gave -0.006 px (seeds 1-8: -0.002 .. -0.017 px by angle)
    assert -0.005 <= np.mean(radial) <= 0.001            # measured -0.0022 px


def test_narrow_window_beats_the_wide_one(charuco_set):
    """The corners of the same views, refined from the truth + 0.3 px noise with half windows
    of 0.15 (used) and 0.3 x the corner spacing: the wide window reaches the markers and is
    worse and biased outwards."""
    data, images, _, det, _ = charuco_set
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


def test_edge_refinement_beats_cornersubpix(charuco_set):
    """The corners of the same views, from the truth + 0.3 px noise: cornerSubPix (narrow
    window, no fallback), then `refine_charuco_edges` from its result. The edge bands avoid the
    markers: the heavy tail of cornerSubPix (corners pulled onto a marker edge) goes."""
    data, images, target, det, _ = charuco_set
    tr = np.load(data / "truth" / "corners.npz")
    truth = tr["pixels"][det.frame, det.camera, det.corner_id]
    rng = np.random.default_rng(0)
    start = truth + rng.normal(0.0, 0.3, truth.shape)
    sub, edge = start.copy(), start.copy()
    grid = target.grid_index()
    for c, f in sorted({(int(c), int(f)) for c, f in zip(det.camera, det.frame)}):
        m = np.flatnonzero((det.camera == c) & (det.frame == f))
        g = read_gray(images.paths[c][f])
        sub[m] = refine_corners(g, start[m], 5, CHARUCO_SPACING_FACTOR)
        edge[m] = refine_charuco_edges(g, sub[m], grid[det.corner_id[m]])
    e_sub, r_sub = _errors(data, det, sub)
    e_edge, r_edge = _errors(data, det, edge)
    assert np.median(e_edge) < 0.6 * np.median(e_sub)
    assert np.percentile(e_edge, 95) < 0.6 * np.percentile(e_sub, 95)
    assert abs(np.mean(r_edge)) < 0.015


def test_charuco_calibration_meets_the_targets(charuco_set):
    """Measured: focal 0.003 / 0.013 % (fx -0.003 / -0.013 %), principal point 0.014 / 0.015
    px, cam_from_rig 0.0036 deg / 0.03 mm, 25 corners beyond 90 deg; the reported focal sigma
    0.011 / 0.012 % (0.3 x bands: focal 0.011 / 0.028 %, 0.0060 deg; straight one-sided edges:
    focal 0.025 / 0.041 %, 0.0077 deg; before the edge refinement: 0.0060 deg, focal sigma
    0.034 / 0.036 %)."""
    data, _, target, det, _ = charuco_set
    res = calibrate_detections(det, target, CalibrationConfig())
    truth = Rig.load(data / "rig.yaml")
    sol = res.solution
    for _c, (a, b) in enumerate(zip(truth.cameras, res.rig.cameras)):
        focal = 100 * np.abs(b.camera.params[:2] / a.camera.params[:2] - 1).max()
        pp = np.abs(b.camera.params[2:4] - a.camera.params[2:4]).max()
        assert focal <= 0.05 and pp <= 0.1, a.name
        k = sol.param_names.index(f"{a.name}.fx")
        sd = 100 * math.sqrt(sol.covariance[k, k]) / b.camera.params[0]
        assert 0.009 <= sd <= 0.02, a.name
    R0 = truth.cameras[0].cam_from_rig.rotation_matrix
    t0 = truth.cameras[0].cam_from_rig.translation
    Ra = truth.cameras[1].cam_from_rig.rotation_matrix @ R0.T
    ta = truth.cameras[1].cam_from_rig.translation - Ra @ t0
    est = res.rig.cameras[1].cam_from_rig
    assert math.degrees(np.linalg.norm(so3_log(est.rotation_matrix @ Ra.T))) <= 0.01
    assert 1000 * np.linalg.norm(est.translation - ta) <= 0.5
    beyond = int(np.sum(res.ray_angle_deg > 90))
    assert 8 <= beyond <= 40                             # measured 25
    assert 4300 <= len(res.obs) <= 5200                  # measured 4875 corners used
