"""mvba.estimation: ray residual Jacobians, robust kernels, forward intersection, rig resection,
gP3P, relative pose.

Scenes are seeded random: a UAV-like rig of four >180 deg fisheye cameras (two stereo pairs, one
looking forward, one backward, 20 cm baselines, a few degrees of mounting error), points all
around it at 2–50 m, 10% of them at infinity, rays up to 100 deg off the optical axis. Every
accuracy check has a window derived from the noise (or from exactness on noise-free data).
"""
from __future__ import annotations

import numpy as np
import pytest

from mvba.estimation import (
    AT_INFINITY, FINITE, REJECT_BEHIND, REJECT_REASONS, REJECT_RESIDUAL, REJECTED, angular_error,
    cauchy_rho, cauchy_weight, huber_rho, huber_weight, intersect_rays, linearize_rays, msac_cost,
    predict_directions, ransac_iterations, ransac_rig_pose, rays_in_world, ray_residuals,
    refine_rig_pose, relative_pose, resect_rig, robust_rho, robust_weight, sampson_errors,
    solve_gp3p, squared_loss, tukey_rho, tukey_weight,
)
from mvba.geometry import Rigid3, se3_exp, so3_exp, so3_log, sphere
from tests._numeric import numeric_jacobian

SEED = 20130904
MAX_ANGLE = np.radians(100.0)     # half field of view of the simulated fisheyes


# --------------------------------------------------------------------------- scene helpers
def uav_rig(rng=None, jitter=0.03):
    """cam_from_rig (4,3,3), (4,3): rig x forward, y left, z up; cameras z = optical axis.
    cam0/cam1 look forward at y = +-0.1 m, cam2/cam3 backward (20 cm stereo baselines)."""
    fwd = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float).T      # columns: camera axes
    bwd = np.array([[0, 1, 0], [0, 0, -1], [-1, 0, 0]], float).T
    pos = np.array([[0.1, 0.1, 0], [0.1, -0.1, 0], [-0.1, -0.1, 0], [-0.1, 0.1, 0]])
    Rc, tc = [], []
    for i, rig_from_cam in enumerate([fwd, fwd, bwd, bwd]):
        if rng is not None:
            rig_from_cam = so3_exp(rng.normal(size=3) * jitter) @ rig_from_cam
        Rc.append(rig_from_cam.T)
        tc.append(-rig_from_cam.T @ pos[i])
    return np.array(Rc), np.array(tc)


def random_points(rng, n, frac_inf=0.1, dmin=2.0, dmax=50.0, center=np.zeros(3)):
    """Normalised homogeneous points around `center`: log-uniform distance, first
    round(frac_inf * n) at infinity."""
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dist = np.exp(rng.uniform(np.log(dmin), np.log(dmax), n))
    X = np.concatenate([center + dirs * dist[:, None], np.ones((n, 1))], axis=1)
    k = int(round(frac_inf * n))
    X[:k] = np.concatenate([dirs[:k], np.zeros((k, 1))], axis=1)
    return X / np.linalg.norm(X, axis=1, keepdims=True)


def observe(X, R, t, Rc, tc, sigma, rng, max_angle=MAX_ANGLE):
    """Every (point, camera) pair within the field of view -> point id, camera, noisy unit ray
    (sigma rad, isotropic on the sphere), exact ray."""
    C = len(Rc)
    pid = np.repeat(np.arange(len(X)), C)
    cam = np.tile(np.arange(C), len(X))
    d = predict_directions(X[pid], R, t, Rc[cam], tc[cam])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ok = d[:, 2] >= np.cos(max_angle)
    pid, cam, d = pid[ok], cam[ok], d[ok]
    m = sphere.retract(d, rng.normal(size=(len(d), 2)) * sigma) if sigma > 0 else d.copy()
    return pid, cam, m, d


def random_pose(rng, rot=1.0, trans=3.0):
    return so3_exp(rng.normal(size=3) * rot), rng.normal(size=3) * trans


def perturb(R, t, rng, rot_deg, trans_m):
    dR, dt = se3_exp(np.r_[rng.normal(size=3) * np.radians(rot_deg) / np.sqrt(3),
                           rng.normal(size=3) * trans_m / np.sqrt(3)])
    return dR @ R, dR @ t + dt


def pose_errors(R_est, t_est, R, t):
    """(rotation error deg, rig position error m)."""
    rot = np.degrees(np.linalg.norm(so3_log(R_est @ R.T)))
    pos = np.linalg.norm(R_est.T @ t_est - R.T @ t)
    return rot, pos


def make_outliers(rays, frac, rng):
    """Replace a fraction of rays by rays 5–60 deg away (gross errors); returns mask."""
    out = rng.random(len(rays)) < frac
    ang = np.radians(rng.uniform(5, 60, out.sum()))
    dirs = rng.normal(size=(out.sum(), 2))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    rays = rays.copy()
    rays[out] = sphere.retract(rays[out], dirs * np.tan(ang)[:, None])
    return rays, out


