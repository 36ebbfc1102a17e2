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
