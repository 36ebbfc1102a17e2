"""Calibrating Ceres batch BA (pycolmap): truth recovered within sigma, metric scale kept by the
rig baseline (not by the initial guess), covariances consistent, far points handled."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from mvba.ba.colmap_batch import (CeresBatchConfig, adjoint, ceres_to_left_jacobian,  # noqa: E402
                                  run_ceres_batch, scale_camera_index,
                                  trajectory_scale_gradient)
from mvba.errors import ConfigError, EstimationError  # noqa: E402
from mvba.evaluation.metrics import ate, centres, position_sigma  # noqa: E402
from mvba.evaluation.synthetic_model import colmap_holdable, make_sparse_model  # noqa: E402
from mvba.geometry import Rigid3  # noqa: E402

# a well-conditioned rig (2 m baselines, 0.2 px): the scale is determined to ~0.03%
GOOD = dict(num_frames=12, num_points=1000, rig_radius=1.0, pixel_sigma=0.2)
# the synthetic models' rig.yaml has no sigma blocks (the batch would hold the calibration):
# the tests of the calibrating batch ask for the self-calibration from the data alone
FREE = dict(rig_prior="none")


@pytest.fixture(scope="module")
def solved():
    est, truth = make_sparse_model(seed=0, **GOOD)
    return est, truth, run_ceres_batch(est, CeresBatchConfig(**FREE))


def test_intrinsics_and_rig_recovered_within_sigma(solved):
    est, truth, res = solved
    m = res.model
    z = []
    for c in range(len(m.rig)):
        d = (np.asarray(m.rig.cameras[c].camera.params)
             - np.asarray(truth.rig.cameras[c].camera.params))
        sig = np.sqrt(np.diag(res.intrinsics_cov[c]))
        assert np.all(sig > 0)
        z.append(d / sig)
        # and the BA really moved them: the input was off by ~0.5 px
        d0 = (np.asarray(est.rig.cameras[c].camera.params)
              - np.asarray(truth.rig.cameras[c].camera.params))
        assert np.abs(d0[:4]).max() > 5 * np.abs(d[:4]).max()
    z = np.concatenate(z)
    rms = float(np.sqrt(np.mean(z ** 2)))
    assert 0.2 < rms < 2.0, rms
    assert np.abs(z).max() < 4.5
    # cam_from_rig of the refined cameras within 4 sigma (translation, left perturbation)
    held = {0, scale_camera_index(est.rig)}
    refined = [c for c in range(len(m.rig)) if c not in held]
    assert refined
    for c in refined:
        e = (m.rig.cameras[c].cam_from_rig @ truth.rig.cameras[c].cam_from_rig.inverse()).log()
        s = np.sqrt(np.diag(res.cam_from_rig_cov[c]))
        assert np.all(np.abs(e / s) < 4.5), (c, e / s)
        assert res.cam_from_rig_cov[c] is not None
    # held cameras are exactly unchanged
    for c in held:
        np.testing.assert_allclose(m.rig.cameras[c].cam_from_rig.matrix(),
                                   est.rig.cameras[c].cam_from_rig.matrix(), atol=1e-12)
        assert res.cam_from_rig_cov[c] is None


def test_scale_kept_within_a_tenth_of_a_percent(solved):
    est, truth, res = solved
    m = res.model
    kf = m.keyframes
    ce = centres(m.rig_from_world_R[kf], m.rig_from_world_t[kf])
    ct = centres(truth.rig_from_world_R[kf], truth.rig_from_world_t[kf])
    s = ate(ce, ct, "sim3")["scale"]
    assert abs(s - 1.0) < 1e-3
    # and within 4 sigma of what the covariance says about the scale (along-track sigma)
    sig = position_sigma(m.rig_from_world_R[kf], m.pose_cov[kf])[-1]
    L = np.linalg.norm(ct[-1] - ct[0])
    assert abs(s - 1.0) < 4 * np.linalg.norm(sig) / L + 1e-5
    # the datum frame is held at its input pose
    f0 = int(kf[0])
    np.testing.assert_allclose(m.rig_from_world(f0).matrix(), est.rig_from_world(f0).matrix(),
                               atol=1e-12)
    assert np.all(m.pose_cov[f0] == 0)


def test_positions_within_sigma_of_truth(solved):
    _, truth, res = solved
    m = res.model
    kf = m.keyframes[1:]
    ce = centres(m.rig_from_world_R[kf], m.rig_from_world_t[kf])
    ct = centres(truth.rig_from_world_R[kf], truth.rig_from_world_t[kf])
    sig = position_sigma(m.rig_from_world_R[kf], m.pose_cov[kf])
    z = (ce - ct) / sig
    rms = float(np.sqrt(np.mean(z ** 2)))
    assert 0.2 < rms < 2.5, rms


def test_metric_scale_comes_from_the_rig_not_the_initial_guess():
    """Start from a solution 2% too large: holding one frame plus the calibrated baseline
    restores the metric scale; pycolmap's TWO_CAMS_FROM_WORLD gauge (printed for the record)
    does worse."""
    est, truth = make_sparse_model(seed=1, **GOOD)
    # the first keyframe sits near the world origin; scale everything about its centre
    c0 = est.world_from_rig_positions()[est.keyframes[0]]
    k = 1.02
    t_sc = est.rig_from_world_t.copy()
    R = est.rig_from_world_R
    cen = est.world_from_rig_positions()
    cen = c0 + k * (cen - c0)
    t_sc = -np.einsum("fab,fb->fa", R, cen)
    X = est.points.copy()
    fin = X[:, 3] > 0
    E = X[fin, :3] / X[fin, 3:]
    E = c0 + k * (E - c0)
    X[fin] = np.c_[E, np.ones(len(E))] / np.linalg.norm(np.c_[E, np.ones(len(E))], axis=1,
                                                        keepdims=True)
    scaled = replace(est, rig_from_world_t=t_sc, points=X)
    res = run_ceres_batch(scaled, CeresBatchConfig(covariance=False, **FREE))
    m = res.model
    kf = m.keyframes
    ce = centres(m.rig_from_world_R[kf], m.rig_from_world_t[kf])
    ct = centres(truth.rig_from_world_R[kf], truth.rig_from_world_t[kf])
    s = ate(ce, ct, "sim3")["scale"]
    assert abs(s - 1.0) < 2e-3, s
    # contrast: pycolmap's own two-camera gauge keeps the scale of the initial guess
    from mvba.ba.colmap_batch import bundle_adjustment_options
    from mvba.io.colmap import read_back, to_colmap

    ho = to_colmap(scaled)
    cfg = pycolmap.BundleAdjustmentConfig()
    for iid in ho.reconstruction.images:
        cfg.add_image(iid)
    for p in ho.points[ho.far[ho.points]]:
        cfg.add_constant_point(int(p) + 1)
    cfg.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    ba = pycolmap.create_default_ceres_bundle_adjuster(
        bundle_adjustment_options(CeresBatchConfig(), 12), cfg, ho.reconstruction)
    ba.solve()
    m2 = read_back(scaled, ho)
    c2 = centres(m2.rig_from_world_R[kf], m2.rig_from_world_t[kf])
    s2 = ate(c2, ct, "sim3")["scale"]
    print(f"scale from a 2% too large start: rig-baseline gauge {s:.5f}, "
          f"TWO_CAMS_FROM_WORLD {s2:.5f}")
    assert abs(s2 - 1.0) > abs(s - 1.0)


def test_covariance_conventions_monte_carlo():
    """Same geometry, independent pixel noise: the spread of the estimates matches the reported
    covariance, which pins Ceres' quaternion tangent (rotation = 2 delta) and the frame change."""
    zs_rot, zs_pos, zs_scale = [], [], []
    for seed in range(8):
        est, truth = make_sparse_model(seed=100 + seed, num_frames=6, num_points=350,
                                       frac_at_infinity=0.0, perturb=False)
        # same geometry for every seed: rebuild from seed 100's truth with new noise
        if seed == 0:
            geo = (est, truth)
        base, tru = geo
        rng = np.random.default_rng(seed)
        noisy = replace(base, obs_pixel=base.obs_pixel - (base.obs_pixel - _ideal(base, tru))
                        + rng.normal(0, 0.5, base.obs_pixel.shape))
        res = run_ceres_batch(noisy, CeresBatchConfig(loss="trivial", refine_cam_from_rig=True,
                                                       **FREE))
        m = res.model
        for f in m.keyframes[1:]:
            C = m.pose_cov[f]
            e = (m.rig_from_world(f) @ Rigid3.from_matrix(np.hstack(
                [tru.rig_from_world_R[f], tru.rig_from_world_t[f][:, None]])).inverse()).log()
            zs_rot.append(e[:3] / np.sqrt(np.diag(C)[:3]))
            zs_pos.append(e[3:] / np.sqrt(np.diag(C)[3:]))
        kf = m.keyframes
        s = ate(centres(m.rig_from_world_R[kf], m.rig_from_world_t[kf]),
                centres(tru.rig_from_world_R[kf], tru.rig_from_world_t[kf]), "sim3")["scale"]
        sig = res.summary.covariance["trajectory_scale_sigma"]["relative"]
        zs_scale.append((1.0 / s - 1.0) / sig)
    r = float(np.sqrt(np.mean(np.square(zs_rot))))
    p = float(np.sqrt(np.mean(np.square(zs_pos))))
    # a factor 2 error in the rotation tangent would give 0.5 or 2
    assert 0.6 < r < 1.5, r
    assert 0.6 < p < 1.5, p
    # the trajectory scale's sigma (joint covariance of all poses): 8 draws, RMS of z within
    # the chi2_8 98 % window [0.55, 1.39] widened a little; measured 0.94
    zs = float(np.sqrt(np.mean(np.square(zs_scale))))
    assert 0.5 < zs < 1.5, (zs, zs_scale)


