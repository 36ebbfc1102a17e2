"""Robust two-view models on unit rays (valid for rays beyond 90 degrees): E and rotation-only.

Everything works on bearing vectors, never on x/z image coordinates, so a fisheye's rays past
the image plane are handled like all others. Hypotheses are generated and scored in vectorised
batches (H hypotheses x N correspondences at once).

- `essential_8pt(f1, f2)`: 8-point essential matrix from rays, batched, with the singular values
  forced to (1, 1, 0).
- `sampson_sphere(E, f1, f2)`: first-order angular distance of (f1, f2) from `f2^T E f1 = 0`,
  with the perturbations taken in the tangent planes of the two unit rays (radians).
- `rotation_kabsch(f1, f2)`: least-squares rotation with `f2 ~ R f1`, batched.
- `check_two_view(f1, f2, scale, cfg, rng)`: the per-camera outlier test of `mvba track`.
- `check_three_view(f1, f2, f3, scale, cfg, rng)`: the test for tracks that slide slowly along
  their epipolar lines (features on occlusion edges: T-junctions), which no two-view test can
  see: one static point must explain all three rays.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def essential_8pt(f1: np.ndarray, f2: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Essential matrices (..., 3, 3) from rays f1, f2 (..., k, 3), k >= 8, `f2^T E f1 = 0`."""
    A = (f2[..., :, :, None] * f1[..., :, None, :]).reshape(f1.shape[:-1] + (9,))
    if weights is not None:
        A = A * weights[..., None]
    if A.shape[-2] > 9:  # normal equations: one 9x9 eigenproblem per batch item
        M = np.swapaxes(A, -1, -2) @ A
        _, V = np.linalg.eigh(M)
        e = V[..., :, 0]
    elif A.shape[-2] < 9:
        # minimal samples: a null vector of A is the last column of the complete Q of A^T
        # (Householder QR, as accurate as the SVD's and ~2.5x cheaper for a batch of 32)
        Q, _ = np.linalg.qr(np.swapaxes(A, -1, -2), mode="complete")
        e = Q[..., :, -1]
    else:
        _, _, Vt = np.linalg.svd(A, full_matrices=True)
        e = Vt[..., -1, :]
    E = e.reshape(e.shape[:-1] + (3, 3))
    U, _, Vt = np.linalg.svd(E)
    return (U * np.array([1.0, 1.0, 0.0])) @ Vt


def sampson_sphere(E: np.ndarray, f1: np.ndarray, f2: np.ndarray) -> np.ndarray:
    """Angular Sampson error (radians) of rays f1, f2 (N, 3) under E (..., 3, 3) -> (..., N)."""
    F1, F2 = f1.T, f2.T                                  # (3, N): sums over a short axis 0 are
    Ef1 = E @ F1                                         # row additions, not 3-element reduces
    Etf2 = np.swapaxes(E, -1, -2) @ F2                   # (..., 3, N)
    num = (Ef1 * F2).sum(-2)
    n2 = num * num
    # squared norms of the tangent parts: |g|^2 - (g . f)^2 for unit f
    den = ((Ef1 * Ef1).sum(-2) - n2) + ((Etf2 * Etf2).sum(-2) - n2)
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-300))


def rotation_kabsch(f1: np.ndarray, f2: np.ndarray,
                    weights: np.ndarray | None = None) -> np.ndarray:
    """Rotations (..., 3, 3) minimising sum |f2 - R f1|^2 over rays (..., k, 3), k >= 2."""
    w = 1.0 if weights is None else weights[..., :, None]
    M = np.swapaxes(f2 * w, -1, -2) @ f1                 # sum f2 f1^T
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    D = np.ones(U.shape[:-1])
    D[..., -1] = d
    return (U * D[..., None, :]) @ Vt


def rotation_residual(R: np.ndarray, f1: np.ndarray, f2: np.ndarray) -> np.ndarray:
    """Angle (radians) between R f1 and f2 for R (..., 3, 3), rays (N, 3) -> (..., N)."""
    d = R @ f1.T - f2.T                                  # (..., 3, N)
    chord = np.sqrt((d * d).sum(-2))
    return 2.0 * np.arcsin(np.minimum(0.5 * chord, 1.0))


