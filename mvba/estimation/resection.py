"""Spatial resection of a multi-camera rig from rays to known homogeneous points.

Two estimators, both on the ray residual of `mvba.estimation.residuals` (angles, no x/z step;
points at infinity constrain the rotation only):

- `refine_rig_pose`: robust iterative ML-type estimation (IRLS Gauss–Newton, left perturbation of
  ``rig_from_world`` as ``Rigid3.retract``). Starts from a prior (the previous frame set's pose),
  down-weights large residuals with a robust kernel (Huber by default), eliminates observations
  whose angular error exceeds ``outlier_k`` sigma once the pose has settled, and stops when the
  update is below the tolerances (typically 2–3 iterations from the previous pose).
- `ransac_rig_pose`: generalized-P3P (`mvba.estimation.gp3p`, own minimal solver, any ray
  directions) in an MSAC loop scored by the angular error on the sphere, with the adaptive
  iteration count, followed by `refine_rig_pose` from the best hypothesis.

`resect_rig` chains them: refinement from the prior, RANSAC when there is no prior or the
refinement fails. Observations are given per ray: world point X (N, 4), observed unit ray in the
camera frame (N, 3), camera index (N,) into cam_from_rig, angular sigma (rad).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from mvba.estimation.gp3p import solve_gp3p
from mvba.estimation.residuals import angular_error, linearize_rays
from mvba.estimation.robust import msac_cost, ransac_iterations, robust_weight
from mvba.geometry.pose import Rigid3, se3_exp

__all__ = ["ResectionResult", "resect_rig", "refine_rig_pose", "refine_rig_poses",
           "ransac_rig_pose"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ResectionResult:
    """Result of a rig resection.

    rig_from_world_R (3, 3), rig_from_world_t (3,) (m): the estimate (the last iterate if not
    successful); inliers (N,) bool; iterations: Gauss–Newton iterations of the final refinement;
    sigma0: a posteriori std of unit weight sqrt(sum_inl |r|^2 / (2 n_inl - 6)) (~1 when the
    sigmas are right); success and reason ("ok" or why not); cov (6, 6): a priori covariance
    of the pose twist [omega, v] (left perturbation, rig frame; multiply by sigma0^2 for the
    empirical one); method: "irls" or "ransac+irls"; ransac_iterations: hypotheses sampled
    (0 without RANSAC).
    """
    rig_from_world_R: np.ndarray
    rig_from_world_t: np.ndarray
    inliers: np.ndarray
    iterations: int
    sigma0: float
    success: bool
    reason: str
    cov: np.ndarray = field(default_factory=lambda: np.full((6, 6), np.nan))
    method: str = "irls"
    ransac_iterations: int = 0

    @property
    def rig_from_world(self) -> Rigid3:
        """The estimate as a `Rigid3`."""
        return Rigid3.from_matrix(np.concatenate([self.rig_from_world_R,
                                                  self.rig_from_world_t[:, None]], axis=1))

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))


# --------------------------------------------------------------------------- input helpers
def _cam_arrays(cam_from_rig):
    """(C,3,3), (C,3) from a Rig, a sequence of Rigid3, or a pair of arrays."""
    if hasattr(cam_from_rig, "cam_from_rig_arrays"):
        return cam_from_rig.cam_from_rig_arrays()
    if isinstance(cam_from_rig, tuple) and len(cam_from_rig) == 2 and \
            not isinstance(cam_from_rig[0], Rigid3):
        R = np.asarray(cam_from_rig[0], dtype=np.float64).reshape(-1, 3, 3)
        t = np.asarray(cam_from_rig[1], dtype=np.float64).reshape(-1, 3)
        return R, t
    poses = list(cam_from_rig)
    if not all(isinstance(p, Rigid3) for p in poses):
        raise ValueError("cam_from_rig: expected a Rig, a sequence of Rigid3 or "
                         "(R (C,3,3), t (C,3))")
    return (np.stack([p.rotation_matrix for p in poses]), np.stack([p.translation for p in poses]))


def _pose_arrays(pose):
    if isinstance(pose, Rigid3):
        return np.array(pose.rotation_matrix), np.array(pose.translation)
    R, t = pose
    return np.asarray(R, dtype=np.float64).reshape(3, 3), np.asarray(t, dtype=np.float64).reshape(3)


def _inputs(X, rays, camera, cam_from_rig, sigma):
    X = np.asarray(X, dtype=np.float64)
    rays = np.asarray(rays, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 4 or rays.shape != (len(X), 3):
        raise ValueError(f"X must be (N, 4) and rays (N, 3), got {X.shape} and {rays.shape}")
    cam = np.asarray(camera).reshape(-1)
    if cam.shape != (len(X),) or not np.issubdtype(cam.dtype, np.integer):
        raise ValueError(f"camera must be an (N,) integer array, got {cam.dtype} {cam.shape}")
    Rc, tc = _cam_arrays(cam_from_rig)
    if len(X) and (cam.min() < 0 or cam.max() >= len(Rc)):
        raise ValueError(f"camera index out of range [0, {len(Rc)})")
    s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (len(X),)).copy()
    if not (np.all(s > 0) and np.isfinite(X).all() and np.isfinite(rays).all()):
        raise ValueError("resection: X and rays must be finite and sigma > 0")
    X = X / np.linalg.norm(X, axis=1, keepdims=True)
    X = np.where(X[:, 3:] < 0, -X, X)          # same point, Xh >= 0 (points at infinity: as given)
    rays = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    return X, rays, cam, Rc, tc, s


def _normalized_errors(X, rays, cam, Rc, tc, s, R, t):
    """Angular error / sigma (N,) for a single pose."""
    d = (Rc[cam] @ (X[:, :3] @ R.T + X[:, 3:] * t)[..., None])[..., 0] + X[:, 3:] * tc[cam]
    return angular_error(rays, d) / s


def _retract(R, t, xi):
    dR, dt = se3_exp(xi)
    return dR @ R, dR @ t + dt


# --------------------------------------------------------------------------- IRLS
def _irls(X, rays, cam, Rc, tc, s, R, t, *, kernel, kernel_k, max_iterations, outlier_k,
          update_tol, settle_q=3.0):
    """Robust phase (kernel weights) until the update is below settle_q standard deviations, then
    elimination of observations beyond outlier_k and ML (unit-weight) Gauss–Newton on the rest
    until an ML update is below update_tol standard deviations with an unchanged inlier set.
    (ML Gauss–Newton converges quadratically here: an update of 0.5 sigma is followed by one of
    ~1e-4 sigma in the tests, so the default 1.0 leaves an error far below the noise.)"""
    N = len(X)
    active = np.ones(N, bool)            # not (yet) eliminated
    Rci, tci = Rc[cam], tc[cam]
    robust_phase = kernel != "none"
    H = np.zeros((6, 6))
    for it in range(1, max_iterations + 1):
        ml_step = not robust_phase
        L = linearize_rays(X, R, t, Rci, tci, rays, s, with_point=False)
        use = active & (L.cos_angle > 0)
        w = use.astype(float)
        if robust_phase:
            w *= robust_weight(np.linalg.norm(L.residual, axis=1), kernel, kernel_k)
        A = L.d_pose
        H = np.einsum("n,nki,nkj->ij", w, A, A)
        g = np.einsum("n,nki,nk->i", w, A, L.residual)
        try:
            xi = -np.linalg.solve(H + 1e-12 * np.trace(H) * np.eye(6), g)
        except np.linalg.LinAlgError:
            return R, t, active, it, False, "singular normal equations"
        R, t = _retract(R, t, xi)
        q = float(np.sqrt(max(xi @ H @ xi, 0.0) / 6.0))   # update in units of its std
        log.debug("it %d q %.3g robust %s active %d", it, q, robust_phase, active.sum())
        tiny = np.linalg.norm(xi) < 1e-13
        if robust_phase and (q < settle_q or tiny):
            robust_phase = False
        if not robust_phase:
            new_active = _normalized_errors(X, rays, cam, Rc, tc, s, R, t) < outlier_k
            changed = bool(np.any(new_active != active))
            active = new_active
            if ml_step and (q < update_tol or tiny) and not changed:
                return R, t, active, it, True, "ok"
    active = _normalized_errors(X, rays, cam, Rc, tc, s, R, t) < outlier_k
    return R, t, active, max_iterations, False, f"not converged in {max_iterations} iterations"


def _finish(X, rays, cam, Rc, tc, s, R, t, inl, it, conv, reason, *, min_inliers,
            min_inlier_ratio, max_sigma0):
    N = len(X)
    L = linearize_rays(X, R, t, Rc[cam], tc[cam], rays, s, with_point=False)
    r = L.residual[inl]
    n_in = int(inl.sum())
    red = 2 * n_in - 6
    sigma0 = float(np.sqrt(np.sum(r * r) / red)) if red > 0 else float("nan")
    A = L.d_pose[inl]
    H = np.einsum("nki,nkj->ij", A, A)
    ev = np.linalg.eigvalsh(H) if n_in else np.zeros(6)
    cov = np.linalg.inv(H) if ev[0] > 1e-12 * max(ev[-1], 1e-300) else np.full((6, 6), np.nan)
    success = conv
    if success and n_in < min_inliers:
        success, reason = False, f"too few inliers ({n_in} < {min_inliers})"
    if success and not np.isfinite(cov).all():
        fin = int(np.count_nonzero(X[inl, 3] > 1e-12))
        success, reason = False, ("pose not observable (degenerate geometry"
                                  + (", no finite points" if fin == 0 else "") + ")")
    if success and not sigma0 <= max_sigma0:
        success, reason = False, f"sigma0 {sigma0:.3g} above {max_sigma0:g} (wrong pose or sigma)"
    if success and n_in < min_inlier_ratio * N:
        success, reason = False, f"inlier ratio {n_in / N:.2f} below {min_inlier_ratio:g}"
    return ResectionResult(R, t, inl, it, sigma0, success, reason, cov)


def refine_rig_pose(X, rays, camera, cam_from_rig, prior, sigma=1e-3, *, kernel: str = "cauchy",
                    kernel_k: float | None = None, max_iterations: int = 10,
                    outlier_k: float = 3.5, update_tol: float = 1.0,
                    min_inliers: int = 6, min_inlier_ratio: float = 0.2,
                    max_sigma0: float = 3.0) -> ResectionResult:
    """Robust iterative ML resection of the rig from a prior pose.

    X (N, 4) homogeneous world points (finite or at infinity; a point at infinity [d, 0] is the
    direction d, its sign matters); rays (N, 3) observed rays in the
    camera frame; camera (N,) int index into cam_from_rig (a Rig, a sequence of Rigid3 or
    (R (C,3,3), t (C,3))); prior: rig_from_world as Rigid3 or (R, t); sigma scalar or (N,) angular
    std (rad). kernel/kernel_k: robust IRLS weight (`mvba.estimation.robust`) on the normalised
    residual |r| (Cauchy: a redescending influence, better than Huber with many gross outliers)
    while the pose update exceeds three standard deviations (``sqrt(xi^T H xi / 6)``);
    then observations whose angle to the prediction exceeds outlier_k sigma (or lie behind the
    camera) are eliminated and unit-weight Gauss–Newton (ML) continues on the rest; stops when
    the update is below update_tol standard deviations and the inlier set is unchanged.
    Fails (success=False, reason) if not converged, too few inliers (count or ratio), pose not
    observable, or sigma0 > max_sigma0.
    """
    X, rays, cam, Rc, tc, s = _inputs(X, rays, camera, cam_from_rig, sigma)
    R, t = _pose_arrays(prior)
    if len(X) < 3:
        return ResectionResult(R, t, np.zeros(len(X), bool), 0, float("nan"), False,
                               f"too few observations ({len(X)})")
    R, t, inl, it, conv, reason = _irls(
        X, rays, cam, Rc, tc, s, R, t, kernel=kernel, kernel_k=kernel_k,
        max_iterations=max_iterations, outlier_k=outlier_k, update_tol=update_tol)
    return _finish(X, rays, cam, Rc, tc, s, R, t, inl, it, conv, reason, min_inliers=min_inliers,
                   min_inlier_ratio=min_inlier_ratio, max_sigma0=max_sigma0)


# --------------------------------------------------------------------------- RANSAC
def ransac_rig_pose(X, rays, camera, cam_from_rig, sigma=1e-3, *, threshold_k: float = 3.5,
                    confidence: float = 0.999, max_iterations: int = 2000,
                    min_iterations: int = 10, batch: int = 32, seed: int = 0,
                    refine: bool = True, refine_options: dict | None = None) -> ResectionResult:
    """Generalized-P3P MSAC for the rig pose without a prior, then `refine_rig_pose`.

    Samples three observations of finite points (different points), solves gP3P (up to 8 poses
    each, batched), scores every hypothesis on all observations by the MSAC cost of the angular
    error / sigma truncated at threshold_k, and draws ``ransac_iterations(inlier_ratio, 3,
    confidence)`` samples (at least min_iterations, at most max_iterations). seed makes it
    deterministic. refine_options: keyword arguments of `refine_rig_pose` (run from the best
    hypothesis if refine; with refine=False the unrefined hypothesis is returned, inliers by
    threshold_k).
    """
    X, rays, cam, Rc, tc, s = _inputs(X, rays, camera, cam_from_rig, sigma)
    N = len(X)
    rng = np.random.default_rng(seed)
    finite = np.flatnonzero(X[:, 3] > 1e-9)
    fail = lambda why, n=0: ResectionResult(np.eye(3), np.zeros(3), np.zeros(N, bool), 0,  # noqa
                                            float("nan"), False, why, method="ransac+irls",
                                            ransac_iterations=n)
    if len(finite) < 3:
        return fail(f"too few observations of finite points ({len(finite)} < 3)")
    P = X[finite, :3] / X[finite, 3:]
    RcT = np.swapaxes(Rc, 1, 2)
    origin = -(RcT @ tc[..., None])[..., 0]                            # camera centres, rig frame
    o_f = origin[cam[finite]]
    d_f = (RcT[cam[finite]] @ rays[finite][..., None])[..., 0]        # rays in the rig frame
    thr2 = threshold_k ** 2
    best_cost, best = np.inf, None
    needed, drawn = min_iterations, 0
    X0, Xh = X[:, :3], X[:, 3:]
    Rci, tci = Rc[cam], tc[cam]
    chunk = max(1, int(1_000_000 // max(N, 1)))
    while drawn < min(max(needed, min_iterations), max_iterations):
        idx = rng.integers(0, len(finite), size=(batch, 3))
        ok = (idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])
        idx = idx[ok]
        drawn += batch
        if len(idx) == 0:
            continue
        Rs, ts, _, _ = solve_gp3p(o_f[idx], d_f[idx], P[idx])
        for a in range(0, len(Rs), chunk):
            Rb, tb = Rs[a:a + chunk], ts[a:a + chunk]
            Y = np.einsum("lij,nj->lni", Rb, X0) + tb[:, None, :] * Xh[None]   # (L, N, 3)
            d = np.einsum("nij,lnj->lni", Rci, Y) + tci[None] * Xh[None]
            e2 = (angular_error(rays[None], d) / s[None]) ** 2
            cost = msac_cost(e2, thr2)
            j = int(np.argmin(cost))
            if cost[j] < best_cost:
                best_cost, best = cost[j], (Rb[j], tb[j])
                ratio = np.count_nonzero(e2[j] < thr2) / N
                needed = ransac_iterations(ratio, 3, confidence, min_iterations, max_iterations)
    if best is None:
        return fail("no gP3P hypothesis (degenerate samples)", drawn)
    R, t = best
    if not refine:
        inl = _normalized_errors(X, rays, cam, Rc, tc, s, R, t) < threshold_k
        return ResectionResult(R, t, inl, 0, float("nan"), True, "ok (unrefined)",
                               method="ransac", ransac_iterations=drawn)
    res = refine_rig_pose(X, rays, cam, (Rc, tc), (R, t), s, **(refine_options or {}))
    return ResectionResult(res.rig_from_world_R, res.rig_from_world_t, res.inliers,
                           res.iterations, res.sigma0, res.success, res.reason, res.cov,
                           "ransac+irls", drawn)


def resect_rig(X, rays, camera, cam_from_rig, sigma=1e-3, prior=None, *,
               ransac_fallback: bool = True, seed: int = 0, ransac_kwargs: dict | None = None,
               **refine_kwargs) -> ResectionResult:
    """Rig resection: `refine_rig_pose` from `prior` (Rigid3 or (R, t)); if there is no prior or
    the refinement fails, `ransac_rig_pose` (if ransac_fallback). refine_kwargs go to every
    `refine_rig_pose` call (also the one after RANSAC), ransac_kwargs to `ransac_rig_pose`."""
    if prior is not None:
        res = refine_rig_pose(X, rays, camera, cam_from_rig, prior, sigma, **refine_kwargs)
        if res.success or not ransac_fallback:
            return res
        log.debug("resection from the prior failed (%s); trying gP3P RANSAC", res.reason)
    return ransac_rig_pose(X, rays, camera, cam_from_rig, sigma, seed=seed,
                           **(ransac_kwargs or {}), refine_options=refine_kwargs)


# --------------------------------------------------------------------------- many frame sets
def _segment_sum(values: np.ndarray, starts: np.ndarray, n: int) -> np.ndarray:
    """Sums of consecutive row groups of `values` (N, ...) starting at `starts` (M,), N = n."""
    out = np.zeros((len(starts),) + values.shape[1:])
    nonempty = np.r_[starts[1:], n] > starts
    if n:
        out[nonempty] = np.add.reduceat(values, starts[nonempty], axis=0)
    return out


def _solve_6x6(H: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """xi = -(H + 1e-12 tr(H) I)^-1 g per frame set; (xi (M, 6), ok (M,))."""
    A = H + 1e-12 * np.trace(H, axis1=1, axis2=2)[:, None, None] * np.eye(6)
    try:
        return -np.linalg.solve(A, g[:, :, None])[:, :, 0], np.ones(len(H), bool)
    except np.linalg.LinAlgError:
        xi, ok = np.zeros((len(H), 6)), np.ones(len(H), bool)
        for m in range(len(H)):
            try:
                xi[m] = -np.linalg.solve(A[m], g[m])
            except np.linalg.LinAlgError:
                ok[m] = False
        return xi, ok


def refine_rig_poses(X, rays, camera, cam_from_rig, frame, prior_R, prior_t, sigma=1e-3, *,
                     kernel: str = "cauchy", kernel_k: float | None = None,
                     max_iterations: int = 10, outlier_k: float = 3.5, update_tol: float = 1.0,
                     min_inliers: int = 6, min_inlier_ratio: float = 0.2,
                     max_sigma0: float = 3.0, settle_q: float = 3.0) -> list[ResectionResult]:
    """`refine_rig_pose` of many frame sets at once (the same IRLS and decisions, vectorised
    over frame sets). frame (N,) frame-set index 0..M-1 of every observation, non-decreasing;
    prior_R (M, 3, 3), prior_t (M, 3). Returns one `ResectionResult` per frame set."""
    X, rays, cam, Rc, tc, s = _inputs(X, rays, camera, cam_from_rig, sigma)
    frame = np.asarray(frame, np.int64).reshape(-1)
    M = len(prior_R)
    starts = np.searchsorted(frame, np.arange(M))
    counts = np.diff(np.r_[starts, len(frame)])
    R = np.array(prior_R, float).reshape(M, 3, 3)
    t = np.array(prior_t, float).reshape(M, 3)
    active = np.ones(len(X), bool)
    robust = np.full(M, kernel != "none")
    live = counts >= 3                        # frame sets still iterating
    conv = np.zeros(M, bool)
    its = np.zeros(M, np.int64)
    reason = np.array(["ok"] * M, dtype=object)
    reason[counts < 3] = "too few observations"
    Rci, tci = Rc[cam], tc[cam]
    for it in range(1, max_iterations + 1):
        fs = np.flatnonzero(live)
        if len(fs) == 0:
            break
        obs = np.flatnonzero(live[frame])
        fo = frame[obs]
        st = np.searchsorted(fo, fs)
        ml_step = ~robust[fs]
        L = linearize_rays(X[obs], R[fo], t[fo], Rci[obs], tci[obs], rays[obs], s[obs],
                           with_point=False)
        w = (active[obs] & (L.cos_angle > 0)).astype(float)
        rob = robust[fo]
        w[rob] *= robust_weight(np.linalg.norm(L.residual[rob], axis=1), kernel, kernel_k)
        A = L.d_pose
        H = _segment_sum((np.swapaxes(A, 1, 2) * w[:, None, None]) @ A, st, len(obs))
        g = _segment_sum(w[:, None] * np.einsum("nki,nk->ni", A, L.residual), st, len(obs))
        xi, ok = _solve_6x6(H, g)
        its[fs] = it
        bad = fs[~ok]
        live[bad] = False
        reason[bad] = "singular normal equations"
        dR, dt = se3_exp(xi)
        R[fs[ok]] = (dR @ R[fs])[ok]
        t[fs[ok]] = ((dR @ t[fs][:, :, None])[:, :, 0] + dt)[ok]
        q = np.sqrt(np.maximum(np.einsum("mi,mij,mj->m", xi, H, xi), 0.0) / 6.0)
        tiny = np.linalg.norm(xi, axis=1) < 1e-13
        robust[fs] &= ~(q < settle_q) & ~tiny
        ml = ok & ~robust[fs]
        if np.any(ml):
            fm = fs[ml]
            om = np.flatnonzero(np.isin(frame, fm))
            err = _errors_many(X[om], rays[om], Rci[om], tci[om], s[om], R[frame[om]],
                               t[frame[om]])
            new_active = err < outlier_k
            flips = np.zeros(M, bool)
            flips[frame[om[new_active != active[om]]]] = True
            active[om] = new_active
            done = fm[ml_step[ml] & ((q[ml] < update_tol) | tiny[ml]) & ~flips[fm]]
            conv[done] = True
            live[done] = False
    # not converged: the last iterate's active set, as `_irls`
    nc = np.flatnonzero(live)
    if len(nc):
        om = np.flatnonzero(np.isin(frame, nc))
        active[om] = _errors_many(X[om], rays[om], Rci[om], tci[om], s[om], R[frame[om]],
                                  t[frame[om]]) < outlier_k
        reason[nc] = f"not converged in {max_iterations} iterations"
    return _finish_many(X, rays, cam, Rc, tc, s, R, t, frame, starts, counts, active, its,
                        conv, reason, min_inliers=min_inliers,
                        min_inlier_ratio=min_inlier_ratio, max_sigma0=max_sigma0)


def _errors_many(X, rays, Rci, tci, s, R, t):
    """Angular error / sigma (N,) with a pose per observation."""
    d = (Rci @ ((R @ X[:, :3, None])[..., 0] + X[:, 3:] * t)[..., None])[..., 0] \
        + X[:, 3:] * tci
    return angular_error(rays, d) / s


def _finish_many(X, rays, cam, Rc, tc, s, R, t, frame, starts, counts, inl, its, conv, reason,
                 *, min_inliers, min_inlier_ratio, max_sigma0) -> list[ResectionResult]:
    """`_finish` per frame set, vectorised."""
    M = len(R)
    L = linearize_rays(X, R[frame], t[frame], Rc[cam], tc[cam], rays, s, with_point=False)
    w = inl.astype(float)
    n_in = _segment_sum(w, starts, len(X)).astype(np.int64)
    rss = _segment_sum(w * np.sum(L.residual ** 2, axis=1), starts, len(X))
    red = 2 * n_in - 6
    sigma0 = np.where(red > 0, np.sqrt(rss / np.maximum(red, 1)), np.nan)
    A = L.d_pose
    H = _segment_sum((np.swapaxes(A, 1, 2) * w[:, None, None]) @ A, starts, len(X))
    ev = np.linalg.eigvalsh(H)
    good = ev[:, 0] > 1e-12 * np.maximum(ev[:, -1], 1e-300)
    cov = np.full((M, 6, 6), np.nan)
    if np.any(good):
        cov[good] = np.linalg.inv(H[good])
    fin = _segment_sum((inl & (X[:, 3] > 1e-12)).astype(float), starts, len(X))
    out = []
    for m in range(M):
        a, b = starts[m], starts[m] + counts[m]
        if counts[m] < 3:
            out.append(ResectionResult(R[m], t[m], np.zeros(counts[m], bool), 0, float("nan"),
                                       False, f"too few observations ({counts[m]})"))
            continue
        success, why = bool(conv[m]), str(reason[m])
        if success and n_in[m] < min_inliers:
            success, why = False, f"too few inliers ({n_in[m]} < {min_inliers})"
        if success and not good[m]:
            success, why = False, ("pose not observable (degenerate geometry"
                                   + (", no finite points" if fin[m] == 0 else "") + ")")
        if success and not sigma0[m] <= max_sigma0:
            success, why = False, (f"sigma0 {sigma0[m]:.3g} above {max_sigma0:g} (wrong pose "
                                   "or sigma)")
        if success and n_in[m] < min_inlier_ratio * counts[m]:
            success, why = False, (f"inlier ratio {n_in[m] / counts[m]:.2f} below "
                                   f"{min_inlier_ratio:g}")
        out.append(ResectionResult(R[m].copy(), t[m].copy(), inl[a:b].copy(), int(its[m]),
                                   float(sigma0[m]), success, why, cov[m]))
    return out
