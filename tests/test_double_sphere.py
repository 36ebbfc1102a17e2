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


def _ds_model(camera: int | None = 1, **kw):
    """make_sparse_model's estimate (and truth) with DOUBLE_SPHERE cameras: all of them
    (`camera` None, make_rig's DS rig) or only `camera` (its WIDE_DS intrinsics, the
    observations then not of that camera's truth: for the hand-over tests only)."""
    from dataclasses import replace

    from mvba.evaluation.synthetic_model import make_sparse_model
    from mvba.rig import Rig

    if camera is None:
        return make_sparse_model(model="DOUBLE_SPHERE", **kw)
    est, truth = make_sparse_model(**kw)
    cams = [replace(rc, camera=camera_from_colmap("DOUBLE_SPHERE", rc.camera.width,
                                                  rc.camera.height, WIDE_DS))
            if c == camera else rc for c, rc in enumerate(est.rig.cameras)]
    return replace(est, rig=Rig(cams, est.rig.stereo_pairs)), truth


def test_double_sphere_rig_gets_a_one_line_error_where_colmap_must_hold_it(tmp_path):
    """DOUBLE_SPHERE is not a COLMAP model: the COLMAP export (and COLMAP's own pipeline, the
    reference of compare-batch) say so in one line, with what to do, before anything is
    written."""
    from mvba.errors import InputError
    from mvba.io.colmap import write_colmap

    m, _ = _ds_model(seed=3, num_frames=4, num_points=100, keyframe_every=2)
    want = ("cam1: the DOUBLE_SPHERE camera model is not a COLMAP model, so this rig cannot be "
            "written as a COLMAP model or reconstructed by COLMAP (compare-batch's Ceres batch "
            "takes it); for COLMAP re-import the calibration with `mvba rig import FILE "
            "--format F --model EUCM --out rig.yaml`")
    with pytest.raises(InputError) as e:
        write_colmap(m, tmp_path / "colmap")
    assert str(e.value).startswith(want) and "\n" not in str(e.value)
    assert not (tmp_path / "colmap").exists()


def test_double_sphere_camera_in_the_ceres_batch_handover_and_cost():
    """The batch hand-over gives a DOUBLE_SPHERE camera COLMAP's EUCM as a parameter container
    (same six parameters); every observation of it is projected by mvba's model
    (`obs_wide`); pycolmap's stand-in residuals are gone from the Ceres problem: Ceres' final
    cost is numpy's cost of the returned model with mvba's double sphere, the other cameras'
    through COLMAP's costs; the refined rig is double sphere again."""
    from mvba.ba.colmap_batch import CeresBatchConfig, robust_cost, run_ceres_batch
    from mvba.io.colmap import read_back, to_colmap

    m, _ = _ds_model(seed=11, num_frames=6, num_points=400)
    cfg = CeresBatchConfig(rig_prior="none")
    ho = to_colmap(m, cfg.handover_options())
    rec = ho.reconstruction
    assert rec.cameras[2].model_name == "EUCM"
    np.testing.assert_allclose(rec.cameras[2].params, m.rig.cameras[1].camera.colmap_params())
    ds = ho.obs_used & (m.obs_camera == 1)
    assert ds.sum() > 500 and np.all(ho.obs_wide[ds])
    assert np.all(ho.obs_point2D_idx[ds] >= 0)              # in the tracks (stand-in blocks)
    assert read_back(m, ho).rig.cameras[1].camera.model_name == "DOUBLE_SPHERE"
    res = run_ceres_batch(m, cfg)
    s = res.summary
    cost = robust_cost(res.model, res.handover, cfg)
    assert abs(cost - s.final_cost) < 1e-9 * s.final_cost, (cost, s.final_cost)
    assert s.wide_observations_not_in_problem == 0
    assert res.model.rig.cameras[1].camera.model_name == "DOUBLE_SPHERE"
    moved = np.abs(res.model.rig.cameras[1].camera.params - m.rig.cameras[1].camera.params)
    assert moved[:4].max() > 0.05                           # its intrinsics were refined
    assert res.intrinsics_cov[1] is not None and np.all(np.diag(res.intrinsics_cov[1]) > 0)