def percentile_linear(x: np.ndarray, q: float) -> float:
    """`np.percentile(x, q)` of a 1-D array (numpy's default 'linear' method, the same
    float operations, so the same result to the bit) by one partial sort: ~25x cheaper for
    a few hundred values (`np.percentile` itself costs ~65 us there)."""
    n = len(x)
    if n == 0 or not np.isfinite(x).all():
        return float(np.percentile(x, q))
    v = (n - 1) * (q / 100)
    lo = min(int(math.floor(v)), n - 1)
    hi = min(lo + 1, n - 1)
    part = np.partition(x, [lo, hi]) if hi > lo else np.partition(x, lo)
    a, b = float(part[lo]), float(part[hi])
    g = v - lo
    diff = b - a
    return b - diff * (1 - g) if g >= 0.5 else a + diff * g


@dataclass
class TwoViewResult:
    """Outcome of `check_two_view`."""
    inliers: np.ndarray      # (N,) bool: keep these tracks
    model: str               # 'E' essential matrix, 'R' rotation only, 'skip' no decision
    parallax_px: float       # 80th percentile of the rotation-compensated motion (px units)
    inlier_ratio: float      # fraction of correspondences the chosen model explains
    hypotheses: int          # hypotheses scored
    E: np.ndarray | None = None   # the essential matrix when model == 'E'


def _msac(residual_fn, fit_fn, n: int, k: int, thr: float, rng: np.random.Generator,
          max_hyp: int, batch: int, confidence: float):
    """Vectorised LO-MSAC: batches of minimal samples; every new best model is re-fitted by
    least squares on its inliers (kept if that lowers the cost) before the RANSAC bound
    ``log(1 - confidence) / log(1 - w^k)`` is updated. Returns (model, residuals, hypotheses)."""
    best_cost, best_model, best_res = math.inf, None, None
    drawn = 0
    needed = max_hyp
    thr2 = thr * thr

    def cost_of(res):
        return np.minimum(res * res, thr2).sum(axis=-1)

    while drawn < min(needed, max_hyp):
        h = min(batch, max_hyp - drawn)
        idx = rng.integers(0, n, size=(h, k))
        models = fit_fn(idx)
        res = residual_fn(models)                           # (h, n), px units
        cost = cost_of(res)
        j = int(np.argmin(cost))
        drawn += h
        if cost[j] >= best_cost:
            continue
        best_cost, best_model, best_res = float(cost[j]), models[j], res[j]
        for _ in range(3):                                  # local optimisation
            inl = np.flatnonzero(best_res < thr)
            if len(inl) <= k:
                break
            model = fit_fn(inl[None, :])[0]
            r = residual_fn(model[None])[0]
            c = float(cost_of(r))
            if c >= best_cost:
                break
            best_cost, best_model, best_res = c, model, r
        w = float(np.mean(best_res < thr))
        if w >= 1.0:
            needed = 0
        elif w > 0:
            denom = math.log(max(1e-12, 1.0 - w ** k))
            needed = int(math.ceil(math.log(1.0 - confidence) / denom)) if denom < 0 else max_hyp
    return best_model, best_res, drawn


def _robust_rotation(f1, f2, inv_scale, c_px: float, iterations: int = 4) -> np.ndarray:
    """Rotation f2 ~ R f1 by iteratively reweighted Kabsch (Cauchy weights, scale c_px)."""
    w = np.ones(len(f1))
    R = np.eye(3)
    for _ in range(iterations):
        R = rotation_kabsch(f1[None], f2[None], w[None])[0]
        r = rotation_residual(R[None], f1, f2)[0] * inv_scale
        w = 1.0 / (1.0 + (r / c_px) ** 2)
    return R


#: `check_two_view` keeps every track without an MSAC when the least-squares E of all of them
#: leaves none beyond this fraction of the threshold
ALL_INLIER_FRACTION = 0.5


