"""The ray bundle adjuster (mvba/ba/solver.py): Jacobians of the anchored factors and the scale
prior against central differences, exactness of the incrementally maintained Schur complement,
incremental vs batch vs truth, marginal covariances vs a dense inverse, robust rejection, points
at infinity, the gauge."""
from __future__ import annotations

import math

import numpy as np
import pytest

from mvba.ba.solver import RayBundleAdjuster, SolverOptions
from mvba.estimation.residuals import ray_residuals
from mvba.geometry import (Rigid3, from_direction, from_euclidean, null_space, rotation_angle,
                           se3_exp, so3_exp)
from mvba.synthetic.rigs import rig_preset

SIGMA = 2e-3


def _rig_arrays():
    return rig_preset("uav4").cam_from_rig_arrays()


def _poses(n: int, step: float = 1.0, seed: int = 0):
    """rig_from_world of a rig moving along +x with small wobbles (world = pose 0)."""
    rng = np.random.default_rng(seed)
    Rs, ts = [], []
    for k in range(n):
        R_wr = so3_exp(np.array([0.02, -0.01, 0.05]) * np.sin(0.7 * k) + rng.normal(0, 0.005, 3))
        c = np.array([step * k, 0.3 * math.sin(0.5 * k), 0.1 * k])
        R = R_wr.T
        Rs.append(R)
        ts.append(-R @ c)
    R0, t0 = Rs[0], ts[0]
    # express in the frame of pose 0 (pose 0 = identity)
    out_R = [R @ R0.T for R in Rs]
    out_t = [t - (R @ R0.T) @ t0 for R, t in zip(Rs, ts)]
    return np.array(out_R), np.array(out_t)


