"""Points in front of the cameras have Xh >= 0 (mvba/ba/solver.py, `hold_at_infinity`, off by
default: docs/compare_batch.md 6g): a point whose step would take Xh below 0 is held on the
plane at infinity (a direction, 2 dof) while the constraint's Lagrange multiplier is positive
and freed when it turns negative.

Checked over random problems: every estimate keeps Xh >= 0 (held ones exactly 0) in the
incremental and the batch mode; the batch cost never increases; the batch ends at the KKT point
of the constrained problem (held points with multiplier >= 0, no descent left); a point handed
over at infinity whose rays show parallax is freed and ends at its true distance; the held
points' Jacobians (the S^3 tangent restricted to ``a^T dl = 0``) against central differences."""
from __future__ import annotations

import numpy as np
import pytest

from mvba.ba.solver import (RayBundleAdjuster, SolverOptions, _free_parallax,
                            _held_inverse_sqrt, _multiplier, _xh_gradient)
from mvba.estimation.residuals import ray_residuals
from mvba.geometry import from_direction, null_space
from tests.test_ba_solver import SIGMA, _centres, _incremental, _poses, _problem, _rig_arrays


@pytest.fixture(scope="module", params=[(0, 3.0), (1, 3.0), (2, 3.0), (0, 0.0), (1, 0.0)])
def solved(request):
    """A problem with 40 % of its points at infinity: the incremental and the batch solution,
    with the default release (any parallax the data ask for) and a 3-sigma threshold."""
    seed, release = request.param
    pb = _problem(seed=10 + seed, n_poses=8, n_points=220, frac_inf=0.4)
    ba, added = _incremental(pb, SolverOptions(hold_at_infinity=True,
                                               infinity_release_sigma=release))
    b = ba.copy()
    st = b.solve_batch()
    return pb, ba, b, st, added


def test_every_point_keeps_xh_nonnegative(solved):
    pb, ba, b, _, added = solved
    for s in (ba, b):
        q = s.points
        held = q.held[:q.n]
        for X in (s.point_estimates(), s.point_estimates(local=True)):
            assert np.all(X[:, 3] >= 0.0)
            assert np.all(X[held, 3] == 0.0)              # held: exactly on the plane
        assert np.all(q.X[:q.n][held, 3] == 0.0)          # ... and so is their theta
    # not vacuous: points at infinity with noise want negative parallax about half the time;
    # with the 3-sigma release nearly all stay held; finite points 4-12 m away are not held
    inf = (pb["X"][:, 3] == 0) & (added >= 0)
    held = b.points.held[added[inf]]
    if b.opt.infinity_release_sigma > 0:
        assert held.mean() > 0.9
    else:
        assert 0.2 < held.mean() < 0.8
    fin = (pb["X"][:, 3] > 0) & (added >= 0)
    assert b.points.held[added[fin]].mean() < 0.02


def test_batch_cost_never_increases_and_ends_at_the_constrained_optimum(solved):
    pb, ba, _, _, _ = solved
    b = ba.copy()
    costs = [b.cost()]
    for _ in range(6):
        st = b.solve_batch(max_iterations=1)
        assert st.final_cost <= st.initial_cost * (1 + 1e-12)
        costs.append(b.cost())
    assert np.all(np.diff(costs) <= 1e-9 * costs[0]), costs
    b.solve_batch()
    # held points at the solution: the multiplier >= 0 (release at any parallax), or the free
    # optimum's parallax within the release threshold; the Gauss-Newton step vanishes
    q = b.points
    held = np.flatnonzero(q.held[:q.n] & q.active[:q.n])
    args = (q.H[held], q.g[held], _xh_gradient(q.X[held]), np.zeros((len(held), 3)))
    assert len(held)
    k = b.opt.infinity_release_sigma
    if k > 0:
        z = _free_parallax(*args)
        assert np.all(z <= k + 1e-6) and np.any(z > 0.5)
    else:
        assert np.all(_multiplier(*args) >= -1e-6 * np.abs(q.g[held]).max())
    dp, dl = b._damped_solution(0.0)
    assert np.abs(dp).max() < 1e-7 and np.abs(dl).max() < 1e-6
    # the constrained solution costs more than the unconstrained one only by the few held dof
    assert costs[-1] >= b.cost() - 1e-9


def test_incremental_and_batch_agree_with_the_constraint(solved):
    _, ba, b, st, _ = solved
    assert st.converged
    dpos = np.linalg.norm(_centres(*ba.pose_estimates()) - _centres(*b.pose_estimates()), axis=1)
    assert dpos.max() < 1e-3
    assert b.cost() <= ba.cost() + 1e-6


def _one_point_batch(R, t, X0, seen, options):
    """A solver with fixed poses (R, t) (K, 3, 3), (K, 3) and one point started at X0 (4,),
    observed by every camera c of every pose k in the direction of ``seen(k, c)`` (a
    homogeneous world point (4,)) where that is within ~78 deg of the camera's axis; after one
    update and the batch. Returns (solver, the poses of its rays (N,))."""
    Rc, tc = _rig_arrays()
    ba = RayBundleAdjuster(Rc, tc, options)
    for k in range(len(R)):
        ba.add_pose(R[k], t[k], fixed=True)
    ba.add_points(np.asarray(X0, float)[None])
    kf, cam, rays = [], [], []
    for k in range(len(R)):
        for c in range(len(Rc)):
            Xw = seen(k, c)
            u = Rc[c] @ (R[k] @ Xw[:3] + t[k] * Xw[3]) + tc[c] * Xw[3]
            if u[2] > 0.2 * np.linalg.norm(u):
                kf.append(k), cam.append(c), rays.append(u / np.linalg.norm(u))
    assert len(kf) >= 6
    ba.add_factors(kf, cam, np.zeros(len(kf), int), np.array(rays), SIGMA)
    ba.update()
    ba.solve_batch()
    return ba, np.array(kf)


