"""Points eliminated from whitened bundle-adjustment Jacobians by the Schur complement, sparse.

The reduced normal matrix ``S = J_c^T J_c - B H^-1 B^T`` (``H`` the 3x3 point blocks, ``B^T =
J_p^T J_c``) of the calibrating batch (`mvba.ba.colmap_batch`). Its unknowns are ordered frame
poses first (6 columns each, columns ``0:nf``), then the calibration (cam_from_rig and
intrinsics, columns ``nf:n``: a few dozen). A point's row block of ``B^T`` is sparse: the 6
columns of each frame that sees it plus the calibration columns. So ``B H^-1 B^T`` is summed by
parts (`PointSchur.finish`):

- calibration x calibration: one GEMM over all points of the dense (Q, 3, nc) calibration part;
- frame x calibration: per observation ``K_f^T (H^-1 B_c)`` (6 x nc), summed per frame;
- frame x frame: per point and pair of its frames ``U_i^T H^-1 U_j`` (6 x 6; ``U`` the point's
  3x6 block of a frame, its observations in that frame's cameras summed), summed per frame pair.

The work is ``sum_p (frames seeing p)^2`` 6x6 products instead of the dense
``(n x 3Q) (3Q x n)`` product (n = 3,100, Q = 23k on the 501-keyframe flight: 56-170 s).
"""
from __future__ import annotations

import numpy as np

__all__ = ["PointSchur", "reduced_normal_matrix", "sym3_inverse"]

_DENSE_BYTES = 1 << 27          # largest dense (3Q, nf) frame part of B^T (128 MB)



def sym3_inverse(H: np.ndarray) -> np.ndarray:
    """Inverses (N,3,3) of symmetric positive definite 3x3 matrices (N,3,3), closed form
    (adjugate / determinant; no per-matrix LAPACK call)."""
    a, b, c = H[:, 0, 0], H[:, 0, 1], H[:, 0, 2]
    d, e, f = H[:, 1, 1], H[:, 1, 2], H[:, 2, 2]
    A = d * f - e * e
    B = c * e - b * f
    Cc = b * e - c * d
    det = a * A + b * B + c * Cc
    inv = np.empty_like(H)
    inv[:, 0, 0], inv[:, 0, 1], inv[:, 0, 2] = A, B, Cc
    inv[:, 1, 0], inv[:, 1, 1], inv[:, 1, 2] = B, a * f - c * c, b * c - a * e
    inv[:, 2, 0], inv[:, 2, 1], inv[:, 2, 2] = Cc, b * c - a * e, a * d - b * b
    return inv / det[:, None, None]


def _dense_is_cheaper(nf: int, Q: int, pairs: float) -> bool:
    """Whether the frame part of B^T (3Q, nf) is better multiplied dense (BLAS GEMM, 2 nf^2 3Q
    flops) than sparse (scipy, ~108 multiply-adds per (point, frame, frame) triple, each ~30x
    a BLAS flop): dense for few frames seen by every point, sparse for long flights; never
    denser than `_DENSE_BYTES`."""
    return 3 * Q * nf * 8 <= _DENSE_BYTES and 2.0 * nf * nf * 3 * Q <= 30 * 108 * pairs


def _segment_sums(keys: np.ndarray, values: np.ndarray):
    """(unique keys, sums of `values` (m, ...) over equal keys) for `keys` (m,) sorted."""
    start = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    return keys[start], np.add.reduceat(values, start, axis=0)


