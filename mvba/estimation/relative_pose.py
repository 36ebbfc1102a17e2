"""Two-view relative pose of one camera from bearing vectors (rays valid beyond 90 deg).

Model: ``lambda2 f2 = R lambda1 f1 + t`` with ``(R, t) = cam2_from_cam1``; epipolar constraint
``eps = f2^T E f1 = 0``, ``E = [t]x R``. **The scale is arbitrary: |t| = 1.**

- Minimal solvers: '5point' (OpenCV's five-point solver on normalised coordinates of the five
  sampled rays, after rotating each view so that the sample's mean ray is the z axis — a sample
  is used only if all its rays are then within 84 deg of that axis, so rays beyond 90 deg off
  the optical axis are fine) or '8point' (linear, directly on the bearing vectors, batched).
- MSAC scoring on the sphere, per (R, t) hypothesis (each E gives four): the Sampson error of
  ``eps`` w.r.t. tangent perturbations of both rays,
  ``e^2 = eps^2 / (|J1^T E^T f2|^2 + |J2^T E f1|^2)
  = eps^2 / (|t x R f1|^2 + |t x f2|^2 - 2 eps^2)``
  (rad^2, divided by sigma^2), with cheirality on rays: a correspondence counts as an outlier if
  the rotated rays are antipodal (``R f1 . f2 <= 0``) or if its triangulated depths are negative
  while the parallax exceeds 3 sigma.
- Refinement: Gauss–Newton with Cauchy weights on the Sampson residuals of the inliers over
  ``R <- exp(omega) R``, ``t <- N(t + J(t) delta)`` (5 DoF, analytic Jacobian), inliers
  re-selected until stable.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mvba.estimation.robust import msac_cost, ransac_iterations, robust_weight
from mvba.geometry.epipolar import decompose_essential, essential_from_pose
from mvba.geometry.rotation import so3_exp
from mvba.geometry.sphere import null_space

__all__ = ["RelativePoseResult", "relative_pose", "sampson_errors", "sampson_jacobian",
           "decompose_essential", "essential_from_pose"]


@dataclass(frozen=True)
class RelativePoseResult:
    """cam2_from_cam1_R (3, 3), cam2_from_cam1_t (3,) with |t| = 1 (scale arbitrary: the true
    translation is an unknown positive multiple); inliers (N,) bool; iterations (refinement);
    ransac_iterations (samples drawn); sigma0 (rms normalised Sampson error of the inliers,
    ~1 when sigma is right); median_parallax (rad, of the inliers); success, reason."""
    cam2_from_cam1_R: np.ndarray
    cam2_from_cam1_t: np.ndarray
    inliers: np.ndarray
    iterations: int
    ransac_iterations: int
    sigma0: float
    median_parallax: float
    success: bool
    reason: str
    scale_is_arbitrary: bool = True

    @property
    def essential(self) -> np.ndarray:
        return essential_from_pose(self.cam2_from_cam1_R, self.cam2_from_cam1_t)

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))


def sampson_errors(R, t, f1, f2) -> tuple[np.ndarray, np.ndarray]:
    """Signed Sampson residual on the sphere (rad) and cheirality data for poses (..., 3, 3),
    (..., 3) and rays (N, 3): returns (e (..., N), u = R f1 (..., N, 3))."""
    u = np.einsum("...ij,nj->...ni", R, f1)
    tt = np.asarray(t)[..., None, :]
    a = np.cross(tt, u)                                     # t x R f1 = E f1
    eps = np.sum(f2 * a, axis=-1)
    b = np.cross(tt, f2)                                    # |E^T f2| = |t x f2|
    den = np.sum(a * a, axis=-1) + np.sum(b * b, axis=-1) - 2.0 * eps * eps
    return eps / np.sqrt(np.maximum(den, 1e-300)), u


def _sampson_e(E, f1, f2):
    """Sampson residuals (K, N) of essential matrices E (K, 3, 3) with |E|_F = sqrt(2)."""
    Ef1 = np.einsum("kij,nj->kni", E, f1)
    Etf2 = np.einsum("kji,nj->kni", E, f2)
    eps = np.sum(f2[None] * Ef1, axis=-1)
    den = np.sum(Ef1 * Ef1, -1) + np.sum(Etf2 * Etf2, -1) - 2.0 * eps * eps
    return eps / np.sqrt(np.maximum(den, 1e-300))


def _in_front(u, f2, t, sigma):
    """Cheirality of correspondences for rotated rays u = R f1, f2, translation t (..., 3)."""
    ab = np.sum(u * f2, axis=-1)
    tt = np.asarray(t)[..., None, :]
    at, bt = np.sum(u * tt, axis=-1), np.sum(f2 * tt, axis=-1)
    det = np.maximum(1.0 - ab * ab, 1e-300)
    l1 = (-at + ab * bt) / det
    l2 = (bt - ab * at) / det
    resolved = np.sqrt(det) > 3.0 * sigma                    # parallax decides the depth sign
    return (ab > 0) & ~(resolved & ((l1 < 0) | (l2 < 0)))


def _eight_point(f1, f2):
    """Batched linear 8-point: samples (B, 8, 3) -> E (B, 3, 3) on the essential manifold."""
    A = (f2[..., :, None] * f1[..., None, :]).reshape(f1.shape[0], f1.shape[1], 9)
    _, _, Vt = np.linalg.svd(A, full_matrices=True)
    E = Vt[:, -1].reshape(-1, 3, 3)
    U, _, Vt = np.linalg.svd(E)
    return U @ np.diag([1.0, 1.0, 0.0]) @ Vt


def _frame_towards(v):
    """Rotation Q (3, 3) with Q v/|v| = e_z."""
    m = v / np.linalg.norm(v)
    Q = np.concatenate([null_space(m).T, m[None]], axis=0)
    if np.linalg.det(Q) < 0:
        Q[0] *= -1.0
    return Q


def _five_point(f1, f2):
    """OpenCV five-point per sample (B, 5, 3); returns E (L, 3, 3) of all samples' solutions."""
    import cv2

    out = []
    for s1, s2 in zip(f1, f2):
        Q1, Q2 = _frame_towards(s1.sum(0)), _frame_towards(s2.sum(0))
        g1, g2 = s1 @ Q1.T, s2 @ Q2.T
        if g1[:, 2].min() < 0.1 or g2[:, 2].min() < 0.1:
            continue
        x1 = np.ascontiguousarray(g1[:, :2] / g1[:, 2:])
        x2 = np.ascontiguousarray(g2[:, :2] / g2[:, 2:])
        try:
            E, _ = cv2.findEssentialMat(x1, x2, np.eye(3), method=cv2.RANSAC, prob=0.99,
                                        threshold=1.0)
        except cv2.error:
            continue
        if E is None or E.shape[0] % 3:
            continue
        Es = E.reshape(-1, 3, 3)
        out.append(Q2.T @ Es @ Q1)
    return np.concatenate(out) if out else np.zeros((0, 3, 3))