def test_trajectory_scale_gradient_against_finite_differences():
    """d(ds/s)/dv of `trajectory_scale_gradient` against central differences of the RMS centre
    distance, with the left perturbation of rig_from_world; held frames have no entries."""
    from mvba.geometry.pose import se3_exp

    est, _ = make_sparse_model(seed=3, num_frames=5, num_points=50)
    frames = np.arange(est.num_frames)
    col = np.array([-1, 0, 6, 12, 18])             # frame 0 held
    g = trajectory_scale_gradient(est, col, frames)
    assert g.shape == (24,)

    def scale(m):
        c = -np.einsum("nba,nb->na", m.rig_from_world_R, m.rig_from_world_t)
        return np.sqrt(np.mean(np.sum((c - c.mean(0)) ** 2, axis=1)))

    s0, h = scale(est), 1e-6
    num = np.zeros(24)
    for f in range(1, 5):
        for j in range(6):
            d = []
            for sgn in (1, -1):
                xi = np.zeros(6)
                xi[j] = sgn * h
                dR, dt = se3_exp(xi[None])
                R, t = est.rig_from_world_R.copy(), est.rig_from_world_t.copy()
                R[f], t[f] = dR[0] @ R[f], dR[0] @ t[f] + dt[0]
                d.append(scale(replace(est, rig_from_world_R=R, rig_from_world_t=t)))
            num[col[f] + j] = (d[0] - d[1]) / (2 * h) / s0
    np.testing.assert_allclose(g, num, atol=1e-7 * np.abs(num).max())
    assert np.abs(g).max() > 0


def _ideal(model, truth):
    """Noise-free pixels of the model's observations under the truth."""
    out = np.empty_like(model.obs_pixel)
    cam_R, cam_t = truth.rig.cam_from_rig_arrays()
    X = truth.points[model.obs_point]
    of, oc = model.obs_frame, model.obs_camera
    Xr = np.einsum("nab,nb->na", truth.rig_from_world_R[of], X[:, :3]) + \
        X[:, 3:] * truth.rig_from_world_t[of]
    for c in range(len(truth.rig)):
        m = oc == c
        Xc = Xr[m] @ cam_R[c].T + X[m, 3:] * cam_t[c]
        out[m] = truth.rig.cameras[c].camera.project(Xc)[0]
    return out


def test_ceres_jacobian_and_adjoint_against_finite_differences():
    rng = np.random.default_rng(3)
    pose = Rigid3.exp(np.r_[rng.normal(0, 0.5, 3), rng.normal(0, 2, 3)])
    J = ceres_to_left_jacobian(pose.translation)
    eps = 1e-6
    from mvba.geometry import quat_multiply
    for i in range(6):
        d = np.zeros(6)
        d[i] = eps
        # Ceres: q' = [cos|d|, sin|d| d/|d|] (x) q ; t' = t + dt  (quaternions [w, x, y, z])
        dq = d[:3]
        n = np.linalg.norm(dq)
        qd = np.r_[np.cos(n), np.sin(n) * dq / n] if n > 0 else np.r_[1.0, 0, 0, 0]
        q2 = quat_multiply(qd, pose.rotation_wxyz)
        p2 = Rigid3(q2 / np.linalg.norm(q2), pose.translation + d[3:])
        xi = pose.local(p2)            # left perturbation [omega, v]
        np.testing.assert_allclose(xi / eps, J[:, i], atol=1e-5)
    A = Rigid3.exp(rng.normal(size=6))
    xi = rng.normal(size=6) * 1e-6
    lhs = (A @ Rigid3.exp(xi) @ A.inverse()).log()
    np.testing.assert_allclose(lhs, adjoint(A) @ xi, atol=1e-12)


def test_far_points_are_refined_as_directions_and_kept_at_infinity():
    """Points at infinity are variables of the Ceres problem (directions on a sphere), not held:
    their directions move toward the truth and come back exactly at infinity."""
    # directions of points at infinity off by ~10 mrad (point_noise / 20), rays 3.4 mrad
    est, truth = make_sparse_model(seed=4, num_frames=8, num_points=600, frac_at_infinity=0.3,
                                   point_noise=0.2)
    res = run_ceres_batch(est, CeresBatchConfig(covariance=False, **FREE))
    m = res.model
    inf = truth.points[:, 3] == 0
    assert inf.sum() > 50
    assert np.all(m.points[inf, 3] == 0)          # still exactly at infinity
    def ang(X):
        d = X[:, :3] / np.linalg.norm(X[:, :3], axis=1, keepdims=True)
        return np.arccos(np.clip(np.sum(d * truth.points[inf, :3], axis=1), -1, 1))
    before = np.median(ang(est.points[inf]))
    after = np.median(ang(m.points[inf]))
    assert after < 0.3 * before, (before, after)
    assert after > 1e-5                 # a noisy estimate, not the truth copied
    assert res.summary.far_points_as_directions == int(inf.sum())
    assert [r["method"] for r in res.summary.rounds] == ["ceres"]
    assert res.summary.termination == "CONVERGENCE"
    # no residual fell behind a camera or beyond the model: all residuals small
    assert res.summary.residuals_after["max_px"] < 10


