"""The 2x2 square-root information of a ray (`CameraModel.ray_sqrt_information`) and the ray
residual whitened by it (`mvba.estimation.residuals`, `RayBundleAdjuster.add_factors`).

W is checked against the inverse of the covariance propagated by central differences of
`project` over thousands of random rays of every camera model (fisheyes past 90 deg), against
the scalar `ray_sigma`, and the whitened residual against the pixel residual it stands for."""
from __future__ import annotations

import math

import numpy as np
import pytest

from mvba.ba.solver import RayBundleAdjuster
from mvba.cameras import camera_from_colmap
from mvba.estimation.residuals import linearize_rays, ray_residuals
from mvba.geometry import null_space, se3_exp
from mvba.geometry import sphere
from tests._numeric import numeric_jacobian

W_IMG, H_IMG = 752, 480
CAMERAS = {
    "OPENCV_FISHEYE": ([190.97, 190.42, 372.3, 243.8, 0.00348, 0.000715, -0.00205, 0.000203],
                       math.radians(95.0)),
    "EUCM": ([189.5, 189.1, 377.1, 236.4, 0.6, 1.1], math.radians(95.0)),
    "DOUBLE_SPHERE": ([156.0, 155.8, 376.5, 240.2, 0.45, 0.58], None),
    "PINHOLE": ([458.654, 457.296, 367.215, 248.375], None),
    "OPENCV": ([458.654, 457.296, 367.215, 248.375, -0.2834, 0.07396, 0.000194, 1.76e-05],
               None),
}
N_RAYS = 3000


def _camera(name):
    params, top = CAMERAS[name]
    return camera_from_colmap(name, W_IMG, H_IMG, params, top)


def _rays(cam, rng, n):
    """n unit rays, uniform on the sphere zone up to just inside the camera's limit (past 90
    degrees for the fisheyes; 55 deg for the perspective models, inside OPENCV's fold)."""
    top = cam.max_ray_angle - 1e-2 if cam.max_ray_angle > math.radians(91) else math.radians(55)
    cos_t = rng.uniform(math.cos(top), 1.0, n)
    phi = rng.uniform(-math.pi, math.pi, n)
    s = np.sqrt(1.0 - cos_t ** 2)
    return np.stack([s * np.cos(phi), s * np.sin(phi), cos_t], -1)


def _fd_pixel_jacobian(cam, n, B, h=1e-6):
    """d pixel / d (tangent coordinates in basis B) (N, 2, 2) by central differences."""
    cols = [(cam.project(n + h * B[:, :, i])[0] - cam.project(n - h * B[:, :, i])[0]) / (2 * h)
            for i in range(2)]
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("name", list(CAMERAS))
def test_information_is_the_inverse_of_the_propagated_covariance(name):
    cam = _camera(name)
    rng = np.random.default_rng(12)
    n = _rays(cam, rng, N_RAYS)
    px, valid = cam.project(n)
    assert valid.all()
    n = cam.unproject(px)                       # the ray the factor holds
    pixel_sigma = rng.uniform(0.2, 1.5, N_RAYS)
    W = cam.ray_sqrt_information(px, pixel_sigma)
    assert W.shape == (N_RAYS, 2, 2)
    B = null_space(n)
    Jt = _fd_pixel_jacobian(cam, n, B)
    cov = pixel_sigma[:, None, None] ** 2 * np.linalg.inv(np.swapaxes(Jt, 1, 2) @ Jt)
    prod = np.swapaxes(W, 1, 2) @ W @ cov                      # W^T W Sigma = I
    err = np.abs(prod - np.eye(2)).max(axis=(1, 2))
    assert err.max() < 1e-6, f"{name}: worst |W^T W Sigma - I| {err.max():.2e}"
    # the scalar ray_sigma is the RMS of the same covariance's axes
    sig = cam.ray_sigma(px, pixel_sigma)
    np.testing.assert_allclose(np.sqrt(np.trace(np.linalg.inv(np.swapaxes(W, 1, 2) @ W),
                                                axis1=1, axis2=2) / 2), sig, rtol=1e-9)
    if name in ("OPENCV_FISHEYE", "EUCM", "DOUBLE_SPHERE"):
        wide = np.degrees(np.arccos(n[:, 2])) > 90.0
        assert wide.sum() > 100
        assert err[wide].max() < 1e-6
        # the fisheye's ray noise is anisotropic (radial vs tangential), growing with the angle
        ev = np.linalg.eigvalsh(cov)
        assert np.median(np.sqrt(ev[wide, 1] / ev[wide, 0])) > 1.3


