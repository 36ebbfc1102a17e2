"""`mvba rig import/export`: Kalibr, Basalt, COLMAP and ROS rig files (mvba.rig_io).

The files are written from each format's documentation (Kalibr's wiki camchain, Basalt's
data/euroc_ds_calib.json, COLMAP's doc/rigs.rst, ROS's camera_info); the foreign projections
are checked against independent formulas (closed-form unprojections, cv2), reported conversion
errors against errors measured here on other rays, and every format round-trips.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from mvba.cameras import camera_from_colmap
from mvba.errors import ConfigError
from mvba.geometry import Rigid3
from mvba.rig import Rig, RigCamera
from mvba.rig_io import ImportOptions, export_rig, import_rig
from mvba.rig_io import projections as pj
from tests._cli import run_cli

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_data" / "uav"

# Kalibr wiki "YAML formats" camchain-imucam layout (EuRoC-like numbers); cam1: omni-radtan.
KALIBR_T_CAM0_IMU = [[0.01779318, 0.99967549, -0.01822936, 0.07008565],
                     [-0.9998017, 0.01795239, 0.00860714, -0.01771023],
                     [0.0089316, 0.0180726, 0.99979678, 0.00399246],
                     [0.0, 0.0, 0.0, 1.0]]
KALIBR_T_C1_C0 = [[0.99998854, 0.00216014, 0.00427195, -0.11003785],
                  [-0.00221074, 0.99992702, 0.01187697, 0.00045792],
                  [-0.00424598, -0.01188627, 0.99992034, -0.00064487],
                  [0.0, 0.0, 0.0, 1.0]]
# Basalt's data/euroc_ds_calib.json (cameras of EuRoC, double sphere), IMU fields trimmed.
BASALT_EUROC_DS = {"value0": {
    "T_imu_cam": [{"px": -0.016774788924641534, "py": -0.068938940687127,
                   "pz": 0.005139123188382424, "qx": -0.007239825785317818,
                   "qy": 0.007541278561558601, "qz": 0.7017845426564943,
                   "qw": 0.7123125505904486},
                  {"px": -0.01507436282032619, "py": 0.0412627204046637,
                   "pz": 0.00316287258752953, "qx": -0.0023360576185881625,
                   "qy": 0.013000769689092388, "qz": 0.7024677108343111,
                   "qw": 0.7115930283929829}],
    "intrinsics": [{"camera_type": "ds", "intrinsics": {
        "fx": 349.7560023050409, "fy": 348.72454229977037, "cx": 365.89440762590149,
        "cy": 249.32995565708704, "xi": -0.2409573942178872, "alpha": 0.566996899163044}},
        {"camera_type": "ds", "intrinsics": {
            "fx": 361.6713883800533, "fy": 360.5856493689301, "cx": 379.40818394080869,
            "cy": 255.9772968522045, "xi": -0.21300835384809328,
            "alpha": 0.5767008625037023}}],
    "resolution": [[752, 480], [752, 480]], "vignette": [],
    "calib_accel_bias": [0.0] * 9, "calib_gyro_bias": [0.0] * 12, "imu_update_rate": 200.0,
    "accel_noise_std": 0.016, "gyro_noise_std": 0.000282, "accel_bias_std": 0.001,
    "gyro_bias_std": 0.0001, "cam_time_offset_ns": 0}}


def _random_rays(fov: float, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    theta = np.arccos(1 - rng.uniform(0, 1, n) * (1 - math.cos(fov)))
    phi = rng.uniform(0, 2 * np.pi, n)
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1)


def _measured_error(project_a, project_b, rays, width, height) -> float:
    """Max pixel distance between two projections over the rays that land in the image."""
    a, _ = project_a(rays)
    b, _ = project_b(rays)
    inside = np.all((a >= -0.5) & (a <= [width - 0.5, height - 0.5]), axis=1)
    return float(np.linalg.norm(a - b, axis=1)[inside].max())


def _write(path: Path, data) -> Path:
    path.write_text(json.dumps(data) if path.suffix == ".json" else yaml.safe_dump(data))
    return path


# ----------------------------------------------------------------------- projections vs formulas
def test_double_sphere_projection_inverts_the_papers_closed_form_unprojection():
    fx, fy, cx, cy, xi, alpha = 349.756, 348.72, 365.89, 249.33, -0.241, 0.567
    proj = pj.double_sphere(fx, fy, cx, cy, xi, alpha)
    rng = np.random.default_rng(0)
    px = rng.uniform([0, 0], [751, 479], (500, 2))
    mx, my = (px[:, 0] - cx) / fx, (px[:, 1] - cy) / fy
    r2 = mx * mx + my * my
    mz = (1 - alpha ** 2 * r2) / (alpha * np.sqrt(1 - (2 * alpha - 1) * r2) + 1 - alpha)
    s = (mz * xi + np.sqrt(mz * mz + (1 - xi * xi) * r2)) / (mz * mz + r2)
    rays = np.stack([s * mx, s * my, s * mz - xi], 1)
    back, valid = proj(rays)
    assert valid.all()
    assert np.abs(back - px).max() < 1e-9


def test_unified_projection_inverts_meis_unprojection_and_equals_eucm():
    fx, fy, cx, cy, xi = 833.0, 830.3, 373.9, 253.7, 0.8
    rng = np.random.default_rng(1)
    px = rng.uniform([0, 0], [751, 479], (500, 2))
    mx, my = (px[:, 0] - cx) / fx, (px[:, 1] - cy) / fy
    r2 = mx * mx + my * my
    s = (xi + np.sqrt(1 + (1 - xi * xi) * r2)) / (1 + r2)
    rays = np.stack([s * mx, s * my, s - xi], 1)
    assert np.abs(pj.omni(fx, fy, cx, cy, xi)(rays)[0] - px).max() < 1e-9
    a = xi / (1 + xi)
    eucm = camera_from_colmap("EUCM", 752, 480, [fx * (1 - a), fy * (1 - a), cx, cy, a, 1.0])
    assert np.abs(eucm.project(rays)[0] - px).max() < 1e-9


def test_perspective_and_equidistant_projections_match_opencv():
    rays = _random_rays(math.radians(60), 400, 2)
    K = np.array([[461.6, 0, 362.7], [0, 460.2, 246.0], [0, 0, 1.0]])
    f = (461.6, 460.2, 362.7, 246.0)
    rational = (-0.28, 0.07, 0.0009, 0.0001, -0.004, 0.01, 0.002, 0.0005)
    ref, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, np.array(rational))
    assert np.abs(pj.perspective(*f, rational)(rays)[0] - ref[:, 0]).max() < 1e-9
    kb = (-0.015, 0.002, -0.0006, 5e-5)
    ref, _ = cv2.fisheye.projectPoints(rays[:, None], np.zeros(3), np.zeros(3), K, np.array(kb))
    assert np.abs(pj.equidistant(*f, kb, past_90=False)(rays)[0] - ref[:, 0]).max() < 1e-9


def test_fov_model_inverts_its_closed_form():
    fx, fy, cx, cy, w = 300.0, 301.0, 320.0, 240.0, 0.93
    rng = np.random.default_rng(3)
    px = rng.uniform([0, 0], [639, 479], (300, 2))
    mx, my = (px[:, 0] - cx) / fx, (px[:, 1] - cy) / fy
    rd = np.hypot(mx, my)
    ru = np.tan(rd * w) / (2 * math.tan(w / 2))
    rays = np.stack([mx * ru / rd, my * ru / rd, np.ones(len(px))], 1)
    assert np.abs(pj.fov_model(fx, fy, cx, cy, w)(rays)[0] - px).max() < 1e-9


# ----------------------------------------------------------------------- Kalibr
def _kalibr_wiki(tmp_path: Path) -> Path:
    t_c1_imu = np.array(KALIBR_T_C1_C0) @ np.array(KALIBR_T_CAM0_IMU)
    data = {
        "cam0": {"camera_model": "pinhole", "intrinsics": [461.629, 460.152, 362.680, 246.049],
                 "distortion_model": "radtan",
                 "distortion_coeffs": [-0.27695497, 0.06712482, 0.00087538, 0.00011556],
                 "T_cam_imu": KALIBR_T_CAM0_IMU, "timeshift_cam_imu": -8.121e-05,
                 "cam_overlaps": [1], "rostopic": "/cam0/image_raw", "resolution": [752, 480]},
        "cam1": {"camera_model": "omni",
                 "intrinsics": [0.80065662, 833.006, 830.345, 373.850, 253.749],
                 "distortion_model": "radtan",
                 "distortion_coeffs": [-0.3351875, 0.13211436, 0.00055967, 0.00057686],
                 "T_cn_cnm1": KALIBR_T_C1_C0,
                 "T_cam_imu": np.round(t_c1_imu, 8).tolist(), "cam_overlaps": [0],
                 "rostopic": "/cam1/image_raw", "resolution": [752, 480]}}
    return _write(tmp_path / "camchain-imucam.yaml", data)


def test_kalibr_camchain_from_the_wiki(tmp_path):
    res = import_rig("kalibr", [_kalibr_wiki(tmp_path)])
    rig = res.rig
    assert rig.names == ["cam0", "cam1"] and rig.stereo_pairs == [(0, 1)]
    c0, c1 = rig.cameras
    assert c0.camera.model_name == "OPENCV" and res.conversions[0].exact
    np.testing.assert_array_equal(c0.camera.params, [461.629, 460.152, 362.680, 246.049,
                                                     -0.27695497, 0.06712482, 0.00087538,
                                                     0.00011556])
    assert res.conversions[0].max_px < 1e-9
    # the rig frame is the IMU: cam0's pose is T_cam_imu itself, cam1 chained from it
    np.testing.assert_allclose(c0.cam_from_rig.matrix(), KALIBR_T_CAM0_IMU, atol=1e-7)
    rel = (c1.cam_from_rig @ c0.cam_from_rig.inverse()).matrix()
    np.testing.assert_allclose(rel, KALIBR_T_C1_C0, atol=1e-7)
    # omni with radtan has no mvba twin: fitted, and the reported error is the real one
    conv = res.conversions[1]
    assert not conv.exact and conv.target in ("EUCM", "OPENCV_FISHEYE")
    omni = pj.omni(833.006, 830.345, 373.850, 253.749, 0.80065662,
                   (-0.3351875, 0.13211436, 0.00055967, 0.00057686))
    rays = _random_rays(math.radians(conv.fov_deg), 20000, 4)
    measured = _measured_error(omni, c1.camera.project, rays, 752, 480)
    assert 0.5 * conv.max_px <= measured <= 1.05 * conv.max_px + 1e-6, (measured, conv)
    assert conv.max_px < 2.0


@pytest.mark.parametrize("model, intrinsics, dist, coeffs, target, tol", [
    ("ds", [-0.2409, 0.567, 349.756, 348.72, 365.89, 249.33], "none", [], None, 0.01),
    ("eucm", [0.59, 1.12, 380.0, 380.5, 375.0, 240.0], "none", [], "EUCM", 1e-9),
    ("pinhole", [190.0, 190.5, 376.0, 240.0], "equidistant",
     [-0.01, 0.003, -0.001, 0.0001], "OPENCV_FISHEYE", 1e-9),
    ("pinhole", [250.0, 250.0, 376.0, 240.0], "fov", [0.92], None, 0.5),
    ("omni", [0.9, 700.0, 700.0, 376.0, 240.0], "none", [], "EUCM", 1e-9),
])
def test_kalibr_models(tmp_path, model, intrinsics, dist, coeffs, target, tol):
    data = {"cam0": {"camera_model": model, "intrinsics": intrinsics, "distortion_model": dist,
                     "distortion_coeffs": coeffs, "resolution": [752, 480]}}
    res = import_rig("kalibr", [_write(tmp_path / "c.yaml", data)])
    conv = res.conversions[0]
    assert conv.exact == (target is not None)
    if target:
        assert conv.target == target
    assert conv.max_px < tol and conv.rms_px <= conv.max_px and conv.rays > 1000
    assert 0 < conv.fov_deg <= 180


def test_kalibr_bad_files_are_one_line_errors(tmp_path):
    good = yaml.safe_load(_kalibr_wiki(tmp_path).read_text())
    cases = {
        "no cameras": {"foo": 1},
        "bad model": {**good, "cam0": {**good["cam0"], "camera_model": "fisheye"}},
        "short intrinsics": {**good, "cam0": {**good["cam0"], "intrinsics": [1, 2, 3]}},
        "no chain": {"cam0": {k: v for k, v in good["cam0"].items() if k != "T_cam_imu"},
                     "cam1": {k: v for k, v in good["cam1"].items()
                              if k not in ("T_cn_cnm1", "T_cam_imu")}},
        "disagreeing chain": {**good, "cam1": {**good["cam1"],
                                               "T_cn_cnm1": np.eye(4).tolist()}},
        "not a rotation": {**good, "cam1": {**good["cam1"], "T_cn_cnm1": (2 * np.eye(4)).tolist()}},
    }
    for what, data in cases.items():
        with pytest.raises(ConfigError) as e:
            import_rig("kalibr", [_write(tmp_path / "bad.yaml", data)])
        assert "\n" not in str(e.value) and "bad.yaml" in str(e.value), what


# ----------------------------------------------------------------------- Basalt
def test_basalt_euroc_double_sphere(tmp_path):
    res = import_rig("basalt", [_write(tmp_path / "euroc_ds_calib.json", BASALT_EUROC_DS)],
                     ImportOptions(stereo_pairs=(("cam0", "cam1"),)))
    assert res.rig.stereo_pairs == [(0, 1)]
    for i, (rc, conv) in enumerate(zip(res.rig.cameras, res.conversions)):
        v = BASALT_EUROC_DS["value0"]["intrinsics"][i]["intrinsics"]
        ds = pj.double_sphere(v["fx"], v["fy"], v["cx"], v["cy"], v["xi"], v["alpha"])
        assert not conv.exact and conv.max_px < 0.01, conv          # double sphere -> KB
        rays = _random_rays(math.radians(conv.fov_deg), 20000, 5 + i)
        measured = _measured_error(ds, rc.camera.project, rays, 752, 480)
        assert measured <= 1.05 * conv.max_px + 1e-6
        p = BASALT_EUROC_DS["value0"]["T_imu_cam"][i]
        imu_from_cam = Rotation.from_quat([p["qx"], p["qy"], p["qz"], p["qw"]]).as_matrix()
        np.testing.assert_allclose(rc.cam_from_rig.rotation_matrix, imu_from_cam.T, atol=1e-12)
        np.testing.assert_allclose(rc.cam_from_rig.inverse().translation,
                                   [p["px"], p["py"], p["pz"]], atol=1e-12)
    # the EuRoC lenses: about 57 degrees to the image corner
    assert all(50 < c.fov_deg < 65 for c in res.conversions)


def test_double_sphere_is_exact_when_asked_for(tmp_path):
    path = _write(tmp_path / "euroc_ds_calib.json", BASALT_EUROC_DS)
    res = import_rig("basalt", [path], ImportOptions(model="DOUBLE_SPHERE"))
    for rc, conv in zip(res.rig.cameras, res.conversions):
        assert conv.exact and conv.max_px < 1e-9 and rc.camera.model_name == "DOUBLE_SPHERE"
    v = BASALT_EUROC_DS["value0"]["intrinsics"][0]["intrinsics"]
    np.testing.assert_array_equal(res.rig.cameras[0].camera.params,
                                  [v[k] for k in ("fx", "fy", "cx", "cy", "xi", "alpha")])


def test_basalt_kb4_is_exact_past_90_degrees(tmp_path):
    data = json.loads(json.dumps(BASALT_EUROC_DS))
    data["value0"]["intrinsics"] = [{"camera_type": "kb4", "intrinsics": {
        "fx": 152.0, "fy": 152.0, "cx": 376.3, "cy": 238.9, "k1": -0.015, "k2": 0.002,
        "k3": -0.0006, "k4": 5e-05}}] * 2
    res = import_rig("basalt", [_write(tmp_path / "kb4.json", data)])
    conv = res.conversions[0]
    assert conv.exact and conv.max_px < 1e-9 and conv.fov_deg > 100


# ----------------------------------------------------------------------- COLMAP
def test_colmap_rig_config_from_the_docs(tmp_path):
    config = [{"cameras": [
        {"image_prefix": "rig1/camera1/", "ref_sensor": True},
        {"image_prefix": "rig1/camera2/",
         "cam_from_rig_rotation": [0.7071067811865475, 0.0, 0.7071067811865476, 0.0],
         "cam_from_rig_translation": [0, 0, 0]}]}]
    cams = ("# Camera list with one line of data per camera:\n"
            "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
            "1 OPENCV_FISHEYE 752 480 152.5 152.0 376.8 239.4 -0.015 0.002 -0.0006 5e-05\n"
            "2 FULL_OPENCV 640 480 400 401 320.5 240.5 -0.2 0.05 0.001 0.0 -0.01 0.0 0.0 0.0\n")
    (tmp_path / "cameras.txt").write_text(cams)
    res = import_rig("colmap", [_write(tmp_path / "rig_config.json", config)],
                     colmap_cameras=tmp_path / "cameras.txt")
    rig = res.rig
    assert rig.names == ["camera1", "camera2"]
    np.testing.assert_allclose(rig.cameras[0].camera.params[:4], [152.5, 152.0, 376.3, 238.9])
    assert rig.cameras[0].cam_from_rig.angle_to(Rigid3.identity()) == 0
    R = rig.cameras[1].cam_from_rig.rotation_matrix
    np.testing.assert_allclose(R, Rotation.from_rotvec([0, math.pi / 2, 0]).as_matrix(),
                               atol=1e-12)
    assert res.conversions[0].exact and not res.conversions[1].exact   # k3 != 0: fitted
    conv = res.conversions[1]
    assert conv.target == "OPENCV" and 0.01 < conv.max_px < 10 and conv.rms_px < conv.max_px
    full = pj.perspective(400, 401, 320, 240, (-0.2, 0.05, 0.001, 0.0, -0.01))
    rays = _random_rays(math.radians(conv.fov_deg), 20000, 8)
    measured = _measured_error(full, rig.cameras[1].camera.project, rays, 640, 480)
    assert 0.5 * conv.max_px <= measured <= 1.05 * conv.max_px


def test_colmap_needs_cameras_and_a_reference(tmp_path):
    cfg = _write(tmp_path / "rig.json", [{"cameras": [{"image_prefix": "a/"},
                                                      {"image_prefix": "b/"}]}])
    with pytest.raises(ConfigError, match="cameras.txt"):
        import_rig("colmap", [cfg])
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 10 10 5 5 5 5\n2 PINHOLE 10 10 5 5 5 5\n")
    with pytest.raises(ConfigError, match="ref_sensor"):
        import_rig("colmap", [cfg], colmap_cameras=tmp_path / "cameras.txt")


# ----------------------------------------------------------------------- ROS
def _ros_info(name, K, D, model, R, P, size=(640, 480)) -> dict:
    return {"image_width": size[0], "image_height": size[1], "camera_name": name,
            "camera_matrix": {"rows": 3, "cols": 3, "data": np.ravel(K).tolist()},
            "distortion_model": model,
            "distortion_coefficients": {"rows": 1, "cols": len(D), "data": list(D)},
            "rectification_matrix": {"rows": 3, "cols": 3, "data": np.ravel(R).tolist()},
            "projection_matrix": {"rows": 3, "cols": 4, "data": np.ravel(P).tolist()}}


def test_ros_stereo_pair_rectified_by_opencv(tmp_path):
    """The pair's extrinsics come back from R and P that cv2.stereoRectify computed."""
    K1 = np.array([[415.1, 0, 320.5], [0, 410.5, 240.1], [0, 0, 1]])
    K2 = np.array([[417.3, 0, 318.2], [0, 412.0, 242.3], [0, 0, 1]])
    D1, D2 = [-0.0177, -0.0073, 0.0058, -0.0001, 0.0], [-0.02, 0.001, 0.0, 0.0002, 0.0]
    R = Rotation.from_rotvec([0.01, -0.03, 0.005]).as_matrix()
    T = np.array([-0.12, 0.004, 0.002])                          # right_from_left
    R1, R2, P1, P2, *_ = cv2.stereoRectify(K1, np.array(D1), K2, np.array(D2), (640, 480),
                                           R, T.reshape(3, 1), alpha=0)
    left = _write(tmp_path / "left.yaml", _ros_info("left", K1, D1, "plumb_bob", R1, P1))
    right = _write(tmp_path / "right.yaml", _ros_info("right", K2, D2, "plumb_bob", R2, P2))
    res = import_rig("ros", [left, right])
    rig = res.rig
    assert rig.names == ["left", "right"] and rig.stereo_pairs == [(0, 1)]
    rl = rig.cameras[1].cam_from_rig @ rig.cameras[0].cam_from_rig.inverse()
    assert rl.angle_to(Rigid3.from_matrix(np.hstack([R, T[:, None]]))) < 1e-9
    np.testing.assert_allclose(rl.translation, T, atol=1e-9)
    assert all(c.exact and c.max_px < 1e-9 for c in res.conversions)


