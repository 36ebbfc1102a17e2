"""Minimal solver of the generalized 3-point pose problem (gP3P) for a multi-camera rig.

Given three rays of a rig (origin ``c_i`` and unit direction ``d_i`` in the rig frame, from any
cameras — one camera gives ordinary P3P) and their three finite world points ``P_i``, find every
``rig_from_world = (R, t)`` with ``R P_i + t = c_i + lambda_i d_i`` and ``lambda_i > 0`` (the point
in front along the ray: no x/z projection, so rays beyond 90 deg off-axis are fine).

Method (distance constraints, then elimination): rigidity gives three quadrics
``|c_i + l_i d_i - c_j - l_j d_j|^2 = |P_i - P_j|^2`` in (l1, l2, l3). Eliminating l2 (resultant of
two monic quadratics, ``(c1-c2)^2 + (b1-b2)(b1 c2 - b2 c1)``) and then l3 (reduction modulo
the (1,3) quadric) leaves one univariate
polynomial of degree <= 8 in l1, solved by batched companion-matrix eigenvalues. Each real
positive root gives (l1, l2, l3) (choosing the consistent root pair), polished by Newton on the
three quadrics, then (R, t) by absolute orientation (Kabsch) of the three point pairs.
Vectorised over K samples; work is done in a per-sample normalised frame for conditioning.
"""
from __future__ import annotations

import numpy as np

__all__ = ["solve_gp3p", "kabsch"]


def kabsch(P, Y):
    """Rotation/translation (R (K,3,3), t (K,3)) with ``Y ~ R P + t`` for point sets (K, n, 3)."""
    pm = P.mean(axis=1, keepdims=True)
    ym = Y.mean(axis=1, keepdims=True)
    Hm = np.swapaxes(P - pm, 1, 2) @ (Y - ym)                          # (K, 3, 3)
    U, _, Vt = np.linalg.svd(Hm)
    det = np.linalg.det(np.swapaxes(Vt, 1, 2) @ np.swapaxes(U, 1, 2))
    Dg = np.broadcast_to(np.eye(3), Hm.shape).copy()
    Dg[:, 2, 2] = np.sign(det) + (det == 0)
    R = np.swapaxes(Vt, 1, 2) @ Dg @ np.swapaxes(U, 1, 2)
    t = ym[:, 0] - (R @ pm[:, 0, :, None])[..., 0]
    return R, t


def _pmul(a, b):
    """Batched univariate polynomial product, coefficients in increasing power (K, n) x (K, m)."""
    out = np.zeros((a.shape[0], a.shape[1] + b.shape[1] - 1))
    for i in range(a.shape[1]):
        out[:, i:i + b.shape[1]] += a[:, i:i + 1] * b
    return out


def _pmul2(a, b):
    """Batched bivariate product (K, n1, m1) x (K, n2, m2), index [power of x, power of z]."""
    K, n1, m1 = a.shape
    _, n2, m2 = b.shape
    out = np.zeros((K, n1 + n2 - 1, m1 + m2 - 1))
    for i in range(n1):
        for j in range(m1):
            out[:, i:i + n2, j:j + m2] += a[:, i:i + 1, j:j + 1] * b
    return out


def _padd(a, b):
    n = max(a.shape[1], b.shape[1])
    out = np.zeros((a.shape[0], n))
    out[:, :a.shape[1]] += a
    out[:, :b.shape[1]] += b
    return out


def _real_roots(coef):
    """Roots of polynomials (K, n+1) (increasing power) -> (K, n) complex, NaN where missing.

    Leading coefficients below 1e-10 of the largest are dropped (degree falls) by deflating the
    companion matrix in a per-degree group.
    """
    K, n1 = coef.shape
    n = n1 - 1
    roots = np.full((K, n), np.nan + 0j)
    scale = np.max(np.abs(coef), axis=1, keepdims=True)
    scale[scale == 0] = 1.0
    c = coef / scale
    big = np.abs(c) > 1e-10
    deg = np.where(big.any(axis=1), n - np.argmax(big[:, ::-1], axis=1), 0)
    for dg in np.unique(deg):
        if dg < 1:
            continue
        sel = np.flatnonzero(deg == dg)
        cs = c[sel, :dg + 1]
        comp = np.zeros((len(sel), dg, dg))
        comp[:, 1:, :-1] = np.eye(dg - 1)
        comp[:, :, -1] = -cs[:, :dg] / cs[:, dg:dg + 1]
        roots[sel, :dg] = np.linalg.eigvals(comp)
    return roots


def _quad_roots(b, c):
    """Both roots of x^2 + b x + c (discriminant clipped at 0) -> (..., 2)."""
    disc = np.sqrt(np.maximum(b * b - 4.0 * c, 0.0))
    return np.stack([(-b - disc) / 2.0, (-b + disc) / 2.0], axis=-1)