@pytest.mark.parametrize("name", ["OPENCV_FISHEYE", "PINHOLE"])
def test_given_basis_rotates_the_information(name):
    """W in another orthonormal tangent basis B Q is W Q (W^T W the same quadratic form)."""
    cam = _camera(name)
    rng = np.random.default_rng(3)
    px = cam.project(_rays(cam, rng, 500))[0]
    n = cam.unproject(px)
    a = rng.uniform(-math.pi, math.pi, 500)
    Q = np.stack([np.stack([np.cos(a), -np.sin(a)], -1), np.stack([np.sin(a), np.cos(a)], -1)],
                 -2)
    W = cam.ray_sqrt_information(px, 0.5)
    Wq = cam.ray_sqrt_information(px, 0.5, null_space(n) @ Q)
    np.testing.assert_allclose(Wq, W @ Q, atol=1e-9 * np.abs(W).max())
    assert cam.ray_sqrt_information(px.reshape(20, 25, 2), 0.5).shape == (20, 25, 2, 2)


def test_no_information_where_the_pixel_has_no_ray():
    cam = _camera("EUCM")
    far = cam.params[2:4] + [10 * cam.params[0], 0.0]
    assert np.isinf(cam.ray_sigma(far, 1.0))
    assert np.all(cam.ray_sqrt_information(far, 1.0) == 0.0)
    with pytest.raises(ValueError, match="pixel_sigma"):
        cam.ray_sqrt_information(far, 0.0)


@pytest.mark.parametrize("name", ["OPENCV_FISHEYE", "EUCM", "DOUBLE_SPHERE"])
def test_whitened_ray_residual_is_the_pixel_residual_in_sigma(name):
    """W J(m)^T N(d) = (project(d) - pixel) / pixel_sigma to first order: the weighting a
    reprojection-error solver (Ceres) gives the same observation, past 90 degrees too."""
    cam = _camera(name)
    rng = np.random.default_rng(5)
    px = cam.project(_rays(cam, rng, N_RAYS))[0]
    m = cam.unproject(px)
    step = 1e-5 * rng.normal(size=(N_RAYS, 2))                # ~ 2e-3 px
    d = sphere.retract(m, step)
    W = cam.ray_sqrt_information(px, 0.3)
    X = np.concatenate([d, np.zeros((N_RAYS, 1))], axis=1)    # points at infinity along d
    r = ray_residuals(X, np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), m,
                      sqrt_information=W)
    pix_res = (cam.project(d)[0] - px) / 0.3
    err = np.linalg.norm(r - pix_res, axis=1) / np.linalg.norm(pix_res, axis=1)
    assert err.max() < 1e-3
    # the isotropic sigma does not: it misweights the wide rays by tens of percent
    s = cam.ray_sigma(px, 0.3)
    r_iso = ray_residuals(X, np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), m, s)
    err_iso = np.abs(np.linalg.norm(r_iso, axis=1) / np.linalg.norm(pix_res, axis=1) - 1)
    assert np.percentile(err_iso[np.arccos(m[:, 2]) > math.radians(80)], 90) > 0.1