def _problem(n_poses=8, n_points=250, frac_inf=0.15, seed=0, outlier_frac=0.0):
    """Truth and noisy ray observations of a small rig BA problem."""
    rng = np.random.default_rng(seed)
    Rc, tc = _rig_arrays()
    R, t = _poses(n_poses, seed=seed)
    n_inf = int(frac_inf * n_points)
    P = np.column_stack([rng.uniform(-5, 5 + n_poses, n_points - n_inf),
                         rng.choice([-1, 1], n_points - n_inf)
                         * rng.uniform(4, 12, n_points - n_inf),
                         rng.uniform(-2, 8, n_points - n_inf)])
    d = rng.normal(size=(n_inf, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.2
    X = np.vstack([from_euclidean(P), from_direction(d)])
    obs = []
    for k in range(n_poses):
        for c in range(len(Rc)):
            dcam = (X[:, :3] @ R[k].T + X[:, 3:] * t[k]) @ Rc[c].T + X[:, 3:] * tc[c]
            u = dcam / np.linalg.norm(dcam, axis=1, keepdims=True)
            vis = np.flatnonzero(u[:, 2] > math.cos(math.radians(95)))
            vis = vis[rng.random(len(vis)) < 0.7]
            noise = (null_space(u[vis]) @ rng.normal(0, SIGMA, (len(vis), 2, 1)))[:, :, 0]
            m = u[vis] + noise
            obs += [(k, c, i, *r) for i, r in zip(vis, m / np.linalg.norm(m, axis=1)[:, None])]
    obs = np.array(obs)
    kf, cam, pt = obs[:, 0].astype(int), obs[:, 1].astype(int), obs[:, 2].astype(int)
    rays = obs[:, 3:]
    bad = np.zeros(len(kf), bool)
    if outlier_frac:
        bad = rng.random(len(kf)) < outlier_frac
        rays[bad] = rays[bad] + rng.normal(0, 40 * SIGMA, (bad.sum(), 3))
        rays[bad] /= np.linalg.norm(rays[bad], axis=1)[:, None]
    return dict(R=R, t=t, X=X, kf=kf, cam=cam, pt=pt, rays=rays, Rc=Rc, tc=tc, bad=bad)


def _centres(R, t):
    return -np.einsum("kji,kj->ki", R, t)


def _incremental(pb, opts=None, seed=1, flush=3):
    """Feed `pb` keyframe by keyframe with perturbed initial values; returns the solver."""
    rng = np.random.default_rng(seed)
    ba = RayBundleAdjuster(pb["Rc"], pb["tc"], opts or SolverOptions())
    K = len(pb["R"])
    added = np.full(len(pb["X"]), -1)
    for k in range(K):
        xi = np.r_[rng.normal(0, 1e-3, 3), rng.normal(0, 1e-2, 3)] if k else np.zeros(6)
        dR, dt = se3_exp(xi)
        ba.add_pose(dR @ pb["R"][k], dR @ pb["t"][k] + dt)
        seen = np.flatnonzero(pb["kf"] <= k)
        counts = np.bincount(pb["pt"][seen], minlength=len(pb["X"]))
        new = np.flatnonzero((counts >= 2) & (added < 0))
        if len(new):
            X = pb["X"][new].copy()
            fin = X[:, 3] > 0
            X[fin, :3] += rng.normal(0, 0.02, (fin.sum(), 3)) * X[fin, 3:]
            X[~fin, :3] += rng.normal(0, 3e-4, ((~fin).sum(), 3))
            Rk, tk = ba.pose_estimates()
            added[new] = ba.add_points(X, -Rk[k].T @ tk[k])
        rows = np.flatnonzero((added[pb["pt"]] >= 0) & (
            (pb["kf"] == k) | np.isin(pb["pt"], new) & (pb["kf"] < k)))
        ba.add_factors(pb["kf"][rows], pb["cam"][rows], added[pb["pt"][rows]], pb["rays"][rows],
                       SIGMA)
        ba.update()
    for _ in range(flush):
        if ba.update(relinearize=True).relinearized_variables == 0:
            break
    return ba, added


# ------------------------------------------------------------------------- normal equations
def _dense_normal_equations(b):
    """H (n, n) and g (n,) = sum_j w_j A_j^T [H | e_j] over the factors in the Schur system,
    assembled factor by factor from their 2-row Jacobians (pose 0 is the gauge), and the mask
    of the unknowns of active points."""
    f, q = b.factors, b.points
    K, P = b.num_poses, q.n
    n = 6 * (K - 1) + 3 * P
    H, g = np.zeros((n, n)), np.zeros(n)
    for j in np.flatnonzero(f.in_schur[:f.n]):
        A = np.zeros((2, n))
        k = f.kf[j]
        if k > 0:
            A[:, 6 * (k - 1):6 * k] = f.Ap[j]
        A[:, 6 * (K - 1) + 3 * f.pt[j]:6 * (K - 1) + 3 * f.pt[j] + 3] = f.Al[j]
        H += f.w[j] * A.T @ A
        g += f.w[j] * A.T @ f.e[j]
    return H, g, np.r_[np.ones(6 * (K - 1), bool), np.repeat(q.active[:P], 3)]


def _held_kkt(b, H, keep):
    """The KKT matrix [[H, C^T], [C, 0]] over the unknowns `keep` of the normal matrix H, C the
    rows ``a^T dl = 0`` (Xh stays 0) of the points held on the plane at infinity."""
    q, K = b.points, b.num_poses
    held = np.flatnonzero(q.held[:q.n] & q.active[:q.n])
    C = np.zeros((len(held), len(H)))
    for r, i in enumerate(held):
        C[r, 6 * (K - 1) + 3 * i:6 * (K - 1) + 3 * i + 3] = null_space(q.X[i])[3]
    C = C[:, keep]
    return np.block([[H[np.ix_(keep, keep)], C.T], [C, np.zeros((len(held), len(held)))]])


@pytest.mark.parametrize("hold", [False, True])
def test_gauss_newton_step_equals_dense_normal_equations(hold):
    """The solver's weighted block products (2-row blocks, batched) and Schur elimination give
    the Gauss-Newton step of the dense normal equations H dx = -g built factor by factor (with
    `hold_at_infinity`: of the KKT system of the held points' constraints)."""
    pb = _problem(seed=4, n_poses=5, n_points=80)
    ba, _ = _incremental(pb, SolverOptions(hold_at_infinity=hold))
    assert ba.points.held[:ba.points.n].any() == hold
    b = ba.copy()
    b._fold_delta()
    b._rebuild_all()
    dp, dl = b._damped_solution(0.0)
    H, g, keep = _dense_normal_equations(b)
    kkt = _held_kkt(b, H, keep)
    x = np.linalg.solve(kkt, np.r_[-g[keep], np.zeros(len(kkt) - keep.sum())])[:keep.sum()]
    step = np.r_[dp[1:].ravel(), dl.ravel()][keep]
    assert np.all(dp[0] == 0.0)
    np.testing.assert_allclose(step, x, rtol=0, atol=1e-10 * np.abs(x).max())


# ------------------------------------------------------------------------- Jacobians
@pytest.mark.parametrize("case", ["finite", "infinity", "behind_axis", "far_anchor"])
def test_anchored_factor_jacobians_vs_central_differences(case):
    """The solver's cached d_pose / d_point of an anchored point equal central differences of
    the residual of the *world* point N([X0l + A Xhl, Xhl]) under the documented perturbations
    (pose: exp(xi) @ rig_from_world; point: retract of the local S^3 coordinates)."""
    Rc, tc = _rig_arrays()
    pose = Rigid3.exp(np.array([0.1, -0.2, 0.3, 1.0, -2.0, 0.5]))
    anchor = {"finite": np.array([0.5, -1.0, 2.0]), "infinity": np.array([3.0, 1.0, 0.0]),
              "behind_axis": np.array([0.0, 0.0, 0.0]),
              "far_anchor": np.array([250.0, -40.0, 10.0])}[case]
    rig_c = pose.inverse().apply(np.zeros(3))
    if case == "infinity":
        Xw = from_direction(np.array([0.3, 0.2, 0.9]))
    elif case == "behind_axis":   # a ray ~100 deg off the optical axis of camera 0
        cam0 = Rigid3(*[np.asarray(a) for a in (rig_preset("uav4").cameras[0].cam_from_rig
                                                  .rotation_wxyz, rig_preset("uav4").cameras[0]
                                                  .cam_from_rig.translation)])
        d_cam = np.array([math.sin(math.radians(100)), 0.0, math.cos(math.radians(100))])
        d_world = (cam0 @ pose).inverse().rotate(d_cam)
        Xw = from_euclidean(rig_c + 6.0 * d_world)
    else:
        Xw = from_euclidean(rig_c + np.array([4.0, 3.0, -1.0]))
    cams = np.array([0, 1, 2, 3])
    ba = RayBundleAdjuster(Rc, tc)
    ba.add_pose(np.eye(3), np.zeros(3))                # fixed gauge pose (unused)
    k = ba.add_pose(pose.rotation_matrix, pose.translation, fixed=False)
    i = int(ba.add_points(Xw[None], anchor)[0])
    # observed rays: prediction perturbed (so that the residual is not zero)
    rng = np.random.default_rng(3)
    d = (Xw[:3] @ pose.rotation_matrix.T + Xw[3] * pose.translation) @ np.swapaxes(
        Rc[cams], 1, 2) + Xw[3] * tc[cams]
    rays = d / np.linalg.norm(d, axis=1, keepdims=True) + rng.normal(0, 3e-3, (4, 3))
    idx = ba.add_factors(np.full(4, k), cams, np.full(4, i), rays, SIGMA)
    ba._linearize(idx)
    f = ba.factors
    Xl = ba.points.X[i].copy()

    def resid(xi, dx):
        R, t = se3_exp(xi)
        Rn, tn = R @ pose.rotation_matrix, R @ pose.translation + t
        y = Xl + null_space(Xl) @ dx
        y /= np.linalg.norm(y)
        xw = np.r_[y[:3] + anchor * y[3], y[3]]
        return ray_residuals(np.tile(xw, (4, 1)), Rn, tn, Rc[cams], tc[cams],
                             rays / np.linalg.norm(rays, axis=1, keepdims=True), SIGMA)

    h = 1e-6
    Jp = np.stack([(resid(h * e, np.zeros(3)) - resid(-h * e, np.zeros(3))) / (2 * h)
                   for e in np.eye(6)], axis=-1)
    # step scaled to the point Jacobian (far from its anchor a point's S^3 coordinates are very
    # sensitive: the reason points are anchored near the cameras)
    hl = h / max(1.0, np.abs(f.Al[idx]).max() / 1e4)
    Jl = np.stack([(resid(np.zeros(6), hl * e) - resid(np.zeros(6), -hl * e)) / (2 * hl)
                   for e in np.eye(3)], axis=-1)
    np.testing.assert_allclose(f.e[idx], resid(np.zeros(6), np.zeros(3)), atol=1e-9)
    scale = np.abs(Jp).max()
    np.testing.assert_allclose(f.Ap[idx], Jp, atol=1e-6 * scale)
    np.testing.assert_allclose(f.Al[idx], Jl, atol=1e-6 * max(np.abs(Jl).max(), 1.0))


def test_scale_prior_jacobian_vs_central_differences():
    ba = RayBundleAdjuster(*_rig_arrays())
    R, t = _poses(3)
    for k in range(3):
        ba.add_pose(R[k], t[k])
    ba.set_scale_prior(2, 1.7, 1e-3)
    k, r, J = ba._scale_prior_terms(R, t)

    def res(xi):
        dR, dt = se3_exp(xi)
        R2, t2 = R.copy(), t.copy()
        R2[2], t2[2] = dR @ R[2], dR @ t[2] + dt
        return ba._scale_prior_terms(R2, t2)[1]

    h = 1e-7
    num = np.array([(res(h * e) - res(-h * e)) / (2 * h) for e in np.eye(6)])
    assert k == 2
    np.testing.assert_allclose(J, num, atol=1e-5 * np.abs(J).max())


# ------------------------------------------------------------------------- bookkeeping
@pytest.mark.parametrize("hold", [False, True])
def test_incremental_schur_complement_equals_rebuild_from_scratch(hold):
    pb = _problem(seed=2)
    ba, _ = _incremental(pb, SolverOptions(hold_at_infinity=hold), flush=0)
    K = ba.num_poses
    W, v = ba._sys.dense(), ba._v[:6 * K].copy()
    b = ba.copy()
    b._sys.reset()
    b._v[:] = 0.0
    q, f = b.points, b.factors
    q.in_schur[:q.n] = False
    f.in_schur[:f.n] = False
    pts = np.arange(q.n)
    # which points are held on the plane at infinity was decided at each one's last refresh
    # (at the pose deltas of that time): keep those decisions
    b._decide_held = lambda pts, act, la: q.held[pts].copy()
    old = b._refresh_points(pts)
    b._schur_update(pts, *old, q.z[pts].copy(), np.zeros(q.n, bool))
    assert np.abs(W).max() > 1.0
    np.testing.assert_allclose(b._sys.dense(), W, atol=1e-12 * np.abs(W).max())
    np.testing.assert_allclose(b._v[:6 * K], v, atol=1e-12 * np.abs(v).max())


def test_copy_is_independent():
    pb = _problem(seed=3, n_poses=5, n_points=120)
    ba, _ = _incremental(pb)
    R0, t0 = ba.pose_estimates()
    X0 = ba.point_estimates()
    b = ba.copy()
    b.solve_batch()
    R1, t1 = ba.pose_estimates()
    np.testing.assert_array_equal(R0, R1)
    np.testing.assert_array_equal(X0, ba.point_estimates())
    assert not np.allclose(_centres(*b.pose_estimates())[1:], _centres(R0, t0)[1:], atol=1e-12)


# ------------------------------------------------------------------------- accuracy
@pytest.fixture(scope="module")
def solved():
    pb = _problem(seed=0)
    ba, added = _incremental(pb)
    b = ba.copy()
    st = b.solve_batch()
    return pb, ba, b, st, added


def test_gauge_first_pose_fixed(solved):
    pb, ba, b, _, _ = solved
    for s in (ba, b):
        R, t = s.pose_estimates()
        np.testing.assert_allclose(R[0], pb["R"][0], atol=1e-15)
        np.testing.assert_allclose(t[0], pb["t"][0], atol=1e-15)


def test_incremental_close_to_batch(solved):
    pb, ba, b, st, _ = solved
    assert st.converged
    dpos, dang = _deviation_from(ba, b)
    assert dpos < 1e-3 and dang < 1e-2             # m, gon
    assert b.cost() <= ba.cost() + 1e-6
    # the batch moved (it is not trivially equal)
    assert dpos > 1e-9


def test_batch_matches_truth_within_its_covariance(solved):
    """Normalised position errors of the batch estimate against the truth: RMS near 1 (two
    sided: a solver that ignores the data or one with wrong covariances fails)."""
    pb, _, b, _, _ = solved
    Rb, tb = b.pose_estimates()
    cov, _ = b.covariances()
    err = _centres(Rb, tb) - _centres(pb["R"], pb["t"])
    z = []
    for k in range(1, len(Rb)):
        C = Rb[k].T @ cov[k, 3:, 3:] @ Rb[k]           # centre moves by -R^T v
        z.append(err[k] @ np.linalg.solve(C, err[k]) / 3.0)
    rms = math.sqrt(np.mean(z))
    assert 0.3 < rms < 2.5, rms
    assert np.abs(err).max() < 0.02


def test_points_at_infinity_stay_directions(solved):
    pb, _, b, _, added = solved
    X = b.point_estimates()
    inf = np.flatnonzero((pb["X"][:, 3] == 0) & (added >= 0))
    assert len(inf) > 10
    Xe = X[added[inf]]
    cosang = np.sum(Xe[:, :3] / np.linalg.norm(Xe[:, :3], axis=1)[:, None] * pb["X"][inf, :3]
                    / np.linalg.norm(pb["X"][inf, :3], axis=1)[:, None], axis=1)
    ang = np.arccos(np.clip(cosang, -1, 1))
    # against the points' own marginal covariance (direction part, tangent plane of X0)
    _, cov = b.covariances()
    Xl = b.point_estimates(local=True)[added[inf]]
    Jl = null_space(Xl)
    C4 = Jl @ cov[added[inf]] @ np.swapaxes(Jl, 1, 2)
    d = Xl[:, :3] / np.linalg.norm(Xl[:, :3], axis=1)[:, None]
    Jd = null_space(d)
    Cd = np.swapaxes(Jd, 1, 2) @ C4[:, :3, :3] @ Jd / np.sum(Xl[:, :3] ** 2, 1)[:, None, None]
    sig = np.sqrt(np.trace(Cd, axis1=1, axis2=2) / 2)
    z = np.sqrt(np.mean((ang / sig) ** 2) / 2)     # ~1 for a consistent estimate
    assert 0.5 < z < 2.0, z
    assert np.median(ang) < 3e-3                   # rad (sigma 2 mrad per ray)
    assert np.median(np.abs(Xe[:, 3])) < 1e-2      # still (nearly) at infinity
    # finite points stay finite: median relative depth error small
    fin = np.flatnonzero((pb["X"][:, 3] > 0) & (added >= 0))
    Pe = X[added[fin], :3] / X[added[fin], 3:]
    Pt = pb["X"][fin, :3] / pb["X"][fin, 3:]
    assert np.median(np.linalg.norm(Pe - Pt, axis=1)) < 0.1


@pytest.mark.parametrize("hold", [False, True])
def test_covariances_equal_dense_inverse(hold):
    """Marginal pose and point covariances from the Schur machinery equal the blocks of the
    inverse of the full (dense) normal matrix (of the KKT system with `hold_at_infinity`)."""
    pb = _problem(seed=4, n_poses=5, n_points=80)
    ba, _ = _incremental(pb, SolverOptions(hold_at_infinity=hold))
    b = ba.copy()
    b.solve_batch()
    pose_cov, point_cov = b.covariances()
    K, P = b.num_poses, b.points.n
    n = 6 * (K - 1) + 3 * P
    H, _, keep = _dense_normal_equations(b)
    good = b.points.active[:P]
    Hinv = np.zeros((n, n))
    # held points (on the plane at infinity): the covariance of the constrained estimate
    Hinv[np.ix_(keep, keep)] = np.linalg.inv(_held_kkt(b, H, keep))[:keep.sum(), :keep.sum()]
    for k in range(1, K):
        s = slice(6 * (k - 1), 6 * k)
        np.testing.assert_allclose(pose_cov[k], Hinv[s, s], rtol=1e-6,
                                   atol=1e-9 * np.abs(Hinv[s, s]).max())
    np.testing.assert_array_equal(pose_cov[0], 0.0)
    for i in np.flatnonzero(good)[:40]:
        s = slice(6 * (K - 1) + 3 * i, 6 * (K - 1) + 3 * i + 3)
        np.testing.assert_allclose(point_cov[i], Hinv[s, s], rtol=1e-5,
                                   atol=1e-8 * np.abs(Hinv[s, s]).max())


def test_gross_outliers_are_rejected_and_accuracy_kept():
    clean = _problem(seed=5)
    dirty = _problem(seed=5, outlier_frac=0.05)
    res = {}
    for name, pb in (("clean", clean), ("dirty", dirty)):
        ba, _ = _incremental(pb)
        b = ba.copy()
        b.solve_batch()
        R, t = b.pose_estimates()
        res[name] = (np.abs(_centres(R, t) - _centres(pb["R"], pb["t"])).max(), b, ba)
    b = res["dirty"][1]
    act = b.factor_active()
    # the solver saw the factors in the order of _incremental: map its rows back by content
    bad_rays = dirty["rays"][dirty["bad"]]
    f = b.factors
    is_bad = (np.abs(f.ray[:f.n, None, :] - bad_rays[None]).sum(-1) < 1e-12).any(1)
    assert is_bad.sum() > 20
    assert np.mean(~act[is_bad]) > 0.8          # most gross outliers switched off
    assert np.mean(~act[~is_bad]) < 0.01        # almost no inlier lost
    assert res["dirty"][0] < 1.5 * res["clean"][0] + 2e-3


def test_update_stats_count_new_factors_and_relinearisation():
    pb = _problem(seed=6, n_poses=4, n_points=100)
    ba, _ = _incremental(pb, flush=0)
    h = ba.history
    assert len(h) == 4
    assert h[0].new_factors > 0 and h[0].relinearized_variables == 0
    assert all(s.affected_points > 0 for s in h)
    assert sum(s.new_factors for s in h) == ba.num_factors
    # no new data: a further update re-linearises little and adds nothing
    st = ba.update()
    assert st.new_factors == 0


def test_relinearisation_threshold_trades_work_for_accuracy():
    """A looser threshold re-linearises fewer variables (the iSAM2 trade-off is real)."""
    pb = _problem(seed=7, n_poses=6, n_points=150)
    tight, _ = _incremental(pb, SolverOptions(relin_threshold=0.05, relin_skip=1), flush=0)
    loose, _ = _incremental(pb, SolverOptions(relin_threshold=5.0, relin_skip=1), flush=0)
    n_t = sum(s.relinearized_variables for s in tight.history)
    n_l = sum(s.relinearized_variables for s in loose.history)
    assert n_t > 2 * n_l


def _with_lone_ray_point(ba, k: int, pb):
    """A copy of `ba` plus a point 0.3 m in front of camera 0 of pose k with two rays of that
    camera: one 3 sigma off, one pointing away from it (rejected: behind), so that the point has
    a single active ray and is switched off (a corrupted track after its other rays' rejection)."""
    b = ba.copy()
    R, t = b.pose_estimates()
    Rcw = pb["Rc"][0] @ R[k]
    tcw = pb["Rc"][0] @ t[k] + pb["tc"][0]
    X = -Rcw.T @ tcw + 0.3 * Rcw.T @ np.array([0.0, 0.0, 1.0])
    i = b.add_points(from_euclidean(X[None]), -R[k].T @ t[k])
    rays = np.array([[3 * SIGMA, 0.0, 1.0], [0.0, 0.0, -1.0]])
    b.add_factors(np.full(2, k), np.zeros(2, int), np.repeat(i, 2), rays, SIGMA)
    return b, int(i[0])


@pytest.mark.parametrize("mode", ["incremental", "batch"])
def test_switched_off_point_pulls_no_pose(mode):
    """A point switched off (one active ray left) must drop out of the pose sums H_pp, g_p as
    well as of the Schur complement: its ray would otherwise tie its pose to a point position
    nothing estimates any more (fault_clean, 10 % outlier tracks: 1.7 vs 0.29 cm ATE)."""
    pb = _problem(seed=4, n_poses=6, n_points=150)
    ba, _ = _incremental(pb)
    b, i = _with_lone_ray_point(ba, 3, pb)
    runs = []
    for s in (ba.copy(), b):
        if mode == "batch":
            s.solve_batch()
        else:
            for _ in range(3):
                s.update()
        runs.append(s.pose_estimates())
    assert not b.point_active()[i] and b.factor_active()[-2:].tolist() == [True, False]
    (R0, t0), (R1, t1) = runs
    np.testing.assert_allclose(_centres(R1, t1), _centres(R0, t0), rtol=0, atol=1e-9)
    np.testing.assert_allclose(R1, R0, rtol=0, atol=1e-10)
    # the ray is not counted either (relinearisation threshold: RMS over a pose's rays)
    assert b.poses.nf[3] == ba.poses.nf[3]


# ------------------------------------------------------------------------- sparse solve
def _banded_problem(n_poses=36, n_points=700, seed=5, outlier_frac=0.0, revisit=False):
    """`_problem` along a longer path with each point seen from a window of keyframes near it
    (a banded reduced camera system); `revisit`: some points are seen again much later (long
    tracks connecting distant keyframes, as on a loop)."""
    pb = _problem(n_poses=n_poses, n_points=n_points, seed=seed, outlier_frac=outlier_frac)
    rng = np.random.default_rng(seed + 100)
    P = len(pb["X"])
    x = np.where(pb["X"][:, 3] > 0, pb["X"][:, 0] / np.maximum(pb["X"][:, 3], 1e-12),
                 rng.uniform(0, n_poses, P))
    lo = np.clip(np.round(x).astype(int) - rng.integers(1, 4, P), 0, n_poses - 2)
    hi = lo + rng.integers(2, 7, P)
    keep = (pb["kf"] >= lo[pb["pt"]]) & (pb["kf"] <= hi[pb["pt"]])
    if revisit:
        back = rng.random(P) < 0.05
        keep |= back[pb["pt"]] & (pb["kf"] >= n_poses - 4)
    for k in ("kf", "cam", "pt", "rays", "bad"):
        pb[k] = pb[k][keep]
    return pb


def _deviation_from(ba, b) -> tuple[float, float]:
    """(max centre distance m, max rotation gon) between two solvers' poses."""
    Ri, ti = ba.pose_estimates()
    Rb, tb = b.pose_estimates()
    dpos = np.linalg.norm(_centres(Ri, ti) - _centres(Rb, tb), axis=1)
    dang = rotation_angle(Ri @ np.swapaxes(Rb, 1, 2))
    return float(dpos.max()), float(dang.max() * 200 / math.pi)


def _assert_sparse_equals_dense(ba):
    dp = ba._solve_poses(exact=True)
    ref = ba._solve_poses_dense()
    assert np.abs(ref).max() > 0
    np.testing.assert_allclose(dp, ref, rtol=0, atol=1e-9 * np.abs(ref).max())


@pytest.mark.parametrize("revisit,skip,spread", [(False, 1, 0), (True, 1, 0), (False, 3, 0),
                                                (True, 3, 3000)])
def test_sparse_solve_equals_dense_solve(revisit, skip, spread):
    """After every incremental update of a banded problem with a second fixed pose, the scale
    prior and rejected factors, the profile Cholesky (partial re-factorisation with the factor
    columns before the first changed row reused, chunks of 4 keyframes) gives the dense
    Cholesky solution to 1e-9 relative; also when the re-linearisation check runs only at
    every third update (`relin_skip`, with a budget) and when a check's re-linearisation is
    spread over the following updates (`relin_spread`)."""
    pb = _banded_problem(outlier_frac=0.03, revisit=revisit)
    rng = np.random.default_rng(3)
    ba = RayBundleAdjuster(pb["Rc"], pb["tc"], SolverOptions(
        profile_chunk=4, relin_skip=skip, relin_budget=0 if skip == 1 or spread else 500,
        relin_spread=spread))
    K = len(pb["R"])
    added = np.full(len(pb["X"]), -1)
    checked = 0
    for k in range(K):
        xi = np.r_[rng.normal(0, 1e-3, 3), rng.normal(0, 1e-2, 3)] if k else np.zeros(6)
        dR, dt = se3_exp(xi)
        ba.add_pose(dR @ pb["R"][k], dR @ pb["t"][k] + dt, fixed=(k in (0, 7)))
        if k == 2:
            c = _centres(pb["R"], pb["t"])
            ba.set_scale_prior(2, float(np.linalg.norm(c[2] - c[0])), 0.01)
        seen = np.flatnonzero(pb["kf"] <= k)
        counts = np.bincount(pb["pt"][seen], minlength=len(pb["X"]))
        new = np.flatnonzero((counts >= 2) & (added < 0))
        if len(new):
            X = pb["X"][new].copy()
            fin = X[:, 3] > 0
            X[fin, :3] += rng.normal(0, 0.02, (fin.sum(), 3)) * X[fin, 3:]
            Rk, tk = ba.pose_estimates()
            added[new] = ba.add_points(X, -Rk[k].T @ tk[k])
        rows = np.flatnonzero((added[pb["pt"]] >= 0) & (
            (pb["kf"] == k) | np.isin(pb["pt"], new) & (pb["kf"] < k)))
        ba.add_factors(pb["kf"][rows], pb["cam"][rows], added[pb["pt"][rows]],
                       pb["rays"][rows], SIGMA)
        ba.update()
        if k >= 3:
            _assert_sparse_equals_dense(ba)
            checked += 1
    assert checked == K - 3
    if spread:
        assert sum(h.deferred_variables for h in ba.history) > 0
    assert np.count_nonzero(~ba.factor_active()) > 0           # rejected factors present
    # the system is sparse: the envelope holds far fewer blocks than the dense triangle
    assert ba._sys.used - ba._sys.garbage < 0.6 * K * (K + 1) / 2
    # batch (damped, full re-factorisations) on the same system
    b = ba.copy()
    b.solve_batch()
    _assert_sparse_equals_dense(b)


@pytest.mark.parametrize("tile", [1, 5, 8, 40])
def test_tiled_group_product_equals_unit_by_unit(monkeypatch, tile):
    """`_BlockAccumulator.add_points` (a merged group's Schur product, one GEMM per tile pair
    over the units, old or new sides of points, touching both tiles) equals the sum of every
    unit's own +-B B^T (the first `nsub` subtracted) to rounding, over unions that are not a
    multiple of the tile and units seen from scattered keyframe sets; and marks exactly the
    block pairs some unit links."""
    import mvba.ba.solver as solver_mod

    monkeypatch.setattr(solver_mod, "_TILE", tile)
    rng = np.random.default_rng(tile)
    for _ in range(6):
        nu = int(rng.integers(1, 70))
        nq = int(rng.integers(1, 40))
        pos, unit = [], []
        for u in range(nq):
            # a few runs of keyframes (a revisit's passes)
            ks = np.unique(np.concatenate([np.arange(s0, min(nu, s0 + int(rng.integers(1, 9))))
                                           for s0 in rng.integers(0, nu, rng.integers(1, 4))]))
            pos.append(ks)
            unit.append(np.full(len(ks), u))
        pos, unit = np.concatenate(pos), np.concatenate(unit)
        B = rng.normal(size=(len(pos), 6, 3))
        nsub = int(rng.integers(0, nq + 1))
        order = rng.permutation(len(pos))
        acc = solver_mod._BlockAccumulator(np.sort(rng.choice(1000, nu, replace=False)))
        acc.add_points(pos[order], unit[order], B[order], nq, nsub)
        want = np.zeros((6 * nu, 6 * nu))
        link = np.zeros((nu, nu), bool)
        for u in range(nq):
            e = np.flatnonzero(unit == u)
            M = np.zeros((6 * nu, 3))
            for k, Bk in zip(pos[e], B[e]):
                M[6 * k:6 * k + 6] = Bk
            want += (-1.0 if u < nsub else 1.0) * M @ M.T
            link[np.ix_(pos[e], pos[e])] = True
        np.testing.assert_array_equal(np.tril(acc.pairs), np.tril(link))
        lower = np.kron(np.tril(np.ones((nu, nu))), np.ones((6, 6))).astype(bool)
        np.testing.assert_allclose(acc.A[lower], want[lower], rtol=0,
                                   atol=1e-12 * max(1.0, np.abs(want).max()))


@pytest.mark.parametrize("product", ["tiles", "buckets"])
@pytest.mark.parametrize("max_rows", [10, 600])
def test_merged_schur_buckets_equal_bucket_by_bucket(monkeypatch, max_rows, product):
    """The Schur update with buckets refined by the coarse bins their points touch and summed
    in dense accumulators before the profile (`schur_merge`; forced here for every bucket of
    >= 2 keyframes, in groups of at most `max_rows` keyframes; each group's product by tiles
    or bucket by bucket, forced) gives the same reduced system (blocks, v; an envelope no
    larger) to rounding as the plain bucket-by-bucket scatter, after every update of a
    revisiting banded problem, and the same estimates."""
    import mvba.ba.solver as solver_mod

    monkeypatch.setattr(solver_mod, "_MERGE_MIN_ROWS", 2)
    monkeypatch.setattr(solver_mod, "_MERGE_MAX_ROWS", max_rows)
    cost = 0.0 if product == "tiles" else 1e30
    monkeypatch.setattr(solver_mod, "_COST_TILE_UNIT", cost)
    monkeypatch.setattr(solver_mod, "_COST_TILE_PAIR", cost)
    tiled = []
    group = solver_mod.RayBundleAdjuster._schur_group
    monkeypatch.setattr(solver_mod.RayBundleAdjuster, "_schur_group",
                        lambda self, *a: tiled.append(group(self, *a)) or tiled[-1])
    flushes = []
    flush = solver_mod._BlockAccumulator.flush
    monkeypatch.setattr(solver_mod._BlockAccumulator, "flush",
                        lambda acc, system: (flushes.append(len(acc.union)),
                                             flush(acc, system)))
    pb = _banded_problem(outlier_frac=0.03, revisit=True)
    rng = np.random.default_rng(3)
    solvers = [RayBundleAdjuster(pb["Rc"], pb["tc"], SolverOptions(
        profile_chunk=4, relin_skip=1, schur_merge=m)) for m in (0.0, 1e-3)]
    K = len(pb["R"])
    added = np.full(len(pb["X"]), -1)
    for k in range(K):
        xi = np.r_[rng.normal(0, 1e-3, 3), rng.normal(0, 1e-2, 3)] if k else np.zeros(6)
        dR, dt = se3_exp(xi)
        seen = np.flatnonzero(pb["kf"] <= k)
        counts = np.bincount(pb["pt"][seen], minlength=len(pb["X"]))
        new = np.flatnonzero((counts >= 2) & (added < 0))
        X = pb["X"][new].copy()
        fin = X[:, 3] > 0
        X[fin, :3] += rng.normal(0, 0.02, (fin.sum(), 3)) * X[fin, 3:]
        for ba in solvers:
            ba.add_pose(dR @ pb["R"][k], dR @ pb["t"][k] + dt, fixed=(k == 0))
            if len(new):
                Rk, tk = ba.pose_estimates()
                ids = ba.add_points(X, -Rk[k].T @ tk[k])
        added[new] = ids if len(new) else added[new]
        rows = np.flatnonzero((added[pb["pt"]] >= 0) & (
            (pb["kf"] == k) | np.isin(pb["pt"], new) & (pb["kf"] < k)))
        for ba in solvers:
            ba.add_factors(pb["kf"][rows], pb["cam"][rows], added[pb["pt"][rows]],
                           pb["rays"][rows], SIGMA)
            ba.update()
        a, b = solvers
        # the refined buckets span subsets of the plain ones' keyframes: never a larger
        # envelope (the plain buckets also add the zero blocks of their unions' pairs)
        assert np.all(b._sys.first >= a._sys.first)
        Wa, Wb = a._sys.dense(), b._sys.dense()
        # both are running sums of removed and added contributions: rounding differences
        # grow with the updates (measured up to 3e-13 / 1.2e-11 of the largest entry)
        np.testing.assert_allclose(Wb, Wa, rtol=0, atol=1e-11 * np.abs(Wa).max())
        np.testing.assert_allclose(b._v, a._v, rtol=0, atol=1e-10 * np.abs(a._v).max())
        assert [h.relinearized_variables for h in b.history] == \
            [h.relinearized_variables for h in a.history]
    assert len(flushes) > 0 and (max_rows > 10 or max(flushes) <= 10)
    assert len(tiled) > 0 and all(tiled) == (product == "tiles") and any(tiled) == all(tiled)
    (Ra, ta), (Rb, tb) = (s.pose_estimates() for s in solvers)
    np.testing.assert_allclose(_centres(Rb, tb), _centres(Ra, ta), rtol=0, atol=1e-11)
    np.testing.assert_allclose(Rb, Ra, rtol=0, atol=1e-11)


def test_refactor_threads_equal_one_thread_to_rounding():
    """`refactor_threads` (two BLAS threads for the re-factorisations of at least
    `refactor_threads_rows` rows; here every one of >= 8 rows) gives the one-thread
    estimates to rounding (multi-threaded BLAS sums in another order)."""
    pb = _banded_problem(outlier_frac=0.03, revisit=True)
    out = []
    for threads in (1, 2):
        ba, _ = _incremental(pb, SolverOptions(profile_chunk=4, refactor_threads=threads,
                                               refactor_threads_rows=8))
        assert ba._sys.large_threads == threads
        out.append(ba.pose_estimates())
    (Ra, ta), (Rb, tb) = out
    np.testing.assert_allclose(_centres(Rb, tb), _centres(Ra, ta), rtol=0, atol=1e-10)
    np.testing.assert_allclose(Rb, Ra, rtol=0, atol=1e-10)


def _random_profile_step(pc, rng, n_max, width):
    """Random update of a ProfileCholesky: new rows, blocks added to random recent pairs and
    now and then to a distant pair (envelope growth)."""
    if pc.n < n_max and rng.random() < 0.5:
        pc.grow(pc.n + int(rng.integers(1, 4)))
    n = pc.n
    lo = max(0, n - int(rng.integers(3, 3 * width)))
    m = int(rng.integers(1, 6))
    rows = np.sort(rng.choice(np.arange(lo, n), size=min(m, n - lo), replace=False))
    if rng.random() < 0.15:
        rows = np.unique(np.r_[rows, rng.integers(0, n)])
    G = rng.normal(size=(6 * len(rows), 4))
    G = (G @ G.T).reshape(len(rows), 6, len(rows), 6).transpose(0, 2, 1, 3)
    ii, jj = np.tril_indices(len(rows))
    pc.add_blocks(rows[ii], rows[jj], -G[ii, jj])         # W -= G: A = D - W gets + G


def test_partial_refactorisation_equals_full():
    """After random sequences of updates (new rows, changed blocks, grown envelopes, changed
    fixed rows and right-hand sides) the partially re-factorised profile Cholesky equals a full
    factorisation of the same matrix and its solution the dense one (1e-9 relative)."""
    from mvba.ba.blas import blas_threads
    from mvba.ba.profile import ProfileCholesky

    with blas_threads(1):
        _random_refactorisation_sequences(ProfileCholesky)


def _random_refactorisation_sequences(ProfileCholesky):
    for seed in range(4):
        rng = np.random.default_rng(seed)
        pc = ProfileCholesky(chunk=int(rng.integers(2, 6)))
        pc.grow(3)
        D = np.zeros((0, 6, 6))
        fixed = np.zeros(0, bool)
        rhs = np.zeros((0, 6))
        partial_rows = []
        for _ in range(60):
            _random_profile_step(pc, rng, 45, 5)
            n = pc.n
            while len(D) < n:
                M = rng.normal(size=(6, 6))
                D = np.concatenate([D, (M @ M.T + 6 * np.eye(6))[None]])
                fixed = np.r_[fixed, rng.random() < 0.05]
                rhs = np.concatenate([rhs, rng.normal(size=(1, 6))])
            if rng.random() < 0.3:
                rhs[-int(rng.integers(1, 8)):] += rng.normal(size=6)
            if rng.random() < 0.05:
                fixed[int(rng.integers(1, n))] ^= True
            fixed[0] = True
            x = pc.solve(D, rhs, fixed)
            if n >= 30:
                partial_rows.append(pc.last_refactor_rows / n)
            full = ProfileCholesky(chunk=pc.chunk)
            full.grow(n)
            full.first, full.off = pc.first.copy(), pc.off.copy()
            full.used, full.W = pc.used, pc.W.copy()
            full.L = np.zeros_like(pc.L)
            full.solve(D, rhs, fixed)
            lens = np.arange(n) - pc.first + 1
            idx = full._ranges(pc.off, lens)
            scale = np.abs(full.L[idx]).max()
            np.testing.assert_allclose(pc.L[idx], full.L[idx], rtol=0, atol=1e-9 * scale)
            free = np.flatnonzero(~fixed)
            rows = (6 * free[:, None] + np.arange(6)).reshape(-1)
            A = pc.dense(D)[np.ix_(rows, rows)]
            ref = np.linalg.solve(A, rhs[free].reshape(-1))
            np.testing.assert_allclose(x[free].reshape(-1), ref, rtol=0,
                                       atol=1e-9 * np.abs(ref).max())
            np.testing.assert_array_equal(x[fixed], 0.0)
        # the partial path was taken: most updates re-factorised a part only
        assert np.median(partial_rows) < 0.6


def test_pose_wildfire_stops_early_and_stays_close():
    """With a back-substitution threshold the solve touches fewer rows and its solution
    differs from the exact one by little (in sigma units of the poses' rays)."""
    pb = _banded_problem(n_poses=40, seed=6)
    ba, _ = _incremental(pb, SolverOptions(profile_chunk=4, pose_wildfire_threshold=1e-3),
                         flush=0)
    ex = ba._solve_poses(exact=True)
    # one new factor at the last keyframe: a small change at the end of the system
    f = ba.factors
    j = int(np.flatnonzero(f.kf[:f.n] == ba.num_poses - 1)[0])
    ba.add_factors(f.kf[j:j + 1], f.cam[j:j + 1], f.pt[j:j + 1], f.ray[j:j + 1], SIGMA)
    ba.update()
    approx = ba.poses.dp[:ba.num_poses].copy()
    exact = ba._solve_poses(exact=True)
    assert ba._sys.last_backsub_rows == ba.num_poses
    p = ba.poses
    dd = approx - exact                 # RMS shift of each pose's rays in sigma units
    d = np.sqrt(np.einsum("ni,nij,nj->n", dd, p.H[:p.n], dd) / np.maximum(p.nf[:p.n], 1))
    assert d.max() < 5e-3, d.max()
    assert not np.allclose(ex, exact, rtol=0, atol=1e-12)


def _random_solves(pc, rng, steps: int):
    """`steps` random profile updates (`_random_profile_step`), each with the inputs of a solve:
    yields (step, D (n, 6, 6), fixed (n,), rhs (n, 6)), row 0 fixed, new rows' terms random."""
    D, fixed, rhs = np.zeros((0, 6, 6)), np.zeros(0, bool), np.zeros((0, 6))
    for step in range(steps):
        _random_profile_step(pc, rng, 40, 5)
        while len(D) < pc.n:
            M = rng.normal(size=(6, 6))
            D = np.concatenate([D, (M @ M.T + 6 * np.eye(6))[None]])
            fixed = np.r_[fixed, False]
            rhs = np.concatenate([rhs, rng.normal(size=(1, 6))])
        rhs[-int(rng.integers(1, 8)):] += rng.normal(size=6)
        fixed[0] = True
        yield step, D, fixed, rhs


def _random_profile_solves(seed0: int, seeds: int, steps: int, max_chunk: int = 6):
    """`_random_solves` on `seeds` fresh profiles (rng seed `seed0 + i`, chunk 2..max_chunk-1,
    3 rows to start): yields (seed, pc, rng, step, D, fixed, rhs)."""
    from mvba.ba.profile import ProfileCholesky

    for seed in range(seeds):
        rng = np.random.default_rng(seed0 + seed)
        pc = ProfileCholesky(chunk=int(rng.integers(2, max_chunk)))
        pc.grow(3)
        for step, D, fixed, rhs in _random_solves(pc, rng, steps):
            yield seed, pc, rng, step, D, fixed, rhs


def _dense_reference(pc, D, fixed, rhs):
    """The free rows, their scalar indices, the dense matrix A over them and A^-1 rhs."""
    free = np.flatnonzero(~fixed)
    rows = (6 * free[:, None] + np.arange(6)).reshape(-1)
    A = pc.dense(D)[np.ix_(rows, rows)]
    return free, rows, A, np.linalg.solve(A, rhs[free].reshape(-1))


def test_stale_factor_pcg_equals_dense_and_keeps_the_factor_consistent():
    """Forced stale-factor solves (only the trailing rows re-factorised, CG preconditioned
    with the partly stale factor) reach the dense solution to their tolerance after random
    update sequences (information added to old rows: the shifted-preconditioner path); a
    direct solve after them re-factorises the stale rows and equals a full factorisation."""
    from mvba.ba.blas import blas_threads
    from mvba.ba.profile import StaleFactorPCG

    pcg = StaleFactorPCG(tolerance=1e-9, max_iterations=200, cost_ratio=0.0, block_cost=0.5)
    used = 0
    with blas_threads(1):
        for seed, pc, _, step, D, fixed, rhs in _random_profile_solves(10, 3, 50):
            n = pc.n
            direct = step % 7 == 6
            x = pc.solve(D, rhs, fixed, pcg=None if direct else pcg)
            used += pc.last_pcg_iterations > 0
            free, rows, A, ref = _dense_reference(pc, D, fixed, rhs)
            e = x[free].reshape(-1) - ref
            # the stopping test r^T M^-1 r estimates e^T A e up to the spread of M^-1 A
            assert np.sqrt(e @ A @ e) <= 1e-8, (seed, step)
            np.testing.assert_array_equal(x[fixed], 0.0)
            if direct:      # the stale rows were re-factorised: L is a full factorisation
                np.testing.assert_allclose(x[free].reshape(-1), ref, rtol=0,
                                           atol=1e-9 * np.abs(ref).max())
                Lref = np.linalg.cholesky(A)
                L = pc._gather(pc.L, 0, n, 0, None)[np.ix_(rows, rows)]
                np.testing.assert_allclose(L, Lref, rtol=0, atol=1e-9 * np.abs(Lref).max())
    assert used >= 60           # the stale path was taken in most of the 150 solves


def test_single_precision_refresh_is_a_preconditioner_only():
    """The refresh after a slow stale-factor solve re-factorises every stale row in float32
    (and every stale-factor solve its trailing rows, `single_tail`) and solves by CG with that
    factor: a few iterations to the dense solution; the rows are marked inexact
    (`single_from`) with their float32 copies cached beside the float64 ones, so the next
    direct solve recomputes them whole and equals a full float64 factorisation (1e-9). With
    `single_refresh` and `single_tail` off the refresh is that direct solve."""
    from mvba.ba.blas import blas_threads
    from mvba.ba.profile import StaleFactorPCG

    refreshes = {True: 0, False: 0}
    with blas_threads(1):
        for single in (True, False):
            pcg = StaleFactorPCG(tolerance=1e-9, max_iterations=200, cost_ratio=0.0,
                                 block_cost=0.5, refresh_iterations=4, single_refresh=single,
                                 single_tail=single)
            for seed, pc, _, step, D, fixed, rhs in _random_profile_solves(20, 3, 40):
                n = pc.n
                direct = step % 9 == 8
                refresh = pc.refresh and not direct and pc.dirty < n
                x = pc.solve(D, rhs, fixed, pcg=None if direct else pcg)
                free, rows, A, ref = _dense_reference(pc, D, fixed, rhs)
                e = x[free].reshape(-1) - ref
                assert np.sqrt(e @ A @ e) <= 1e-8, (single, seed, step)
                if refresh:
                    refreshes[single] += 1
                    if single:
                        assert 0 < pc.last_pcg_iterations <= 6, pc.last_pcg_iterations
                        # every stale row refreshed (none left stale), those rows inexact
                        assert pc.dirty == n and pc.single_from is not None \
                            and pc.single_from < n
                        for b, d32 in pc._chunk_L32.items():
                            got = pc._cached_chunk(b)
                            if got is not None:
                                np.testing.assert_array_equal(d32, got[2].astype(np.float32))
                    else:
                        assert pc.last_pcg_iterations == 0 and pc.single_from is None
                if direct:
                    assert pc.single_from is None
                    np.testing.assert_allclose(x[free].reshape(-1), ref, rtol=0,
                                               atol=1e-9 * np.abs(ref).max())
                    L = pc._gather(pc.L, 0, n, 0, None)[np.ix_(rows, rows)]
                    Lref = np.linalg.cholesky(A)
                    np.testing.assert_allclose(L, Lref, rtol=0,
                                               atol=1e-9 * np.abs(Lref).max())
    assert refreshes[True] >= 10 and refreshes[False] >= 10, refreshes


def test_pcg_matrix_chunks_follow_every_change_of_the_matrix():
    """The PCG keeps its dense matrix chunks between solves (`_matrix_chunk`): after random
    changes of W (new rows, blocks, grown envelopes), of the diagonal terms D of old rows and
    of the fixed rows, every forced stale-factor solve still reaches the dense solution, and
    unchanged chunks were reused (the same arrays) in most solves."""
    from mvba.ba.blas import blas_threads
    from mvba.ba.profile import StaleFactorPCG

    pcg = StaleFactorPCG(tolerance=1e-10, max_iterations=300, cost_ratio=0.0, block_cost=0.5)
    reused = changed = 0
    with blas_threads(1):
        for seed, pc, rng, step, D, fixed, rhs in _random_profile_solves(40, 3, 60, 5):
            what = rng.random()
            if what < 0.3 and pc.n > 4:          # D of an old row
                k = int(rng.integers(1, pc.n - 2))
                M = rng.normal(size=(6, 6))
                D[k] = M @ M.T + 6 * np.eye(6)
                changed += 1
            elif what < 0.4 and pc.n > 4:        # a row fixed or released
                k = int(rng.integers(1, pc.n))
                fixed[k] = not fixed[k]
                changed += 1
            before = {a: v[4] for a, v in pc._chunk_A.items()}
            x = pc.solve(D, rhs, fixed, pcg=pcg)
            reused += sum(pc._chunk_A.get(a, (None,) * 6)[4] is v
                          for a, v in before.items())
            # only aligned chunks are kept: those are the ones a change of W drops
            assert all(a % pc.chunk == 0 for a in pc._chunk_A)
            free, rows, A, ref = _dense_reference(pc, D, fixed, rhs)
            e = x[free].reshape(-1) - ref
            assert np.sqrt(e @ A @ e) <= 1e-9, (seed, step)
            np.testing.assert_array_equal(x[fixed], 0.0)
    assert changed >= 40 and reused >= 100, (changed, reused)


def test_stale_factor_pcg_in_the_solver_stays_at_the_direct_solution(monkeypatch):
    """The incremental solver with its stale-factor PCG chosen wherever possible (cost model
    forced: `cost_ratio` 0, `block_cost` 5) on a revisiting banded problem: CG converges in
    most updates (a few fall back to the direct solve), and the estimates after the finishing
    flush stay within 1 % of the poses' sigma of the solver that always re-factorises; the
    batch from either state reaches the same optimum (1e-7 of the sigma)."""
    import functools

    import mvba.ba.solver as solver_module
    from mvba.ba.blas import blas_threads
    from mvba.ba.profile import StaleFactorPCG

    pb = _banded_problem(outlier_frac=0.03, revisit=True)
    with blas_threads(1):
        direct, _ = _incremental(pb, SolverOptions(profile_chunk=4, pcg_tolerance=0.0))
        monkeypatch.setattr(solver_module, "StaleFactorPCG", functools.partial(
            StaleFactorPCG, cost_ratio=0.0, block_cost=5.0))
        stale, _ = _incremental(pb, SolverOptions(profile_chunk=4))
    iterations = np.array([h.pcg_iterations for h in stale.history])
    limit = StaleFactorPCG().max_iterations
    assert np.count_nonzero((iterations > 0) & (iterations < limit)) >= 20
    assert not any(h.pcg_iterations for h in direct.history)
    cov, _ = direct.covariances()
    var = np.einsum("kii->ki", cov)[1:]
    sigma_m = float(np.median(np.sqrt(var[:, 3:].sum(axis=1))))
    sigma_gon = float(np.median(np.sqrt(var[:, :3].sum(axis=1)))) * 200 / math.pi
    dpos, dang = _deviation_from(stale, direct)
    assert dpos <= 0.01 * sigma_m and dang <= 0.01 * sigma_gon, (dpos, dang, sigma_m, sigma_gon)
    a, b = stale.copy(), direct.copy()
    a.solve_batch()
    b.solve_batch()
    dpos, dang = _deviation_from(a, b)
    assert dpos <= 1e-7 * sigma_m and dang <= 1e-7 * sigma_gon, (dpos, dang)


def test_covariances_with_only_the_gauge_pose():
    """A map of one keyframe (every pose fixed, as in a short sequence with a single keyframe):
    `covariances` gives zero pose covariance and the points' own blocks, equal to the dense
    inverse of their normal matrix (it failed: the envelope inverse was never computed)."""
    pb = _problem(seed=6, n_poses=1, n_points=120)
    ba, _ = _incremental(pb)
    pose_cov, point_cov = ba.covariances()
    np.testing.assert_array_equal(pose_cov, 0.0)
    f, q = ba.factors, ba.points
    act = np.flatnonzero(f.in_schur[:f.n])
    good = np.flatnonzero(q.active[:q.n])
    assert len(good) > 20
    for i in good[:30]:
        rows = act[f.pt[act] == i]
        H = sum(f.w[j] * f.Al[j].T @ f.Al[j] for j in rows)
        np.testing.assert_allclose(point_cov[i], np.linalg.inv(H), rtol=1e-6)


def _common_motion(ba, omega, v):
    """Deltas (dp (K, 6), dl (P, 3)) that move every pose and point by one rigid world motion
    G = exp([omega, v]): rig_from_world T_k -> T_k G^-1, points X -> G X."""
    from mvba.geometry import se3_log

    GR, Gt = se3_exp(np.r_[omega, v])
    p, q = ba.poses, ba.points
    K, P = p.n, q.n
    R, t = p.R[:K], p.t[:K]
    # exp(dp_k) = T_k G^-1 T_k^-1
    GiR, Git = GR.T, -GR.T @ Gt
    MR = R @ GiR @ np.swapaxes(R, 1, 2)
    Mt = (R @ Git) + t - (MR @ t[:, :, None])[:, :, 0]
    dp = se3_log(MR, Mt)
    X, A = q.X[:P], q.A[:P]
    Xw0 = X[:, :3] + A * X[:, 3:]
    Xl_new = np.concatenate([Xw0 @ GR.T + X[:, 3:] * (Gt - A), X[:, 3:]], axis=1)
    dl = (np.swapaxes(null_space(X), 1, 2) @ Xl_new[:, :, None])[:, :, 0] \
        / np.sum(X * Xl_new, axis=1)[:, None]
    return dp, dl


def test_common_motion_keeps_the_linearisation_and_the_relative_test_skips_it():
    """A rigid motion of all poses and points together (what a segment far from the gauge
    does when the chain flexes) leaves every ray residual unchanged, and the cached linear
    model predicts so (residual change ~0 to second order): the "relative" re-linearisation
    test re-linearises nothing, while the absolute (iSAM2) test re-linearises every pose."""
    def rms_shift(d, H, n):                            # the rays' RMS shift in sigma units
        return np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", d, H, d), 0) / np.maximum(n, 1))

    pb = _banded_problem(n_poses=20, n_points=400, seed=8)
    ba, _ = _incremental(pb, SolverOptions(relin_test="relative"))
    ba.solve_batch()                                   # delta 0, all linearised at theta
    cost0 = ba.cost()
    dp, dl = _common_motion(ba, np.array([1e-3, -0.7e-3, 1.4e-3]),
                            np.array([0.014, -0.007, 0.01]))
    p, q, f = ba.poses, ba.points, ba.factors
    K, P = p.n, q.n
    p.dp[:K], q.dl[:P] = dp, dl
    # the nonlinear problem does not see the motion (the factors see poses relative to points)
    assert abs(ba.cost() - cost0) < 1e-10 * cost0
    free = np.flatnonzero(~p.fixed[:K])
    ap = rms_shift(dp, p.H[:K], p.nf[:K])[free]
    al = rms_shift(dl, q.H[:P], q.nf[:P])[q.active[:P]]
    lim = ba.opt.relin_absolute_limit
    thr = ba.opt.relin_threshold
    assert ap.min() > thr and ap.max() < lim, (ap.min(), ap.max())   # over the threshold
    assert np.median(al) > 2 * thr and al.max() < lim, (np.median(al), al.max())
    # the linear model at theta predicts the (unchanged) residuals to << the threshold
    rel_p = ba._relative_shift(ba._by_pose.of(free), f.kf, free)
    pts = np.flatnonzero(q.active[:P])
    rel_l = ba._relative_shift(ba._by_point.of(pts), f.pt, pts)
    assert rel_p.max() < 0.02 and rel_l.max() < 0.02, (rel_p.max(), rel_l.max())
    absolute = ba.copy()
    absolute.opt = SolverOptions(relin_test="absolute")
    for s in (ba, absolute):
        s._dl_changed = [np.arange(P)]
    rp, rl = ba._relin_variables()
    assert len(rp) == 0 and len(rl) == 0
    rp, rl = absolute._relin_variables()
    assert len(rp) == len(free) and len(rl) > 0.5 * len(pts)


def test_relative_relinearisation_close_to_batch():
    """The incremental solution with the relative re-linearisation test equals the batch
    within the same windows as the absolute (iSAM2) test, with no more re-linearisation."""
    pb = _banded_problem(n_poses=36, seed=9)
    out = {}
    for mode in ("absolute", "relative"):
        ba, _ = _incremental(pb, SolverOptions(relin_test=mode, relin_skip=1))
        b = ba.copy()
        assert b.solve_batch().converged
        dpos, dang = _deviation_from(ba, b)
        assert dpos < 1e-3 and dang < 1e-2, (mode, dpos, dang)
        out[mode] = sum(s.relinearized_variables for s in ba.history)
    assert out["relative"] <= out["absolute"], out


def test_position_prior_jacobian_and_a_georeferenced_solve():
    """GNSS-like position priors on the antenna of every pose: (1) the prior's Jacobian (left
    perturbation [omega, v] of rig_from_world) equals central differences; (2) after
    `transform_world` into another frame (pose 0 freed) the cost is unchanged and the
    estimates are the old ones moved rigidly; (3) with priors of the true antenna path in that
    frame (2 / 2 / 4 cm noise, 4.9 cm 3D) the incremental and batch solutions land within
    2.5 cm RMS of the truth there without any alignment, the profile solve equals the dense
    one with the priors, and a gross prior (5 m off) is down-weighted by the Huber kernel
    (effect below 1 cm)."""
    from mvba.geometry import so3_exp

    pb = _banded_problem(n_poses=24, n_points=500, seed=11)
    ba, _ = _incremental(pb, SolverOptions(relin_skip=1, relin_test="absolute"))
    a = np.array([0.05, -0.02, 0.15])
    # (1) Jacobian
    R0, t0 = ba.pose_estimates()
    ba.add_position_priors(np.arange(3), a, np.zeros((3, 3)), np.tile(np.eye(3) / 0.02, (3, 1, 1)))
    k, r, J, _ = ba._position_prior_terms(R0, t0)
    for m in range(3):
        for c in range(6):
            e = np.zeros(6)
            e[c] = 1e-6
            dR, dt = se3_exp(e)
            Rp, tp = R0.copy(), t0.copy()
            Rp[k[m]], tp[k[m]] = dR @ R0[k[m]], dR @ t0[k[m]] + dt
            dR, dt = se3_exp(-e)
            Rm, tm = R0.copy(), t0.copy()
            Rm[k[m]], tm[k[m]] = dR @ R0[k[m]], dR @ t0[k[m]] + dt
            fd = (ba._position_prior_terms(Rp, tp)[1][m] - ba._position_prior_terms(Rm, tm)[1][m])
            np.testing.assert_allclose(fd / 2e-6, J[m, :, c], rtol=1e-6, atol=1e-6)
    # (2) a rigid move of the world
    Rn, tn = so3_exp(np.array([0.3, -0.2, 1.1])), np.array([12.0, -4.0, 3.0])
    ba._position_priors = None                                 # the Jacobian check's priors
    cost0 = ba.cost()
    ba.transform_world(Rn, tn)
    assert abs(ba.cost() - cost0) < 1e-9 * cost0
    R1, t1 = ba.pose_estimates()
    np.testing.assert_allclose(R1, R0 @ Rn.T, atol=1e-12)
    np.testing.assert_allclose(t1, t0 - np.einsum("kab,b->ka", R1, tn), atol=1e-9)
    assert not ba.poses.fixed[:ba.num_poses].any()
    # (3) priors of the true antenna path in the new frame
    Rt = pb["R"] @ Rn.T
    tt = pb["t"] - np.einsum("kab,b->ka", Rt, tn)
    truth = np.einsum("kba,kb->ka", Rt, a - tt)
    rng = np.random.default_rng(2)
    sig = np.array([0.02, 0.02, 0.04])
    fixes = truth + rng.normal(size=truth.shape) * sig
    fixes[7] += np.array([3.0, -4.0, 0.0])                     # one gross error
    K = ba.num_poses
    ba.add_position_priors(np.arange(K), a, fixes, np.tile(np.diag(1 / sig), (K, 1, 1)))
    _assert_sparse_equals_dense(ba)
    for _ in range(4):
        ba.update(relinearize=True)   # iterate (each update a check)
    bb = ba.copy()
    bb.solve_batch()
    for sol in (ba, bb):
        R, t = sol.pose_estimates()
        c = -np.einsum("kba,kb->ka", R, t)
        c_true = -np.einsum("kba,kb->ka", Rt, tt)
        err = np.linalg.norm(c - c_true, axis=1)
        # the fixes' own 3D noise is 4.9 cm RMS: the rays average it down
        assert err.max() < 0.04, err.max()
        assert np.sqrt(np.mean(err ** 2)) < 0.025
    # the gross prior: its pose within 1 cm of the solve without it
    cc = ba.copy()
    cc._position_priors = None
    cc.add_position_priors(np.delete(np.arange(K), 7), a, np.delete(fixes, 7, axis=0),
                           np.tile(np.diag(1 / sig), (K - 1, 1, 1)))
    cc.solve_batch()
    (Ra, ta), (Rb, tb) = bb.pose_estimates(), cc.pose_estimates()
    d = np.linalg.norm(np.einsum("kba,kb->ka", Ra, ta) - np.einsum("kba,kb->ka", Rb, tb), axis=1)
    assert d.max() < 0.01, d.max()


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e ** 2)))