def _recovery(model: str) -> dict:
    """The Ceres batch of compare-batch on make_sparse_model's rig of `model` cameras (12 key
    frames, 2 m baselines, 0.2 px): errors against the truth in sigmas."""
    from mvba.ba.colmap_batch import CeresBatchConfig, run_ceres_batch, scale_camera_index
    from mvba.evaluation.metrics import ate, centres
    from mvba.evaluation.synthetic_model import make_sparse_model

    est, truth = make_sparse_model(seed=0, model=model, num_frames=12, num_points=1000,
                                   rig_radius=1.0, pixel_sigma=0.2)
    res = run_ceres_batch(est, CeresBatchConfig(rig_prior="none"))   # no sigma blocks: free
    m = res.model
    z, z0 = [], []
    for c in range(len(m.rig)):
        p_t = np.asarray(truth.rig.cameras[c].camera.params)
        sig = np.sqrt(np.diag(res.intrinsics_cov[c]))
        z.append((np.asarray(m.rig.cameras[c].camera.params) - p_t) / sig)
        z0.append((np.asarray(est.rig.cameras[c].camera.params) - p_t)[:4] / sig[:4])
    held = {0, scale_camera_index(est.rig)}
    zr = [(m.rig.cameras[c].cam_from_rig @ truth.rig.cameras[c].cam_from_rig.inverse()).log()
          / np.sqrt(np.diag(res.cam_from_rig_cov[c])) for c in range(len(m.rig)) if c not in held]
    kf = m.keyframes
    a = ate(centres(m.rig_from_world_R[kf], m.rig_from_world_t[kf]),
            centres(truth.rig_from_world_R[kf], truth.rig_from_world_t[kf]), "sim3")
    return {"z": np.concatenate(z), "z_input": np.concatenate(z0), "z_rig": np.concatenate(zr),
            "scale": a["scale"], "ate_m": a["rmse"], "summary": res.summary,
            "wide": sum(res.summary.handover["observations_wide"].values()),
            "used": res.summary.handover["observations_used_total"]}


@pytest.mark.slow
def test_double_sphere_rig_is_recovered_by_the_ceres_batch_like_a_kb_rig():
    """Basalt's default model through compare-batch's Ceres batch: a rig of four DOUBLE_SPHERE
    cameras (every observation a Python cost) recovers intrinsics, cam_from_rig, scale and
    trajectory within the windows of the same rig with OPENCV_FISHEYE (KB) cameras
    (docs/compare_batch.md "DOUBLE_SPHERE")."""
    kb, ds = _recovery("OPENCV_FISHEYE"), _recovery("DOUBLE_SPHERE")
    assert ds["wide"] == ds["used"] > 10000 and kb["wide"] < kb["used"] / 2
    for r in (kb, ds):
        rms = float(np.sqrt(np.mean(r["z"] ** 2)))
        assert 0.4 < rms < 1.8 and np.abs(r["z"]).max() < 4.5, r["z"]
        assert np.abs(r["z_input"]).max() > 5 * np.abs(r["z"][:4]).max()   # really moved
        assert np.abs(r["z_rig"]).max() < 4.5, r["z_rig"]
        assert abs(r["scale"] - 1.0) < 1e-3
    assert 0.5 < ds["ate_m"] / kb["ate_m"] < 2.0, (ds["ate_m"], kb["ate_m"])


def test_compare_batch_stage_on_a_double_sphere_workspace(tmp_path):
    """`compare_batch` on a workspace whose rig is all DOUBLE_SPHERE: the Ceres batch and
    mvba's batch run, the calibrating Ceres batch lands nearer the truth than the perturbed
    input (as for KB, tests/test_compare_stage.py); batch_ceres/ holds the refined model but no
    COLMAP files (their absence explained)."""
    import json

    from mvba.compare import CompareConfig, compare_batch
    from mvba.io.tum import Trajectory, write_tum

    est, truth = _ds_model(None, seed=7, num_frames=8, num_points=500, rig_radius=0.6,
                           pixel_sigma=0.3)
    ws, seq = tmp_path / "ws", tmp_path / "seq"
    est.save(ws)
    seq.mkdir()
    write_tum(seq / "groundtruth.txt", Trajectory.from_rig_from_world(
        est.timestamps, truth.rig_from_world_R, truth.rig_from_world_t))
    cfg = CompareConfig(reference=False)
    cfg.ceres.rig_prior = "none"        # rig.yaml perturbed, no sigma blocks: calibrate
    d = json.loads(compare_batch(cfg, ws, sequence_dir=seq).read_text())
    sol = d["solutions"]
    assert sol["ceres_batch"]["status"] == "ok" and sol["mvba_batch"]["status"] == "ok"
    assert "DOUBLE_SPHERE" in sol["ceres_batch"]["colmap_model"]
    assert (ws / "batch_ceres" / "model.npz").is_file()
    assert not (ws / "batch_ceres" / "colmap").exists()
    gt = d["ground_truth"]
    inc = gt["incremental"]["keyframes"]["ate_se3"]["rmse"]
    assert 0.0002 < gt["ceres_batch"]["keyframes"]["ate_se3"]["rmse"] < inc < 0.05
    assert 0.99 < gt["ceres_batch"]["keyframes"]["ate_sim3"]["scale"] < 1.01