# =========================================================================== residuals
@pytest.fixture(scope="module")
def jacobian_case():
    """Observations of a UAV rig: finite and infinite points, rays beyond 90 deg, small
    mismatch between observed and predicted rays (so residuals are non-zero)."""
    rng = np.random.default_rng(SEED)
    Rc, tc = uav_rig(rng)
    R, t = random_pose(rng)
    X = random_points(rng, 300, frac_inf=0.2, dmin=1.0, dmax=30.0, center=-R.T @ t)
    pid, cam, m, d = observe(X, R, t, Rc, tc, 0.01, rng, max_angle=np.radians(170.0))
    sigma = rng.uniform(0.5e-3, 2e-3, len(pid))
    return dict(X=X[pid], R=R, t=t, Rc=Rc[cam], tc=tc[cam], m=m, d=d, sigma=sigma)


def test_jacobian_case_covers_infinity_and_wide_rays(jacobian_case):
    c = jacobian_case
    assert np.count_nonzero(c["X"][:, 3] == 0.0) > 50                  # points at infinity
    assert np.count_nonzero(c["d"][:, 2] < 0.0) > 50                   # rays beyond 90 deg
    assert np.count_nonzero(c["d"][:, 2] < -0.5) > 5                   # beyond 120 deg (seam)


@pytest.mark.parametrize("which", ["pose", "point", "cam"])
def test_ray_jacobians_match_central_differences(jacobian_case, which):
    c = jacobian_case
    X, R, t, Rc, tc, m, s = (c[k] for k in ("X", "R", "t", "Rc", "tc", "m", "sigma"))
    N = len(X)
    L = linearize_rays(X, R, t, Rc, tc, m, s, with_cam=True)
    if which == "pose":
        def f(xi):
            dR, dt = se3_exp(xi)
            return ray_residuals(X, dR @ R, dR @ t + dt, Rc, tc, m, s)
        J, k = L.d_pose, 6
    elif which == "point":
        def f(dx):
            return ray_residuals(sphere.retract(X, np.broadcast_to(dx, (N, 3))), R, t, Rc, tc, m, s)
        J, k = L.d_point, 3
    else:
        def f(xi):
            dR, dt = se3_exp(xi)
            return ray_residuals(X, R, t, dR @ Rc, tc @ dR.T + dt, m, s)
        J, k = L.d_cam, 6
    Jn = numeric_jacobian(f, k)
    rel = np.linalg.norm(Jn - J, axis=(1, 2)) / np.linalg.norm(J, axis=(1, 2))
    assert rel.max() <= 1e-6, f"{which}: worst relative error {rel.max():.2e}"
    inf = X[:, 3] == 0.0
    wide = c["d"][:, 2] < 0.0
    assert rel[inf].max() <= 1e-6 and rel[wide].max() <= 1e-6
    if which == "pose":      # points at infinity do not constrain the translation
        assert np.abs(J[inf, :, 3:]).max() == 0.0
        assert np.abs(J[~inf, :, 3:]).max() > 0.0


def test_residual_value_and_cheirality(jacobian_case):
    c = jacobian_case
    X, R, t, Rc, tc, m, s = (c[k] for k in ("X", "R", "t", "Rc", "tc", "m", "sigma"))
    r = ray_residuals(X, R, t, Rc, tc, m, s)
    d = predict_directions(X, R, t, Rc, tc)
    np.testing.assert_allclose(r, sphere.reduce(m, d) / s[:, None], atol=1e-12)
    ang = angular_error(m, d)
    np.testing.assert_allclose(np.linalg.norm(r, axis=1) * s, np.sin(ang), atol=1e-12)
    # exact observations give zero residual; the antipode also does, flagged by cos_angle < 0
    exact = d / np.linalg.norm(d, axis=1, keepdims=True)
    L = linearize_rays(X, R, t, Rc, tc, exact, s)
    assert np.abs(L.residual).max() < 1e-9 and np.all(L.cos_angle > 0.999999)
    Lb = linearize_rays(X, R, t, Rc, tc, -exact, s)
    assert np.abs(Lb.residual).max() < 1e-9 and np.all(Lb.cos_angle < -0.999999)
    np.testing.assert_allclose(angular_error(-exact, d), np.pi, atol=1e-6)