def sampson_jacobian(R, t, f1, f2):
    """Sampson residuals e (N,) (rad) and their analytic derivatives (N, 5) w.r.t.
    ``R <- exp(omega) R`` (3) and ``t <- N(t + J(t) delta)`` (2), for unit t."""
    u = f1 @ R.T
    a = np.cross(t, u)                                      # E f1
    b = np.cross(t, f2)
    eps = np.sum(f2 * a, axis=1)
    den = np.maximum(np.sum(a * a, 1) + np.sum(b * b, 1) - 2 * eps * eps, 1e-300)
    tu = u @ t
    g_eps_w = tu[:, None] * f2 - np.sum(f2 * u, 1)[:, None] * t
    g_eps_t = np.cross(u, f2)
    g_den_w = 2 * tu[:, None] * a - 4 * eps[:, None] * g_eps_w
    g_den_t = 2 * np.cross(u, a) + 2 * np.cross(f2, b) - 4 * eps[:, None] * g_eps_t
    sq = np.sqrt(den)
    k = (eps / (2 * den * sq))[:, None]
    gw = g_eps_w / sq[:, None] - k * g_den_w
    gt = (g_eps_t / sq[:, None] - k * g_den_t) @ null_space(t)
    return eps / sq, np.concatenate([gw, gt], axis=1)