def test_ceres_final_cost_is_the_cost_of_the_returned_estimate():
    """One Ceres problem, its converged solution returned: numpy's robust cost of the returned
    model (mvba's camera models, every used observation incl. the wide rays, far points as
    directions) plus the prior equals Ceres' final cost; the rays beyond 90 deg are in it."""
    from mvba.ba.colmap_batch import robust_cost

    est, truth = make_sparse_model(seed=11, num_frames=6, num_points=400)
    start = replace(est, rig=_with_sigma(truth.rig))
    for cfg in (CeresBatchConfig(rig_prior="none"), CeresBatchConfig()):
        res = run_ceres_batch(start, cfg)
        s = res.summary
        cost = robust_cost(res.model, res.handover, cfg)
        if s.rig_prior.get("prior_observations"):
            from mvba.ba.colmap_batch import RigPrior, linearize_batch

            prior = RigPrior.from_rig(start.rig, s.sigma0_a_priori_px)
            for c, t in enumerate(s.rig_prior["tests"]):
                for g in (0, 1):
                    grp = t[("intrinsics", "cam_from_rig")[g]]
                    prior.active[c][g] = grp is None or grp["prior"] == "applied"
            held = s.self_calibration["held"]
            assert not held, held             # loose enough to be determined here
            lin = linearize_batch(res.model, res.handover, cfg, s.datum_frame,
                             scale_camera_index(start.rig), prior=prior)
            cost += lin.prior_cost
        assert abs(cost - s.final_cost) < 1e-9 * s.final_cost, (cost, s.final_cost)
        ho = s.handover
        assert ho["observations_used_beyond_90deg"] > 50          # the 185 deg rig
        assert sum(ho["observations_wide"].values()) >= ho["observations_used_beyond_90deg"]
        assert s.wide_observations_not_in_problem == 0
        left = {k: v for k, v in ho["observations_left_out_total"].items() if v}
        # only observed rays beyond the model's own range (92.5 deg) stay out, counted
        assert set(left) <= {"ray_beyond_camera_model"}, left


def _quat(R):
    w, x, y, z = Rigid3.from_matrix(np.c_[R, np.zeros(3)]).rotation_wxyz
    return np.array([x, y, z, w])


def _plus(block, k, eps):
    """Tangent step k of a 7-vector [q, t] block (q' = exp(delta) q), or additive."""
    from mvba.ba.ceres_terms import quat_matrix

    b = block.copy()
    if len(block) == 7 and k < 3:
        d = np.zeros(3)
        d[k] = eps
        b[:4] = _quat(Rigid3.exp(np.r_[d, 0, 0, 0]).rotation_matrix @ quat_matrix(block[:4]))
    else:
        b[k + (1 if len(block) == 7 else 0)] += eps
    return b


def _check_cost_fd(cost, blocks, nres):
    """A pyceres cost's analytic Jacobians against central differences in the tangent space of
    the quaternion blocks (what Ceres' quaternion manifold applies) and of the Euclidean ones."""
    from mvba.ba.ceres_terms import quat_matrix

    r = np.zeros(nres)
    J = [np.zeros(nres * len(b)) for b in blocks]
    assert cost.Evaluate(blocks, r, J)
    for i, b in enumerate(blocks):
        Ja = J[i].reshape(nres, len(b))
        ntan = len(b) - 1 if len(b) == 7 else len(b)
        for k in range(ntan):
            rp, rm = np.zeros(nres), np.zeros(nres)
            eps = 1e-6 * max(1.0, np.abs(b).max())
            cost.Evaluate([_plus(b, k, eps) if j == i else bb for j, bb in enumerate(blocks)],
                          rp, None)
            cost.Evaluate([_plus(b, k, -eps) if j == i else bb for j, bb in enumerate(blocks)],
                          rm, None)
            num = (rp - rm) / (2 * eps)
            if len(b) == 7 and k < 3:          # tangent direction: J_ambient @ dq/d delta
                q = b[:4]
                d = np.zeros(3)
                d[k] = 1e-7
                dq = (_quat(Rigid3.exp(np.r_[d, 0, 0, 0]).rotation_matrix @
                            quat_matrix(q)) - q) / 1e-7
                ana = Ja[:, :4] @ dq
            else:
                ana = Ja[:, k + (1 if len(b) == 7 else 0)]
            np.testing.assert_allclose(ana, num, rtol=1e-5, atol=1e-6 * np.abs(num).max()
                                       + 1e-9)


def _wide_ray_blocks(cam, angle_deg: float, rng):
    """(cost, blocks) of a WideRayCost of `cam` whose point lies `angle_deg` off the axis,
    frame and sensor poses random, the keypoint 0.3 px off the projection."""
    from mvba.ba.ceres_terms import CameraCache, WideRayCost

    a = np.radians(angle_deg)
    Xc = np.array([np.sin(a), 0.3 * np.sin(a), np.cos(a)]) * 4.0
    pose_R = Rigid3.exp(rng.normal(size=6) * 0.3)
    sens_R = Rigid3.exp(rng.normal(size=6) * 0.3)
    Xw = (pose_R.inverse() @ sens_R.inverse()).apply(Xc[None])[0]
    pose = np.r_[_quat(pose_R.rotation_matrix), pose_R.translation]
    sens = np.r_[_quat(sens_R.rotation_matrix), sens_R.translation]
    pix, _ = cam.project(Xc[None])
    cost = WideRayCost(CameraCache(cam), pix[0] + 0.5 + 0.3, sens)
    return cost, [Xw.copy(), pose, sens, cam.colmap_params()]


def test_wide_ray_and_prior_costs_against_finite_differences():
    """WideRayCost (mvba's camera model on pycolmap's blocks) and SensorPriorCost: analytic
    Jacobians against central differences in the tangent space of the quaternion blocks
    (q' = exp(delta) q, what Ceres' quaternion manifold applies) and of the Euclidean ones."""
    import pyceres  # noqa: F401

    from mvba.ba.ceres_terms import SensorPriorCost

    est, _ = make_sparse_model(seed=3, num_frames=3, num_points=50)
    rng = np.random.default_rng(0)
    cam = est.rig.cameras[2].camera
    for angle in (60.0, 91.0):                    # within COLMAP's reach and beyond 90 deg
        _check_cost_fd(*_wide_ray_blocks(cam, angle, rng), 2)
    A = Rigid3.exp(rng.normal(size=6) * 0.2)
    calib = Rigid3.exp(rng.normal(size=6) * 0.2)
    S = Rigid3.exp(rng.normal(size=6) * 0.01) @ calib @ A.inverse()
    cost = SensorPriorCost(A.rotation_matrix, A.translation, calib.rotation_matrix,
                           calib.translation, np.array([3.0, 2.0, 1.0, 5.0, 6.0, 7.0]))
    _check_cost_fd(cost, [np.r_[_quat(S.rotation_matrix), S.translation]], 6)