def test_residual_invariant_to_point_scale_and_broadcasting(jacobian_case):
    c = jacobian_case
    X, R, t, Rc, tc, m = (c[k] for k in ("X", "R", "t", "Rc", "tc", "m"))
    r1 = ray_residuals(X, R, t, Rc, tc, m, 1e-3)
    r2 = ray_residuals(X * 7.5, np.broadcast_to(R, (len(X), 3, 3)), np.broadcast_to(t, (len(X), 3)),
                       Rc, tc, m, np.full(len(X), 1e-3))
    np.testing.assert_allclose(r1, r2, atol=1e-12)
    L1 = linearize_rays(X, R, t, Rc, tc, m, 1e-3)
    L2 = linearize_rays(X * 7.5, R, t, Rc, tc, m, 1e-3)
    np.testing.assert_allclose(L1.d_point, L2.d_point, atol=1e-9)
    with pytest.raises(ValueError):
        ray_residuals(np.zeros((3, 4)), R, t, Rc[:3], tc[:3], m[:3])


# =========================================================================== robust
def test_robust_weights_and_losses():
    u = np.linspace(-12, 12, 2001)
    for w, rho, _k in [(huber_weight, huber_rho, 1.345), (cauchy_weight, cauchy_rho, 2.3849),
                      (tukey_weight, tukey_rho, 4.6851)]:
        ww = w(u)
        assert np.all(ww <= 1.0) and np.all(ww >= 0.0)
        assert w(np.array([0.0]))[0] == 1.0
        drho = np.gradient(rho(u), u)                       # rho'(u) = w(u) u
        inner = np.abs(u) < 11.9
        np.testing.assert_allclose(drho[inner], (ww * u)[inner], atol=5e-3)
        np.testing.assert_allclose(rho(np.array([1e-3]))[0], 0.5e-6, rtol=1e-3)
    np.testing.assert_allclose(huber_weight([0.5, 2.69]), [1.0, 0.5])
    assert tukey_weight([4.7])[0] == 0.0 and tukey_weight([4.6])[0] > 0.0
    np.testing.assert_allclose(cauchy_weight([2.3849]), [0.5])
    np.testing.assert_allclose(robust_weight([3.0], "huber", k=2.0), [2.0 / 3.0])
    np.testing.assert_allclose(robust_weight([5.0], "none"), [1.0])
    with pytest.raises(ValueError, match="kernel"):
        robust_weight([1.0], "welsch")


def test_squared_loss_is_ceres_convention_of_the_kernels():
    """squared_loss (Ceres: rho(s) of s = |r|^2, the calibrating and the Ceres batch BA) and
    robust_rho / robust_weight (IRLS on u = |r| / sigma) are one loss: 2 rho(u) = rho_s(u^2),
    w(u) = rho_s'(u^2); rho_s' against central differences; the closed forms at the width."""
    rng = np.random.default_rng(3)
    u = np.concatenate([rng.uniform(0, 12, 4000), [0.0, 1e-6]])
    for loss, c in [("huber", 1.7), ("cauchy", 2.3849), ("huber", 1.345), ("cauchy", 0.4)]:
        rho_s, w_s = squared_loss(u * u, loss, c)
        np.testing.assert_allclose(rho_s, 2.0 * robust_rho(u, loss, c), rtol=1e-14, atol=1e-300)
        np.testing.assert_allclose(w_s, robust_weight(u, loss, c), rtol=1e-14)
    s = np.exp(rng.uniform(-6, 5, 3000))
    for loss in ("huber", "cauchy", "soft_l1"):
        h = 1e-6 * s
        rho_s, w_s = squared_loss(s, loss, 1.5)
        fd = (squared_loss(s + h, loss, 1.5)[0] - squared_loss(s - h, loss, 1.5)[0]) / (2 * h)
        away = np.abs(s - 2.25) > 1e-3                      # Huber's kink at s = c^2
        np.testing.assert_allclose(w_s[away], fd[away], rtol=1e-6)
        np.testing.assert_allclose(squared_loss(np.array([1e-8]), loss, 1.5)[0], 1e-8, rtol=1e-6)
    c = 1.5
    np.testing.assert_allclose(squared_loss(np.array([9.0]), "huber", c)[0], 2 * c * 3 - c * c)
    np.testing.assert_allclose(squared_loss(np.array([c * c]), "cauchy", c)[1], 0.5)
    np.testing.assert_allclose(squared_loss(np.array([3 * c * c]), "soft_l1", c)[1], 0.5)
    for loss, scale in [("none", 1.0), ("trivial", 1.0), ("huber", np.inf)]:
        rho_s, w_s = squared_loss(s, loss, scale)
        assert np.array_equal(rho_s, s) and np.all(w_s == 1.0)
    with pytest.raises(ValueError, match="robust loss"):
        squared_loss(s, "welsch", 1.0)


def test_msac_and_ransac_iterations():
    e2 = np.array([[0.0, 1.0, 100.0], [4.0, 4.0, 4.0]])
    np.testing.assert_allclose(msac_cost(e2, 9.0), [10.0, 12.0])
    # log(0.01) / log(1 - 0.5^3) = 34.49
    assert ransac_iterations(0.5, 3, 0.99) == 35
    assert ransac_iterations(1.0, 3, 0.99, min_iterations=7) == 7
    assert ransac_iterations(0.0, 3, 0.99, max_iterations=500) == 500
    assert ransac_iterations(0.7, 8, 0.999) > ransac_iterations(0.7, 5, 0.999) > \
        ransac_iterations(0.7, 3, 0.999)


