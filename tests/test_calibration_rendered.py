"""End to end on the bundled rendered calibration set (sample_data/calib: the uav4 rig in a
ChArUco calibration room of four 10x7 boards, 23 frame sets, ground truth in its rig.yaml):
detection, calibration, outputs; and on rendered calibration rooms.

Measured on the bundled set (docs/calibration.md, "The sample calibration set"): focal <= 0.010
%, principal point <= 0.018 px, cam_from_rig <= 0.0072 deg and <= 0.10 mm, 81 corners beyond 90
deg; errors over the reported sigma up to 4.5 (RMS 2.0 over the rotations: that sigma is about
1.4x optimistic over seeds 1-3)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mvba.calibration import CalibrationConfig, calibrate
from mvba.geometry import so3_log
from mvba.rig import Rig

pytestmark = pytest.mark.slow


def cam_from_rig_errors(truth: Rig, est: Rig, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(3,) rotation error (rad, camera frame) and (3,) translation error (m) of the estimated
    cam_from_rig of camera `k` against the truth re-expressed in the calibration's rig frame
    (camera 0's)."""
    T0 = truth.cameras[0].cam_from_rig
    Ra = truth.cameras[k].cam_from_rig.rotation_matrix @ T0.rotation_matrix.T
    ta = truth.cameras[k].cam_from_rig.translation - Ra @ T0.translation
    b = est.cameras[k].cam_from_rig
    return so3_log(b.rotation_matrix @ Ra.T), b.translation - ta


def room_against_truth(paths, data, focal_max: float, pp_max: float, rot_max_deg: float,
                       t_max_mm: float) -> tuple[dict, list]:
    """The calibrated rig of a room run against the truth: focal (relative), principal point
    (px), cam_from_rig rotation (deg) and translation (mm) below their bounds, and every
    rotation component within 4 of its reported sigma. Returns (report, [(e_rot, e_t, s_rot,
    s_t) per camera 1..]) for further checks (rad, m)."""
    truth = Rig.load(data / "rig.yaml")
    est = Rig.load(paths["rig"])
    rep = json.loads(paths["report"].read_text())
    errors = []
    for k, (a, b) in enumerate(zip(truth.cameras, est.cameras)):
        pa, pb = a.camera.params, b.camera.params
        assert np.abs(pb[:2] / pa[:2] - 1).max() < focal_max, a.name
        assert np.abs(pb[2:4] - pa[2:4]).max() < pp_max, a.name
        if k == 0:
            continue
        e_rot, e_t = cam_from_rig_errors(truth, est, k)
        assert math.degrees(np.linalg.norm(e_rot)) < rot_max_deg, a.name
        assert 1000 * np.linalg.norm(e_t) < t_max_mm, a.name
        cr = rep["cameras"][k]["cam_from_rig"]
        s_rot = np.radians(cr["sigma_rotation_deg"])
        s_t = np.array(cr["sigma_translation_mm"]) / 1000
        # camera-frame rotation error vs its sigma (the report's axes are the camera's)
        assert np.all(np.abs(e_rot) < 4 * s_rot + 1e-7), a.name
        errors.append((e_rot, e_t, s_rot, s_t))
    return rep, errors


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory, repo_root):
    data = repo_root / "sample_data" / "calib"
    if not (data / "truth" / "target.yaml").is_file():
        pytest.skip(f"{data} is missing (regenerate: mvba simulate sample_calib {data})")
    out = tmp_path_factory.mktemp("calib") / "rig.yaml"
    from mvba.pipeline import with_room_boards     # the room's other boards, as `mvba run`

    target = data / "truth" / "target.yaml"
    paths = calibrate(with_room_boards(CalibrationConfig(), target), data, target, out)
    return data, paths