def test_double_sphere_wide_ray_cost_against_finite_differences():
    """A DOUBLE_SPHERE camera's observations (all of them `WideRayCost`s, the model has no
    COLMAP counterpart): Jacobians w.r.t. point, frame, sensor and the six intrinsics against
    central differences, from the axis to 120 deg off it; the flat projection
    (`double_sphere_scalar`) equals the model's (`mvba.cameras.DoubleSphere`)."""
    from mvba.ba.ceres_terms import double_sphere_scalar
    from mvba.evaluation.synthetic_model import make_rig

    cam = make_rig(model="DOUBLE_SPHERE").cameras[1].camera
    rng = np.random.default_rng(4)
    for angle in (5.0, 45.0, 89.0, 95.0, 120.0):
        cost, blocks = _wide_ray_blocks(cam, angle, rng)
        assert cost.double_sphere
        _check_cost_fd(cost, blocks, 2)
    rays = rng.normal(size=(300, 3))
    rays[:, 2] = np.abs(rays[:, 2])
    pix, ok, J_ray, J_par = cam.project_with_jacobians(rays)
    assert ok.all()
    for k in range(len(rays)):
        u, Jr, Jp = double_sphere_scalar(cam.params, rays[k])
        np.testing.assert_allclose(u, pix[k], rtol=0, atol=1e-9)
        np.testing.assert_allclose(Jr, J_ray[k], rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(Jp, J_par[k], rtol=1e-10, atol=1e-10)


def test_bad_inputs():
    est, _ = make_sparse_model(seed=2, num_frames=4, num_points=100)
    with pytest.raises(EstimationError, match="no observation"):
        run_ceres_batch(replace(est, obs_pixel=np.full_like(est.obs_pixel, np.nan)))
    with pytest.raises(ConfigError, match="loss_scale_px"):
        run_ceres_batch(est, CeresBatchConfig(loss_scale_px=0))
    with pytest.raises(ConfigError, match="camera 0"):
        run_ceres_batch(est, CeresBatchConfig(scale_camera="cam0"))
    with pytest.raises(ConfigError, match="datum_frame"):
        run_ceres_batch(est, CeresBatchConfig(datum_frame=99))


def test_numpy_and_pycolmap_covariances_agree():
    """Two independent implementations of the same covariance: pycolmap's estimator (with the
    experimental_custom_poses workaround) and mvba's numpy Schur complement, on a problem
    pycolmap's estimator holds entirely (no wide rays, no far points)."""
    est, _ = make_sparse_model(seed=11, num_frames=6, num_points=400, frac_at_infinity=0.0)
    est, _ = colmap_holdable(est)
    for loss in ("trivial", "cauchy"):
        # the same estimate for both (one Ceres solve), covariances at it
        a = run_ceres_batch(est, CeresBatchConfig(loss=loss, covariance_backend="numpy", **FREE))
        b = run_ceres_batch(est, CeresBatchConfig(loss=loss, covariance_backend="pycolmap",
                                                  **FREE))
        assert a.summary.wide_observations == a.summary.far_points_as_directions == 0
        assert a.summary.covariance["backend"].startswith("numpy")
        assert b.summary.covariance["backend"].startswith("pycolmap")
        kf = est.keyframes[1:]
        # measured: 1.2e-6 relative (poses), 9e-7 (sigmas); the bench problem: < 7e-6
        np.testing.assert_allclose(a.pose_cov[kf], b.pose_cov[kf], rtol=2e-5,
                                   atol=2e-5 * np.abs(b.pose_cov[kf]).max())
        for c in range(len(est.rig)):
            for x, y in ((a.intrinsics_cov[c], b.intrinsics_cov[c]),
                         (a.cam_from_rig_cov[c], b.cam_from_rig_cov[c])):
                assert (x is None) == (y is None)
                if x is not None:
                    np.testing.assert_allclose(np.sqrt(np.diag(x)), np.sqrt(np.diag(y)),
                                               rtol=2e-5)


def _exact_model(seed: int = 5, num_far: int = 40, num_finite_as_inf: int = 60):
    """(model, truth): noise-free pixels of every visible point in every keyframe; the model
    holds the true poses, rig and points except that `num_finite_as_inf` true finite points (7-30
    m away) are stored at infinity (as an incremental solver does with points entered at
    infinity and never promoted), plus `num_far` finite points 3-5 km away (mountains)."""
    from mvba.geometry import normalize_homogeneous
    from mvba.model import SparseModel

    _, tru = make_sparse_model(seed=seed, num_frames=8, num_points=600, frac_at_infinity=0.2,
                               perturb=False)
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(num_far, 3))
    d[:, 2] = np.abs(d[:, 2]) * 0.1
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    far = d * rng.uniform(3e3, 5e3, (num_far, 1)) + np.array([3.5, 1.0, 0.0])
    X = np.concatenate([tru.points, normalize_homogeneous(np.c_[far, np.ones(num_far)])])
    cam_R, cam_t = tru.rig.cam_from_rig_arrays()
    obs = []
    for f in range(len(tru.rig_from_world_R)):
        Xr = X[:, :3] @ tru.rig_from_world_R[f].T + X[:, 3:] * tru.rig_from_world_t[f]
        for c, rc in enumerate(tru.rig.cameras):
            pix, ok = rc.camera.project(Xr @ cam_R[c].T + X[:, 3:] * cam_t[c])
            idx = np.flatnonzero(ok & rc.camera.in_image(pix))
            obs.append((np.full(idx.size, f), np.full(idx.size, c), idx, pix[idx]))
    of, oc, op, px = (np.concatenate([o[k] for o in obs]) for k in range(4))
    F = len(tru.rig_from_world_R)
    truth = replace(tru, points=X)
    est = X.copy()
    cnt = np.bincount(op, minlength=len(X))
    cand = np.flatnonzero((X[:, 3] > 0) & (cnt >= 2))
    cand = cand[np.linalg.norm(X[cand, :3] / X[cand, 3:], axis=1) < 100]
    sel = rng.choice(cand, num_finite_as_inf, replace=False)
    c0 = -tru.rig_from_world_R[0].T @ tru.rig_from_world_t[0]
    u = X[sel, :3] / X[sel, 3:] - c0
    est[sel] = np.c_[u / np.linalg.norm(u, axis=1, keepdims=True), np.zeros(len(sel))]
    model = SparseModel(rig=tru.rig, frame_names=[f"{f:06d}" for f in range(F)],
                        timestamps=np.arange(F) * 0.1, rig_from_world_R=tru.rig_from_world_R,
                        rig_from_world_t=tru.rig_from_world_t, keyframes=np.arange(F),
                        point_ids=np.arange(len(X)), points=est, obs_frame=of, obs_camera=oc,
                        obs_point=op, obs_pixel=px)
    return model, truth, sel


def _distance_from_truth(res, model, truth) -> dict:
    """Relative changes of the batch result against the truth: poses (m per m of the path),
    scale, cam_from_rig translations (m per m of baseline), intrinsics (relative)."""
    m = res.model
    kf = m.keyframes
    ce = centres(m.rig_from_world_R[kf], m.rig_from_world_t[kf])
    ct = centres(truth.rig_from_world_R[kf], truth.rig_from_world_t[kf])
    L = float(np.sum(np.linalg.norm(np.diff(ct, axis=0), axis=1)))
    rig_t = max(np.linalg.norm(np.asarray(a.cam_from_rig.translation) -
                               np.asarray(b.cam_from_rig.translation)) /
                np.linalg.norm(b.cam_from_rig.translation)
                for a, b in zip(m.rig.cameras, truth.rig.cameras))
    intr = max(np.max(np.abs(np.asarray(a.camera.params) - np.asarray(b.camera.params)) /
                      np.maximum(np.abs(np.asarray(b.camera.params)), 1.0))
               for a, b in zip(m.rig.cameras, truth.rig.cameras))
    return {"pose": float(np.max(np.linalg.norm(ce - ct, axis=1)) / L),
            "scale": abs(ate(ce, ct, "sim3")["scale"] - 1.0), "rig": float(rig_t),
            "intrinsics": float(intr)}


def test_noise_free_handover_stays_at_truth():
    """Exact observations, the truth handed over: the calibrating batch must not move. Any
    motion is a bias of the hand-over (on the rendered fault_clean flight the old hand-over,
    which held points at infinity with parallax there and far points on a 100 km sphere, moved
    the rear cameras by 45 mm and the scale by -3.5 %)."""
    model, truth, as_inf = _exact_model()
    res = run_ceres_batch(model, CeresBatchConfig(covariance=False, **FREE))
    ho = res.summary.handover
    assert ho["points_at_infinity_handed_over_finite"] == len(as_inf)
    assert ho["far_points_held"] >= 40 + 80           # the mountains and the true ones
    assert res.summary.far_points_as_directions == ho["far_points_held"]
    d = _distance_from_truth(res, model, truth)
    assert max(d.values()) < 1e-6, d
    # the points at infinity with parallax came back as finite points, at their true place
    X = res.model.points[as_inf]
    np.testing.assert_allclose(X[:, :3] / X[:, 3:], truth.points[as_inf, :3] /
                               truth.points[as_inf, 3:], rtol=1e-6, atol=1e-6)
    # contrast: what the old hand-over did with the same model
    old = run_ceres_batch(model, CeresBatchConfig(covariance=False, **FREE,
                                                  triangulate_at_infinity=False))
    d_old = _distance_from_truth(old, model, truth)
    assert max(d_old.values()) > 1e-4, d_old
    sphere = run_ceres_batch(model, CeresBatchConfig(covariance=False, far_point_radius=1e5,
                                                     **FREE))
    d_sphere = _distance_from_truth(sphere, model, truth)
    assert max(d_sphere.values()) > 1e-6, d_sphere
    print(f"max relative motion from truth: {max(d.values()):.1e} (old hand-over "
          f"{max(d_old.values()):.1e}, 100 km sphere {max(d_sphere.values()):.1e})")