class PointSchur:
    """Accumulates the points-eliminated normal equations over chunks of whole images
    (`add`), then eliminates the points (`finish`). Kept per chunk: the direct part
    ``L_i^T L_i`` per image (into S), the point blocks ``H_p`` (Q,3,3), ``J_p^T r`` (Q,3), the
    calibration part of ``B^T`` (Q, 3, n - nf) and the frame part per observation (O, 3, 6)."""

    def __init__(self, n: int, Q: int, intr, damping: float, gradient: bool, nf: int):
        self.n, self.Q, self.intr, self.damping = int(n), int(Q), intr, float(damping)
        self.nf = int(nf)                       # columns 0:nf frame poses, nf:n calibration
        self.S = np.zeros((n + 1, n + 1))      # row/column n: trash of the constant blocks
        self.g = np.zeros(n + 1) if gradient else None
        self.H = np.zeros((Q, 3, 3))
        self.gp = np.zeros((Q, 3))
        self.Bc = np.zeros((Q, 3, n - nf))      # calibration columns of J_p^T J_c
        self.obs_point: list = []               # per chunk (m,) point of each frame block
        self.obs_col: list = []                 # (m,) first column of its frame
        self.obs_K: list = []                   # (m, 3, 6) J_p^T J_frame
        self.any_point = False

    def add(self, Lo, Jpt, image, frame_col, sensor_col, cam, point, res=None) -> None:
        """Add observations whose images (keys `image` (m,)) are contiguous and complete (an
        image is never split between two calls). Arguments as `reduced_normal_matrix`'s."""
        n, S, g = self.n, self.S, self.g
        W = Lo.shape[2]
        bounds = np.flatnonzero(np.r_[True, image[1:] != image[:-1], True])
        first = bounds[:-1]
        # global column of every local column of each image (from its first observation); n
        # (the trash) where the block is not variable: every image has full-width slices
        cs = np.full((first.size, W), n, dtype=np.int64)
        fc, sc, cc = frame_col[first], sensor_col[first], cam[first]
        mf = fc >= 0
        cs[mf, 0:6] = fc[mf, None] + np.arange(6)
        ms = sc >= 0
        cs[ms, 6:12] = sc[ms, None] + np.arange(6)
        for c, (o0, k) in enumerate(self.intr):
            cs[cc == c, 12:12 + k] = o0 + np.arange(k)
        for i, (s0, e0) in enumerate(zip(bounds[:-1], bounds[1:])):
            cj = cs[i]
            if np.all(cj == n):
                continue
            Li = Lo[s0:e0].reshape(-1, W)           # (2 Oi, W) view
            S[np.ix_(cj, cj)] += Li.T @ Li          # repeated trash indices: only trash lost
            if res is not None:
                g[cj] += Li.T @ res[s0:e0].reshape(-1)
        mp = point >= 0
        if self.Q and np.any(mp):
            self.any_point = True
            self._add_points(Lo[mp], Jpt[mp], point[mp], frame_col[mp], sensor_col[mp],
                             cam[mp], None if res is None else res[mp])

    def _add_points(self, Lo, Jpt, pm, frame_col, sensor_col, cam, res) -> None:
        """Point blocks, J_p^T r and the two parts of B^T of observations with a point."""
        Q = self.Q
        for a in range(3):                      # symmetric: 6 sums over the observations
            for b in range(a, 3):
                w = np.bincount(pm, weights=Jpt[:, 0, a] * Jpt[:, 0, b] +
                                Jpt[:, 1, a] * Jpt[:, 1, b], minlength=Q)
                self.H[:, a, b] += w
                if b != a:
                    self.H[:, b, a] += w
        if res is not None:
            JtR = Jpt[:, 0, :] * res[:, 0:1] + Jpt[:, 1, :] * res[:, 1:2]
            for k in range(3):
                self.gp[:, k] += np.bincount(pm, weights=JtR[:, k], minlength=Q)
        K = np.einsum("mri,mrw->miw", Jpt, Lo)      # (m, 3, W) J_p^T L
        var = frame_col >= 0
        if np.any(var):
            self.obs_point.append(pm[var])
            self.obs_col.append(frame_col[var])
            self.obs_K.append(K[var, :, 0:6])
        nf = self.nf
        for c, (o0, k) in enumerate(self.intr):
            mc = cam == c
            if not np.any(mc):
                continue
            sc = np.unique(sensor_col[mc])
            slots, cols = [], []
            if sc.size == 1 and sc[0] >= 0:
                slots += list(range(6, 12))
                cols += list(range(int(sc[0]) - nf, int(sc[0]) - nf + 6))
            elif sc.size > 1:
                raise ValueError("one camera's observations with different sensor columns")
            slots += list(range(12, 12 + k))
            cols += list(range(o0 - nf, o0 - nf + k))
            if not slots:
                continue
            idx = np.flatnonzero(mc)
            idx = idx[np.argsort(pm[idx], kind="stable")]
            up, sums = _segment_sums(pm[idx], K[idx[:, None, None], np.arange(3)[None, :, None],
                                                np.array(slots)[None, None, :]])
            self.Bc[up[:, None, None], np.arange(3)[None, :, None],
                    np.array(cols)[None, None, :]] += sums

    def finish(self):
        """S (n, n); with a gradient (S, g (n,), point_step) -- see `reduced_normal_matrix`."""
        n, nf = self.n, self.nf
        Q = self.Q if self.any_point else 0
        S = self.S[:n, :n]
        if not Q:
            if self.g is None:
                return S
            return S, self.g[:n], lambda dc: np.zeros((0, 3))
        Hinv = sym3_inverse(self.H + self.damping * np.eye(3))
        HBc = np.matmul(Hinv, self.Bc)                       # (Q, 3, nc)
        nc = n - nf
        S[nf:, nf:] -= self.Bc.reshape(3 * Q, nc).T @ HBc.reshape(3 * Q, nc)
        op, ocol, K = (np.concatenate(x) if x else np.zeros((0,) + s, t) for x, s, t in (
            (self.obs_point, (), np.int64), (self.obs_col, (), np.int64),
            (self.obs_K, (3, 6), float)))
        self._frame_parts(S, op, ocol, K, Hinv, HBc)
        if self.g is None:
            return S
        Hg = np.einsum("qij,qj->qi", Hinv, self.gp)           # H^-1 J_p^T r (Q, 3)
        g = self.g[:n].copy()
        g[nf:] -= np.einsum("qil,qi->l", self.Bc, Hg)
        gf = np.einsum("oik,oi->ok", K, Hg[op])                # (O, 6)
        g[:nf] -= np.bincount((ocol[:, None] + np.arange(6)).ravel(), weights=gf.ravel(),
                              minlength=nf)[:nf]
        gp, Bc = self.gp, self.Bc

        def point_step(dc: np.ndarray) -> np.ndarray:
            v = gp + np.einsum("qil,l->qi", Bc, dc[nf:])
            Kd = np.einsum("oik,ok->oi", K, dc[ocol[:, None] + np.arange(6)])
            for i in range(3):
                v[:, i] += np.bincount(op, weights=Kd[:, i], minlength=Q)
            return -np.einsum("qij,qj->qi", Hinv, v)

        return S, g, point_step

    def _frame_parts(self, S, op, ocol, K, Hinv, HBc) -> None:
        """S[frame rows, *] -= U^T H^-1 [U | B_c] with U (3Q, nf) the sparse frame part of
        B^T: per point and frame that sees it, a 3x6 block (its observations in that frame's
        cameras summed). Two products, frame x frame and frame x calibration: scipy sparse, or
        dense where that is cheaper (`_dense_is_cheaper`)."""
        import scipy.sparse as sp

        nf, Q = self.nf, self.Q
        if not op.size:
            return
        NF = nf // 6
        order = np.lexsort((ocol, op))              # point-major, then frame
        ukey, U = _segment_sums(op[order] * NF + ocol[order] // 6, K[order])   # (u, 3, 6)
        up, uf = ukey // NF, ukey % NF
        rows = np.broadcast_to((3 * up)[:, None, None] + np.arange(3)[None, :, None], U.shape)
        cols = np.broadcast_to((6 * uf)[:, None, None] + np.arange(6)[None, None, :], U.shape)
        HU = np.matmul(Hinv[up], U)                 # (u, 3, 6)
        pairs = float(np.sum(np.bincount(up, minlength=Q).astype(float) ** 2))
        if _dense_is_cheaper(nf, Q, pairs):
            Usp = np.zeros((3 * Q, nf))
            Usp[rows, cols] = U                     # (point, frame) unique: no sums needed
            HUsp = np.zeros((3 * Q, nf))
            HUsp[rows, cols] = HU
            S[:nf, :nf] -= Usp.T @ HUsp
        else:
            Usp = sp.csr_matrix((U.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * Q, nf))
            HUsp = sp.csr_matrix((HU.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * Q, nf))
            S[:nf, :nf] -= (Usp.T @ HUsp).toarray()
        if nf < self.n:
            block = Usp.T @ HBc.reshape(3 * Q, self.n - nf)       # (nf, nc)
            S[:nf, nf:] -= block
            S[nf:, :nf] -= block.T


def reduced_normal_matrix(Lo, Jpt, image, frame_col, sensor_col, intr, cam, point, Q, n,
                          damping, res=None):
    """Points-eliminated normal matrix ``S = J_c^T J_c - J_c^T J_p (J_p^T J_p + d I)^-1 J_p^T J_c``
    (n, n) of whitened per-observation Jacobians.

    `Lo` (O,2,W) local Jacobians [frame pose 0:6 | cam_from_rig 6:12 | intrinsics 12:12+k] and
    `Jpt` (O,2,3) w.r.t. the Euclidean point; `image` (O,) image key; `frame_col`, `sensor_col`
    (O,) first global column of the observation's pose / sensor block (-1: constant; frame
    columns before every calibration column); `intr` per camera (first column, count); `cam`
    (O,); `point` (O,) variable point index (-1: constant); `damping` d added to every point
    block (as COLMAP's estimator does). One pass over the images (`PointSchur`).

    With `res` (O,2) whitened residuals (same order and weighting as `Lo`) it returns
    ``(S, g, point_step)`` instead: the reduced gradient ``g = J_c^T r - B H^-1 J_p^T r`` (n,)
    and ``point_step(dc) -> (Q,3) = -H^-1 (J_p^T r + B^T dc)``, the back-substitution of a
    Gauss-Newton step ``S dc = -g``.
    """
    bounds = np.flatnonzero(np.r_[True, image[1:] != image[:-1], True])
    runs = image[bounds[:-1]]
    if np.unique(runs).size != runs.size:           # images not contiguous: sort once
        order = np.argsort(image, kind="stable")
        Lo, Jpt, image, point = Lo[order], Jpt[order], image[order], point[order]
        frame_col, sensor_col, cam = frame_col[order], sensor_col[order], cam[order]
        res = None if res is None else res[order]
    calib = [int(s) for s in np.unique(sensor_col) if s >= 0] + [o for o, k in intr if k]
    nf = min(calib + [n])
    acc = PointSchur(n, Q, intr, damping, res is not None, nf)
    acc.add(Lo, Jpt, image, frame_col, sensor_col, cam, point, res)
    return acc.finish()