def _rotation_errors_deg(R, R_true):
    """(K,) angles (deg) between rotation stacks."""
    return np.degrees(rotation_angle(R @ np.swapaxes(R_true, 1, 2)))


def test_attitude_prior_jacobian_and_an_oriented_solve():
    """INS-like attitude priors: (1) the prior's Jacobian (left perturbation of rig_from_world)
    equals central differences at residuals up to 0.3 rad (where Jl^-1 matters); (2) moved
    into another world frame (pose 0 freed) with position priors on the antenna and attitude
    priors of 0.05 deg per axis, the profile solve equals the dense one and every pose's
    orientation lands closer to the truth than with the position priors alone; (3) a gross
    attitude (5 deg off) is down-weighted by the Huber kernel: the poses move < 0.005 deg."""
    from mvba.geometry import so3_exp

    pb = _banded_problem(n_poses=24, n_points=500, seed=11)
    ba, _ = _incremental(pb)
    rng = np.random.default_rng(4)
    # (1) Jacobian at residuals up to 0.3 rad
    R0, t0 = ba.pose_estimates()
    obs = np.swapaxes(R0[:3], 1, 2) @ so3_exp(rng.uniform(-0.17, 0.17, (3, 3)))
    W = np.stack([np.diag(rng.uniform(50, 200, 3)) for _ in range(3)])
    ba.add_attitude_priors(np.arange(3), obs, W)
    k, r, J, _ = ba._attitude_prior_terms(R0)
    assert np.abs(J[:, :, 3:]).max() == 0
    for m in range(3):
        for c in range(3):
            e = np.zeros(3)
            e[c] = 1e-6
            Rp, Rm = R0.copy(), R0.copy()
            Rp[k[m]], Rm[k[m]] = so3_exp(e) @ R0[k[m]], so3_exp(-e) @ R0[k[m]]
            fd = ba._attitude_prior_terms(Rp)[1][m] - ba._attitude_prior_terms(Rm)[1][m]
            np.testing.assert_allclose(fd / 2e-6, J[m, :, c], rtol=1e-6, atol=1e-5)
    ba._attitude_priors = None
    # (2) in a new world frame: position priors alone, then with attitude priors
    Rn, tn = so3_exp(np.array([0.3, -0.2, 1.1])), np.array([12.0, -4.0, 3.0])
    ba.transform_world(Rn, tn)
    Rt = pb["R"] @ Rn.T
    tt = pb["t"] - np.einsum("kab,b->ka", Rt, tn)
    a = np.array([0.05, -0.02, 0.15])
    K = ba.num_poses
    sig = np.array([0.02, 0.02, 0.04])
    fixes = np.einsum("kba,kb->ka", Rt, a - tt) + rng.normal(size=(K, 3)) * sig
    ba.add_position_priors(np.arange(K), a, fixes, np.tile(np.diag(1 / sig), (K, 1, 1)))
    pos_only = ba.copy()
    pos_only.solve_batch()
    s_att = np.radians(0.05)
    ins = np.swapaxes(Rt, 1, 2) @ so3_exp(rng.normal(0, s_att, (K, 3)))
    ba.add_attitude_priors(np.arange(K), ins, np.tile(np.eye(3) / s_att, (K, 1, 1)))
    _assert_sparse_equals_dense(ba)
    for _ in range(4):
        ba.update()
    with_att = ba.copy()
    with_att.solve_batch()
    e_pos = _rotation_errors_deg(pos_only.pose_estimates()[0], Rt)
    e_ins = _rotation_errors_deg(np.swapaxes(ins, 1, 2), Rt)
    assert _rms(e_pos) > 0.5                 # the roll about the straight path: barely fixed
    for sol in (ba, with_att):
        e_att = _rotation_errors_deg(sol.pose_estimates()[0], Rt)
        # better than the INS alone (0.087 deg RMS) and than the positions alone
        assert _rms(e_att) < 0.7 * _rms(e_ins) and e_att.max() < 0.1, (_rms(e_att), _rms(e_ins))
    # (3) one gross attitude: bounded influence (vs the same prior with a squared loss)
    gross = ins.copy()
    gross[5] = gross[5] @ so3_exp(np.radians([5.0, 0.0, 0.0]))
    moved = {}
    for huber_k in (3.0, 1e9):
        cc = with_att.copy()
        cc._attitude_priors = None
        cc.add_attitude_priors(np.arange(K), gross, np.tile(np.eye(3) / s_att, (K, 1, 1)),
                               huber_k)
        cc.solve_batch()
        moved[huber_k] = _rotation_errors_deg(cc.pose_estimates()[0],
                                              with_att.pose_estimates()[0]).max()
    assert moved[3.0] < 0.05 * moved[1e9] and moved[3.0] < 0.03, moved