@pytest.mark.parametrize("which", ["pose", "point", "cam"])
def test_whitened_jacobians_match_central_differences(which):
    cam = _camera("OPENCV_FISHEYE")
    rng = np.random.default_rng(9)
    N = 400
    dR, dt = se3_exp(rng.normal(0, 0.2, 6))
    R, t = dR, dt
    Rc, tc = se3_exp(rng.normal(0, 0.3, 6))
    d_cam = _rays(cam, rng, N)
    depth = np.where(rng.random(N) < 0.25, np.inf, rng.uniform(1.0, 30.0, N))
    # world points seen along d_cam (finite or at infinity), observed with ~1 px noise
    Y = np.einsum("ji,nj->ni", Rc, d_cam)                       # rig-frame directions
    dirs_w = np.einsum("ji,nj->ni", R, Y)
    fin = np.isfinite(depth)
    c_cam_w = R.T @ (-Rc.T @ tc - t)
    X = np.zeros((N, 4))
    X[fin, :3] = c_cam_w + dirs_w[fin] * depth[fin, None]
    X[fin, 3] = 1.0
    X[~fin, :3] = dirs_w[~fin]
    px = cam.project(d_cam)[0] + rng.normal(0, 1.0, (N, 2))
    m = cam.unproject(px)
    W = cam.ray_sqrt_information(px, 0.3)
    L = linearize_rays(X, R, t, Rc, tc, m, with_cam=True, sqrt_information=W)
    if which == "pose":
        def f(xi):
            eR, et = se3_exp(xi)
            return ray_residuals(X, eR @ R, eR @ t + et, Rc, tc, m, sqrt_information=W)
        J, k = L.d_pose, 6
    elif which == "point":
        def f(dx):
            return ray_residuals(sphere.retract(X, np.broadcast_to(dx, (N, 3))), R, t, Rc, tc,
                                 m, sqrt_information=W)
        J, k = L.d_point, 3
    else:
        def f(xi):
            eR, et = se3_exp(xi)
            return ray_residuals(X, R, t, eR @ Rc, eR @ tc + et, m, sqrt_information=W)
        J, k = L.d_cam, 6
    Jn = numeric_jacobian(f, k)
    nz = np.linalg.norm(J, axis=(1, 2)) > 0
    rel = np.linalg.norm(Jn - J, axis=(1, 2))[nz] / np.linalg.norm(J, axis=(1, 2))[nz]
    assert rel.max() <= 1e-6, f"{which}: worst relative error {rel.max():.2e}"
    np.testing.assert_allclose(L.residual, f(np.zeros(k)), atol=1e-12)
    # W = I / sigma reproduces the scalar path
    s = rng.uniform(1e-3, 3e-3, N)
    Ls = linearize_rays(X, R, t, Rc, tc, m, s, with_cam=True)
    Lw = linearize_rays(X, R, t, Rc, tc, m, with_cam=True,
                        sqrt_information=np.eye(2) / s[:, None, None])
    for a, b in ((Ls.residual, Lw.residual), (Ls.d_pose, Lw.d_pose), (Ls.d_point, Lw.d_point),
                 (Ls.d_cam, Lw.d_cam)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13 * np.abs(a).max())


