"""rig.yaml: round trip, validation errors naming file and key."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml

from mvba.cameras import camera_from_colmap
from mvba.errors import ConfigError
from mvba.geometry import Rigid3
from mvba.rig import Rig, RigCamera

FISHEYE = [190.97, 190.42, 375.5, 239.5, 0.00340, 0.00123, -0.00114, 0.00023]


def make_rig() -> Rig:
    cams = []
    for i in range(4):
        cam = camera_from_colmap("OPENCV_FISHEYE", 752, 480, FISHEYE, max_ray_angle=np.radians(95))
        q = np.array([np.cos(0.1 * i), np.sin(0.1 * i), 0.0, 0.0])
        cams.append(RigCamera(f"cam{i}", cam, Rigid3(q, [0.0, 0.2 * i, 0.01]), 0.5 + 0.1 * i))
    return Rig(cams, [(0, 1), (2, 3)])


def test_round_trip(tmp_path):
    rig = make_rig()
    path = rig.save(tmp_path / "rig.yaml")
    back = Rig.load(path)
    assert back.names == rig.names and back.stereo_pairs == rig.stereo_pairs
    for a, b in zip(rig.cameras, back.cameras):
        assert a.camera.model_name == b.camera.model_name
        np.testing.assert_allclose(a.camera.params, b.camera.params, rtol=0, atol=1e-12)
        assert abs(a.camera.max_ray_angle - b.camera.max_ray_angle) < 1e-12
        np.testing.assert_allclose(a.cam_from_rig.matrix(), b.cam_from_rig.matrix(), atol=1e-12)
        assert a.pixel_sigma == b.pixel_sigma
    R, t = back.cam_from_rig_arrays()
    assert R.shape == (4, 3, 3) and t.shape == (4, 3)
    assert back.index("cam2") == 2


def _write(tmp_path, data) -> str:
    p = tmp_path / "rig.yaml"
    p.write_text(yaml.safe_dump(data))
    return str(p)


@pytest.mark.parametrize("edit, fragment", [
    (lambda d: d["cameras"][0].update(focal=1), "unknown key 'cameras[0].focal'"),
    (lambda d: d.update(stereo=[]), "unknown key 'stereo'"),
    (lambda d: d["cameras"][1].update(params=[1, 2, 3]), "cameras[1](cam1)"),
    (lambda d: d["cameras"][0]["cam_from_rig"].update(rotation_wxyz=[1, 1, 0, 0]),
     "must be a unit quaternion"),
    (lambda d: d["cameras"][0]["cam_from_rig"].update(translation=[0, 0]), "must have 3 numbers"),
    (lambda d: d["cameras"][0]["cam_from_rig"].update(translation=[0, float("nan"), 0]),
     "non-finite"),
    (lambda d: d["cameras"][0].update(width=-752), "must be a positive integer"),
    (lambda d: d["cameras"][0].update(model="KANNALA"), "KANNALA"),
    (lambda d: d["cameras"][0].update(pixel_sigma=0), "pixel_sigma' must be positive"),
    (lambda d: d.update(stereo_pairs=[["cam0", "cam9"]]), "names camera 'cam9'"),
    (lambda d: d["cameras"][1].update(name="cam0"), "unique"),
    (lambda d: d["cameras"][0].pop("params"), "'cameras[0].params' is missing"),
])
def test_bad_rig_files(tmp_path, edit, fragment):
    data = copy.deepcopy(make_rig().to_dict())
    edit(data)
    path = _write(tmp_path, data)
    with pytest.raises(ConfigError) as e:
        Rig.load(path)
    assert fragment in str(e.value)
    assert path in str(e.value)


def test_missing_rig_file(tmp_path):
    with pytest.raises(ConfigError, match="rig file not found"):
        Rig.load(tmp_path / "none.yaml")


# ---------------------------------------------------------------------------- optional sigma block
def make_sigma_rig() -> Rig:
    from mvba.rig import CalibrationSigma

    rig = make_rig()
    for c in range(4):
        p = np.r_[0.03, 0.031, 0.02, 0.021, np.full(4, np.nan)]
        if c == 1:
            p[4:] = [1e-4, 2e-4, 3e-4, 4e-4]
        rot = [np.nan] * 3 if c == 0 else [7e-5, 8e-5, 9e-5]     # camera 0: held by calibrate
        rig = rig.replace_camera(c, sigma=CalibrationSigma(p, rot, [2.5e-4, 2.6e-4, 2.7e-4]))
    return rig


def test_sigma_round_trip_and_old_files_stay_valid(tmp_path):
    rig = make_sigma_rig()
    text = rig.save(tmp_path / "rig.yaml").read_text()
    assert "\n  sigma:" in text and "null" in text          # unknown std written as null
    back = Rig.load(tmp_path / "rig.yaml")
    assert back.has_sigma()
    for a, b in zip(rig.cameras, back.cameras):
        np.testing.assert_array_equal(a.sigma.params, b.sigma.params)     # NaN == NaN here
        np.testing.assert_array_equal(a.sigma.rotation, b.sigma.rotation)
        np.testing.assert_array_equal(a.sigma.translation, b.sigma.translation)
    # a file without sigma blocks: valid, no sigma, written without one
    plain = Rig.load(make_rig().save(tmp_path / "plain.yaml"))
    assert not plain.has_sigma() and all(c.sigma is None for c in plain.cameras)
    assert "\n  sigma:" not in (tmp_path / "plain.yaml").read_text()
    # replace_camera keeps it
    assert back.replace_camera(2, pixel_sigma=0.7).cameras[2].sigma is back.cameras[2].sigma


@pytest.mark.parametrize("edit, fragment", [
    (lambda s: s.update(foo=1), "unknown key 'cameras[0](cam0).sigma.foo'"),
    (lambda s: s.pop("cam_from_rig"), "sigma.cam_from_rig' is missing"),
    (lambda s: s.update(params=[0.1] * 7), "one std per parameter of OPENCV_FISHEYE (8)"),
    (lambda s: s.update(params=[0.1] * 7 + [0]), "must be positive numbers or null"),
    (lambda s: s.update(params=[0.1] * 7 + [-1]), "must be positive numbers or null"),
    (lambda s: s.update(params=[0.1] * 7 + ["x"]), "must be a list of 8 positive numbers"),
    (lambda s: s["cam_from_rig"].update(rotation=[1e-4, 1e-4]), "rotation' must be a list of 3"),
    (lambda s: s["cam_from_rig"].update(translation=[1e-4, "x", 1e-4]),
     "translation' must be a list of 3 positive numbers or null (standard"),
    (lambda s: s["cam_from_rig"].update(translation=[1e-4, 0.0, 1e-4]),
     "translation' must be positive numbers or null"),
    (lambda s: s["cam_from_rig"].update(translation=[1e-4, float("inf"), 1e-4]),
     "must be positive numbers"),
    (lambda s: s["cam_from_rig"].pop("rotation"), "cam_from_rig.rotation' is missing"),
    (lambda s: s["cam_from_rig"].update(scale=1),
     "unknown key 'cameras[0](cam0).sigma.cam_from_rig.scale'"),
    (lambda s: s.update(cam_from_rig=[1, 2]), "must be a mapping with rotation (rad)"),
])
def test_bad_sigma_blocks(tmp_path, edit, fragment):
    data = copy.deepcopy(make_sigma_rig().to_dict())
    edit(data["cameras"][0]["sigma"])
    path = _write(tmp_path, data)
    with pytest.raises(ConfigError) as e:
        Rig.load(path)
    assert fragment in str(e.value), str(e.value)
    assert path in str(e.value) and "\n" not in str(e.value)


def test_sigma_block_not_a_mapping(tmp_path):
    data = copy.deepcopy(make_rig().to_dict())
    data["cameras"][0]["sigma"] = [0.1, 0.2]
    with pytest.raises(ConfigError, match=r"sigma' must be a mapping with params and cam_from_rig"):
        Rig.load(_write(tmp_path, data))


def test_sigma_from_covariance():
    """What `mvba calibrate` passes: intrinsics covariance (P,P), cam_from_rig covariance of
    [omega, v] (6,6) and the pose; translation std is that of t = exp(omega) t + v."""
    from mvba.geometry import so3_exp
    from mvba.rig import CalibrationSigma

    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    Cp = A @ A.T * 1e-8
    pose = Rigid3.from_matrix(np.c_[so3_exp([0.1, 0.2, -0.3]), [0.1, -0.2, 0.05]])
    P = np.diag([1e-4, 4e-4, 9e-4, 1.6e-3, 1e-8, 0, 0, 0])
    s = CalibrationSigma.from_covariance(P, Cp, pose, fixed=[7])
    np.testing.assert_allclose(s.params[:5], [0.01, 0.02, 0.03, 0.04, 1e-4])
    assert np.all(np.isnan(s.params[5:]))               # zero variance / fixed: unknown
    np.testing.assert_allclose(s.rotation, np.sqrt(np.diag(Cp)[:3]))
    # Monte Carlo of the translation std
    xi = rng.multivariate_normal(np.zeros(6), Cp, size=20000)
    t = np.array([(Rigid3.exp(x) @ pose).translation for x in xi[:4000]])
    np.testing.assert_allclose(s.translation, t.std(axis=0), rtol=0.06)
    # a held pose (zero covariance, e.g. calibrate's reference camera): unknown, written as null
    held = CalibrationSigma.from_covariance(P, np.zeros((6, 6)), pose)
    assert np.all(np.isnan(held.rotation)) and np.all(np.isnan(held.translation))
    assert held.to_dict()["cam_from_rig"] == {"rotation": [None] * 3, "translation": [None] * 3}
    with pytest.raises(ConfigError, match="must be"):
        CalibrationSigma.from_covariance(P[:3], Cp[:5], pose)
    with pytest.raises(ConfigError, match="camera cam0: sigma.params has 3 values"):
        RigCamera("cam0", make_rig().cameras[0].camera, pose,
                  sigma=CalibrationSigma([0.1, 0.1, 0.1], [1e-4] * 3, [1e-4] * 3))