@pytest.mark.parametrize("skip,budget,spread", [(4, 0, 0), (4, 400, 0), (1, 400, 0),
                                               (4, 0, 1500)])
def test_relin_skip_and_budget_close_to_batch(skip, budget, spread):
    """iSAM2's relinearizeSkip (the check at every `skip`-th update; the point wildfire before
    it; in between only the variables of the update's new factors and second looks) and a
    per-update budget of re-linearised factors: the check runs exactly when
    scheduled or when the budget left variables over; after the finishing (forced) updates
    the incremental solution equals the batch within 1 mm / 0.01 gon and the points' deltas
    equal a full back-substitution to 0.3 sigma (stale by more before it)."""
    pb = _banded_problem(n_poses=36, seed=9)
    keep = pb["kf"] < 34                       # the last update (34) is not a check (36)
    pb = dict(pb, R=pb["R"][:34], t=pb["t"][:34],
              **{k: pb[k][keep] for k in ("kf", "cam", "pt", "rays", "bad")})
    ba, _ = _incremental(pb, SolverOptions(relin_skip=skip, relin_budget=budget,
                                           relin_spread=spread), flush=0)
    h = ba.history
    for i, s in enumerate(h):
        due = (i + 1) % skip == 0 or (budget > 0 and i > 0 and h[i - 1].deferred_variables > 0)
        assert s.relin_checked == due, i
    if budget or spread:
        assert any(s.deferred_variables for s in h)
    stale = _point_staleness(ba)
    for _ in range(6):
        if ba.update(relinearize=True).relinearized_variables == 0:
            break
    after = _point_staleness(ba)
    assert after < 0.3, after                  # the wildfire rule's lag (0.06-0.22 measured)
    if skip > 1:
        assert stale > max(0.2, 2 * after), (stale, after)
    b = ba.copy()
    assert b.solve_batch().converged
    dpos, dang = _deviation_from(ba, b)
    assert dpos < 1e-3 and dang < 1e-2, (dpos, dang)