def test_add_factors_takes_exactly_one_weight():
    ba = RayBundleAdjuster(np.eye(3)[None], np.zeros((1, 3)))
    ba.add_pose(np.eye(3), np.zeros(3))
    ba.add_points(np.array([[0.0, 0.0, 1.0, 0.0]]))
    ray = np.array([[0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="exactly one"):
        ba.add_factors([0], [0], [0], ray)
    with pytest.raises(ValueError, match="exactly one"):
        ba.add_factors([0], [0], [0], ray, 1e-3, np.eye(2)[None])
    with pytest.raises(ValueError, match=r"\(1, 2, 2\)"):
        ba.add_factors([0], [0], [0], ray, sqrt_information=np.eye(2))
    ba.add_factors([0], [0], [0], ray, 1e-3)
    ba.add_factors([0], [0], [0], ray, sqrt_information=np.diag([1e3, 2e3])[None])
    np.testing.assert_array_equal(ba.factors.W[:2], [np.eye(2) * 1e3, np.diag([1e3, 2e3])])


def _small_rig_problem(rng):
    """Two fisheye cameras 0.2 m apart (scale from the rig), 5 rig poses along 2 m, 80
    landmarks (20 at infinity), pixel noise 0.3 px: observations (kf, cam, pt, pixel)."""
    cam = _camera("OPENCV_FISHEYE")
    Rc = np.stack([np.eye(3), se3_exp(np.r_[0.0, math.pi, 0.0, 0.0, 0.0, 0.0])[0]])
    tc = np.stack([np.zeros(3), Rc[1] @ -np.array([0.0, 0.0, -0.2])])
    K = 5
    R = np.stack([se3_exp(np.r_[rng.normal(0, 0.05, 3), 0, 0, 0])[0] for _ in range(K)])
    c = np.stack([np.array([0.5 * k, 0.0, 0.0]) for k in range(K)])
    t = -np.einsum("kij,kj->ki", R, c)
    Xf = np.c_[rng.uniform(-6, 8, (60, 1)), rng.uniform(-6, 6, (60, 1)),
               rng.choice([-1, 1], (60, 1)) * rng.uniform(2, 6, (60, 1)), np.ones((60, 1))]
    Xi = np.c_[sphere.normalize(rng.normal(size=(20, 3))), np.zeros((20, 1))]
    X = np.r_[Xf, Xi]
    rows = []
    for k in range(K):
        for ci in range(2):
            d = np.einsum("ij,nj->ni", Rc[ci], np.einsum("ij,nj->ni", R[k], X[:, :3])
                          + t[k] * X[:, 3:]) + tc[ci] * X[:, 3:]
            px, ok = cam.project(d)
            px = px + rng.normal(0, 0.3, px.shape)
            ok &= cam.in_image(px) & cam.unproject_with_validity(px)[1]
            rows += [(k, ci, p, *px[p]) for p in np.flatnonzero(ok)]
    obs = np.array(rows)
    return cam, Rc, tc, R, t, X, obs


def _batch(cam, Rc, tc, R, t, X, obs, weighting, rng):
    from mvba.ba.solver import SolverOptions

    kf, ci, pt = (obs[:, j].astype(int) for j in range(3))
    px = obs[:, 3:]
    ba = RayBundleAdjuster(Rc, tc, SolverOptions(robust_kernel="none"))
    for k in range(len(R)):           # poses perturbed by ~1 cm / 0.5 mrad, pose 0 held
        dR, dt = se3_exp(np.r_[rng.normal(0, 5e-4, 3), rng.normal(0, 0.01, 3)] * (k > 0))
        ba.add_pose(dR @ R[k], dR @ t[k] + dt)
    ba.add_points(X)
    rays = cam.unproject(px)
    if weighting == "W":
        ba.add_factors(kf, ci, pt, rays, sqrt_information=cam.ray_sqrt_information(px, 0.3))
    else:
        ba.add_factors(kf, ci, pt, rays, cam.ray_sigma(px, 0.3))
    ba.update()
    st = ba.solve_batch(tolerance=1e-14)
    return ba, st, (kf, ci, pt, rays, cam.ray_sqrt_information(px, 0.3))


def test_solver_minimises_the_cost_whitened_by_w():
    """The batch with sqrt_information W ends where the gradient of 0.5 sum |W J^T N(d)|^2
    over the poses vanishes; the isotropic-sigma solution does not (a different minimum)."""
    rng = np.random.default_rng(21)
    prob = _small_rig_problem(rng)
    cam, Rc, tc = prob[:3]
    assert len(prob[-1]) > 400

    def cost_grad(ba, obs_w):
        kf, ci, pt, rays, W = obs_w
        R, t = ba.pose_estimates()
        X = ba.point_estimates()

        def cost(R, t):
            r = ray_residuals(X[pt], R[kf], t[kf], Rc[ci], tc[ci], rays, sqrt_information=W)
            return 0.5 * np.sum(r ** 2)
        g = []
        for k in range(1, len(R)):
            for i in range(6):
                e = np.zeros(6)
                e[i] = 1e-7
                vals = []
                for sgn in (1.0, -1.0):
                    dR, dt = se3_exp(sgn * e)
                    R2, t2 = R.copy(), t.copy()
                    R2[k], t2[k] = dR @ R[k], dR @ t[k] + dt
                    vals.append(cost(R2, t2))
                g.append((vals[0] - vals[1]) / 2e-7)
        return cost(R, t), np.array(g)

    ba_w, st_w, obs_w = _batch(*prob, "W", np.random.default_rng(1))
    ba_s, st_s, _ = _batch(*prob, "sigma", np.random.default_rng(1))
    assert st_w.converged and st_s.converged
    c_w, g_w = cost_grad(ba_w, obs_w)
    c_s, g_s = cost_grad(ba_s, obs_w)
    assert ba_w.cost() == pytest.approx(c_w, rel=1e-9)
    assert c_w < c_s
    assert np.abs(g_w).max() < 1e-3 * np.abs(g_s).max()