# =========================================================================== intersection
def _trajectory_rays(rng, X, n_frames, sigma, step=0.5):
    """Rays of the UAV rig flying along x (step m per frame), with per-frame rotations."""
    Rc, tc = uav_rig(rng)
    pids, cs, ds = [], [], []
    for f in range(n_frames):
        R = so3_exp(rng.normal(size=3) * 0.05)
        C = np.array([f * step, 0.0, 0.0])
        t = -R @ C
        pid, cam, m, _ = observe(X, R, t, Rc, tc, sigma, rng)
        c, d = rays_in_world(R, t, Rc[cam], tc[cam], m)
        pids.append(pid), cs.append(c), ds.append(d)
    return np.concatenate(pids), np.concatenate(cs), np.concatenate(ds)


def _direction_error(Xest, Xtrue):
    u = Xest[:, :3] / np.linalg.norm(Xest[:, :3], axis=1, keepdims=True)
    return np.arccos(np.clip(np.sum(u * Xtrue[:, :3], axis=1), -1.0, 1.0))


def test_intersection_noise_free_is_exact():
    rng = np.random.default_rng(SEED + 1)
    X = random_points(rng, 500, frac_inf=0.1)
    pid, c, d = _trajectory_rays(rng, X, 3, 0.0)
    res = intersect_rays(pid, c, d, 1e-3, n_points=len(X))
    ok = res.n_rays >= 2
    assert ok.mean() > 0.95
    same = np.sign(np.sum(res.X * X, axis=1))
    err = np.linalg.norm(res.X - same[:, None] * X, axis=1)
    assert err[ok].max() < 1e-9
    assert np.all(res.X[ok, 3] >= 0.0)
    assert np.all(res.status[ok][X[ok, 3] > 0] == FINITE)
    assert np.all(res.status[ok][X[ok, 3] == 0] == AT_INFINITY)


def test_intersection_finite_points_accuracy_matches_covariance():
    rng = np.random.default_rng(SEED + 2)
    sigma = 1e-3
    X = random_points(rng, 3000, frac_inf=0.0, dmin=2.0, dmax=20.0, center=np.array([1, 0, 0.]))
    pid, c, d = _trajectory_rays(rng, X, 5, sigma)
    res = intersect_rays(pid, c, d, sigma, n_points=len(X))
    ok = res.status == FINITE
    assert ok.mean() > 0.97
    # Mahalanobis error in reduced coordinates: chi^2 with 3 dof (mean 3) -> two-sided window
    dx = np.einsum("nij,ni->nj", sphere.null_space(res.X[ok]), X[ok])
    m2 = np.einsum("ni,nij,nj->n", dx, np.linalg.inv(res.cov[ok]), dx)
    assert 2.6 < m2.mean() < 3.4, m2.mean()
    assert 0.9 < np.nanmean(res.sigma0[ok] ** 2) < 1.1
    P, Pt = res.X[ok, :3] / res.X[ok, 3:], X[ok, :3] / X[ok, 3:]
    dist_err = np.linalg.norm(P - Pt, axis=1)
    rng_dist = np.linalg.norm(Pt - np.array([1.0, 0, 0]), axis=1)
    rel = dist_err / rng_dist
    assert 1e-4 < np.median(rel) < 5e-3, np.median(rel)       # 2–20 m, 2 m of baselines
    assert np.percentile(rel, 99) < 0.05


def test_intersection_points_at_infinity():
    rng = np.random.default_rng(SEED + 3)
    sigma = 1e-3
    X = random_points(rng, 1000, frac_inf=1.0)
    pid, c, d = _trajectory_rays(rng, X, 4, sigma)
    res = intersect_rays(pid, c, d, sigma, n_points=len(X))
    ok = res.n_rays >= 4
    assert ok.mean() > 0.9
    assert np.mean(res.status[ok] == AT_INFINITY) > 0.99          # 3 sigma test: ~0.1% finite
    assert np.mean(res.status[ok] == REJECTED) < 0.005
    # X ~ [d; 0]: Xh tiny, direction right; the error is consistent with ~ sigma / sqrt(n)
    assert np.all(res.X[ok, 3] >= 0.0) and np.percentile(res.X[ok, 3], 90) < 2e-3
    ang = _direction_error(res.X[ok], X[ok])
    assert np.median(ang) < 1e-3 and np.percentile(ang, 95) < 1e-3, np.percentile(ang, 95)
    assert np.median(ang) > 5e-5                             # not suspiciously perfect
    assert np.all(np.isfinite(res.cov[ok]))
    # snapped to Xh = 0; the covariance says the distance is undetermined (Xh ~ 0 +- sigma_h)
    inf = ok & (res.status == AT_INFINITY)
    assert np.all(res.X[inf, 3] == 0.0)
    J = sphere.null_space(res.X[inf])
    sd_h = np.sqrt(np.einsum("ni,nij,nj->n", J[:, 3, :], res.cov[inf], J[:, 3, :]))
    assert np.all(sd_h > 1e-4) and np.all(sd_h < 1e-2)       # 2 m of baseline, 1 mrad rays
    # the unconstrained ML estimate keeps Xh ~ 0 (within 3 sigma) instead
    free = intersect_rays(pid, c, d, sigma, n_points=len(X), snap_to_infinity=False)
    assert np.mean(free.X[ok, 3] > 0) > 0.2 and np.percentile(free.X[ok, 3], 99) < 3e-3