def solve_gp3p(origins, directions, points, *, newton_iterations: int = 3):
    """All gP3P solutions of K samples.

    origins (K, 3, 3): ray origins c_i in the rig frame (m); directions (K, 3, 3): ray directions
    d_i in the rig frame (any norm); points (K, 3, 3): finite world points P_i (m).
    Returns (R (L, 3, 3), t (L, 3), sample (L,) int, depths (L, 3)): every real solution with
    positive depths; L <= 8 K. Degenerate samples (collinear points, coincident points) yield none.
    """
    c = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    P = np.asarray(points, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=2, keepdims=True)
    good, sc, pbar, cbar, Pn, cn, D2 = _normalised_frames(c, P)
    q = _quadrics(d, cn, D2)
    roots = _real_roots(_eliminate(q))                                 # (K, deg)
    x = roots.real
    ok = (np.abs(roots.imag) <= 1e-6 * (1.0 + np.abs(roots.real))) & (x > 0) & good[:, None]
    ok &= np.isfinite(x)
    ks, ri = np.nonzero(ok)
    x = x[ks, ri]
    if len(x) == 0:
        return np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0, int), np.zeros((0, 3))
    lam = _depths_of_roots(q, ks, x)
    lam, keep = _newton_polish(lam, d[ks], cn[ks], D2[ks], newton_iterations)
    ks, lam = ks[keep], lam[keep]
    if len(ks) == 0:
        return np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0, int), np.zeros((0, 3))
    Yk = cn[ks] + lam[:, :, None] * d[ks]
    R, tn = kabsch(Pn[ks], Yk)
    # back from the normalised frames: Y = sc Yn + cbar, P = sc Pn + pbar
    s_ = sc[ks]
    t = s_[:, None] * tn + cbar[ks, 0] - (R @ pbar[ks, 0, :, None])[..., 0]
    return R, t, ks, lam * s_[:, None]


def _normalised_frames(c, P):
    """Per sample: world points centred (pbar) and scaled by the mean side (sc), origins
    centred (cbar) and scaled alike. Returns (good (K,) non-degenerate, sc, pbar, cbar, Pn, cn,
    squared normalised sides D2 (K, 3): D12, D13, D23)."""
    pbar = P.mean(axis=1, keepdims=True)
    sides = np.linalg.norm(P[:, [0, 0, 1]] - P[:, [1, 2, 2]], axis=2)   # D12, D13, D23
    sc = sides.mean(axis=1)
    area = np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1)
    good = (sc > 0) & (area > 1e-6 * np.maximum(sides.max(axis=1), 1e-300) ** 2)
    sc = np.where(sc > 0, sc, 1.0)
    cbar = c.mean(axis=1, keepdims=True)
    Pn = (P - pbar) / sc[:, None, None]
    cn = (c - cbar) / sc[:, None, None]
    D2 = (sides / sc[:, None]) ** 2
    return good, sc, pbar, cbar, Pn, cn, D2


def _dot(u, v):
    return np.sum(u * v, axis=1)


def _quadrics(d, cn, D2) -> dict:
    """The three rigidity quadrics as monic quadratics with polynomial coefficients, depths
    (x, y, z) = (l1, l2, l3): e12 = y^2 + B1(x) y + C1(x), e23 = y^2 + B2(z) y + C2(z),
    e13 = z^2 + B3(x) z + C3(x); plus a23, k23 and the d.c terms e23 needs."""
    K = d.shape[0]
    d1, d2, d3 = d[:, 0], d[:, 1], d[:, 2]
    c12, c13, c23 = cn[:, 0] - cn[:, 1], cn[:, 0] - cn[:, 2], cn[:, 1] - cn[:, 2]
    a12, a13, a23 = _dot(d1, d2), _dot(d1, d3), _dot(d2, d3)
    k12 = _dot(c12, c12) - D2[:, 0]
    k13 = _dot(c13, c13) - D2[:, 1]
    k23 = _dot(c23, c23) - D2[:, 2]
    B1 = np.zeros((K, 2, 1)); B1[:, 0, 0] = -2 * _dot(d2, c12); B1[:, 1, 0] = -2 * a12
    C1 = np.zeros((K, 3, 1)); C1[:, 0, 0] = k12; C1[:, 1, 0] = 2 * _dot(d1, c12); C1[:, 2, 0] = 1
    B2 = np.zeros((K, 1, 2)); B2[:, 0, 0] = 2 * _dot(d2, c23); B2[:, 0, 1] = -2 * a23
    C2 = np.zeros((K, 1, 3)); C2[:, 0, 0] = k23; C2[:, 0, 1] = -2 * _dot(d3, c23); C2[:, 0, 2] = 1
    B3 = np.stack([-2 * _dot(d3, c13), -2 * a13], axis=1)
    C3 = np.stack([k13, 2 * _dot(d1, c13), np.ones(K)], axis=1)
    return dict(B1=B1, C1=C1, B2=B2, C2=C2, B3=B3, C3=C3, a23=a23, k23=k23,
                d2c23=_dot(d2, c23), d3c23=_dot(d3, c23))


