"""DOUBLE_SPHERE (mvba/cameras/double_sphere.py): Jacobians against finite differences, round
trips, the domain, and agreement with the double sphere formula of rig_io's Basalt reader."""
from __future__ import annotations

import math

import numpy as np
import pytest

from mvba.cameras import CameraConfigError, camera_from_colmap
from mvba.rig_io import projections as pj

W, H = 752, 480
EUROC_DS = [349.756, 348.725, 365.894, 249.330, -0.2410, 0.5670]      # Basalt euroc_ds_calib
WIDE_DS = [156.0, 155.8, 376.5, 240.2, 0.45, 0.58]                     # a 195-degree lens


def _rays(rng, n, theta_max):
    cos_t = rng.uniform(math.cos(theta_max), 1.0, n)
    phi = rng.uniform(-math.pi, math.pi, n)
    s = np.sqrt(1 - cos_t ** 2)
    return np.stack([s * np.cos(phi), s * np.sin(phi), cos_t], -1)


@pytest.mark.parametrize("params", [EUROC_DS, WIDE_DS])
def test_jacobians_match_finite_differences(params):
    cam = camera_from_colmap("DOUBLE_SPHERE", W, H, params)
    rng = np.random.default_rng(0)
    rays = _rays(rng, 200, cam.max_ray_angle - 0.05) * rng.uniform(0.5, 3, (200, 1))
    rays = np.concatenate([rays, [[0, 0, 1.0], [1e-9, -1e-9, 2.0]]])     # at the axis
    _, _, J_ray, J_par = cam.project_with_jacobians(rays)
    h = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        num = (cam.project(rays + d)[0] - cam.project(rays - d)[0]) / (2 * h)
        np.testing.assert_allclose(J_ray[:, :, k], num, atol=1e-5 * (1 + np.abs(num).max()))
    for k in range(6):
        p1, p0 = np.array(params, float), np.array(params, float)
        step = 1e-6 * max(1.0, abs(params[k]))
        p1[k] += step
        p0[k] -= step
        num = (cam.with_params(p1).project(rays)[0] - cam.with_params(p0).project(rays)[0]) \
            / (2 * step)
        np.testing.assert_allclose(J_par[:, :, k], num, rtol=1e-5, atol=1e-6)
    assert np.allclose(np.einsum("nij,nj->ni", J_ray, rays), 0, atol=1e-8)   # scale-invariant


@pytest.mark.parametrize("params", [EUROC_DS, WIDE_DS])
def test_round_trips(params):
    cam = camera_from_colmap("DOUBLE_SPHERE", W, H, params)
    rng = np.random.default_rng(1)
    px = rng.uniform([-0.5, -0.5], [W - 0.5, H - 0.5], (20000, 2))
    rays, valid = cam.unproject_with_validity(px)
    back, ok = cam.project(rays[valid])
    assert valid.sum() > 10000 and ok.all()
    assert np.abs(back - px[valid]).max() < 1e-8
    rays = _rays(rng, 20000, cam.max_ray_angle - 1e-3)
    pix, ok = cam.project(rays)
    assert ok.all()
    back = cam.unproject(pix)
    ang = np.arctan2(np.linalg.norm(np.cross(back, rays), axis=1), np.sum(back * rays, 1))
    assert ang.max() < 1e-9


def test_domain_and_parameter_checks():
    wide = camera_from_colmap("DOUBLE_SPHERE", W, H, WIDE_DS)
    assert math.degrees(wide.model_angle_limit) > 97.5          # a 195-degree lens fits
    assert wide.project(np.array([[0.0, 0.0, -1.0]]))[1][0] == False  # noqa: E712 (behind)
    assert camera_from_colmap("DOUBLE_SPHERE", W, H, EUROC_DS).model_angle_limit == \
        pytest.approx(pj.double_sphere_domain(-0.2410, 0.5670))
    for bad in ([300, 300, 376, 240, 0.1, 1.2], [300, 300, 376, 240, 1.5, 0.5]):
        with pytest.raises(CameraConfigError):
            camera_from_colmap("DOUBLE_SPHERE", W, H, bad)


def test_agrees_with_the_readers_double_sphere_formula():
    cam = camera_from_colmap("DOUBLE_SPHERE", W, H, WIDE_DS)
    rays = _rays(np.random.default_rng(2), 5000, cam.max_ray_angle)
    ref, _ = pj.double_sphere(*WIDE_DS)(rays)
    assert np.abs(cam.project(rays)[0] - ref).max() < 1e-10


def test_double_sphere_rig_gets_a_one_line_error_at_the_colmap_handover(tmp_path):
    """DOUBLE_SPHERE is not a COLMAP model: the COLMAP export and the Ceres batch (whose first
    step is the hand-over; compare-batch records it as failed and goes on) say so in one line,
    with what to do, before anything is written."""
    from dataclasses import replace

    from mvba.ba.colmap_batch import run_ceres_batch
    from mvba.errors import InputError
    from mvba.evaluation.synthetic_model import make_sparse_model
    from mvba.io.colmap import write_colmap
    from mvba.rig import Rig

    est, _ = make_sparse_model(seed=3, num_frames=4, num_points=100, keyframe_every=2)
    cams = [replace(rc, camera=camera_from_colmap("DOUBLE_SPHERE", rc.camera.width,
                                                  rc.camera.height, WIDE_DS))
            if c == 1 else rc for c, rc in enumerate(est.rig.cameras)]
    m = replace(est, rig=Rig(cams, est.rig.stereo_pairs))
    want = ("cam1: the DOUBLE_SPHERE camera model is not a COLMAP model, so this rig cannot be "
            "handed to COLMAP or its Ceres batch; re-import the calibration with `mvba rig "
            "import FILE --format F --model EUCM --out rig.yaml`")
    for call in (lambda: write_colmap(m, tmp_path / "colmap"), lambda: run_ceres_batch(m)):
        with pytest.raises(InputError) as e:
            call()
        assert str(e.value).startswith(want) and "\n" not in str(e.value)
    assert not (tmp_path / "colmap").exists()