def _random_block(seed: int, Q: int, k: int, p_seen: float, duplicate: int | None):
    """A random reduced-system problem and its dense Jacobian: 4 frames (1..3 variable, 6
    columns each), 2 cameras (camera 1's sensor variable), k intrinsics per camera, Q points
    seen with probability p_seen plus one constant (far) point per image, observation
    `duplicate` repeated (a point seen twice in one image) unless None. Observations are
    camera-major, as covariance_numpy sorts them."""
    rng = np.random.default_rng(seed)
    F, C = 4, 2
    fcol = {1: 0, 2: 6, 3: 12}
    scol = {1: 18}
    intr = [(24, k), (24 + k, k)]
    n = 24 + 2 * k
    obs = [(f, c, p) for f in range(F) for c in range(C) for p in range(Q)
           if rng.random() < p_seen]
    obs += [(f, c, -1) for f in range(F) for c in range(C)]
    if duplicate is not None:
        obs.append(obs[duplicate])
    obs.sort(key=lambda o: (o[1], o[0]))
    of, oc, op = (np.array([o[i] for o in obs]) for i in range(3))
    O, W = len(obs), 12 + k
    Lo = rng.normal(size=(O, 2, W))
    Jpt = rng.normal(size=(O, 2, 3))
    J = np.zeros((2 * O, n + 3 * Q))
    for o in range(O):
        r = slice(2 * o, 2 * o + 2)
        if of[o] in fcol:
            J[r, fcol[of[o]]:fcol[of[o]] + 6] += Lo[o, :, 0:6]
        if oc[o] in scol:
            J[r, scol[oc[o]]:scol[oc[o]] + 6] += Lo[o, :, 6:12]
        J[r, intr[oc[o]][0]:intr[oc[o]][0] + k] += Lo[o, :, 12:12 + k]
        if op[o] >= 0:
            J[r, n + 3 * op[o]:n + 3 * op[o] + 3] += Jpt[o]
    args = (Lo, Jpt, of * C + oc, np.array([fcol.get(f, -1) for f in of]),
            np.array([scol.get(c, -1) for c in oc]), intr, oc, op, Q, n)
    return rng, J, n, args