@pytest.mark.parametrize("budget", [1, 2000, 6000, 10**9])
def test_relin_spread_batches_partition_the_check(budget):
    """`relin_spread`: a check's selection (poses and points to re-linearise) is cut into
    batches of contiguous keyframes, newest first, more of them for a smaller work budget;
    together they are exactly the selection without spreading, and the following
    updates re-linearise them one batch each (the queue empties; at most
    `relin_spread_updates` of them) while the solution stays the dense solve's."""
    pb = _banded_problem(n_poses=30, seed=4)
    ba, _ = _incremental(pb, SolverOptions(relin_skip=1), flush=0)
    rng = np.random.default_rng(2)
    K = ba.num_poses
    ba.poses.dp[1:K] += rng.normal(0, 3e-3, (K - 1, 6))          # a burst due everywhere
    ba._back_substitute(np.arange(ba.num_points))
    ref = ba.copy()
    rp, rl = ref._relin_variables(0)
    assert len(rp) > 5 and len(rl) > 50
    b = ba.copy()
    p0, l0 = b._spread(*b._relin_variables(0), budget)
    batches = [(p0, l0)] + list(b._relin_queue)
    allp = np.concatenate([x for x, _ in batches])
    alll = np.concatenate([x for _, x in batches])
    np.testing.assert_array_equal(np.sort(allp), rp)             # a partition of the selection
    np.testing.assert_array_equal(np.sort(alll), rl)
    f = b.factors
    ranges = []
    for bp, bl in batches:
        keys = np.r_[bp, [f.kf[b._by_point.of(np.array([i]))].max() for i in bl]]
        ranges.append((keys.max(), keys.min()))
    for (_, lo0), (hi1, _) in zip(ranges[:-1], ranges[1:]):
        assert lo0 > hi1                                          # contiguous, newest first
    if budget >= 10**9:
        assert len(batches) == 1
    if budget <= 2000:
        assert len(batches) > 3
    assert b._deferred == len(allp) + len(alll) - len(p0) - len(l0)
    n_queue = len(b._relin_queue)
    capped = b.copy()
    b.opt.relin_spread_updates = n_queue
    for i in range(n_queue):
        b.update(relinearize=False)
        assert len(b._relin_queue) == n_queue - 1 - i
        _assert_sparse_equals_dense(b)
    capped.opt.relin_spread_updates = 1            # at most one batch until the next check
    for _ in range(2):
        capped.update(relinearize=False)
    assert len(capped._relin_queue) == max(0, n_queue - 1)
    # a check with a non-empty queue tests the queued points again
    c = ba.copy()
    c._spread(*c._relin_variables(0), 1)
    queued = np.concatenate([x for _, x in c._relin_queue])
    assert len(queued)
    _, again = c._relin_variables(0)            # nothing else changed: exactly the queued ones
    np.testing.assert_array_equal(again, np.sort(queued))
    assert not c._relin_queue