def check_two_view(f1: np.ndarray, f2: np.ndarray, scale: np.ndarray, cfg,
                   rng: np.random.Generator) -> TwoViewResult:
    """Which of the correspondences f1[i] <-> f2[i] (unit rays, one camera, two frames) to keep.

    `scale` (N,) is the angle (rad) that one pixel subtends at each correspondence, so that all
    thresholds are in pixels whatever the position in the fisheye image. First a rotation-only
    model is fitted (3-ray Kabsch MSAC). If the rotation-compensated motion (parallax) of most
    tracks is below `cfg.min_parallax_px`, E is degenerate: the rotation model decides with the
    looser `cfg.rotation_threshold_px`. Otherwise an 8-point MSAC on the sphere decides with the
    Sampson angle and `cfg.threshold_px`; a model that explains fewer than
    `cfg.min_inlier_ratio` of the tracks rejects nothing ('skip').
    """
    n = len(f1)
    keep_all = np.ones(n, bool)
    if n < cfg.min_tracks:
        return TwoViewResult(keep_all, "skip", float("nan"), 1.0, 0)
    inv = 1.0 / scale

    def fit_R(idx):
        return rotation_kabsch(f1[idx], f2[idx])

    def res_R(R):
        return rotation_residual(R, f1, f2) * inv

    # does rotation alone explain the motion? A robust (IRLS, Cauchy) least-squares rotation
    # answers cheaply; only when it says 'nearly pure rotation' is a rotation MSAC run
    R = _robust_rotation(f1, f2, inv, cfg.rotation_threshold_px)
    rR = res_R(R[None])[0]
    hR = 0
    parallax = percentile_linear(rR, 80)
    if parallax < 2.0 * cfg.min_parallax_px:
        R, rR, hR = _msac(res_R, fit_R, n, 3, cfg.rotation_threshold_px, rng,
                          min(cfg.max_hypotheses, 2 * cfg.batch), cfg.batch, cfg.confidence)
        parallax = percentile_linear(rR, 80)
    if parallax < cfg.min_parallax_px:
        inl = rR < cfg.rotation_threshold_px
        ratio = float(inl.mean())
        if ratio < cfg.min_inlier_ratio:
            return TwoViewResult(keep_all, "skip", parallax, ratio, hR)
        return TwoViewResult(inl, "R", parallax, ratio, hR)

    def fit_E(idx):
        return essential_8pt(f1[idx], f2[idx])

    def res_E(E):
        return sampson_sphere(E, f1, f2) * inv

    # the common case, no outlier: one least-squares E of all tracks (what the MSAC's local
    # optimisation ends with) explains every track well inside the threshold. Then no track
    # is inconsistent with a rigid motion and the MSAC would reject none: skip it
    E = fit_E(np.arange(n)[None])[0]
    rE = res_E(E[None])[0]
    if float(rE.max()) < ALL_INLIER_FRACTION * cfg.threshold_px:
        return TwoViewResult(keep_all, "E", parallax, 1.0, hR + 1, E)
    E, rE, hE = _msac(res_E, fit_E, n, 8, cfg.threshold_px, rng, cfg.max_hypotheses,
                      cfg.batch, cfg.confidence)
    inl = rE < cfg.threshold_px
    ratio = float(inl.mean())
    if ratio < cfg.min_inlier_ratio:
        return TwoViewResult(keep_all, "skip", parallax, ratio, hR + hE)
    return TwoViewResult(inl, "E", parallax, ratio, hR + hE, E)


def depths_two_view(R: np.ndarray, t: np.ndarray, f1: np.ndarray, f2: np.ndarray):
    """Least-squares depths (l1, l2) with l2 f2 ~ R l1 f1 + t, and sin(parallax), per ray pair."""
    u = f1 @ R.T
    ab = (u * f2).sum(-1)
    at = u @ t
    bt = f2 @ t
    det = np.maximum(1.0 - ab * ab, 1e-300)
    return (-at + ab * bt) / det, (bt - ab * at) / det, np.sqrt(det)