def test_ros_plumb_bob_with_k3_is_fitted_and_checked_against_opencv(tmp_path):
    K = np.array([[580.5, 0, 315.3], [0, 576.6, 247.5], [0, 0, 1]])
    D = [0.134462, -0.311908, 0.002304, 0.003083, 0.1]
    P = np.hstack([K, np.zeros((3, 1))])
    res = import_rig("ros", [_write(tmp_path / "c.yaml",
                                    _ros_info("cam", K, D, "plumb_bob", np.eye(3), P))])
    conv = res.conversions[0]
    assert not conv.exact and conv.target == "OPENCV"
    rays = _random_rays(math.radians(conv.fov_deg), 20000, 7)
    def cv_project(r):
        return cv2.projectPoints(r, np.zeros(3), np.zeros(3), K, np.array(D))[0][:, 0], None
    measured = _measured_error(cv_project, res.rig.cameras[0].camera.project, rays, 640, 480)
    assert measured <= 1.05 * conv.max_px + 1e-6 and conv.max_px < 1.0


def test_ros_takes_one_or_two_cameras(tmp_path):
    with pytest.raises(ConfigError, match="stereo pair"):
        import_rig("ros", [tmp_path / f"{i}.yaml" for i in range(3)])


# ----------------------------------------------------------------------- round trips
def _mixed_rig() -> Rig:
    rng = np.random.default_rng(11)
    cams = [camera_from_colmap("EUCM", 640, 480, [250, 251, 321.2, 238.7, 0.62, 1.05]),
            camera_from_colmap("OPENCV", 640, 480, [400, 402, 318, 242, -0.1, 0.02, 1e-3, -5e-4]),
            camera_from_colmap("PINHOLE", 640, 480, [400, 400, 320, 240]),
            camera_from_colmap("OPENCV_FISHEYE", 640, 480, [180, 180, 320, 240, 0.01, -0.002,
                                                            0.0005, -5e-05],
                               max_ray_angle=math.radians(85)),
            camera_from_colmap("DOUBLE_SPHERE", 640, 480, [150, 150.3, 319, 241, 0.3, 0.6],
                               max_ray_angle=math.radians(100))]
    poses = [Rigid3.exp(np.concatenate([rng.normal(0, 0.5, 3), rng.normal(0, 0.2, 3)]))
             for _ in cams]
    return Rig([RigCamera(f"c{i}", c, p) for i, (c, p) in enumerate(zip(cams, poses))],
               [(0, 1), (2, 3)])