def _point_staleness(ba) -> float:
    """Max over active points of the RMS ray shift (sigma) between their current delta and
    the one a full back-substitution from the current pose updates gives."""
    q = ba.points
    c = ba.copy()
    c._back_substitute(np.arange(q.n))
    d = c.points.dl[:q.n] - q.dl[:q.n]
    a = q.active[:q.n]
    return float(np.sqrt(np.einsum("ni,nij,nj->n", d, q.H[:q.n], d)[a]
                         / np.maximum(q.nf[:q.n][a], 1)).max())


# ------------------------------------------------------------------ weak and empty poses
def test_indefinite_chunk_is_solved_with_the_smallest_sufficient_shift():
    """A chunk of the reduced system that is indefinite beyond the tiny Levenberg damping (as
    measured at 3,432 keyframes: smallest eigenvalue -0.21 at a mean diagonal of 1.2e6, where
    1e-9 x the mean diagonal did not help and the solve raised) is factorised with a shift past
    its smallest eigenvalue: the solve returns finite values and counts the shifted chunk; a
    positive definite system is solved exactly with no shift."""
    from mvba.ba.profile import ProfileCholesky

    rng = np.random.default_rng(4)
    n = 5
    M = rng.normal(size=(6 * n, 6 * n))
    A = M @ M.T * 1e6 / (6 * n)
    w, V = np.linalg.eigh(A)
    rhs = rng.normal(size=(n, 6))
    for lam_min, shifted in ((1e3, 0), (-0.21, 1)):
        w2 = w.copy()
        w2[0] = lam_min
        A2 = (V * w2) @ V.T
        pc = ProfileCholesky(chunk=8)
        pc.grow(n)
        blocks = A2.reshape(n, 6, n, 6).transpose(0, 2, 1, 3)
        ii, jj = np.tril_indices(n)
        off = ii != jj
        pc.add_blocks(ii[off], jj[off], -blocks[ii[off], jj[off]])   # W = -A off the diagonal
        D = blocks[np.arange(n), np.arange(n)]
        x = pc.solve(D, rhs, np.zeros(n, bool))
        assert pc.last_shifted_chunks == shifted
        assert np.all(np.isfinite(x))
        if not shifted:
            np.testing.assert_allclose(x.reshape(-1), np.linalg.solve(A2, rhs.reshape(-1)),
                                       rtol=1e-9, atol=1e-12)
        else:   # the shift is bounded: 1.5 |lambda_min| + 1e-9 mean diagonal
            L = pc._dense_L(0, n, 0)
            d = np.diag(L @ L.T - A2)
            assert np.allclose(d, d[0]) and 0 < d[0] <= 1.5 * 0.21 + 1e-9 * np.diag(A2).mean()