def pose_from_essential(E: np.ndarray, f1: np.ndarray, f2: np.ndarray):
    """(R, t) with |t| = 1 of the four decompositions of E that puts most points in front."""
    from mvba.geometry.epipolar import decompose_essential

    Rs, ts = decompose_essential(E[None])
    best, best_n = None, -1
    for R, t in zip(Rs[0], ts[0]):
        l1, l2, _ = depths_two_view(R, t, f1, f2)
        n = int(np.count_nonzero((l1 > 0) & (l2 > 0)))
        if n > best_n:
            best, best_n = (R, t), n
    return best


def triangulate_rays(Rs, ts, fs) -> np.ndarray:
    """Homogeneous points (N, 4) seen along rays fs[k] (N, 3) by cameras x_k = R_k X + t_k w
    (linear, on the sphere: f_k x (R_k X + t_k w) = 0; points at infinity included)."""
    from mvba.geometry.rotation import skew

    rows = []
    for R, t, f in zip(Rs, ts, fs):
        P = np.hstack([R, t[:, None]])                       # (3, 4)
        rows.append(skew(f) @ P)                              # (N, 3, 4)
    A = np.concatenate(rows, axis=1)                          # (N, 3k, 4)
    # the null vector of A: eigenvector of the smallest eigenvalue of A^T A (4 x 4, batched;
    # cheaper than the SVD of A and as accurate for unit-ray rows)
    _, V = np.linalg.eigh(np.swapaxes(A, 1, 2) @ A)
    X = V[:, :, 0]
    # sign: in front of the first camera (w may be ~0 or slightly negative for far points)
    front = np.einsum("ni,ni->n", X[:, :3] @ Rs[0].T + X[:, 3:] * ts[0], fs[0])
    return X * np.where(front < 0, -1.0, 1.0)[:, None]


def check_three_view(f1, f2, f3, scale, cfg, rng) -> tuple[np.ndarray | None, dict]:
    """Which tracks (rays f1, f2, f3 of frames r1 < r2 < t) are one static point.

    Relative poses (r1 -> r2) and (r1 -> t) come from the two-view models (need 'E' for both);
    the ratio of the two unknown baselines is the median depth ratio of tracks with parallax;
    every track is then triangulated from its three rays and kept if its largest angular
    residual is below `cfg.three_view_threshold_px` (pixel units via `scale`). Returns
    (keep mask, info), or (None, info) when the motion does not allow the test.
    """
    info = {"model": "skip"}
    r13 = check_two_view(f1, f3, scale, cfg, rng)
    if r13.model != "E":
        return None, info
    r12 = check_two_view(f1, f2, scale, cfg, rng)
    if r12.model != "E":
        return None, info
    both = r13.inliers & r12.inliers
    if both.sum() < cfg.min_tracks:
        return None, info
    R12, t12 = pose_from_essential(r12.E, f1[both], f2[both])
    R13, t13 = pose_from_essential(r13.E, f1[both], f3[both])
    l12, _, s12 = depths_two_view(R12, t12, f1, f2)
    l13, _, s13 = depths_two_view(R13, t13, f1, f3)
    px = cfg.min_parallax_px * 2
    use = both & (l12 > 0) & (l13 > 0) & (s12 / scale > px) & (s13 / scale > px)
    if use.sum() < max(5, cfg.min_tracks // 2):
        return None, info
    ratio = float(np.median(l12[use] / l13[use]))
    Rs = [np.eye(3), R12, R13]
    ts = [np.zeros(3), t12, ratio * t13]
    fs = [f1, f2, f3]
    X = triangulate_rays(Rs, ts, fs)
    worst = np.zeros(len(f1))
    for R, t, f in zip(Rs, ts, fs):
        x = X[:, :3] @ R.T + X[:, 3:] * t
        x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-300)
        ang = 2.0 * np.arcsin(np.minimum(0.5 * np.linalg.norm(x - f, axis=1), 1.0))
        worst = np.maximum(worst, ang / scale)
    info = {"model": "3v", "ratio": ratio, "used": int(use.sum())}
    return worst < cfg.three_view_threshold_px, info