def test_sample_calibration_against_truth(sample_run):
    data, paths = sample_run
    truth = Rig.load(data / "rig.yaml")
    est = Rig.load(paths["rig"])
    assert est.names == truth.names
    for k, (a, b) in enumerate(zip(truth.cameras, est.cameras)):
        pa, pb = a.camera.params, b.camera.params
        assert np.abs(pb[:2] / pa[:2] - 1).max() < 0.0003, a.name         # 0.03 % focal
        assert np.abs(pb[2:4] - pa[2:4]).max() < 0.04, a.name              # principal point
        e_rot, e_t = cam_from_rig_errors(truth, est, k)
        assert math.degrees(np.linalg.norm(e_rot)) < 0.01, a.name          # issue 3's target
        assert np.linalg.norm(e_t) < 0.0003, a.name                        # 0.3 mm
        # rig.yaml's sigma block: errors against the truth in units of it (measured up to 4.5,
        # cam3's rotation about its x axis; RMS 1.57 over the 34 values)
        z = np.concatenate([(pb[:4] - pa[:4]) / b.sigma.params[:4],
                            e_rot / b.sigma.rotation, e_t / b.sigma.translation])
        z = z[np.isfinite(z)]
        assert len(z) == (4 if k == 0 else 10) and np.abs(z).max() < 6, (b.name, z)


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
    assert rep["detection"]["charuco_views"] == s["views_used"]
    assert len(rep["views"]) == s["views_used"]
    for name in ("residuals", "coverage", "view_rms"):
        assert paths[name].stat().st_size > 20_000


# ---------------------------------------------------------------------------- calibration room
ROOM_FRAMES = 12


@pytest.fixture(scope="module")
def room_run(tmp_path_factory):
    """A 12-frame version of configs/simulate/calib_uav4_room.yaml (four static chessboards,
    the uav4 rig turned through them), rendered, detected (classic finder only: the boards are
    seen near the image centres) and calibrated through the stage with extra_targets."""
    from mvba.config import override
    from mvba.synthetic.stage import load_simulate_config, simulate

    root = tmp_path_factory.mktemp("room")
    data = root / "set"
    simulate(override(load_simulate_config("calib_uav4_room"), {"frames": ROOM_FRAMES}), data)
    cfg = CalibrationConfig(extra_targets=[str(data / "truth" / f"target_board{j}.yaml")
                                           for j in (1, 2, 3)],
                            chessboard_fallback="none", plots=False)
    paths = calibrate(cfg, data, data / "truth" / "target.yaml", root / "out" / "rig.yaml")
    return data, paths


def test_room_calibration_against_truth(room_run):
    """Measured (docs/calibration.md): focal <= 0.027 %, principal point <= 0.05 px,
    cam_from_rig <= 0.014 deg and <= 0.28 mm, the backward pair included. Upper bounds ~3x
    that; the errors must also agree with the reported sigmas (< 4 sigma) and the sigmas lie
    in a window around the measured ones (a model that ignored the board layout or
    mis-weighted the corners would move them)."""
    data, paths = room_run
    _, errors = room_against_truth(paths, data, 0.0008, 0.15, 0.04, 0.8)  # focal 0.08 %
    for _e_rot, e_t, s_rot, s_t in errors:
        assert 0.004 < math.degrees(np.linalg.norm(s_rot)) < 0.03
        assert 0.1 < 1000 * np.linalg.norm(s_t) < 0.8
        assert np.all(np.abs(e_t) < 4 * s_t + 1e-7)


def test_room_report_lists_boards_and_detections(room_run):
    data, paths = room_run
    rep = json.loads(paths["report"].read_text())
    s = rep["summary"]
    assert s["frames_used"] == ROOM_FRAMES and 0.04 < s["rms_px"] < 0.2
    assert 40 <= s["views_used"] <= 4 * ROOM_FRAMES and s["rejected_views"] <= 2
    assert [b["target"] for b in rep["boards"]] == [
        "chessboard 9x6 inner corners, 50 mm squares", "chessboard 7x8 inner corners, 70 mm "
        "squares", "chessboard 11x4 inner corners, 70 mm squares", "chessboard 5x10 inner "
        "corners, 70 mm squares"]
    for b in rep["boards"]:
        assert b["corners_used"] > 500
        if b["board"] > 0:
            sig = b["board0_from_board"]["sigma_rotation_deg"]
            assert 0.003 < max(sig) < 0.15
    det = rep["detection"]
    assert len(det["boards"]) == 4 and det["views"] >= 60     # views of single boards
    # cameras see more than one board in many images: a view (camera, frame) holds corners of
    # several boards
    assert det["views"] > det["images_with_a_board"]