def test_pose_without_information_gets_no_step():
    """A keyframe whose rays are all garbage loses them all to the robust rejection; from then
    on it has no information and is held (step 0), whatever round-off its sums keep (measured
    at 3,432 keyframes: |H| 9e-9 with no ray left; injected here, the old solve turned the
    pose by ~1 rad), and the other poses keep the accuracy of the clean problem."""
    pb = _problem(seed=5)
    rng = np.random.default_rng(3)
    g = pb["kf"] == 5
    r = rng.normal(size=(int(g.sum()), 3))
    pb["rays"][g] = r / np.linalg.norm(r, axis=1)[:, None]
    ba, _ = _incremental(pb)
    f, p = ba.factors, ba.poses
    assert not ba.factor_active()[f.kf[:f.n] == 5].any() and p.nf[5] == 0
    p.H[5] += 1e-9 * np.eye(6)          # the round-off a long run leaves in emptied sums
    p.g[5] += 1e-6
    R0, t0 = ba.pose_estimates()
    st = ba.update(relinearize=True)
    R1, t1 = ba.pose_estimates()
    assert st.held_poses == 1
    np.testing.assert_array_equal(R1[5], R0[5])
    np.testing.assert_array_equal(t1[5], t0[5])
    e = np.linalg.norm(_centres(R1, t1) - _centres(pb["R"], pb["t"]), axis=1)
    clean, _ = _incremental(_problem(seed=5))
    ec = np.linalg.norm(_centres(*clean.pose_estimates()) - _centres(pb["R"], pb["t"]), axis=1)
    others = np.arange(len(e)) != 5
    assert e[others].max() <= 1.2 * ec[others].max() + 1e-3