def _compare(rig: Rig, back: Rig, tol_px: float, same_frame: bool) -> None:
    for a, b in zip(rig.cameras, back.cameras):
        fov = min(a.camera.max_ray_angle, b.camera.max_ray_angle, math.radians(89))
        rays = _random_rays(fov, 5000, 9)
        err = _measured_error(a.camera.project, b.camera.project, rays, a.camera.width,
                              a.camera.height)
        assert err <= tol_px, (a.name, err, tol_px)
        rel_a = a.cam_from_rig @ rig.cameras[0].cam_from_rig.inverse()
        rel_b = b.cam_from_rig @ back.cameras[0].cam_from_rig.inverse()
        assert rel_a.angle_to(rel_b) < 1e-9 and rel_a.distance_to(rel_b) < 1e-9
        if same_frame:
            assert a.cam_from_rig.angle_to(b.cam_from_rig) < 1e-9
            assert a.cam_from_rig.distance_to(b.cam_from_rig) < 1e-9


@pytest.mark.parametrize("fmt", ["kalibr", "basalt", "colmap", "ros"])
@pytest.mark.parametrize("which", ["sample", "mixed"])
def test_round_trip_within_the_reported_error(tmp_path, fmt, which):
    rig = Rig.load(SAMPLE / "rig.yaml") if which == "sample" else _mixed_rig()
    if fmt == "ros":
        from mvba.rig_io import subset
        rig = subset(rig, rig.names[:2] if which == "sample" else ["c0", "c4"])
    out = tmp_path / ("ros" if fmt == "ros" else "rig_config.json" if fmt == "colmap"
                      else "calib.json" if fmt == "basalt" else "camchain.yaml")
    report = export_rig(rig, fmt, out)
    paths = [out / f"{n}.yaml" for n in rig.names] if fmt == "ros" else [out]
    imported = import_rig(fmt, paths, colmap_cameras=tmp_path / "cameras.txt")
    back = imported.rig
    # both conversions reported (export, then import: a double sphere is fitted by default)
    tol = 1e-9 + max(a.max_px + b.max_px for a, b in zip(report.conversions,
                                                         imported.conversions))
    _compare(rig, back, 1.05 * tol, same_frame=fmt in ("kalibr", "basalt"))
    if fmt in ("kalibr", "basalt", "colmap"):
        assert back.names == [f"cam{i}" for i in range(len(rig))] or back.names == rig.names
    if fmt == "kalibr":
        assert back.stereo_pairs == rig.stereo_pairs
    if fmt == "ros" and which == "mixed":
        assert not report.conversions[0].exact and report.conversions[0].max_px < 0.5  # EUCM
    if which == "mixed":      # the double sphere: exact in Kalibr and Basalt, else fitted
        k = 1 if fmt == "ros" else 4
        ds = report.conversions[k]
        assert ds.exact == (fmt in ("kalibr", "basalt")) and ds.max_px < 0.5, ds
        assert imported.conversions[k].max_px < 0.5


