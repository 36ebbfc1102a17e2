"""Points at infinity as homogeneous points (x, w) on S^3 in the Ceres batch
(`CeresBatchConfig.points_at_infinity: homogeneous`, `HomogeneousRayCost`): analytic Jacobians
against finite differences over random rays (beyond 90 deg, w of both signs), the cost
continuous through w = 0 and equal to `WideRayCost` for w > 0, and the read-back of the points
(Ceres' final cost = mvba's cost of the returned model)."""
from __future__ import annotations

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from mvba.ba.colmap_batch import CeresBatchConfig, robust_cost, run_ceres_batch  # noqa: E402
from mvba.evaluation.synthetic_model import make_sparse_model  # noqa: E402
from mvba.geometry import Rigid3  # noqa: E402


def _quat(R):
    w, x, y, z = Rigid3.from_matrix(np.c_[R, np.zeros(3)]).rotation_wxyz
    return np.array([x, y, z, w])


def _rotated(q, k, eps):
    """q' = exp(eps e_k) q (Ceres' quaternion manifold, left increment)."""
    from mvba.ba.ceres_terms import quat_matrix

    d = np.zeros(6)
    d[k] = eps
    return _quat(Rigid3.exp(d).rotation_matrix @ quat_matrix(q))


def _fd_jacobians(cost, blocks, eps=1e-6):
    """Central differences (2, n_tangent) per block: quaternion blocks in the left rotation
    tangent (then t additive), the others additive in their ambient coordinates."""
    out = []
    for i, b in enumerate(blocks):
        cols = []
        for k in range(len(b) - 1 if len(b) == 7 else len(b)):
            r = []
            for s in (eps, -eps):
                bb = b.copy()
                if len(b) == 7 and k < 3:
                    bb[:4] = _rotated(b[:4], k, s)
                else:
                    bb[k + (1 if len(b) == 7 else 0)] += s
                ri = np.zeros(2)
                assert cost.Evaluate([bb if j == i else x for j, x in enumerate(blocks)], ri,
                                     None)
                r.append(ri)
            cols.append((r[0] - r[1]) / (2 * eps))
        out.append(np.array(cols).T)
    return out


def _analytic_tangent(cost, blocks):
    """Analytic Jacobians, quaternion columns mapped to the left rotation tangent."""
    J = [np.zeros(2 * len(b)) for b in blocks]
    r = np.zeros(2)
    assert cost.Evaluate(blocks, r, J)
    out = []
    for b, Ja in zip(blocks, J):
        Ja = Ja.reshape(2, len(b))
        if len(b) == 7:
            dq = np.array([(_rotated(b[:4], k, 1e-7) - b[:4]) / 1e-7 for k in range(3)]).T
            Ja = np.c_[Ja[:, :4] @ dq, Ja[:, 4:]]
        out.append(Ja)
    return r, out


def _random_case(rng, cam, sensor_kind):
    """A homogeneous point (4,) seen by `cam` 20-100 deg off its axis with w of either sign
    (|w| up to ~0.02, i.e. parallax from points 50 m away to points beyond infinity), random
    frame and sensor poses; blocks and the cost (keypoint 0.4 px off)."""
    from mvba.ba.ceres_terms import CameraCache, HomogeneousRayCost

    a, b = np.radians(rng.uniform(20, 100)), rng.uniform(0, 2 * np.pi)
    d_cam = np.array([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), np.cos(a)])
    F = Rigid3.exp(np.r_[rng.normal(size=3) * 0.5, rng.normal(size=3) * 30])
    S = Rigid3.exp(np.r_[rng.normal(size=3) * 0.3, rng.normal(size=3) * 0.3])
    w = rng.uniform(-0.02, 0.02)
    # choose x so that the camera ray R_s (R_f x + t_f w) + t_s w points along d_cam
    v = d_cam * rng.uniform(0.5, 2.0)
    x = F.rotation_matrix.T @ (S.rotation_matrix.T @ (v - S.translation * w)
                               - F.translation * w)
    h = np.r_[x, w] / np.linalg.norm(np.r_[x, w])
    pose = np.r_[_quat(F.rotation_matrix), F.translation]
    sens = np.r_[_quat(S.rotation_matrix), S.translation]
    sensor = {"block": sens, "constant": (S.rotation_matrix, np.asarray(S.translation)),
              "none": None}[sensor_kind]
    pix, _ = cam.project(np.array([d_cam]))
    cost = HomogeneousRayCost(CameraCache(cam), pix[0] + 0.5 + rng.normal(size=2) * 0.4,
                              sensor)
    blocks = [h, pose] + ([sens] if cost.has_sensor else []) + [cam.colmap_params()]
    return cost, blocks, np.degrees(a)