def test_a_point_handed_over_at_infinity_with_parallax_is_freed():
    """A finite point 6 m away, added as its direction [d, 0] from the first pose: its rays
    from 8 poses 1 m apart ask for a parallax of many sigma, the batch frees it and finds it."""
    R, t = _poses(8)
    P = np.array([3.0, 6.0, 1.0])
    ba, _ = _one_point_batch(R, t, from_direction(P[None])[0], lambda k, c: np.r_[P, 1.0],
                             SolverOptions(hold_at_infinity=True))
    X = ba.point_estimates()[0]
    assert not ba.points.held[0]
    np.testing.assert_allclose(X[:3] / X[3], P, atol=1e-6)


def test_a_point_beyond_infinity_is_held_and_keeps_its_direction():
    """The rays of a point at infinity made to converge *behind* it (negative parallax): the
    free optimum has Xh < 0; the solver holds it at Xh = 0 in the direction of the rays."""
    Rc, tc = _rig_arrays()
    R, t = _poses(6)
    d = R[0].T @ Rc[0].T @ np.array([0.3, 0.2, 1.0])      # about camera 0's axis
    d /= np.linalg.norm(d)
    centres = _centres(R, t)

    def diverging(k, c):                       # from a point 400 m behind the cameras
        cc = centres[k] + R[k].T @ (-Rc[c].T @ tc[c])        # camera centre, world
        return np.r_[d + cc / 400.0, 0.0]

    ba, kf = _one_point_batch(R, t, from_direction(d[None])[0], diverging,
                              SolverOptions(robust_kernel="none", hold_at_infinity=True))
    X = ba.point_estimates()[0]
    assert ba.points.held[0] and X[3] == 0.0
    # its direction: the rays' mean one (they fan out by +-0.5 deg about it)
    w = np.mean([d + c / 400.0 for c in centres[kf]], axis=0)
    w /= np.linalg.norm(w)
    assert np.degrees(np.arccos(np.clip(X[:3] @ w, -1, 1))) < 0.1
    # the free optimum lies beyond infinity (what the constraint prevents)
    free = ba.copy()
    free.points.held[0] = False
    q = free.points
    Hinv = np.linalg.inv(q.H[0])
    dl_free = -Hinv @ q.g[0]
    assert (_xh_gradient(q.X[:1])[0] @ dl_free) < 0


def test_held_point_jacobian_against_central_differences():
    """The held point's reduced coordinates u (2,) enter as dl = P u (P a basis of a^T dl = 0):
    the retraction keeps Xh = 0 exactly and the residual's Jacobian is Al P."""
    pb = _problem(seed=13, n_poses=6, n_points=150, frac_inf=0.5)
    ba, _ = _incremental(pb, SolverOptions(hold_at_infinity=True))
    b = ba.copy()
    b.solve_batch()
    q, f = b.points, b.factors
    i = int(np.flatnonzero(q.held[:q.n] & q.active[:q.n])[0])
    j = int(np.flatnonzero((f.pt[:f.n] == i) & f.active[:f.n])[0])
    X = q.X[i]
    a = _xh_gradient(X[None])
    P = null_space(a)[0]                                    # (3, 2)
    R, t = b.pose_estimates()
    k, c = f.kf[j], f.cam[j]
    tk = t[k] + R[k] @ q.A[i]

    def residual(u):
        Xn = X + null_space(X[None])[0] @ (P @ u)
        assert Xn[3] == pytest.approx(0.0, abs=1e-15)
        Xn /= np.linalg.norm(Xn)
        return ray_residuals(Xn[None], R[k][None], tk[None], b.cam_R[c][None],
                             b.cam_t[c][None], f.ray[j][None], f.sigma[j:j + 1])[0]
    h = 1e-7
    num = np.stack([(residual(h * e) - residual(-h * e)) / (2 * h) for e in np.eye(2)], axis=1)
    b._linearize(np.array([j]))
    np.testing.assert_allclose(f.Al[j] @ P, num, rtol=1e-5, atol=1e-6 * np.abs(num).max())
    # the restricted inverse: Linv^T Linv = P (P^T H P)^-1 P^T, zero along a
    H = q.H[i]
    Linv, _ = _held_inverse_sqrt(H[None], a)
    C = Linv[0].T @ Linv[0]
    np.testing.assert_allclose(C, P @ np.linalg.inv(P.T @ H @ P) @ P.T, rtol=1e-9,
                               atol=1e-12 * np.abs(C).max())
    assert np.abs(C @ a[0]).max() < 1e-9 * np.abs(C).max()


def test_off_by_default_points_stay_free_on_s3():
    """Without `hold_at_infinity` nothing is held and points at infinity may end beyond it."""
    pb = _problem(seed=10, n_poses=8, n_points=220, frac_inf=0.4)
    ba, _ = _incremental(pb)
    ba.solve_batch()
    assert not ba.points.held[:ba.points.n].any()
    assert ba.point_estimates()[:, 3].min() < 0.0