def test_intersection_classifies_near_far_infinite_and_rejects():
    rng = np.random.default_rng(SEED + 4)
    sigma = 1e-3
    n = 300
    near = random_points(rng, n, frac_inf=0.0, dmin=2.0, dmax=10.0)
    far = random_points(rng, n, frac_inf=0.0, dmin=20e3, dmax=50e3)    # parallax << sigma
    inf = random_points(rng, n, frac_inf=1.0)
    X = np.concatenate([near, far, inf])
    pid, c, d = _trajectory_rays(rng, X, 3, sigma, step=0.3)
    M = len(pid)
    # point group 4: rays pointing away (every ray of those points reversed)
    rev = np.isin(pid, np.arange(10, 20))
    d[rev] = -d[rev]
    # group 5: one ray of each of these points off by 50 sigma
    bad_pts = np.arange(30, 40)
    for p in bad_pts:
        i = np.flatnonzero(pid == p)[0]
        d[i] = sphere.retract(d[i], np.array([50 * sigma, 0.0]))
    # group 6: a point with a single ray; group 7: two rays from the same centre
    pid = np.concatenate([pid, [3 * n, 3 * n + 1, 3 * n + 1]])
    c = np.concatenate([c, np.zeros((3, 3))])
    d = np.concatenate([d, [[1.0, 0, 0], [0, 1.0, 0], [0, 1.0, 1e-3]]])
    res = intersect_rays(pid, c, d, sigma, n_points=3 * n + 3)
    st, why = res.status, np.array(REJECT_REASONS)[res.reject_reason]
    nr = res.n_rays
    good_near = np.setdiff1d(np.flatnonzero(nr[:n] >= 2), np.r_[10:20, 30:40])
    assert np.mean(st[good_near] == FINITE) > 0.99
    far_ok = n + np.flatnonzero(nr[n:2 * n] >= 2)
    inf_ok = 2 * n + np.flatnonzero(nr[2 * n:3 * n] >= 2)
    assert np.mean(st[far_ok] == AT_INFINITY) > 0.97
    assert np.mean(st[inf_ok] == AT_INFINITY) > 0.97
    assert np.mean(st[far_ok] == REJECTED) < 0.02 and np.mean(st[inf_ok] == REJECTED) < 0.02
    assert np.all(st[10:20] == REJECTED) and np.all(why[10:20] == "behind")
    assert np.all(st[30:40] == REJECTED) and np.all(why[30:40] == "large_residual")
    assert st[3 * n] == REJECTED and why[3 * n] == "too_few_rays"
    assert st[3 * n + 1] == REJECTED and why[3 * n + 1] == "degenerate"
    assert st[3 * n + 2] == REJECTED and why[3 * n + 2] == "too_few_rays"   # no rays at all
    assert REJECT_REASONS[REJECT_BEHIND] == "behind" and REJECT_REASONS[REJECT_RESIDUAL] == \
        "large_residual" and res.reject_reason[10] == REJECT_BEHIND
    assert np.isnan(res.X[3 * n + 2]).all()
    # parallax: near points see metres of baseline, far ones almost none
    assert np.median(res.parallax[good_near]) > 0.02 and np.max(res.parallax[far_ok]) < 2e-2
    assert len(res.ray_error) == M + 3


def test_intersection_diverging_rays_give_a_point_at_infinity():
    # two rays 1 m apart that diverge by 2 mrad: the ML point is "beyond infinity" -> Xh = 0
    c = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    d = np.array([[0.0, 0, 1], [np.sin(2e-3), 0, np.cos(2e-3)]])
    res = intersect_rays(np.array([0, 0]), c, d, 1e-3)
    assert res.X[0, 3] == 0.0 and res.status[0] == AT_INFINITY
    np.testing.assert_allclose(res.X[0, :3], [np.sin(1e-3), 0, np.cos(1e-3)], atol=1e-9)
    # converging by 2 mrad: finite point at ~500 m, in front
    d2 = np.array([[0.0, 0, 1], [-np.sin(2e-3), 0, np.cos(2e-3)]])
    r2 = intersect_rays(np.array([0, 0]), c, d2, 1e-4)
    P = r2.X[0, :3] / r2.X[0, 3]
    np.testing.assert_allclose(P, [0.0, 0, 1.0 / np.tan(2e-3)], rtol=1e-9, atol=1e-9)
    assert r2.status[0] == FINITE