# ---------------------------------------------------------------------------- ChArUco room
CHARUCO_ROOM_FRAMES = 12
# measured on the 12-frame room: focal <= 0.078 %, principal point <= 0.035 px, cam_from_rig
# <= 0.0137 deg and <= 0.15 mm (backward pair included), 44 corners beyond 90 deg, 4840 used;
# bounds about 2.5-3x (12 frames are a fifth of the preset's 60, where all targets are met)
FOCAL_MAX, PP_MAX, ROT_MAX_DEG, T_MAX_MM = 0.002, 0.1, 0.04, 0.5
BEYOND_90 = (20, 90)


@pytest.fixture(scope="module")
def charuco_room_run(tmp_path_factory):
    """A 12-frame version of configs/simulate/calib_uav4_charuco_room.yaml (four 10x7 ChArUco
    boards with disjoint marker ids), rendered, detected and calibrated through the stage."""
    from mvba.config import override
    from mvba.synthetic.stage import load_simulate_config, simulate

    root = tmp_path_factory.mktemp("croom")
    data = root / "set"
    simulate(override(load_simulate_config("calib_uav4_charuco_room"),
                      {"frames": CHARUCO_ROOM_FRAMES}), data)
    cfg = CalibrationConfig(extra_targets=[str(data / "truth" / f"target_board{j}.yaml")
                                           for j in (1, 2, 3)], plots=False)
    paths = calibrate(cfg, data, data / "truth" / "target.yaml", root / "out" / "rig.yaml")
    return data, paths


def test_charuco_room_calibration_against_truth(charuco_room_run):
    """Every board is found by its own marker ids, and the backward pair is tied to the
    forward one through the board layout (errors within 4 sigma). Measured: see
    CHARUCO_ROOM_FRAMES; the 60-frame room meets all of issue 3's targets (docs/calibration.md)."""
    data, paths = charuco_room_run
    rep, _ = room_against_truth(paths, data, FOCAL_MAX, PP_MAX, ROT_MAX_DEG, T_MAX_MM)
    s = rep["summary"]
    assert s["frames_used"] == CHARUCO_ROOM_FRAMES and s["rejected_views"] <= 2
    assert BEYOND_90[0] <= s["corners_beyond_90deg"] <= BEYOND_90[1]
    assert [b["target"] for b in rep["boards"]] == [
        f"ChArUco 10x7 squares of 80 mm, DICT_4X4_250{ids}"
        for ids in ("", ", markers 35..", ", markers 70..", ", markers 105..")]
    for b in rep["boards"]:
        assert b["corners_used"] > 500
    assert 4000 <= s["corners_used"] <= 5600


def test_sample_image_blur_in_rig_and_report(sample_run):
    """calibrate measures each camera's image blur on the boards' edges (rig.yaml's
    `image_blur_px`, report `image_blur`). The renderer draws a board's squares on whole
    power-of-two texel blocks, exact at every mip level, and samples them bilinearly: about a
    pixel's box (0.29 px) and a little more; measured 0.33-0.34 px on all four cameras."""
    data, paths = sample_run
    est = Rig.load(paths["rig"])
    rep = json.loads(paths["report"].read_text())
    blur = {b["camera"]: b for b in rep["image_blur"]}
    for cam in est.cameras:
        b = blur[cam.name]
        assert cam.image_blur_px == b["sigma_px"]
        assert 0.29 < cam.image_blur_px < 0.36, cam.name
        assert b["edges"] > 300 and b["sigma_p25_px"] < b["sigma_px"] < b["sigma_p75_px"]
    assert max(c.image_blur_px for c in est.cameras) - min(c.image_blur_px
                                                          for c in est.cameras) < 0.03