def test_add_dense_equals_add_blocks_of_the_gathered_blocks():
    """`ProfileCholesky.add_dense` (one slice add per run of consecutive keyframes) leaves W
    and the envelope bit-identical to `add_blocks` of the blocks `_lower_blocks` gathers, for
    random key sets with gaps, random spanned pairs, envelopes that must grow, a fixed row,
    and a Fortran-ordered matrix whose upper triangle holds junk (as dsyrk leaves it)."""
    import copy

    from mvba.ba.profile import ProfileCholesky
    from mvba.ba.solver import _lower_blocks

    rng = np.random.default_rng(11)
    for _ in range(30):
        n_rows = int(rng.integers(5, 60))
        base = ProfileCholesky(chunk=8)
        base.grow(n_rows)
        band = rng.integers(0, 6, n_rows)
        i0 = np.arange(n_rows)
        j0 = np.maximum(i0 - band, 0)
        base.add_blocks(i0, j0, rng.normal(size=(n_rows, 6, 6)))
        base.fixed[rng.integers(0, n_rows)] = True
        base.dirty = n_rows
        keys = np.sort(rng.choice(n_rows, size=int(rng.integers(1, n_rows + 1)), replace=False))
        n = len(keys)
        pairs = rng.random((n, n)) < rng.uniform(0.2, 1.0)
        np.fill_diagonal(pairs, rng.random(n) < 0.8)
        A = np.asfortranarray(rng.normal(size=(6 * n, 6 * n)))
        A_sym = np.tril(A) + np.tril(A, -1).T          # what the lower triangle means
        A[np.triu_indices(6 * n, 1)] = rng.normal(size=(6 * n) * (6 * n - 1) // 2) * 1e3
        one, two = copy.deepcopy(base), copy.deepcopy(base)
        ii, jj = np.nonzero(np.tril(pairs))
        one.add_blocks(keys[ii], keys[jj], _lower_blocks(A, n, ii, jj))
        two.add_dense(keys, pairs, A)
        assert np.array_equal(one.first, two.first) and one.dirty == two.dirty
        assert np.array_equal(one.off, two.off) and one.used == two.used
        np.testing.assert_array_equal(one.W[:one.used], two.W[:two.used])
        # and the blocks are those of the symmetric matrix A means
        ref = base.dense()
        rows = (6 * keys[:, None] + np.arange(6)).reshape(-1)
        mask = np.kron(np.tril(pairs) | np.tril(pairs).T, np.ones((6, 6), bool))
        ref[np.ix_(rows, rows)] -= np.where(mask, A_sym, 0.0)   # dense() is diag(D) - W
        np.testing.assert_allclose(two.dense(), ref, rtol=0, atol=1e-12)