@pytest.mark.parametrize("sparse", [False, True])
@pytest.mark.parametrize("duplicates", [False, True])
def test_reduced_normal_matrix_equals_dense_schur_complement(duplicates, sparse, monkeypatch):
    """`_reduced_normal_matrix` (per-image GEMMs, the point parts of B^T, closed-form point
    inverses) against the Schur complement of an explicitly assembled dense Jacobian; with a
    point seen twice in one image both observations must count; the frame products dense and
    (`_DENSE_BYTES` 0) sparse."""
    import mvba.ba.schur as schur
    from mvba.ba.schur import reduced_normal_matrix as _reduced_normal_matrix

    if sparse:
        monkeypatch.setattr(schur, "_DENSE_BYTES", 0)

    Q = 7
    _, J, n, args = _random_block(3, Q, 3, 0.7, 3 if duplicates else None)
    N = J.T @ J
    damping = 1e-8
    Npp = N[n:, n:] + damping * np.eye(3 * Q)
    ref = N[:n, :n] - N[:n, n:] @ np.linalg.solve(Npp, N[n:, :n])
    S = _reduced_normal_matrix(*args, damping)
    np.testing.assert_allclose(S, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


@pytest.mark.parametrize("sparse", [False, True])
@pytest.mark.parametrize("duplicates", [False, True])
def test_reduced_gradient_and_point_step_equal_the_dense_gauss_newton_step(duplicates, sparse,
                                                                         monkeypatch):
    """`_reduced_normal_matrix(..., res=r)`: the reduced gradient and the back-substituted point
    step give the same Gauss-Newton step as solving the full dense (damped) normal equations
    (frame products dense and sparse)."""
    import mvba.ba.schur as schur
    from mvba.ba.schur import reduced_normal_matrix as _reduced_normal_matrix

    if sparse:
        monkeypatch.setattr(schur, "_DENSE_BYTES", 0)

    Q = 9
    rng, J, n, args = _random_block(7, Q, 2, 0.8, 5 if duplicates else None)
    r = rng.normal(size=(J.shape[0] // 2, 2))
    damping = 1e-8
    N = J.T @ J + np.diag(np.r_[np.zeros(n), np.full(3 * Q, damping)])
    ref = -np.linalg.solve(N, J.T @ r.reshape(-1))
    S, g, point_step = _reduced_normal_matrix(*args, damping, res=r)
    dc = -np.linalg.solve(S, g)
    np.testing.assert_allclose(dc, ref[:n], rtol=1e-7, atol=1e-9 * np.abs(ref).max())
    np.testing.assert_allclose(point_step(dc), ref[n:].reshape(Q, 3), rtol=1e-7,
                               atol=1e-9 * np.abs(ref).max())


def _sigma_diffs(a, b):
    """Max |a - b| / sigma_b over keyframe poses (rotation, translation), intrinsics and
    cam_from_rig; max relative difference of their sigmas."""
    out = {"pose": 0.0, "intrinsics": 0.0, "rig": 0.0, "sigma": 0.0}
    for f in a.model.keyframes[1:]:
        pa = Rigid3.from_matrix(np.c_[a.model.rig_from_world_R[f], a.model.rig_from_world_t[f]])
        pb = Rigid3.from_matrix(np.c_[b.model.rig_from_world_R[f], b.model.rig_from_world_t[f]])
        s = np.sqrt(np.diag(b.pose_cov[f]))
        out["pose"] = max(out["pose"], np.abs(pb.local(pa) / s).max())
        out["sigma"] = max(out["sigma"], np.abs(np.sqrt(np.diag(a.pose_cov[f])) / s - 1).max())
    for c in range(len(a.model.rig)):
        ca, cb_ = a.model.rig.cameras[c], b.model.rig.cameras[c]
        if b.intrinsics_cov[c] is not None:
            s = np.sqrt(np.diag(b.intrinsics_cov[c]))
            m = s > 0
            d = (np.asarray(ca.camera.params) - np.asarray(cb_.camera.params))[m] / s[m]
            out["intrinsics"] = max(out["intrinsics"], np.abs(d).max())
            sa = np.sqrt(np.diag(a.intrinsics_cov[c]))[m]
            out["sigma"] = max(out["sigma"], np.abs(sa / s[m] - 1).max())
        if b.cam_from_rig_cov[c] is not None:
            s = np.sqrt(np.diag(b.cam_from_rig_cov[c]))
            d = cb_.cam_from_rig.local(ca.cam_from_rig) / s
            out["rig"] = max(out["rig"], np.abs(d).max())
            sa = np.sqrt(np.diag(a.cam_from_rig_cov[c]))
            out["sigma"] = max(out["sigma"], np.abs(sa / s - 1).max())
    return out


def test_chunked_linearisation_equals_one_chunk(monkeypatch):
    """`linearize_batch` accumulates chunks of whole images (`_CHUNK_OBS`): with chunks of a few
    images (point blocks, gradients and J_c^T J_p summed over many chunks) S, g, the cost and
    the point step are those of one chunk per camera, to rounding."""
    import mvba.ba.colmap_batch as cbm
    from mvba.io.colmap import to_colmap

    est, _ = make_sparse_model(seed=11, num_frames=6, num_points=400)
    ho = to_colmap(est)
    cfg = CeresBatchConfig()
    datum, scale = int(ho.frames[0]), cbm.scale_camera_index(est.rig)
    one = cbm.linearize_batch(est, ho, cfg, datum, scale, gradient=True)
    calls = []
    add = cbm._PointSchur.add
    monkeypatch.setattr(cbm._PointSchur, "add", lambda self, *a: calls.append(1) or add(self, *a))
    monkeypatch.setattr(cbm, "_CHUNK_OBS", 50)
    many = cbm.linearize_batch(est, ho, cfg, datum, scale, gradient=True)
    assert len(calls) > 4 * len(est.rig), len(calls)        # the chunking really happened
    import mvba.ba.schur as schur
    monkeypatch.setattr(schur, "_DENSE_BYTES", 0)           # frame products sparse: the same
    sparse = cbm.linearize_batch(est, ho, cfg, datum, scale, gradient=True)
    np.testing.assert_allclose(sparse.S, one.S, rtol=0, atol=1e-12 * np.abs(one.S).max())
    np.testing.assert_allclose(sparse.g, one.g, rtol=0, atol=1e-12 * np.abs(one.g).max())
    np.testing.assert_allclose(many.S, one.S, rtol=0, atol=1e-12 * np.abs(one.S).max())
    np.testing.assert_allclose(many.g, one.g, rtol=0, atol=1e-12 * np.abs(one.g).max())
    assert many.cost == pytest.approx(one.cost, rel=1e-12)
    dc = -np.linalg.solve(one.S, one.g)
    ref = one.point_step(dc)
    np.testing.assert_allclose(many.point_step(dc), ref, rtol=0, atol=1e-9 * np.abs(ref).max())
    # points eliminated in groups (`_GROUP_BYTES`: the memory bound of B^T): the same system
    n = one.S.shape[0]
    monkeypatch.setattr(cbm, "_GROUP_BYTES", 24 * n * 37)         # 37 points per group
    calls.clear()
    grouped = cbm.linearize_batch(est, ho, cfg, datum, scale, gradient=True)
    assert len(one.var_points) > 5 * 37
    np.testing.assert_allclose(grouped.S, one.S, rtol=0, atol=1e-12 * np.abs(one.S).max())
    np.testing.assert_allclose(grouped.g, one.g, rtol=0, atol=1e-12 * np.abs(one.g).max())
    assert grouped.cost == pytest.approx(one.cost, rel=1e-12)
    np.testing.assert_allclose(grouped.point_step(dc), ref, rtol=0,
                               atol=1e-9 * np.abs(ref).max())


@pytest.mark.parametrize("seed", [0, 1])
def test_outlier_rejection_removes_moderate_outliers_and_helps(seed):
    """3% of the observations 2 px off (10 sigma; the 1.5 px Cauchy loss still gives them 0.36
    weight): the 5-robust-sigma rejection after the Ceres solve removes exactly those (counted
    as rejected_as_outlier) and Ceres re-solves; intrinsics and rig come out nearer the truth."""
    from dataclasses import replace as dc_replace

    est, truth = make_sparse_model(seed=seed, **GOOD)
    rng = np.random.default_rng(seed)
    bad = rng.random(len(est.obs_pixel)) < 0.03
    ang = rng.uniform(0, 2 * np.pi, bad.sum())
    px = est.obs_pixel.copy()
    px[bad] += 2.0 * np.c_[np.cos(ang), np.sin(ang)]
    est = dc_replace(est, obs_pixel=px)
    errs = {}
    for k in (0.0, 5.0):
        r = run_ceres_batch(est, CeresBatchConfig(reject_sigma=k, **FREE))
        e = []
        for c in range(len(est.rig)):
            s = np.sqrt(np.diag(r.intrinsics_cov[c]))
            m = s > 0
            e += list((np.asarray(r.model.rig.cameras[c].camera.params) -
                       np.asarray(truth.rig.cameras[c].camera.params))[m] / s[m])
        rig_mm = sum(np.linalg.norm(np.asarray(a.cam_from_rig.translation) -
                                    np.asarray(b.cam_from_rig.translation)) * 1e3
                     for a, b in zip(r.model.rig.cameras, truth.rig.cameras))
        errs[k] = (float(np.sqrt(np.mean(np.square(e)))), rig_mm)
        rejected = r.obs_rejected
        if k:
            info = r.summary.outlier_rejection
            assert info["rejected"] == int(rejected.sum())
            assert sum(r.summary.handover["observations_left_out"]["rejected_as_outlier"]
                       .values()) == int(rejected.sum())
            assert [x["method"] for x in r.summary.rounds] == ["ceres", "ceres"]
            assert 0.15 < info["robust_sigma_px"] < 0.25          # the 0.2 px noise
            corrupted = bad & (r.handover.obs_used | rejected)
            # measured: all corrupted ones rejected, 0 and 3 clean ones
            assert (rejected & corrupted).sum() >= 0.98 * corrupted.sum()
            assert (rejected & ~corrupted).sum() <= 0.01 * corrupted.sum()
        else:
            assert r.summary.outlier_rejection == "none" and not rejected.any()
    # measured: intrinsics error/sigma RMS 1.53 -> 1.45 and 1.40 -> 1.19; rig 3.1 -> 2.8 and
    # 3.0 -> 1.6 mm (sum over the cameras)
    assert errs[5.0][0] < errs[0.0][0] and errs[5.0][1] < errs[0.0][1], errs


def test_outlier_rejection_floor_keeps_noise_free_observations():
    """Noise-free pixels: the robust sigma is ~0, the floor (0.2 of the a-priori sigma) keeps
    every observation."""
    model, _, _ = _exact_model()
    res = run_ceres_batch(model, CeresBatchConfig(covariance=False, reject_sigma=5.0))
    info = res.summary.outlier_rejection
    assert info["robust_sigma_px"] < 1e-3 and info["rejected"] == 0, info
    assert info["threshold_px"] == pytest.approx(0.2 * min(rc.pixel_sigma
                                                           for rc in model.rig.cameras))


# ---------------------------------------------------------------------------- calibration prior
def _with_sigma(rig, focal_rel=1.5e-4, pp=0.02, rot=np.radians(0.004), trans=0.25e-3):
    from mvba.rig import CalibrationSigma

    for c, rc in enumerate(rig.cameras):
        p = np.full(len(rc.camera.params), np.nan)
        p[0:2] = focal_rel * np.asarray(rc.camera.params[0:2])
        p[2:4] = pp
        rig = rig.replace_camera(c, sigma=CalibrationSigma(p, np.full(3, rot), np.full(3, trans)))
    return rig


def test_prior_jacobian_against_finite_differences():
    """RigPrior.terms: residuals s0 (x - x_calib) / sigma and their Jacobians w.r.t. the
    Gauss-Newton updates (intrinsics additive, cam_from_rig T' = exp([omega, v]) T)."""
    from mvba.ba.colmap_batch import RigPrior

    est, truth = make_sparse_model(seed=3, num_frames=3, num_points=50)
    prior = RigPrior.from_rig(_with_sigma(truth.rig), 0.5)
    vi = np.arange(8)
    rig = est.rig.replace_camera(2, cam_from_rig=Rigid3.exp([0.01, -0.02, 0.005, 0.01, 0, -0.02])
                                 @ est.rig.cameras[2].cam_from_rig)
    ti, tp = prior.terms(rig, 2, vi, True)
    assert np.all(np.isnan(prior.rig.cameras[2].sigma.params[4:])) and np.all(ti[1][4:] == 0)
    eps = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        moved = rig.replace_camera(2, cam_from_rig=Rigid3.exp(d) @ rig.cameras[2].cam_from_rig)
        num = (prior.terms(moved, 2, vi, True)[1][0] - tp[0]) / eps
        np.testing.assert_allclose(num, tp[1][:, k], rtol=1e-4, atol=1e-3 * np.abs(tp[1]).max())
    p = np.array(rig.cameras[2].camera.params)
    p[0] += 1e-3
    moved = rig.replace_camera(2, camera=rig.cameras[2].camera.with_params(p))
    assert abs((prior.terms(moved, 2, vi, True)[0][0][0] - ti[0][0]) / 1e-3 - ti[1][0]) < 1e-6
    assert prior.terms(rig, 0, vi, False)[1] is None      # a held cam_from_rig: no prior term
    # unknown (NaN) rotation std: those rows carry nothing, the translation rows stay
    from mvba.rig import CalibrationSigma

    sig = prior.rig.cameras[2].sigma
    half = RigPrior.from_rig(prior.rig.replace_camera(2, sigma=CalibrationSigma(
        sig.params, [np.nan] * 3, sig.translation)), 0.5)
    r, Jp = half.terms(rig, 2, vi, True)[1]
    assert np.all(r[:3] == 0) and np.all(Jp[:3] == 0)
    np.testing.assert_array_equal(r[3:], tp[0][3:])


@pytest.fixture(scope="module")
def prior_runs():
    """The same problem started from the true calibration: without and with its prior."""
    est, truth = make_sparse_model(seed=0, **GOOD)
    start = replace(est, rig=_with_sigma(truth.rig, focal_rel=2e-4, pp=0.03,
                                         rot=np.radians(0.005), trans=0.3e-3))
    free = run_ceres_batch(start, CeresBatchConfig(rig_prior="none"))
    with_prior = run_ceres_batch(start, CeresBatchConfig())
    return start, truth, free, with_prior


def test_prior_holds_the_calibration_and_narrows_its_sigma(prior_runs):
    start, truth, free, res = prior_runs
    assert free.summary.rig_prior["status"] == "none (rig_prior: none)"
    info = res.summary.rig_prior
    assert info["status"].startswith("rig_yaml") and not info["flagged"], info
    assert info["prior_observations"] == 4 * 4 + 6 * 2        # fx fy cx cy x 4, 2 free rigs
    m, mf = res.model, free.model
    chi2 = chi2_free = 0.0
    for c, t in enumerate(info["tests"]):
        ti = t["intrinsics"]
        sp, post = np.array(ti["sigma_prior"]), np.array(ti["sigma_post"])
        s_free = np.sqrt(np.diag(free.intrinsics_cov[c]))[:4]
        # data + prior: narrower than either (correlated parameters' priors narrow it further)
        assert np.all(post < sp) and np.all(post < s_free), (post, sp, s_free)
        # the prior pulls: the change is well within its sigma and smaller than without it
        assert np.all(np.abs(ti["change_over_sigma_prior"]) < 3.0), ti
        d_free = (np.asarray(mf.rig.cameras[c].camera.params) -
                  start.rig.cameras[c].camera.params)[:4]
        chi2 += float(np.sum(np.square(ti["change_over_sigma_prior"])))
        chi2_free += float(np.sum((d_free / sp) ** 2))
        np.testing.assert_allclose(ti["change"], (np.asarray(m.rig.cameras[c].camera.params)
                                                  - start.rig.cameras[c].camera.params)[:4])
    assert chi2 < 0.5 * chi2_free, (chi2, chi2_free)          # measured 3.0 vs 33.3 (16 values)
    # one Ceres solve of reprojections and prior, converged
    assert [r["method"] for r in res.summary.rounds] == ["ceres"]
    assert res.summary.termination == "CONVERGENCE"


def test_prior_of_a_wrong_calibration_is_flagged_dropped_and_recovered():
    """rig.yaml says a refined camera's cam_from_rig is right to 0.004 deg, but it is 1 deg off:
    Baarda's |w| of that prior flags it; it is dropped and the data recover the truth. Kept
    (rig_prior_drop_flagged false), the estimate stays near the wrong value."""
    from mvba.synthetic.faults import perturb_rig

    est, truth = make_sparse_model(seed=0, **GOOD)
    c = [k for k in range(len(truth.rig)) if k not in (0, scale_camera_index(truth.rig))][0]
    bad = perturb_rig(_with_sigma(truth.rig), c, 1.0)
    start = replace(est, rig=bad)
    res = run_ceres_batch(start, CeresBatchConfig())
    info = res.summary.rig_prior
    name = truth.rig.cameras[c].name
    assert info["dropped"] == [f"{name}.cam_from_rig"], info["dropped"]
    grp = info["tests"][c]["cam_from_rig"]
    assert grp["prior"] == "dropped (flagged)" and grp["max_abs_w"] > 50
    err = np.degrees(res.model.rig.cameras[c].cam_from_rig.angle_to(
        truth.rig.cameras[c].cam_from_rig))
    assert err < 0.01, err
    kept = run_ceres_batch(start, CeresBatchConfig(rig_prior_drop_flagged=False))
    ki = kept.summary.rig_prior
    assert f"{name}.cam_from_rig" in ki["flagged"] and not ki["dropped"]
    err_kept = np.degrees(kept.model.rig.cameras[c].cam_from_rig.angle_to(
        truth.rig.cameras[c].cam_from_rig))
    assert err_kept > 0.5, err_kept


def test_prior_config_errors():
    with pytest.raises(ConfigError, match="rig_prior must be"):
        CeresBatchConfig(rig_prior="calib").validate()
    with pytest.raises(ConfigError, match="rig_prior_flag must be > 0"):
        CeresBatchConfig(rig_prior_flag=0).validate()
    with pytest.raises(ConfigError, match="determined_ratio must be in"):
        CeresBatchConfig(determined_ratio=0).validate()


def test_refined_rig_carries_its_posterior_sigma(prior_runs):
    """The refined rig's sigma blocks: the batch's covariance where it estimated (narrower
    than the prior it started from), the input's values where it held (reference camera 0 and
    the scale camera's cam_from_rig)."""
    start, _, free, res = prior_runs
    scale_cam = scale_camera_index(start.rig)
    for c, rc in enumerate(res.model.rig.cameras):
        sig, before = rc.sigma, start.rig.cameras[c].sigma
        np.testing.assert_allclose(sig.params, np.sqrt(np.diag(res.intrinsics_cov[c])))
        assert np.all(sig.params[:4] < before.params[:4])
        if c in (0, scale_cam):
            np.testing.assert_array_equal(sig.rotation, before.rotation)
            np.testing.assert_array_equal(sig.translation, before.translation)
        else:
            assert np.all(sig.rotation < before.rotation)
            Cp = res.cam_from_rig_cov[c]
            np.testing.assert_allclose(sig.rotation, np.sqrt(np.diag(Cp)[:3]))
    # without a prior the data alone: wider than with it
    for c, rc in enumerate(free.model.rig.cameras):
        assert np.all(rc.sigma.params[:4] > res.model.rig.cameras[c].sigma.params[:4])


# ---------------------------------------------------------------------------- rendered flight
@pytest.fixture(scope="module")
def perturbed_flight(tmp_path_factory) -> dict:
    """fault_clean (rendered, 40 frame sets, the true rig for track and reconstruct), then
    compare-batch with rig.yaml's backward pair (cam2, cam3) rotated by 0.05 deg and shifted
    by 2 mm, given with sigma blocks that admit it (0.05 deg, 2 mm per component)."""
    import json
    import shutil

    from mvba.compare import CompareConfig, compare_batch
    from mvba.model import SparseModel
    from mvba.reconstruction import ReconstructConfig, reconstruct
    from mvba.rig import Rig
    from mvba.synthetic import load_simulate_config, simulate
    from mvba.synthetic.faults import misaligned_rig
    from mvba.tracking import TrackConfig, track

    tmp = tmp_path_factory.mktemp("perturbed")
    seq = simulate(load_simulate_config("fault_clean"), tmp / "seq")
    tracks = track(TrackConfig(), seq, seq / "rig.yaml", tmp / "tracks")
    ws = reconstruct(ReconstructConfig(), tracks, seq / "rig.yaml", tmp / "rec",
                     groundtruth=seq / "groundtruth.txt")
    true_rig = Rig.load(seq / "rig.yaml")
    off = misaligned_rig(true_rig, ("cam2", "cam3"), 0.05, 2e-3)
    work = tmp / "rec_off"
    shutil.copytree(ws, work)
    off.save(work / "rig.yaml")
    cfg = CompareConfig()
    cfg.reference = False
    comp = json.loads(compare_batch(cfg, work, sequence_dir=seq).read_text())
    refined = SparseModel.load(work / "batch_ceres").rig
    errors = {}
    for name in ("cam2", "cam3"):
        c = true_rig.index(name)
        est, tru = refined.cameras[c].cam_from_rig, true_rig.cameras[c].cam_from_rig
        errors[name] = {"rotation_deg": float(np.degrees(est.angle_to(tru))),
                        "start_deg": float(np.degrees(off.cameras[c].cam_from_rig.angle_to(tru))),
                        "translation_m": np.asarray(est.translation) - np.asarray(tru.translation)}
    return {"comparison": comp, "errors": errors}


@pytest.mark.slow
def test_perturbed_backward_pair_reported_honestly(perturbed_flight):
    """The Ceres batch uses every observation, moves the backward pair's rotations toward the
    truth, reports per cam_from_rig component whether the data determine it, and its
    a-posteriori sigma covers the error it is left with. Measured (a-priori 0.5 px weighting):
    rotation errors 0.027 / 0.027 deg (start 0.05; 0.033 / 0.036 before the association
    check), ratio sigma_post / sigma_prior 0.29-0.42 (determined); translations 1.6 / 2.0 mm
    off (start 2 mm), ratio 0.85-0.92 (not determined: estimated with the prior)."""
    comp, errors = perturbed_flight["comparison"], perturbed_flight["errors"]
    cb = comp["solutions"]["ceres_batch"]
    assert cb["status"] == "ok" and cb["termination"] == "CONVERGENCE", cb.get("message")
    ho = cb["handover"]
    assert sum(ho["observations_left_out_total"].values()) == 0, ho["observations_left_out_total"]
    assert ho["observations_used_beyond_90deg"] > 0
    params = cb["self_calibration"]["parameters"]
    for name, err in errors.items():
        assert 0.045 < err["start_deg"] < 0.055
        assert err["rotation_deg"] < 0.8 * err["start_deg"], (name, err)    # measured 0.54
        mine = {e["param"]: e for e in params if e["camera"] == name
                and e["group"] == "cam_from_rig"}
        assert set(mine) == {"rx", "ry", "rz", "tx", "ty", "tz"}, mine
        assert all(mine[p]["determined"] for p in ("rx", "ry", "rz")), mine
        rot_sigma = np.linalg.norm([mine[p]["sigma_post"] for p in ("rx", "ry", "rz")])
        assert np.radians(err["rotation_deg"]) < 3.0 * rot_sigma, (name, err, rot_sigma)
        for k, p in enumerate(("tx", "ty", "tz")):
            e = mine[p]
            assert e["determined"] in (True, False) and e["sigma_ratio"] is not None
            if not e["determined"]:
                assert "with its prior" in e["status"], e
            # honest: the stated a-posteriori sigma covers the translation error left
            assert abs(err["translation_m"][k]) < 3.0 * e["sigma_post"], (name, p, err, e)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="issue 12 target not met on this 40-frame flight: "
                   "rotations end 0.027 / 0.027 deg from the truth (0.033 / 0.036 before the "
                   "association check; nor on flights of up to 960 frame sets: a systematic "
                   "pitch error of the backward cameras, docs/compare_batch.md 6f'). Measured "
                   "(docs/compare_batch.md 6f): from exact observations the batch recovers "
                   "0.0008 deg without the prior (so solver, gauge and far points are not the "
                   "limit) and 0.022 deg with it (at the a-priori 0.5 px the flight determines "
                   "each axis as well as the 0.05 deg prior); from the tracks the data's own "
                   "minimum is 0.026 / 0.032 deg off (correlated track errors; robust rejection, "
                   "a_posteriori weighting: >= 0.015 deg)")
def test_perturbed_backward_pair_rotation_within_a_hundredth_degree(perturbed_flight):
    for name, err in perturbed_flight["errors"].items():
        assert err["rotation_deg"] <= 0.01, (name, err)


def test_covariance_blocks_equal_the_dense_inverse():
    """`covariance_from` forms only the reported blocks from L^-1 (LAPACK's triangular inverse):
    the frames' 6x6 blocks, intrinsics, cam_from_rig, the calibration block with its
    correlations and the scale variance equal those of the dense inverse of S."""
    from types import SimpleNamespace

    from mvba.ba.covariance import covariance_from, trajectory_scale_gradient

    est, _ = make_sparse_model(seed=2, num_frames=5, num_points=50)
    rng = np.random.default_rng(4)
    var_frames = [1, 2, 3, 4]
    frame_col = np.array([-1, 0, 6, 12, 18])
    P = len(est.rig.cameras[0].camera.params)
    intr = [(30 + 3 * c, np.array([0, 2, 5])) for c in range(len(est.rig))]
    n = 30 + 3 * len(est.rig)
    A = rng.normal(size=(n, 2 * n))
    S = A @ A.T
    lin = SimpleNamespace(S=S, var_frames=var_frames, frame_col=frame_col,
                          sensor_col=np.array([-1, 24] + [-1] * (len(est.rig) - 2)), intr=intr)
    cv = covariance_from(lin, est)
    ref = np.linalg.inv(S)
    tol = dict(rtol=1e-9, atol=1e-12 * np.abs(ref).max())
    for f in var_frames:
        o = frame_col[f]
        np.testing.assert_allclose(cv.pose[f], ref[o:o + 6, o:o + 6], **tol)
    assert np.all(np.isnan(cv.pose[0]))
    np.testing.assert_allclose(cv.cam_from_rig[1], ref[24:30, 24:30], **tol)
    assert cv.cam_from_rig[0] is None
    for c, (o, vi) in enumerate(intr):
        full = np.zeros((P, P))
        full[np.ix_(vi, vi)] = ref[o:o + 3, o:o + 3]
        np.testing.assert_allclose(cv.intrinsics[c], full, **tol)
    np.testing.assert_allclose(cv.full[24:, 24:], ref[24:, 24:], **tol)
    g = trajectory_scale_gradient(est, frame_col, var_frames)
    g = np.pad(g, (0, n - g.size))
    assert cv.scale_var == pytest.approx(g @ ref @ g, rel=1e-9)


def test_flat_fisheye_wide_ray_evaluation_equals_the_general_one():
    """`WideRayCost._evaluate_fisheye` (one flat function) gives the residuals and Jacobians of
    the general path (`_evaluate_any`: `_fisheye` and the helpers) on random rays from 30 to
    100 deg, for a variable, a constant and no sensor block."""
    from mvba.ba.ceres_terms import WideRayCost, CameraCache

    est, _ = make_sparse_model(seed=3, num_frames=3, num_points=50)
    cam = est.rig.cameras[1].camera
    assert cam.model_name == "OPENCV_FISHEYE"
    rng = np.random.default_rng(8)
    checked = 0
    for _ in range(40):
        a, b = np.radians(rng.uniform(30, 100)), rng.uniform(0, 2 * np.pi)
        Xw = np.array([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), np.cos(a)]) * 5
        pose = np.r_[rng.normal(size=4), rng.normal(size=3) * 0.1]
        pose[:4] /= np.linalg.norm(pose[:4]) * rng.uniform(0.9, 1.1)    # not quite unit
        sens = np.r_[rng.normal(size=4) * [0.05, 0.05, 0.05, 1], rng.normal(size=3) * 0.1]
        sens[:4] /= np.linalg.norm(sens[:4])
        R = Rigid3.exp(rng.normal(size=6) * 0.05)
        for sensor in (sens, (R.rotation_matrix, np.asarray(R.translation)), None):
            cost = WideRayCost(CameraCache(cam), rng.uniform(0, 500, 2), sensor)
            blocks = [Xw, pose] + ([sens] if cost.has_sensor else []) + [cam.colmap_params()]
            out = []
            for f in (cost._evaluate_any, cost._evaluate_fisheye):
                r = np.zeros(2)
                J = [np.zeros(2 * len(x)) for x in blocks]
                ok = f(blocks, r, J)
                out.append((ok, r, J))
            assert out[0][0] == out[1][0]
            if out[0][0]:
                checked += 1
                np.testing.assert_allclose(out[1][1], out[0][1], rtol=1e-13, atol=1e-10)
                for Ja, Jb in zip(out[0][2], out[1][2]):
                    np.testing.assert_allclose(Jb, Ja, rtol=1e-12, atol=1e-9)
    assert checked > 100