def _refine(R, t, f1, f2, s, inl, *, threshold_k, max_iterations):
    """Cauchy-weighted Gauss–Newton on the Sampson residuals (5 DoF)."""
    it = 0
    for it in range(1, max_iterations + 1):
        e, A = sampson_jacobian(R, t, f1, f2)
        r = e / s
        A = A / s[:, None]
        w = robust_weight(r, "cauchy") * inl
        H = (A * w[:, None]).T @ A
        g = (A * w[:, None]).T @ r
        dx = -np.linalg.solve(H + 1e-12 * np.trace(H) * np.eye(5), g)
        R = so3_exp(dx[:3]) @ R
        t = t + null_space(t) @ dx[3:]
        t = t / np.linalg.norm(t)
        e, u = sampson_errors(R, t, f1, f2)
        new_inl = (np.abs(e / s) < threshold_k) & _in_front(u, f2, t, s)
        q = float(np.sqrt(max(dx @ H @ dx, 0.0) / 5.0))
        changed = bool(np.any(new_inl != inl))
        inl = new_inl
        if q < 1e-2 and not changed:
            return R, t, inl, it, True
    return R, t, inl, it, False


def relative_pose(rays1, rays2, sigma=1e-3, *, solver: str = "5point", threshold_k: float = 3.0,
                  confidence: float = 0.999, max_iterations: int = 1000,
                  min_iterations: int = 20, batch: int = 32, seed: int = 0,
                  refine_iterations: int = 20, min_inliers: int = 15,
                  min_parallax: float = 0.0) -> RelativePoseResult:
    """Relative pose cam2_from_cam1 (|t| = 1, scale arbitrary) from corresponding unit rays.

    rays1, rays2 (N, 3) rays of the same points in the frames of camera 1 and 2 (any norm, any
    direction on the sphere); sigma scalar or (N,) angular std (rad); solver '5point' or
    '8point'; threshold_k: inlier threshold on |Sampson error| / sigma; confidence /
    max_iterations / min_iterations / batch: adaptive MSAC; seed: random generator seed;
    min_parallax: fail (reason) if the median inlier parallax (angle between R f1 and f2, rad)
    is below it — translation is then unreliable (near pure rotation).
    """
    f1 = np.asarray(rays1, dtype=np.float64)
    f2 = np.asarray(rays2, dtype=np.float64)
    if f1.ndim != 2 or f1.shape[1] != 3 or f2.shape != f1.shape:
        raise ValueError(f"rays1 and rays2 must both be (N, 3), got {f1.shape} and {f2.shape}")
    if solver not in ("5point", "8point"):
        raise ValueError(f"solver must be '5point' or '8point', got {solver!r}")
    f1 = f1 / np.linalg.norm(f1, axis=1, keepdims=True)
    f2 = f2 / np.linalg.norm(f2, axis=1, keepdims=True)
    N = len(f1)
    s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (N,)).copy()
    k = 5 if solver == "5point" else 8
    if N < max(k, min_inliers):
        return RelativePoseResult(np.eye(3), np.array([1.0, 0, 0]), np.zeros(N, bool), 0, 0,
                                  np.nan, np.nan, False, f"too few correspondences ({N})")
    best, drawn = _msac(f1, f2, s, k, threshold_k ** 2, np.random.default_rng(seed),
                        confidence, min_iterations, max_iterations, batch)
    if best is None:
        return RelativePoseResult(np.eye(3), np.array([1.0, 0, 0]), np.zeros(N, bool), 0, drawn,
                                  np.nan, np.nan, False, "no hypothesis (degenerate samples)")
    R, t = best
    e, u = sampson_errors(R, t, f1, f2)
    inl = (np.abs(e / s) < threshold_k) & _in_front(u, f2, t, s)
    it, conv = 0, True
    if refine_iterations > 0 and inl.sum() >= 5:
        R, t, inl, it, conv = _refine(R, t, f1, f2, s, inl, threshold_k=threshold_k,
                                      max_iterations=refine_iterations)
    e, u = sampson_errors(R, t, f1, f2)
    n_in = int(inl.sum())
    sigma0 = float(np.sqrt(np.sum((e[inl] / s[inl]) ** 2) / max(n_in - 5, 1)))
    par = np.arccos(np.clip(np.sum(u[inl] * f2[inl], axis=1), -1.0, 1.0))
    med_par = float(np.median(par)) if n_in else float("nan")
    success, reason = True, "ok"
    if not conv:
        success, reason = False, f"refinement not converged in {refine_iterations} iterations"
    if n_in < min_inliers:
        success, reason = False, f"too few inliers ({n_in} < {min_inliers})"
    elif not med_par >= min_parallax:
        success, reason = False, (f"median parallax {np.degrees(med_par):.3g} deg below "
                                  f"{np.degrees(min_parallax):.3g} deg (near pure rotation)")
    return RelativePoseResult(R, t, inl, it, drawn, sigma0, med_par, success, reason)