# ----------------------------------------------------------------------- CLI
def test_cli_import_export_and_bad_input(tmp_path):
    camchain = tmp_path / "camchain.yaml"
    code, err = run_cli(["rig", "export", SAMPLE / "rig.yaml", "--format", "kalibr",
                         "--out", camchain])
    assert code == 0, err
    out = tmp_path / "rig.yaml"
    code, err = run_cli(["rig", "import", camchain, "--format", "kalibr", "--out", out,
                         "--max-ray-angle-deg", "95"])
    assert code == 0, err
    back = Rig.load(out)
    assert [math.degrees(c.camera.max_ray_angle) for c in back.cameras] == pytest.approx([95] * 4)
    code, err = run_cli(["rig", "import", camchain, "--format", "kalibr", "--out", out])
    assert code == 1 and "already exists" in err
    bad = _write(tmp_path / "bad.yaml", {"cam0": {"camera_model": "pinhole"}})
    code, err = run_cli(["rig", "import", bad, "--format", "kalibr", "--out", tmp_path / "x.yaml"])
    assert code == 1 and len(err.strip().splitlines()) == 1 and "intrinsics" in err
    assert not (tmp_path / "x.yaml").exists()
    code, err = run_cli(["rig", "import", bad, "--format", "nope", "--out", tmp_path / "x.yaml"])
    assert code == 2