def test_homogeneous_ray_cost_jacobians_against_finite_differences():
    """Thousands of random rays (20-100 deg off the axis, w of both signs, every sensor
    variant, a fisheye and a double-sphere camera): analytic = central differences."""
    est, _ = make_sparse_model(seed=3, num_frames=3, num_points=50)
    from mvba.cameras import DoubleSphere

    fish = est.rig.cameras[1].camera
    assert fish.model_name == "OPENCV_FISHEYE"
    ds = DoubleSphere(width=fish.width, height=fish.height,
                      params=[300.0, 300.0, 320.0, 240.0, -0.2, 0.6])
    rng = np.random.default_rng(12)
    checked, beyond_90, negative = 0, 0, 0
    for i in range(2400):
        cam = fish if i % 4 else ds
        cost, blocks, angle = _random_case(rng, cam, ("block", "constant", "none")[i % 3])
        r = np.zeros(2)
        if not cost.Evaluate(blocks, r, None):
            continue                      # outside the double sphere's domain
        _, Ja = _analytic_tangent(cost, blocks)
        Jn = _fd_jacobians(cost, blocks)
        for a, n in zip(Ja, Jn):
            np.testing.assert_allclose(a, n, rtol=2e-5, atol=2e-5 * np.abs(n).max() + 1e-7)
        checked += 1
        beyond_90 += angle > 90
        negative += blocks[0][3] < 0
    assert checked > 2000 and negative > 900 and beyond_90 > 150, (checked, negative, beyond_90)


def test_homogeneous_cost_equals_the_euclidean_one_and_is_continuous_at_infinity():
    """For w > 0 the residual of (X, 1) / |.| is `WideRayCost`'s of X; at w = 0 it is the
    limit of points ever farther away along x, and a small negative w continues it."""
    from mvba.ba.ceres_terms import CameraCache, HomogeneousRayCost, WideRayCost

    est, _ = make_sparse_model(seed=3, num_frames=3, num_points=50)
    cam = est.rig.cameras[2].camera
    rng = np.random.default_rng(5)
    for _ in range(200):
        F = Rigid3.exp(np.r_[rng.normal(size=3) * 0.5, rng.normal(size=3) * 5])
        S = Rigid3.exp(np.r_[rng.normal(size=3) * 0.2, rng.normal(size=3) * 0.2])
        pose = np.r_[_quat(F.rotation_matrix), F.translation]
        sens = np.r_[_quat(S.rotation_matrix), S.translation]
        a = np.radians(rng.uniform(10, 95))
        d = (F.inverse() @ S.inverse()).rotation_matrix @ np.array([np.sin(a), 0, np.cos(a)])
        kp = rng.uniform(100, 500, 2)
        cam_p = cam.colmap_params()
        hom = HomogeneousRayCost(CameraCache(cam), kp, sens)
        euc = WideRayCost(CameraCache(cam), kp, sens)
        X = (F.inverse() @ S.inverse()).apply(np.array([[0.3, -0.2, 6.0]]))[0]
        r1, r2 = np.zeros(2), np.zeros(2)
        h = np.r_[X, 1.0] / np.linalg.norm(np.r_[X, 1.0])
        assert hom.Evaluate([h, pose, sens, cam_p], r1, None)
        assert euc.Evaluate([X, pose, sens, cam_p], r2, None)
        np.testing.assert_allclose(r1, r2, atol=1e-9)
        r_inf = np.zeros(2)
        assert hom.Evaluate([np.r_[d, 0.0], pose, sens, cam_p], r_inf, None)
        step = []
        for w in (1e-7, -1e-7):
            r = np.zeros(2)
            assert hom.Evaluate([np.r_[d, w] / np.hypot(1, w), pose, sens, cam_p], r, None)
            step.append(r - r_inf)
        assert np.abs(step[0]).max() < 1e-3         # continuous through w = 0 ...
        assert np.abs(step[0] + step[1]).max() < 1e-6 * max(np.abs(step[0]).max(), 1e-3)  # smooth
        far = d * 1e9
        r3 = np.zeros(2)
        assert euc.Evaluate([far, pose, sens, cam_p], r3, None)
        np.testing.assert_allclose(r_inf, r3, atol=1e-3)