def _msac(f1, f2, s, k: int, thr2: float, rng, confidence: float, min_iterations: int,
          max_iterations: int, batch: int):
    """Adaptive MSAC over batches of k-point samples: ((R, t) of the lowest cost or None,
    samples drawn)."""
    N = len(f1)
    best_cost, best = np.inf, None
    needed, drawn = min_iterations, 0
    chunk = max(1, int(1_000_000 // N))
    while drawn < min(max(needed, min_iterations), max_iterations):
        idx = np.argsort(rng.random((batch, N)), axis=1)[:, :k] if N <= 64 else \
            rng.integers(0, N, size=(batch, k))
        srt = np.sort(idx, axis=1)
        idx = idx[np.all(srt[:, 1:] != srt[:, :-1], axis=1)]
        drawn += batch
        if len(idx) == 0:
            continue
        E = _five_point(f1[idx], f2[idx]) if k == 5 else _eight_point(f1[idx], f2[idx])
        if len(E) == 0:
            continue
        found = _best_pose_of_essentials(E, f1, f2, s, thr2, best_cost, chunk)
        if found is not None:
            best_cost, best, ratio = found
            needed = ransac_iterations(ratio, k, confidence, min_iterations, max_iterations)
    return best, drawn


def _best_pose_of_essentials(E, f1, f2, s, thr2: float, best_cost: float, chunk: int):
    """The pose with the lowest MSAC cost (cheirality included) among the four of each
    essential matrix in E (L, 3, 3), if below `best_cost`: (cost, (R, t), inlier ratio) or None."""
    N = len(f1)
    # the Sampson cost is the same for the four poses of an E and cheirality can only add to
    # it: prune every E whose cheirality-free cost is not below the best (exact pruning)
    E = E / np.linalg.norm(E, axis=(1, 2), keepdims=True) * np.sqrt(2.0)
    keep = np.zeros(len(E), bool)
    for a in range(0, len(E), chunk):
        e2 = (_sampson_e(E[a:a + chunk], f1, f2) / s) ** 2
        keep[a:a + chunk] = msac_cost(e2, thr2) < best_cost
    if not keep.any():
        return None
    Rh, th = decompose_essential(E[keep])
    Rh, th = Rh.reshape(-1, 3, 3), th.reshape(-1, 3)
    found = None
    for a in range(0, len(Rh), chunk):
        Rb, tb = Rh[a:a + chunk], th[a:a + chunk]
        e, u = sampson_errors(Rb, tb, f1, f2)
        e2 = (e / s) ** 2
        e2 = np.where(_in_front(u, f2, tb, s), e2, thr2)
        cost = msac_cost(e2, thr2)
        j = int(np.argmin(cost))
        if cost[j] < best_cost:
            best_cost = cost[j]
            found = (cost[j], (Rb[j], tb[j]), np.count_nonzero(e2[j] < thr2) / N)
    return found