@pytest.mark.slow
def test_kalibr_import_reconstructs_the_sample_like_the_true_rig(tmp_path):
    """A camchain-imucam.yaml written here from sample_data/uav/rig.yaml (numpy, not mvba's
    writer), imported, tracks and reconstructs the sample with the true rig's ATE."""
    rig = yaml.safe_load((SAMPLE / "rig.yaml").read_text())
    data, prev = {}, None
    for i, c in enumerate(rig["cameras"]):
        w, x, y, z = c["cam_from_rig"]["rotation_wxyz"]
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
        T[:3, 3] = c["cam_from_rig"]["translation"]
        p = c["params"]
        entry = {"camera_model": "pinhole", "intrinsics": p[:4],
                 "distortion_model": "equidistant", "distortion_coeffs": p[4:],
                 "resolution": [c["width"], c["height"]], "T_cam_imu": T.tolist(),
                 "rostopic": f"/{c['name']}/image_raw"}
        if prev is not None:
            entry["T_cn_cnm1"] = (T @ np.linalg.inv(prev)).tolist()
        entry["cam_overlaps"] = [i + 1] if i % 2 == 0 else [i - 1]
        data[f"cam{i}"], prev = entry, T
    camchain = _write(tmp_path / "camchain-imucam.yaml", data)
    imported = tmp_path / "imported.yaml"
    code, err = run_cli(["rig", "import", camchain, "--format", "kalibr", "--out", imported,
                         "--max-ray-angle-deg", "95"])
    assert code == 0, err
    ate = {}
    for name, rig_path in (("true", SAMPLE / "rig.yaml"), ("imported", imported)):
        code, err = run_cli(["track", SAMPLE, "--rig", rig_path, "--out", tmp_path / f"t_{name}",
                             "-q"])
        assert code == 0, err
        code, err = run_cli(["reconstruct", tmp_path / f"t_{name}", "--rig", rig_path,
                             "--groundtruth", SAMPLE / "groundtruth.txt", "--out",
                             tmp_path / f"r_{name}", "-q"])
        assert code == 0, err
        ev = json.loads((tmp_path / f"r_{name}" / "report.json").read_text())["evaluation"]
        ate[name] = ev["ate_rmse_m"]
    assert 0 < ate["true"] < 0.01
    assert abs(ate["imported"] - ate["true"]) < 0.05 * ate["true"], ate