def _pad2(a, n=5, m=5):
    out = np.zeros((a.shape[0], n, m))
    out[:, :a.shape[1], :a.shape[2]] = a
    return out


def _eliminate(q: dict):
    """The univariate polynomial (K, <= 9) in x = l1: y eliminated by the resultant of e12 and
    e23, then z by reduction modulo e13."""
    B1, C1, B2, C2, B3, C3 = (q[k] for k in ("B1", "C1", "B2", "C2", "B3", "C3"))
    dC = _pad2(C1, 3, 3) - _pad2(C2, 3, 3)
    dB = _pad2(B1, 2, 2) - _pad2(B2, 2, 2)
    cross = _pad2(_pmul2(B1, C2), 3, 3) - _pad2(_pmul2(B2, C1), 3, 3)
    F = _pad2(_pmul2(dC, dC)) + _pad2(_pmul2(dB, cross))               # (K, 5, 5): [x^i, z^j]
    f = [F[:, :, j] for j in range(5)]                                 # f_j(x)
    for j in (4, 3, 2):                                                # z^2 = -B3 z - C3
        f[j - 1] = _padd(f[j - 1], -_pmul(B3, f[j]))
        f[j - 2] = _padd(f[j - 2], -_pmul(C3, f[j]))
    Pz, Qz = f[1], f[0]
    return _padd(_padd(_pmul(Qz, Qz), -_pmul(_pmul(B3, Pz), Qz)), _pmul(C3, _pmul(Pz, Pz)))


def _horner(p, v):
    out = np.zeros_like(v)
    for i in range(p.shape[1] - 1, -1, -1):
        out = out * v + p[:, i]
    return out


def _depths_of_roots(q: dict, ks, x):
    """(L, 3) depths (x, y, z) of the roots x of samples ks: y from e12 and z from e13, the
    pair of their two roots each that best satisfies e23."""
    b3, c3 = _horner(q["B3"][ks], x), _horner(q["C3"][ks], x)
    zr = _quad_roots(b3, c3)                                            # (L, 2)
    b1, c1 = _horner(q["B1"][ks, :, 0], x), _horner(q["C1"][ks, :, 0], x)
    yr = _quad_roots(b1, c1)
    # pick (y, z) minimising |e23|
    yy = np.repeat(yr, 2, axis=1)
    zz = np.tile(zr, (1, 2))
    kk = ks[:, None]
    e23 = yy * yy + zz * zz - 2 * q["a23"][kk] * yy * zz + 2 * q["d2c23"][kk] * yy \
        - 2 * q["d3c23"][kk] * zz + q["k23"][kk]
    best = np.argmin(np.abs(e23), axis=1)
    return np.stack([x, yy[np.arange(len(x)), best], zz[np.arange(len(x)), best]], axis=1)


_PAIRS = ((0, 1, 0), (0, 2, 1), (1, 2, 2))


def _quadric_residuals(lam, dk, ck, Dk):
    """e_ij = |c_i + l_i d_i - c_j - l_j d_j|^2 - D_ij^2 (L, 3) and their Jacobian (L, 3, 3)."""
    Yk = ck + lam[:, :, None] * dk
    E = np.zeros((len(lam), 3))
    Jm = np.zeros((len(lam), 3, 3))
    for i, j, q in _PAIRS:
        diff = Yk[:, i] - Yk[:, j]
        E[:, q] = np.sum(diff * diff, axis=1) - Dk[:, q]
        Jm[:, q, i] = 2 * np.sum(diff * dk[:, i], axis=1)
        Jm[:, q, j] = -2 * np.sum(diff * dk[:, j], axis=1)
    return E, Jm


def _newton_polish(lam, dk, ck, Dk, iterations: int):
    """Newton on the three quadrics; returns (depths, keep: residual < 1e-6 and depths > 0)."""
    for _ in range(iterations):
        E, Jm = _quadric_residuals(lam, dk, ck, Dk)
        sing = np.abs(np.linalg.det(Jm)) < 1e-14
        Jm[sing] = np.eye(3)
        step = np.linalg.solve(Jm, E[..., None])[..., 0]
        lam = lam - np.where(sing[:, None], 0.0, step)
    E, _ = _quadric_residuals(lam, dk, ck, Dk)
    return lam, (np.max(np.abs(E), axis=1) < 1e-6) & np.all(lam > 0, axis=1)
