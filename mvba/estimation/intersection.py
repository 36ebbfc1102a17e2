"""Forward intersection of rays in homogeneous coordinates (points at infinity allowed).

Each point p is observed by rays i with camera centre ``C_i`` (world, m) and unit direction
``m_i`` (world). The estimate is the homogeneous point ``X = [X0, Xh]`` on S^3 minimising
``sum_i |J(m_i)^T N(X0 - Xh C_i)|^2 / sigma_i^2`` — the ray residual of docs/formats.md §1 (and of
`mvba.estimation.residuals`) written in the world frame, where it has the same value up to a
rotation of each tangent basis (isotropic sigma).

Method, vectorised over all points (segment sums over the rays of each point):

1. per point a local frame (origin at the mean centre, unit = rms spread of the centres) for
   conditioning;
2. linear solution: the eigenvector of the smallest eigenvalue of ``sum_i P_i^T P_i / sigma_i^2``
   with ``P_i = J(m_i)^T [I | -C_i]`` (2x4: the point lies on the ray's line), its sign chosen so
   the point is in front along the majority of rays;
3. Gauss–Newton on the ray residual in reduced coordinates of S^3 (step halving per point when
   the cost rises). A solution with ``Xh < 0`` (rays diverge: "beyond infinity") is constrained
   to ``Xh = 0`` and its direction re-estimated on S^2, so ``Xh >= 0`` always holds with the
   point in front;
4. covariance (3x3, reduced coordinates of the returned world X, a priori: sigma0 = 1) from the
   normal matrix at the solution; classification (see `IntersectionResult`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

from mvba.geometry.sphere import null_space

__all__ = ["intersect_rays", "IntersectionResult", "rays_in_world", "FINITE", "AT_INFINITY",
           "REJECTED", "REJECT_REASONS", "REJECT_NONE", "REJECT_FEW_RAYS", "REJECT_DEGENERATE",
           "REJECT_BEHIND", "REJECT_RESIDUAL"]

FINITE, AT_INFINITY, REJECTED = 0, 1, 2
#: reject_reason codes (index into this tuple); 0 = not rejected.
REJECT_REASONS = ("none", "too_few_rays", "degenerate", "behind", "large_residual")
_OK, _FEW, _DEGENERATE, _BEHIND, _RESIDUAL = range(5)
#: public names of the reject_reason codes
REJECT_NONE, REJECT_FEW_RAYS, REJECT_DEGENERATE, REJECT_BEHIND, REJECT_RESIDUAL = range(5)


@dataclass(frozen=True)
class IntersectionResult:
    """Forward intersection of N points (index = the point_index given to `intersect_rays`).

    X (N, 4): spherically normalised world points, Xh >= 0 (NaN where no ray was given);
        AT_INFINITY points are exactly [u, 0] with snap_to_infinity (the default).
    cov (N, 3, 3): covariance of the reduced coordinates of X (tangent basis
        ``mvba.geometry.null_space(X)``), a priori (from the rays' sigma, sigma0 = 1).
    parallax (N,): largest angle (rad) between two rays of the point.
    status (N,) int8: FINITE (distance significantly determined: ``Xh > infinity_k * sigma_Xh``),
        AT_INFINITY (kept; X is the estimate, Xh ~ 0, with its uncertainty), REJECTED.
    reject_reason (N,) int8: index into REJECT_REASONS (too few rays, degenerate normal
        matrix, a ray pointing away from the point, a normalised ray error above the limit).
    n_rays (N,), sigma0 (N,): rms whitened residual sqrt(sum|r|^2 / (2 n - 3)) (NaN if n < 2).
    ray_error (M,): angle between each ray and its point divided by that ray's sigma, in the
        order of the input rays (pi / sigma for a point behind the ray).
    iterations: Gauss–Newton iterations used (max over points).
    """
    X: np.ndarray
    cov: np.ndarray
    parallax: np.ndarray
    status: np.ndarray
    reject_reason: np.ndarray
    n_rays: np.ndarray
    sigma0: np.ndarray
    ray_error: np.ndarray
    iterations: int

    @property
    def finite(self) -> np.ndarray:
        return self.status == FINITE

    @property
    def at_infinity(self) -> np.ndarray:
        return self.status == AT_INFINITY

    @property
    def accepted(self) -> np.ndarray:
        return self.status != REJECTED


def rays_in_world(rig_from_world_R, rig_from_world_t, cam_from_rig_R, cam_from_rig_t, rays):
    """Camera centres (M, 3) and unit ray directions (M, 3) in the world of camera-frame rays.

    Per ray the rig pose (R (3,3)|(M,3,3), t (3,)|(M,3)) and cam_from_rig (R_c, t_c, same
    broadcasting); rays (M, 3) in the camera frame (any norm).
    """
    R = np.asarray(rig_from_world_R, dtype=np.float64)
    t = np.asarray(rig_from_world_t, dtype=np.float64)
    Rc = np.asarray(cam_from_rig_R, dtype=np.float64)
    tc = np.asarray(cam_from_rig_t, dtype=np.float64)
    Rcw = Rc @ R                                                       # cam_from_world
    tcw = (Rc @ t[..., None])[..., 0] + tc
    RcwT = np.swapaxes(Rcw, -1, -2)
    centers = -(RcwT @ tcw[..., None])[..., 0]
    m = np.asarray(rays, dtype=np.float64)
    dirs = (RcwT @ m[..., None])[..., 0]
    dirs = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
    return np.broadcast_to(centers, dirs.shape).copy(), dirs


class _Segments:
    """Rays sorted by point: segment k is rays starts[k] : starts[k] + counts[k]. Segment sums
    use a sparse (K, M) indicator matrix (10x faster than np.add.reduceat on small blocks)."""

    def __init__(self, seg, starts, counts):
        self.starts, self.counts, self.K, self.M = starts, counts, len(starts), len(seg)
        self.S = sparse.csr_matrix((np.ones(len(seg)), (seg, np.arange(len(seg)))),
                                   shape=(len(starts), len(seg)))


def _segsum(a: np.ndarray, sg: _Segments) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    return (sg.S @ a.reshape(sg.M, -1)).reshape((sg.K,) + a.shape[1:])


_PAIRS3 = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
_PAIRS4 = _PAIRS3 + ((0, 3), (1, 3), (2, 3), (3, 3))


def _dot(a, b):
    return np.einsum("mi,mi->m", a, b)


def _sin2(m, n):
    """|m x n|^2 = |J(m)^T n|^2 for unit m, n (exact also for small angles)."""
    x = np.cross(m, n)
    return _dot(x, x)


def _assemble(Q, pairs, n):
    H = np.empty((Q.shape[0], n, n))
    for k, (i, j) in enumerate(pairs):
        H[:, i, j] = Q[:, k]
        H[:, j, i] = Q[:, k]
    return H


def _normal_eq(n, ne, m, s, c, sg):
    """Segment-summed normal equations of the ray residual ``r = J(m)^T N(e) / s`` with
    ``e = X0 - Xh c`` (or e = U for a point at infinity, c None), w.r.t. the 4-vector X (or the
    3-vector U), in closed form: with ``J J^T = I - m m^T``, ``P = I - n n^T``, ``q = P m``,
    the per-ray blocks are ``A^T A = (P - q q^T) / (|e| s)^2`` and ``A^T r = -(m.n) q / (|e| s^2)``,
    mapped through ``[I | -c]``. Returns H (K, 4|3, 4|3), g (K, 4|3), per-ray |r|^2 (M,)."""
    mn = _dot(m, n)
    q = m - mn[:, None] * n
    w = 1.0 / (ne * s) ** 2
    cols = [w * (float(i == j) - n[:, i] * n[:, j] - q[:, i] * q[:, j]) for i, j in _PAIRS3]
    a = -(mn * w * ne)[:, None] * q
    if c is None:
        pairs, k = _PAIRS3, 3
    else:
        nc, qc = _dot(n, c), _dot(q, c)
        Bc = w[:, None] * (c - n * nc[:, None] - q * qc[:, None])
        cols += [-Bc[:, 0], -Bc[:, 1], -Bc[:, 2], w * (_dot(c, c) - nc * nc - qc * qc)]
        a = np.concatenate([a, -_dot(a, c)[:, None]], axis=1)
        pairs, k = _PAIRS4, 4
    H = _assemble(_segsum(np.stack(cols, axis=1), sg), pairs, k)
    return H, _segsum(a, sg), _sin2(m, n) / (s * s)


def _unit_e(X, c, seg):
    Xr = X[seg]
    e = Xr[:, :3] - Xr[:, 3:] * c
    ne = np.maximum(np.linalg.norm(e, axis=1), 1e-12)                   # 0: point at a centre
    return e / ne[:, None], ne


def _point_normal_eq(X, c, m, s, seg, sg):
    """Normal equations (K,3,3), (K,3) in S^3 reduced coordinates of X (K, 4) and |r|^2 (M,)."""
    n, ne = _unit_e(X, c, seg)
    H4, g4, r2 = _normal_eq(n, ne, m, s, c, sg)
    H, g = _project(null_space(X), H4, g4)
    return H, g, r2


def _cost(X, c, m, s, seg, sg):
    n, _ = _unit_e(X, c, seg)
    return _segsum(_sin2(m, n) / (s * s), sg)


def _project(J, H4, g4):
    """Normal equations in reduced coordinates: J^T H J, J^T g (J (K, n, n-1))."""
    Jt = np.swapaxes(J, 1, 2)
    return Jt @ H4 @ J, (Jt @ g4[..., None])[..., 0]


def _solve_sym(H, g):
    """Batched solve H dx = g with a tiny relative ridge (H symmetric PSD)."""
    tr = np.trace(H, axis1=1, axis2=2)
    k = H.shape[-1]
    Hr = H + (1e-12 * tr + 1e-300)[:, None, None] * np.eye(k)
    return np.linalg.solve(Hr, g[..., None])[..., 0]


def _parallax(dirs, seg, starts, counts):
    """Max pairwise angle between the rays of each segment (sorted order). Segments are grouped
    by ray count (powers of two) and padded within a group, in chunks of bounded size."""
    K = len(starts)
    out = np.zeros(K)
    if K == 0:
        return out
    pos = np.arange(len(seg)) - starts[seg]
    group = np.ceil(np.log2(np.maximum(counts, 1))).astype(int)
    for gval in np.unique(group):
        pts = np.flatnonzero((group == gval) & (counts >= 2))
        if len(pts) == 0:
            continue
        kmax = int(counts[pts].max())
        chunk = max(1, int(2_000_000 // (kmax * kmax)))
        for a in range(0, len(pts), chunk):
            p = pts[a:a + chunk]
            local = np.full(K, -1)
            local[p] = np.arange(len(p))
            sel = np.flatnonzero(local[seg] >= 0)
            D = np.zeros((len(p), kmax, 3))
            valid = np.zeros((len(p), kmax), bool)
            D[local[seg[sel]], pos[sel]] = dirs[sel]
            valid[local[seg[sel]], pos[sel]] = True
            # chord lengths |d_i - d_j|^2 = 2 - 2 d_i.d_j; the largest gives the largest angle
            G = D @ np.swapaxes(D, 1, 2)
            ch2 = np.where(valid[:, :, None] & valid[:, None, :], 2.0 - 2.0 * G, 0.0)
            chord = np.sqrt(np.clip(ch2.max(axis=(1, 2)), 0.0, 4.0))
            out[p] = 2.0 * np.arcsin(np.minimum(chord / 2.0, 1.0))
    return out


def _constrain_to_infinity(Xl, mask, seg, sg, d, s, iterations):
    """Replace the points in mask by the ML direction [u, 0] (Gauss–Newton on S^2), starting
    from X0 (or from the mean ray direction where X0 = 0)."""
    if not mask.any():
        return Xl
    mean_dir = _segsum(d, sg)
    n0 = np.linalg.norm(Xl[:, :3], axis=1, keepdims=True)
    U = np.where(n0 > 1e-9, Xl[:, :3], mean_dir)
    U = U / np.maximum(np.linalg.norm(U, axis=1, keepdims=True), 1e-300)
    U[~np.isfinite(U).all(axis=1) | (np.linalg.norm(U, axis=1) < 0.5)] = [0.0, 0.0, 1.0]
    for _ in range(max(iterations, 3)):
        H3, g3, _ = _normal_eq(U[seg], np.ones(len(seg)), d, s, None, sg)
        H, g = _project(null_space(U), H3, g3)
        du = -_solve_sym(H, g)
        Un = U + (null_space(U) @ du[..., None])[..., 0]
        Un /= np.linalg.norm(Un, axis=1, keepdims=True)
        U = np.where(mask[:, None], Un, U)
        if np.max(np.abs(du[mask])) < 1e-12:
            break
    return np.where(mask[:, None], np.concatenate([U, np.zeros((len(U), 1))], axis=1), Xl)


def _evaluate(Xl, scale, cbar, c, d, s, seg, sg, counts, one_centre):
    """World points, covariance, per-ray errors and per-point checks for local solutions Xl."""
    Xw = np.concatenate([Xl[:, :3] * scale[:, None] + Xl[:, 3:] * cbar, Xl[:, 3:]], axis=1)
    Xw /= np.linalg.norm(Xw, axis=1, keepdims=True)
    H, _, r2 = _point_normal_eq(Xw, c, d, s, seg, sg)
    ev = np.linalg.eigvalsh(H)
    degenerate = ~(ev[:, 0] > 1e-12 * np.maximum(ev[:, -1], 1e-300)) | one_centre
    cov = np.linalg.inv(np.where(degenerate[:, None, None], np.eye(3), H))
    J4 = null_space(Xw)
    var_h = np.einsum("ki,kij,kj->k", J4[:, 3, :], cov, J4[:, 3, :])
    e = Xw[seg, :3] - Xw[seg, 3:] * c
    dots = np.sum(d * e, axis=1)
    err = np.arctan2(np.linalg.norm(np.cross(d, e), axis=1), dots) / s
    red = 2 * counts - 3
    rss = _segsum(r2, sg)
    return dict(Xw=Xw, degenerate=degenerate, cov=cov, var_h=var_h, err=err,
                behind=_segsum((dots <= 0).astype(int), sg) > 0,
                maxerr=np.maximum.reduceat(err, sg.starts),
                sigma0=np.where(red > 0, np.sqrt(rss / np.maximum(red, 1)), np.nan))


def intersect_rays(point_index, centers, directions, sigma=1e-3, *, n_points: int | None = None,
                   iterations: int = 10, max_normalized_error: float = 5.0,
                   infinity_k: float = 3.0, min_rays: int = 2,
                   snap_to_infinity: bool = True) -> IntersectionResult:
    """Forward intersection of M rays into N homogeneous points (see the module docstring).

    point_index (M,) int in [0, N): the point each ray belongs to (any order, any counts);
    centers (M, 3) camera centres in the world (m); directions (M, 3) ray directions in the world
    (any norm); sigma scalar or (M,) angular std of each ray (rad); n_points N (default
    max(point_index) + 1); iterations: Gauss–Newton limit (stops earlier when every update is
    below 1e-12); max_normalized_error: reject a point if any ray's angle to it exceeds this many
    sigma; infinity_k: a point is FINITE only if ``Xh > infinity_k * sigma(Xh)``; min_rays:
    fewer rays -> rejected; snap_to_infinity: return AT_INFINITY points as the constrained
    estimate [u, 0] (ML direction with Xh = 0, covariance there) instead of the unconstrained
    ML estimate with Xh ~ 0 (whose X0 direction, seen from the world origin, is off by up to
    |camera offset| * Xh). Cost: O(M) vectorised numpy, no loop over points.
    """
    pidx, C, D, S, N = _checked_rays(point_index, centers, directions, sigma, n_points)
    M = len(pidx)
    X_out = np.full((N, 4), np.nan)
    cov_out = np.full((N, 3, 3), np.nan)
    par_out = np.zeros(N)
    status = np.full(N, REJECTED, np.int8)
    reason = np.full(N, _FEW, np.int8)
    nr_out = np.bincount(pidx, minlength=N) if M else np.zeros(N, int)
    s0_out = np.full(N, np.nan)
    err_out = np.full(M, np.nan)
    if M == 0:
        return IntersectionResult(X_out, cov_out, par_out, status, reason, nr_out, s0_out,
                                  err_out, 0)

    # ---- sorted, compact segments
    order = np.argsort(pidx, kind="stable")
    ps = pidx[order]
    uniq, starts, counts = np.unique(ps, return_index=True, return_counts=True)
    seg = np.repeat(np.arange(len(uniq)), counts)
    sg = _Segments(seg, starts, counts)
    c, d, s = C[order], D[order], S[order]

    cbar, scale, one_centre, cl = _local_frames(c, seg, sg)
    Xl = _linear_solution(cl, d, s, seg, sg)
    Xl, it_used = _gauss_newton_s3(Xl, cl, d, s, seg, sg, (counts >= 2) & ~one_centre,
                                   iterations)
    ev, st = _classify(Xl, scale, cbar, c, d, s, seg, sg, one_centre, iterations, infinity_k,
                       snap_to_infinity)
    degenerate = ev["degenerate"]
    rs = np.full(len(uniq), _OK, np.int8)
    rs[ev["maxerr"] > max_normalized_error] = _RESIDUAL
    rs[ev["behind"] | ev["behind_significantly"]] = _BEHIND
    rs[degenerate] = _DEGENERATE
    rs[counts < max(min_rays, 2)] = _FEW
    st = np.where(rs != _OK, REJECTED, st).astype(np.int8)

    X_out[uniq] = ev["Xw"]
    cov_out[uniq] = np.where(degenerate[:, None, None], np.nan, ev["cov"])
    par_out[uniq] = _parallax(d, seg, starts, counts)
    status[uniq] = st
    reason[uniq] = rs
    s0_out[uniq] = ev["sigma0"]
    err_out[order] = ev["err"]
    return IntersectionResult(X_out, cov_out, par_out, status, reason, nr_out, s0_out,
                              err_out, it_used)


def _checked_rays(point_index, centers, directions, sigma, n_points):
    """(point_index (M,), centres (M,3), unit directions (M,3), sigma (M,), N) as float64;
    ValueError for bad shapes, values or indices."""
    pidx = np.asarray(point_index)
    if pidx.ndim != 1 or not np.issubdtype(pidx.dtype, np.integer):
        raise ValueError(f"point_index: expected a 1-D integer array, got {pidx.dtype} "
                         f"{pidx.shape}")
    M = len(pidx)
    C = np.asarray(centers, dtype=np.float64).reshape(M, 3)
    D = np.asarray(directions, dtype=np.float64).reshape(M, 3)
    S = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (M,)).copy()
    if not (np.isfinite(C).all() and np.isfinite(D).all() and np.all(S > 0)):
        raise ValueError("intersect_rays: centers/directions must be finite and sigma > 0")
    if M and pidx.min() < 0:
        raise ValueError("point_index: negative index")
    N = int(n_points) if n_points is not None else (int(pidx.max()) + 1 if M else 0)
    if M and pidx.max() >= N:
        raise ValueError(f"point_index: index {int(pidx.max())} >= n_points {N}")
    D = D / np.linalg.norm(D, axis=1, keepdims=True)
    return pidx, C, D, S, N


def _local_frames(c, seg, sg):
    """Step 1: per point the mean centre cbar (K,3), the rms spread `scale` (K,) (1 where all
    rays share one centre: `one_centre` (K,) bool) and the centres in that frame (M,3)."""
    counts = sg.counts
    cbar = _segsum(c, sg) / counts[:, None]
    spread = np.sqrt(_segsum(np.sum((c - cbar[seg]) ** 2, axis=1), sg) / counts)
    one_centre = ~(spread > 1e-9 * (1.0 + np.linalg.norm(cbar, axis=1)))   # no depth at all
    scale = np.where(one_centre, 1.0, spread)
    cl = (c - cbar[seg]) / scale[seg, None]
    return cbar, scale, one_centre, cl


def _linear_solution(cl, d, s, seg, sg):
    """Step 2: the smallest eigenvector (K,4) of sum_i P_i^T P_i / s_i^2, in front of the
    majority of rays."""
    # sum_i P_i^T P_i / s_i^2 with P_i = J(m_i)^T [I | -c_i]: J J^T = I - m m^T, i.e. the normal
    # matrix of a "residual" with n = 0, q = m and |e| = 1
    A4 = _normal_eq(np.zeros_like(d), np.ones(len(d)), d, s, cl, sg)[0]
    _, V = np.linalg.eigh(A4)
    Xl = V[:, :, 0]
    front = np.sum(d * (Xl[seg, :3] - Xl[seg, 3:] * cl), axis=1)
    vote = _segsum(np.sign(front), sg) + 1e-3 * np.sign(_segsum(front, sg))
    return np.where(vote[:, None] < 0, -Xl, Xl)


def _gauss_newton_s3(Xl, cl, d, s, seg, sg, active, iterations):
    """Step 3: Gauss–Newton on S^3 (local frame) for the `active` points, per-point step
    halving. Returns (Xl, iterations used)."""
    cost = _cost(Xl, cl, d, s, seg, sg)
    it_used = 0
    for it in range(iterations):
        H, g, _ = _point_normal_eq(Xl, cl, d, s, seg, sg)
        dx = -_solve_sym(H, g)
        dx[~active] = 0.0
        step = np.ones(sg.K)
        Jl = null_space(Xl)
        for _ in range(8):
            Xn = Xl + (Jl @ (dx * step[:, None])[..., None])[..., 0]
            Xn /= np.linalg.norm(Xn, axis=1, keepdims=True)
            cn = _cost(Xn, cl, d, s, seg, sg)
            worse = cn > cost * (1.0 + 1e-10) + 1e-20
            if not worse.any():
                break
            step = np.where(worse, 0.5 * step, step)
        ok = ~worse
        Xl = np.where(ok[:, None], Xn, Xl)
        cost = np.where(ok, cn, cost)
        it_used = it + 1
        if np.max(np.abs(dx * step[:, None]) * ok[:, None], initial=0.0) < 1e-11:
            break
    return Xl, it_used


def _classify(Xl, scale, cbar, c, d, s, seg, sg, one_centre, iterations, infinity_k,
              snap_to_infinity):
    """Step 4: (the `_evaluate` dict of the final world points, plus "behind_significantly";
    status FINITE / AT_INFINITY (K,) before the rejection checks)."""
    counts = sg.counts
    # classification on the unconstrained solution: Xh significantly > 0 -> finite; < 0 ->
    # the rays' intersection lies behind them; else at infinity. Then diverging rays
    # (Xh < 0, "beyond infinity") and, with snap_to_infinity, every point at infinity are
    # constrained to Xh = 0 with the direction re-estimated on S^2.
    ev = _evaluate(Xl, scale, cbar, c, d, s, seg, sg, counts, one_centre)
    sd_h = np.sqrt(np.maximum(ev["var_h"], 0.0))
    xh = ev["Xw"][:, 3]
    st = np.where(xh > infinity_k * sd_h, FINITE, AT_INFINITY)
    behind_sig = xh < -infinity_k * sd_h
    constrain = (xh < 0) | ((st == AT_INFINITY) & (xh != 0.0) & snap_to_infinity)
    if constrain.any():
        Xl = _constrain_to_infinity(Xl, constrain, seg, sg, d, s, iterations)
        ev = _evaluate(Xl, scale, cbar, c, d, s, seg, sg, counts, one_centre)
    ev["behind_significantly"] = behind_sig
    return ev, st