def test_intersection_is_independent_of_ray_order():
    rng = np.random.default_rng(SEED + 5)
    X = random_points(rng, 200)
    pid, c, d = _trajectory_rays(rng, X, 3, 1e-3)
    a = intersect_rays(pid, c, d, 1e-3, n_points=len(X))
    p = rng.permutation(len(pid))
    b = intersect_rays(pid[p], c[p], d[p], 1e-3, n_points=len(X))
    ok = a.n_rays >= 2
    np.testing.assert_allclose(a.X[ok], b.X[ok], atol=1e-9)
    np.testing.assert_array_equal(a.status, b.status)
    np.testing.assert_allclose(a.ray_error[p], b.ray_error, atol=1e-6)
    with pytest.raises(ValueError):
        intersect_rays(pid.astype(float), c, d)


def test_intersection_parallax_is_the_largest_ray_angle():
    rng = np.random.default_rng(SEED + 12)
    counts = np.r_[np.full(300, 2), rng.integers(3, 40, 40), 150]
    pid = np.repeat(np.arange(len(counts)), counts)
    X = random_points(rng, len(counts), frac_inf=0.0, dmin=1.0, dmax=5.0)
    c = rng.normal(size=(len(pid), 3))
    d = X[pid, :3] / X[pid, 3:] - c
    res = intersect_rays(pid, c, d, 1e-3)
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    ref = np.array([np.arccos(np.clip(u[pid == k] @ u[pid == k].T, -1, 1)).max()
                    for k in range(len(counts))])
    np.testing.assert_allclose(res.parallax, ref, atol=1e-7)
    assert np.all(res.status == FINITE)