# ----------------------------------------------------------------------- every --help, -v / -q
def _all_commands(command, path=()):
    import click

    yield path, command
    if isinstance(command, click.Group):
        for name, sub in command.commands.items():
            yield from _all_commands(sub, path + (name,))


def test_every_help_has_an_example_and_takes_v_and_q_after_the_command():
    from click.testing import CliRunner

    from cli.main import cli

    for path, _ in _all_commands(cli):
        result = CliRunner().invoke(cli, [*path, "--help"])
        assert result.exit_code == 0, path
        assert "Examples:" in result.output and "\n    mvba " in result.output, path
        assert "-v, --verbose" in result.output and "-q, --quiet" in result.output, path


@pytest.mark.parametrize("argv, level", [
    ("rig export R -v", "INFO"), ("-v rig export R", "INFO"), ("-v rig export R -v", "DEBUG"),
    ("rig export R -vv", "DEBUG"), ("-q rig export R", "ERROR"), ("rig -q export R", "ERROR"),
    ("rig export R", "WARNING")])
def test_verbosity_before_or_after_the_command(tmp_path, argv, level):
    """`-v` anywhere; `-q` of a command without a -q of its own (the group `rig`) lowers the
    log level like the top-level -q (rig export's own -q prints only the paths)."""
    import logging

    from click.testing import CliRunner

    from cli.main import cli

    log = logging.getLogger("mvba")
    old = log.level
    args = [str(SAMPLE / "rig.yaml") if a == "R" else a for a in argv.split()]
    try:
        result = CliRunner().invoke(cli, [*args, "--format", "basalt", "--out",
                                          str(tmp_path / "c.json")])
        assert result.exit_code == 0, result.output
        assert logging.getLevelName(log.level) == level
    finally:
        log.setLevel(old)