@pytest.fixture(scope="module")
def both_point_models():
    est, truth = make_sparse_model(seed=4, num_frames=8, num_points=600, frac_at_infinity=0.3,
                                   point_noise=0.2)
    out = {}
    for kind in ("directions", "homogeneous"):
        cfg = CeresBatchConfig(covariance=False, points_at_infinity=kind,
                               rig_prior="none")     # no sigma blocks: calibrate
        out[kind] = (cfg, run_ceres_batch(est, cfg))
    return est, truth, out


def test_homogeneous_points_read_back_and_final_cost(both_point_models):
    """Ceres' final cost is mvba's robust cost of the returned model (the homogeneous points
    read back with their w, some negative); the extra freedom gives a cost no higher than
    the directions'; points at infinity move toward the truth."""
    est, truth, out = both_point_models
    cfg, res = out["homogeneous"]
    s = res.summary
    assert s.termination == "CONVERGENCE"
    assert s.wide_observations_not_in_problem == 0
    cost = robust_cost(res.model, res.handover, cfg)
    assert abs(cost - s.final_cost) < 1e-9 * s.final_cost, (cost, s.final_cost)
    inf = truth.points[:, 3] == 0
    w = res.model.points[inf, 3]
    assert np.count_nonzero(w < 0) > 10 and np.count_nonzero(w > 0) > 10   # both signs
    assert np.abs(w).max() < 1e-2           # tiny parallax fitted to the noise, not wild
    assert s.final_cost <= out["directions"][1].summary.final_cost * (1 + 1e-9)

    def ang(X):
        d = X[:, :3] / np.linalg.norm(X[:, :3], axis=1, keepdims=True)
        return np.arccos(np.clip(np.sum(d * truth.points[inf, :3], axis=1), -1, 1))
    assert np.median(ang(res.model.points[inf])) < 0.3 * np.median(ang(est.points[inf]))


def test_points_at_infinity_option_is_checked():
    from mvba.errors import ConfigError

    with pytest.raises(ConfigError, match="points_at_infinity"):
        CeresBatchConfig(points_at_infinity="sphere").validate()
    with pytest.raises(ConfigError, match="homogeneous"):
        CeresBatchConfig(points_at_infinity="homogeneous",
                         covariance_backend="pycolmap").validate()


def test_points_beyond_infinity_are_handed_over_at_infinity():
    """A model point with a small negative Xh (read back from homogeneous points) is handed
    over at infinity in the direction of its x (not at the antipode -x / |Xh|)."""
    from dataclasses import replace

    from mvba.io.colmap import HandoverOptions, to_colmap

    est, _ = make_sparse_model(seed=4, num_frames=8, num_points=300, frac_at_infinity=0.3)
    X = est.points.copy()
    rows = np.flatnonzero(est.at_infinity())[:20]
    X[rows, 3] = -1e-5
    X[rows] /= np.linalg.norm(X[rows], axis=1, keepdims=True)
    ho = to_colmap(replace(est, points=X), HandoverOptions(world_origin="centre"))
    assert np.all(ho.far[rows])
    for p in rows.tolist():
        Y = np.asarray(ho.reconstruction.points3D[p + 1].xyz)
        d = Y / np.linalg.norm(Y)
        assert d @ (X[p, :3] / np.linalg.norm(X[p, :3])) > 1 - 1e-9