# =========================================================================== gP3P
def test_gp3p_minimal_solver_finds_the_true_pose():
    rng = np.random.default_rng(SEED + 6)
    K = 1000
    R = so3_exp(rng.normal(size=(K, 3)) * 2.0)
    t = rng.normal(size=(K, 3)) * 5.0
    o = rng.normal(size=(K, 3, 3)) * 0.2
    o[: K // 4] = 0.0                                          # central cameras (plain P3P)
    d = rng.normal(size=(K, 3, 3))                              # any direction on the sphere
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    lam = np.exp(rng.uniform(0.0, np.log(50.0), (K, 3)))
    P = np.einsum("kji,knj->kni", R, o + lam[..., None] * d - t[:, None, :])
    Rs, ts, ks, depths = solve_gp3p(o, d, P)
    assert np.all(depths > 0) and len(ks) <= 8 * K
    rot = np.linalg.norm(so3_log(Rs @ np.swapaxes(R[ks], 1, 2)), axis=1)
    err = rot + np.linalg.norm(ts - t[ks], axis=1)
    best = np.full(K, np.inf)
    np.minimum.at(best, ks, err)
    assert np.mean(best < 1e-8) > 0.995, np.mean(best < 1e-8)
    # every returned solution is consistent: the points lie on their rays, in front
    Y = np.einsum("lij,lnj->lni", Rs, P[ks]) + ts[:, None, :]
    np.testing.assert_allclose(Y, o[ks] + depths[..., None] * d[ks], atol=1e-6)


# =========================================================================== resection
@pytest.fixture(scope="module")
def resection_case():
    rng = np.random.default_rng(SEED + 7)
    Rc, tc = uav_rig(rng)
    R, t = random_pose(rng)
    X = random_points(rng, 500, frac_inf=0.1, center=-R.T @ t)
    return rng, Rc, tc, R, t, X


def test_resection_noise_free_converges_fast(resection_case):
    rng, Rc, tc, R, t, X = resection_case
    pid, cam, m, d = observe(X, R, t, Rc, tc, 0.0, rng)
    assert np.mean(d[:, 2] < 0) > 0.1                          # rays beyond 90 deg in use
    for _k in range(5):
        R0, t0 = perturb(R, t, rng, 2.0, 0.3)
        res = refine_rig_pose(X[pid], m, cam, (Rc, tc), (R0, t0), 1e-3)
        rot, pos = pose_errors(res.rig_from_world_R, res.rig_from_world_t, R, t)
        assert res.success, res.reason
        assert res.iterations <= 5 and rot < 0.01 and pos < 1e-3
        assert rot < 1e-9 and pos < 1e-9                         # in fact exact
        assert res.inliers.all() and res.sigma0 < 1e-6


def test_resection_with_noise_and_outliers(resection_case):
    rng, Rc, tc, R, t, X = resection_case
    sigma = 1e-3
    rots, poss, m2s = [], [], []
    for k in range(6):
        pid, cam, m, _ = observe(X, R, t, Rc, tc, sigma, rng)
        m, out = make_outliers(m, 0.3 if k % 2 else 0.0, rng)
        R0, t0 = perturb(R, t, rng, 1.0, 0.1)
        res = refine_rig_pose(X[pid], m, cam, (Rc, tc), (R0, t0), sigma)
        assert res.success, res.reason
        assert res.iterations <= 5
        assert 0.85 < res.sigma0 < 1.15
        if out.any():
            assert np.mean(~res.inliers[out]) > 0.97               # outliers flagged
        assert np.mean(~res.inliers[~out]) < 0.01                  # few inliers lost
        rot, pos = pose_errors(res.rig_from_world_R, res.rig_from_world_t, R, t)
        rots.append(rot), poss.append(pos)
        xi = Rigid3.from_matrix(np.c_[R, t]).local(res.rig_from_world)
        m2s.append(xi @ np.linalg.solve(res.cov, xi))
    # 1 mrad on ~1000 rays: sub-centimetre / hundredths of a degree, consistent with cov
    assert max(rots) < 0.05 and max(poss) < 0.01
    assert 1e-4 < np.median(rots) and 1e-5 < np.median(poss)     # noise did reach the pose
    assert np.mean(m2s) < 3 * 6


def test_resection_ransac_from_no_prior(resection_case):
    rng, Rc, tc, R, t, X = resection_case
    sigma = 1e-3
    pid, cam, m, _ = observe(X, R, t, Rc, tc, sigma, rng)
    m, out = make_outliers(m, 0.3, rng)
    cams = [Rigid3.from_matrix(np.c_[Rc[i], tc[i]]) for i in range(4)]
    res = ransac_rig_pose(X[pid], m, cam, cams, sigma, seed=3)
    assert res.success, res.reason
    assert res.method == "ransac+irls" and 10 <= res.ransac_iterations <= 2000
    rot, pos = pose_errors(res.rig_from_world_R, res.rig_from_world_t, R, t)
    assert rot < 0.05 and pos < 0.01
    assert np.mean(~res.inliers[out]) > 0.97
    assert isinstance(res.rig_from_world, Rigid3)
    # deterministic for a seed
    res2 = ransac_rig_pose(X[pid], m, cam, cams, sigma, seed=3)
    np.testing.assert_array_equal(res.rig_from_world_R, res2.rig_from_world_R)


def test_resect_rig_falls_back_to_ransac_from_a_wrong_prior(resection_case):
    rng, Rc, tc, R, t, X = resection_case
    pid, cam, m, _ = observe(X, R, t, Rc, tc, 1e-3, rng)
    # upside down and turned: the wide-angle rig converges from surprisingly far (tested: 2.5 rad
    # about the vertical), but not from a half turn
    wrong = Rigid3.from_matrix(np.c_[so3_exp(np.array([0, 0, np.pi])) @ R, t])
    res = refine_rig_pose(X[pid], m, cam, (Rc, tc), wrong, 1e-3)
    assert not res.success and res.reason != "ok"
    near = Rigid3.from_matrix(np.c_[so3_exp(np.array([0, 0, 2.5])) @ R, t + 1.0])
    assert refine_rig_pose(X[pid], m, cam, (Rc, tc), near, 1e-3).success
    res = resect_rig(X[pid], m, cam, (Rc, tc), 1e-3, prior=wrong, seed=1)
    assert res.success and res.method == "ransac+irls"
    rot, pos = pose_errors(res.rig_from_world_R, res.rig_from_world_t, R, t)
    assert rot < 0.05 and pos < 0.01
    good = resect_rig(X[pid], m, cam, (Rc, tc), 1e-3,
                      prior=Rigid3.from_matrix(np.c_[R, t]))
    assert good.success and good.method == "irls" and good.iterations <= 3
    # refinement options reach the refinement after RANSAC, not RANSAC's own iteration limit
    res = resect_rig(X[pid], m, cam, (Rc, tc), 1e-3, prior=wrong, seed=1, max_iterations=4,
                     ransac_kwargs=dict(min_iterations=64))
    assert res.success and res.method == "ransac+irls" and res.ransac_iterations >= 64
    assert res.iterations <= 4


def test_resection_failures_have_reasons(resection_case):
    rng, Rc, tc, R, t, X = resection_case
    # only points at infinity: the rotation is determined, the translation is not
    inf = X[:, 3] == 0
    pid, cam, m, _ = observe(X[inf], R, t, Rc, tc, 1e-3, rng)
    res = refine_rig_pose(X[inf][pid], m, cam, (Rc, tc), (R, t), 1e-3)
    assert not res.success and "not observable" in res.reason
    res = ransac_rig_pose(X[inf][pid], m, cam, (Rc, tc), 1e-3)
    assert not res.success and "finite" in res.reason
    # pure noise: no pose explains the rays
    pid, cam, m, _ = observe(X, R, t, Rc, tc, 1e-3, rng)
    noise = rng.normal(size=m.shape)
    res = ransac_rig_pose(X[pid], noise, cam, (Rc, tc), 1e-3, max_iterations=200)
    assert not res.success


# =========================================================================== relative pose
def _two_views(rng, n, sigma, frac_out=0.0, baseline=1.0, rot=0.3):
    X = random_points(rng, n, frac_inf=0.1, dmin=3.0, dmax=30.0)
    R2 = so3_exp(rng.normal(size=3) * rot)
    C2 = rng.normal(size=3)
    C2 *= baseline / np.linalg.norm(C2)
    t2 = -R2 @ C2
    d1 = X[:, :3] / np.linalg.norm(X[:, :3], axis=1, keepdims=True)
    d2 = X[:, :3] @ R2.T + X[:, 3:] * t2
    d2 /= np.linalg.norm(d2, axis=1, keepdims=True)
    ok = (d1[:, 2] >= np.cos(MAX_ANGLE)) & (d2[:, 2] >= np.cos(MAX_ANGLE))
    d1, d2 = d1[ok], d2[ok]
    wide = (d1[:, 2] < 0) | (d2[:, 2] < 0)
    if sigma > 0:
        d1 = sphere.retract(d1, rng.normal(size=(len(d1), 2)) * sigma)
        d2 = sphere.retract(d2, rng.normal(size=(len(d2), 2)) * sigma)
    d2, out = make_outliers(d2, frac_out, rng)
    return d1, d2, R2, t2 / np.linalg.norm(t2), out, wide


@pytest.mark.parametrize("solver", ["5point", "8point"])
def test_relative_pose_noise_free(solver):
    rng = np.random.default_rng(SEED + 8)
    f1, f2, R, t, _, wide = _two_views(rng, 400, 0.0)
    assert wide.mean() > 0.1
    res = relative_pose(f1, f2, 1e-3, solver=solver, seed=2)
    assert res.success, res.reason
    assert np.linalg.norm(so3_log(res.cam2_from_cam1_R @ R.T)) < 1e-8
    assert np.linalg.norm(res.cam2_from_cam1_t - t) < 1e-8
    assert res.scale_is_arbitrary and abs(np.linalg.norm(res.cam2_from_cam1_t) - 1) < 1e-12
    assert res.inliers.all()


@pytest.mark.parametrize("solver", ["5point", "8point"])
def test_relative_pose_noise_outliers_wide_rays(solver):
    rng = np.random.default_rng(SEED + 9)
    sigma = 1e-3
    for k in range(3):
        f1, f2, R, t, out, wide = _two_views(rng, 400, sigma, frac_out=0.3)
        res = relative_pose(f1, f2, sigma, solver=solver, seed=k)
        assert res.success, res.reason
        rot = np.degrees(np.linalg.norm(so3_log(res.cam2_from_cam1_R @ R.T)))
        tdir = np.degrees(np.arccos(np.clip(res.cam2_from_cam1_t @ t, -1, 1)))
        assert 1e-4 < rot < 0.2 and 1e-3 < tdir < 1.5, (rot, tdir)
        assert np.mean(~res.inliers[out]) > 0.95
        assert np.mean(~res.inliers[~out]) < 0.03
        assert np.mean(res.inliers[~out & wide]) > 0.95         # wide rays are used
        assert 0.8 < res.sigma0 < 1.2


def test_relative_pose_sampson_jacobian_matches_central_differences():
    from mvba.estimation.relative_pose import sampson_jacobian
    rng = np.random.default_rng(SEED + 11)
    f1, f2, R, t, _, wide = _two_views(rng, 200, 1e-2)
    assert wide.any()
    e, A = sampson_jacobian(R, t, f1, f2)
    np.testing.assert_allclose(e, sampson_errors(R, t, f1, f2)[0], atol=1e-15)

    def f(x):
        t2 = t + sphere.null_space(t) @ x[3:]
        return sampson_jacobian(so3_exp(x[:3]) @ R, t2 / np.linalg.norm(t2), f1, f2)[0]
    An = numeric_jacobian(f, 5)
    rel = np.linalg.norm(An - A, axis=1) / np.linalg.norm(A, axis=1)
    assert rel.max() < 1e-6, rel.max()


def test_relative_pose_pure_rotation_is_flagged():
    rng = np.random.default_rng(SEED + 10)
    f1, f2, _, _, _, _ = _two_views(rng, 300, 1e-3, baseline=1e-6)
    res = relative_pose(f1, f2, 1e-3, min_parallax=np.radians(0.5))
    assert not res.success and "parallax" in res.reason
    with pytest.raises(ValueError):
        relative_pose(f1, f2[:5])