# ----------------------------------------------------------------------- mutated files
def _mutations(data, rng, n: int):
    """`n` copies of `data` with one value replaced or one key removed somewhere."""
    import copy

    bad_values = [None, "x", [], {}, -1, 0, 1e308, True, [1, 2], [[1, 2], [3]], float("nan")]
    paths = []

    def walk(node, path):
        if isinstance(node, dict):
            for k, v in node.items():
                paths.append(path + (k,))
                walk(v, path + (k,))
        elif isinstance(node, list):
            for i, v in enumerate(node):
                paths.append(path + (i,))
                walk(v, path + (i,))

    walk(data, ())
    for _ in range(n):
        d = copy.deepcopy(data)
        path = paths[rng.integers(len(paths))]
        parent = d
        for k in path[:-1]:
            parent = parent[k]
        if isinstance(parent, dict) and rng.random() < 0.3:
            del parent[path[-1]]
        else:
            parent[path[-1]] = bad_values[rng.integers(len(bad_values))]
        yield d


@pytest.mark.parametrize("fmt", ["kalibr", "basalt", "colmap", "ros"])
def test_mutated_files_import_or_fail_in_one_line(tmp_path, fmt):
    """Every mutation of a valid file either imports or is one ConfigError line naming the
    file; no other exception."""
    from mvba.errors import MvbaError

    from mvba.rig_io import subset

    rig = subset(Rig.load(SAMPLE / "rig.yaml"), ["cam0", "cam1"])
    out = tmp_path / ("ros" if fmt == "ros" else "rig_config.json" if fmt == "colmap"
                      else "calib.json" if fmt == "basalt" else "camchain.yaml")
    export_rig(rig, fmt, out)
    files = [out / "cam0.yaml", out / "cam1.yaml"] if fmt == "ros" else [out]
    rng = np.random.default_rng(12)
    imported = 0
    originals = [json.loads(f.read_text()) if f.suffix == ".json" else yaml.safe_load(f.read_text())
                 for f in files]
    for trial in range(25):
        which = int(rng.integers(len(files)))
        data = next(_mutations(originals[which], rng, 1))
        target = tmp_path / f"m{trial}{files[which].suffix}"
        target.write_text(json.dumps(data) if target.suffix == ".json" else yaml.safe_dump(data))
        paths = [target if i == which else f for i, f in enumerate(files)]
        try:
            import_rig(fmt, paths, colmap_cameras=tmp_path / "cameras.txt")
            imported += 1
        except MvbaError as e:
            assert "\n" not in str(e) and str(e).strip(), (trial, data)
    assert 0 < imported < 25          # some mutations are harmless (names, unused fields)
