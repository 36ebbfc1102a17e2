"""End to end on the bundled rendered calibration set (sample_data/calib: the uav4 rig, 9x6
chessboard, ground truth in its rig.yaml): detection, calibration, outputs.

The bundled set is small (21 frames; the two stereo pairs share few views). Measured here
(docs/calibration.md): focal <= 0.057 %, principal point <= 0.105 px, cam_from_rig <= 0.039 deg
and <= 0.5 mm (front pair 0.008 deg, 0.18 mm), 105 corners beyond 90 deg. The bounds leave a
margin of about 3x, so a regression of that size fails."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mvba.calibration import CalibrationConfig, calibrate
from mvba.geometry import so3_log
from mvba.rig import Rig

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory, repo_root):
    data = repo_root / "sample_data" / "calib"
    if not (data / "truth" / "target.yaml").is_file():
        pytest.skip(f"{data} is missing (regenerate: mvba simulate sample_calib {data})")
    out = tmp_path_factory.mktemp("calib") / "rig.yaml"
    paths = calibrate(CalibrationConfig(), data, data / "truth" / "target.yaml", out)
    return data, paths


def test_sample_calibration_against_truth(sample_run):
    data, paths = sample_run
    truth = Rig.load(data / "rig.yaml")
    est = Rig.load(paths["rig"])
    assert est.names == truth.names
    R0 = truth.cameras[0].cam_from_rig.rotation_matrix
    t0 = truth.cameras[0].cam_from_rig.translation
    for a, b in zip(truth.cameras, est.cameras):
        pa, pb = a.camera.params, b.camera.params
        assert np.abs(pb[:2] / pa[:2] - 1).max() < 0.0015, a.name         # 0.15 % focal
        assert np.abs(pb[2:4] - pa[2:4]).max() < 0.3, a.name               # principal point
        Ra = a.cam_from_rig.rotation_matrix @ R0.T                         # rig frame = cam0
        ta = a.cam_from_rig.translation - Ra @ t0
        rot = math.degrees(np.linalg.norm(so3_log(b.cam_from_rig.rotation_matrix @ Ra.T)))
        assert rot < 0.15, a.name
        assert np.linalg.norm(b.cam_from_rig.translation - ta) < 0.002, a.name   # 2 mm
    # the front pair (cam0, cam1) shares many views: tighter
    R1 = truth.cameras[1].cam_from_rig.rotation_matrix @ R0.T
    rot1 = math.degrees(np.linalg.norm(so3_log(est.cameras[1].cam_from_rig.rotation_matrix
                                               @ R1.T)))
    assert rot1 < 0.03


def test_sample_report_is_complete_and_plausible(sample_run):
    data, paths = sample_run
    rep = json.loads(paths["report"].read_text())
    s = rep["summary"]
    assert s["cameras"] == 4 and 15 <= s["frames_used"] <= 24
    assert 0.03 < s["rms_px"] < 0.3                  # rendered corners: ~0.1 px, never zero
    assert s["corners_beyond_90deg"] > 50             # the set puts corners past 90 deg
    for cam in rep["cameras"]:
        assert cam["views_used"] >= 8 and cam["corners_used"] >= 8 * 54 * 0.8
        assert 0.0 < cam["sigma"]["fx"] < 0.5 and 0.0 < cam["sigma"]["cx"] < 0.5
        assert cam["views_with_board"] >= cam["views_used"]
        assert 60 < cam["max_corner_angle_deg"] < 100
    assert rep["cameras"][0]["cam_from_rig"].get("fixed") is True
    assert 0 < rep["cameras"][2]["cam_from_rig"]["sigma_rotation_deg"][0] < 1.0
    assert 0.0 < rep["adjustment"]["sigma0"] < 2.0
    assert rep["detection"]["classic_views"] > 0
    assert len(rep["views"]) == s["views_used"]
    for name in ("residuals", "coverage", "view_rms"):
        assert paths[name].stat().st_size > 20_000
