"""Block-profile (envelope) Cholesky of the reduced camera system, with partial re-factorisation.

The reduced camera system of `RayBundleAdjuster` has one 6x6 block per pair of keyframes that
observe a common point. Keyframes are ordered as they come (recent ones last, iSAM's order), so
row ``i`` of the lower triangle is non-zero only from its *first* co-visible keyframe
``first[i]`` to the diagonal: a profile (envelope). Cholesky keeps the envelope (no fill outside
it), so the factor ``L`` is stored in the same layout as the matrix.

Partial re-factorisation: the columns ``< j0`` of ``L`` depend only on the columns ``< j0`` of
the matrix; when an update changes blocks in rows and columns ``>= j0`` only, rows ``>= j0`` of
``L`` are recomputed and the rest kept (iSAM's "variables after the first changed one"). The
forward solution ``y = L^-1 rhs`` is cached the same way. The back substitution runs from the
last row towards the first and stops (iSAM2's wildfire) once the rows that reach further back
changed their solution by less than a threshold (0: the exact full back substitution).

Rows are processed in chunks of `chunk` block rows as dense BLAS-3 problems:
``X = S[c, F:a] L[F:a, F:a]^-T``, ``L[c, c] = chol(S[c, c] - X X^T)`` with ``F`` the first
column any row of chunk ``c = [a, b)`` reaches. Marginal covariances come from the block
Takahashi recurrence on the same envelope (`inverse_envelope`).

Stale factor (`StaleFactorPCG`): where re-factorising from the first changed row costs more
than a CG solve, only the trailing rows are re-factorised and the system is solved by CG
preconditioned with the partly stale factor; once CG needs many iterations, the next solve
*refreshes* every stale row, in float32 (a preconditioner only: about twice the BLAS rate;
the columns before its first row are kept exact), then solves by CG (one iteration, measured).
A direct solve re-factorises every stale or float32 row in float64 (`single_from`, `dirty`).

Storage: block ``(i, j)``, ``first[i] <= j <= i``, at ``off[i] + j - first[i]`` of a flat
``(n, 6, 6)`` array; a row whose envelope grows is moved to the end (the hole is reclaimed by
`_compact`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.linalg as sla

from mvba.ba.blas import blas_threads

__all__ = ["ProfileCholesky", "StaleFactorPCG"]

B = 6   # block size (pose dimension)


@dataclass(frozen=True)
class StaleFactorPCG:
    """When to solve by CG preconditioned with a partly stale factor instead of
    re-factorising (`ProfileCholesky.solve`)."""
    tolerance: float = 1e-3          # stop at sqrt(r^T M^-1 r) <= this: the energy norm of
    #                                  the error sqrt(e^T A e) (sigma units of the whitened
    #                                  system) up to the spread of the eigenvalues of M^-1 A
    max_iterations: int = 30         # not converged: re-factorise and solve directly
    refresh_iterations: int = 8      # more CG iterations than this: the next solve is direct
    cost_ratio: float = 1.5          # use PCG when re-factorising costs more than this times it
    block_cost: float = 80.0         # PCG cost per envelope block in units of one block row
    #                                  squared of the re-factorisation (measured: a dense 230-
    #                                  keyframe loop 2x faster by PCG, a 300-keyframe line
    #                                  re-linearisation burst 0.8x; docs/incremental_ba.md)
    single_refresh: bool = True      # the refresh re-factorises the stale rows in float32 (a
    #                                  preconditioner only, ~2x the BLAS rate) and solves by
    #                                  CG with it, instead of the float64 direct solve
    single_precondition: bool = True  # the CG's two triangular passes per iteration with a
    #                                  float32 copy of the factor (half their memory traffic;
    #                                  residuals, products with A and the iterates float64)
    single_tail: bool = True         # the trailing rows a stale-factor solve re-factorises
    #                                  in float32 too (they only precondition its CG)


def _shifted_cholesky(C: np.ndarray, rel: float = 1e-9) -> np.ndarray:
    """Cholesky factor of C + d I for a chunk C (m, m) of the reduced system that is not
    numerically positive definite: a pose with fewer active rays than its degrees of freedom,
    or a direction whose information is below the round-off of the elimination. First the
    damping d = rel * mean |diag C| (Levenberg, acting on the weak directions only); if that
    is not enough, the shift past the smallest eigenvalue, d = 1.5 max(-lambda_min, 0) + that."""
    scale = float(np.abs(np.diag(C)).mean()) * rel + 1e-12
    eye = np.eye(len(C))
    try:
        return np.linalg.cholesky(C + scale * eye)
    except np.linalg.LinAlgError:
        lam = float(np.linalg.eigvalsh(C)[0])
        return np.linalg.cholesky(C + (1.5 * max(-lam, 0.0) + scale) * eye)


class ProfileCholesky:
    """Symmetric block matrix ``A = diag(D) - W`` (W in a lower block profile, D per-row 6x6
    blocks given at solve time) with its cached, partially re-factorised Cholesky factor.

    Rows flagged `fixed` at solve time are excluded (identity rows, zero solution)."""

    def __init__(self, chunk: int = 32):
        self.chunk = int(chunk)
        # BLAS threads for re-factorisations of at least `large_rows` rows (1: the caller's)
        self.large_threads = 1
        self.large_rows = 256
        self.n = 0
        self.first = np.zeros(0, np.int64)
        self.off = np.zeros(0, np.int64)
        self.W = np.zeros((0, B, B))
        self.L = np.zeros((0, B, B))
        self.Z = None                      # inverse on the envelope (after `inverse_envelope`)
        self.used = 0
        self.garbage = 0
        self.dirty = 0                     # first row whose factor row is out of date
        self.D = np.zeros((0, B, B))       # diagonal terms of the last factorisation
        self.fixed = np.zeros(0, bool)
        self.rhs = np.zeros((0, B))        # right-hand side of the cached forward solution
        self.y = np.zeros((0, B))          # cached L^-1 rhs
        self.x = np.zeros((0, B))          # last solution
        self.last_refactor_rows = 0        # rows re-factorised by the last `solve`
        self.last_backsub_rows = 0         # rows back-substituted by the last `solve`
        self.last_pcg_iterations = 0       # PCG iterations of the last `solve` (0: direct)
        self.last_shifted_chunks = 0       # chunks of the last `solve` made positive definite
        #                                    by a diagonal shift (`_shifted_cholesky`)
        self.factored = 0                  # rows that have a factor row (stale or not)
        self.refresh = False               # the stale factor needed many CG iterations: refresh
        # dense factor rows per aligned chunk a: (F, end, L[a:end, F:end]) as `_gather` gives
        # them (entries outside the envelope zero), kept from the last re-factorisation
        self._chunk_L: dict[int, tuple[int, int, np.ndarray]] = {}
        # float32 copies of cached chunks for single-precision refreshes (same keys, dropped
        # with their chunk)
        self._chunk_L32: dict[int, np.ndarray] = {}
        # first row whose factor row was computed in float32 (a preconditioner only; inexact
        # in its columns >= single_from, the refresh keeps those before exact): a direct
        # solve re-factorises from there; None: none
        self.single_from: int | None = None
        # dense matrix chunks of the PCG (`_matrix_chunk`): aligned chunk a -> (F, c, D[a:c],
        # fixed[F:c], A[a:c, F:a], A[a:c, a:c] symmetric), kept while no block of W in rows
        # a..c-1 changes (`_make_room` drops them); made by the first PCG solve, so a flight
        # that never takes the PCG keeps none
        self._chunk_A: dict[int, tuple] = {}

    # ------------------------------------------------------------------ storage
    def _reserve(self, extra: int) -> None:
        need = self.used + extra
        if need <= len(self.W):
            return
        cap = max(need, 2 * len(self.W), 256)
        for name in ("W", "L"):
            old = getattr(self, name)
            new = np.zeros((cap, B, B))
            new[:self.used] = old[:self.used]
            setattr(self, name, new)

    def grow(self, n: int) -> None:
        """Append rows until there are `n` (each with only its diagonal block)."""
        k = n - self.n
        if k <= 0:
            return
        self._reserve(k)
        self.first = np.r_[self.first, np.arange(self.n, n)]
        self.off = np.r_[self.off, self.used + np.arange(k)]
        self.W[self.used:self.used + k] = 0.0
        self.L[self.used:self.used + k] = 0.0
        self.used += k
        for name in ("D", "rhs", "y", "x"):
            old = getattr(self, name)
            setattr(self, name, np.concatenate([old, np.zeros((k,) + old.shape[1:])]))
        self.fixed = np.r_[self.fixed, np.zeros(k, bool)]
        self.dirty = min(self.dirty, self.n)
        self.n = n

    def _extend(self, rows: np.ndarray, new_first: np.ndarray) -> None:
        """Grow the envelope of `rows` (unique) to start at `new_first` (< current first)."""
        lens = rows - new_first + 1
        self._reserve(int(lens.sum()))
        for r, f0, m in zip(rows.tolist(), new_first.tolist(), lens.tolist()):
            o, f = self.off[r], self.first[r]
            k = r - f + 1
            s = self.used
            self.W[s:s + m] = 0.0
            self.L[s:s + m] = 0.0
            self.W[s + f - f0:s + m] = self.W[o:o + k]
            self.L[s + f - f0:s + m] = self.L[o:o + k]
            self.off[r], self.first[r] = s, f0
            self.used += m
            self.garbage += k
        if self.garbage > self.used // 2:
            self._compact()

    def _compact(self) -> None:
        lens = np.arange(self.n) - self.first + 1
        src = self._ranges(self.off, lens)
        self.W[:len(src)] = self.W[src]
        self.L[:len(src)] = self.L[src]
        self.off = np.r_[0, np.cumsum(lens)[:-1]].astype(np.int64)
        self.used = len(src)
        self.garbage = 0

    @staticmethod
    def _ranges(starts: np.ndarray, lens: np.ndarray) -> np.ndarray:
        """Concatenation of arange(s, s + m) for every (s, m)."""
        tot = int(lens.sum())
        if tot == 0:
            return np.zeros(0, np.int64)
        base = np.repeat(starts - np.r_[0, np.cumsum(lens)[:-1]], lens)
        return base + np.arange(tot)

    def add_blocks(self, i: np.ndarray, j: np.ndarray, blocks: np.ndarray) -> None:
        """W[i, j] += blocks (n, 6, 6) for pairs i >= j (unique pairs; for i == j the full
        symmetric block). Grows envelopes as needed and marks the factor out of date."""
        if len(i) == 0:
            return
        self._make_room(i, j)
        self.W[self.off[i] + j - self.first[i]] += blocks

    def add_dense(self, keys: np.ndarray, pairs: np.ndarray, A: np.ndarray) -> None:
        """W[keys[a], keys[b]] += block (a, b) of the symmetric (6n, 6n) matrix `A` for the
        block pairs a >= b where `pairs[a, b]` (keys (n,) sorted, unique; only the lower
        triangle of `A` is read, and in Fortran order, as dsyrk writes it, without a copy):
        `add_blocks` of those blocks without gathering them, one slice add per run of
        consecutive keyframes in a row (the diagonal blocks, made symmetric, in one add).
        Bit-identical to `add_blocks`."""
        n = len(keys)
        a, b = np.nonzero(np.tril(pairs))
        if not len(a):
            return
        i, j = keys[a], keys[b]
        self._make_room(i, j)
        V = A.T.reshape(n, B, n, B)                 # V[b, c, a, r] = A[6a + r, 6b + c]
        d = a == b
        if d.any():
            Gd = np.tril(V[b[d], :, a[d], :].transpose(0, 2, 1))
            self.W[self.off[i[d]] + j[d] - self.first[i[d]]] += \
                Gd + np.swapaxes(np.tril(Gd, -1), 1, 2)
        a, b, i, j = a[~d], b[~d], i[~d], j[~d]
        if not len(a):
            return
        brk = np.r_[True, (a[1:] != a[:-1]) | (b[1:] != b[:-1] + 1) | (j[1:] != j[:-1] + 1)]
        starts = np.flatnonzero(brk).tolist()
        ends = starts[1:] + [len(a)]
        o = (self.off[i] + j - self.first[i]).tolist()
        a, b = a.tolist(), b.tolist()
        W = self.W
        for s, e in zip(starts, ends):
            W[o[s]:o[s] + e - s] += V[b[s]:b[e - 1] + 1, :, a[s], :].transpose(0, 2, 1)

    def _make_room(self, i: np.ndarray, j: np.ndarray) -> None:
        """Grow the envelopes of rows i to hold blocks (i, j) and mark the factor out of
        date from the first live column."""
        if self._chunk_A:
            for a in (np.unique(i // self.chunk) * self.chunk).tolist():
                self._chunk_A.pop(a, None)
        out = j < self.first[i]
        if np.any(out):
            need = np.full(self.n, np.iinfo(np.int64).max)
            np.minimum.at(need, i[out], j[out])
            grow = np.flatnonzero(need < self.first)
            self._extend(grow, need[grow])
        # blocks in rows or columns of fixed rows (as of the last solve) do not enter A
        live = ~(self.fixed[i] | self.fixed[j])
        if np.any(live):
            self.dirty = min(self.dirty, int(j[live].min()))

    def reset(self) -> None:
        """W <- 0 (envelopes kept); the factor is out of date."""
        self.W[:self.used] = 0.0
        self.dirty = 0
        self.factored = 0
        self.single_from = None
        self._chunk_L, self._chunk_L32, self._chunk_A = {}, {}, {}

    def state(self) -> tuple:
        return (self.first.copy(), self.off.copy(), self.W[:self.used].copy(), self.used,
                self.garbage)

    def restore(self, s: tuple) -> None:
        first, off, W, used, garbage = s
        self.first, self.off, self.used, self.garbage = first.copy(), off.copy(), used, garbage
        self._reserve(0)
        self.W[:used] = W
        self.dirty = 0
        self.factored = 0                  # L does not match the restored layout
        self.single_from = None
        self._chunk_L, self._chunk_L32, self._chunk_A = {}, {}, {}

    # ------------------------------------------------------------------ dense gathers
    def _gather(self, arr: np.ndarray, a: int, c: int, F: int, fixed: np.ndarray | None,
                dtype=np.float64) -> np.ndarray:
        """Dense lower part of rows a..c-1, columns F..c-1 of `arr` ((c-a)*6, (c-F)*6), as
        `dtype` (rounded once, no float64 copy first)."""
        rows = np.arange(a, c)
        lo = np.maximum(self.first[a:c], F)
        cnt = rows - lo + 1
        ri = np.repeat(rows, cnt)
        cj = self._ranges(lo, cnt)
        # (row, 6, column, 6) layout: the dense matrix is a view of it, no transposed copy
        D = np.zeros((c - a, B, c - F, B), dtype)
        D[ri - a, :, cj - F, :] = arr[self.off[ri] + cj - self.first[ri]]
        if fixed is not None:
            D[fixed[a:c]] = 0.0
            D[:, :, fixed[F:c]] = 0.0
        return D.reshape((c - a) * B, (c - F) * B)

    def _scatter_L(self, a: int, c: int, F: int, dense: np.ndarray) -> None:
        rows = np.arange(a, c)
        lo = np.maximum(self.first[a:c], F)
        cnt = rows - lo + 1
        ri = np.repeat(rows, cnt)
        cj = self._ranges(lo, cnt)
        D = dense.reshape(c - a, B, c - F, B)
        self.L[self.off[ri] + cj - self.first[ri]] = D[ri - a, :, cj - F, :]

    def _keep_chunk(self, a: int, c: int, F: int, dense: np.ndarray,
                    dense32: np.ndarray | None = None) -> None:
        """Cache the dense factor rows a..c-1 (columns F..c-1) of an aligned chunk, with the
        entries left of each row's envelope set to 0 as `_gather` returns them (and their
        float32 copy `dense32` when given). The arrays are kept, not copied: the caller gives
        them up."""
        if a % self.chunk:
            return
        kept = [d for d in (dense, dense32) if d is not None]
        for r in np.flatnonzero(self.first[a:c] > F):
            for d in kept:
                d[B * r:B * r + B, :(int(self.first[a + r]) - F) * B] = 0.0
        self._chunk_L[a] = (F, c, dense)
        if dense32 is None:
            self._chunk_L32.pop(a, None)
        else:
            self._chunk_L32[a] = dense32

    def _cached_chunk(self, b: int) -> tuple[int, int, np.ndarray] | None:
        """The cached dense rows of the aligned chunk starting at b, if still valid."""
        got = self._chunk_L.get(b)
        if got is None:
            return None
        F, c, dense = got
        if c != min(b + self.chunk, self.n) or F != int(self.first[b:c].min()):
            return None
        return got

    def _cached_chunk32(self, b: int) -> tuple[int, int, np.ndarray] | None:
        """`_cached_chunk` in float32 (converted once, kept with the chunk)."""
        got = self._cached_chunk(b)
        if got is None:
            return None
        d32 = self._chunk_L32.get(b)
        if d32 is None:
            d32 = self._chunk_L32[b] = got[2].astype(np.float32)
        return got[0], got[1], d32

    def _dense_L(self, r0: int, r1: int, F: int) -> np.ndarray:
        """L[r0:r1, F:r1] dense (as `_gather(self.L, r0, r1, F, None)`), from the cached chunks
        where they are valid (r1 aligned to a chunk or the end), else gathered. One whole
        chunk is returned without a copy (read only)."""
        if r0 % self.chunk == 0 and r1 == min(r0 + self.chunk, self.n):
            got = self._cached_chunk(r0)
            if got is not None and got[0] == F:
                return got[2]
        out = np.zeros(((r1 - r0) * B, (r1 - F) * B))
        for b in range((r0 // self.chunk) * self.chunk, r1, self.chunk):
            got = self._cached_chunk(b)
            if got is None or got[1] > r1:
                return self._gather(self.L, r0, r1, F, None)
            Fb, c, dense = got
            lo = max(b, r0)
            f0 = max(Fb, F)
            out[(lo - r0) * B:(c - r0) * B, (f0 - F) * B:(c - F) * B] = \
                dense[(lo - b) * B:, (f0 - Fb) * B:]
        return out

    def dense(self, D: np.ndarray | None = None) -> np.ndarray:
        """The full symmetric matrix diag(D) - W (tests, small problems)."""
        A = -self._gather(self.W, 0, self.n, 0, None)
        A = np.tril(A) + np.tril(A, -1).T
        if D is not None:
            for r in range(self.n):
                A[B * r:B * r + B, B * r:B * r + B] += D[r]
        return A

    # ------------------------------------------------------------------ factor and solve
    def _chunk_matrix(self, a: int, c: int, F: int, D, fixed, dtype=np.float64
                      ) -> tuple[np.ndarray, np.ndarray]:
        """(A[a:c, F:a], A[a:c, a:c] symmetric) of A = diag(D) - W (fixed rows and columns:
        identity), gathered as `dtype`."""
        S = self._gather(self.W, a, c, F, fixed, dtype)
        np.negative(S, out=S)
        w = (a - F) * B
        Cd = np.tril(S[:, w:]) + np.tril(S[:, w:], -1).T
        k = np.arange(c - a)
        Cd.reshape(c - a, B, c - a, B)[k, :, k, :] += \
            np.where(fixed[a:c, None, None], np.eye(B), D[a:c])
        return S[:, :w], Cd

    def _refactor(self, j0: int, shift: bool = False, keep: int | None = None,
                  single: bool = False) -> None:
        """Rows j0.. of L (and of the forward solution y) from rows < j0. `shift`: make a
        chunk that is not positive definite so by a diagonal shift (preconditioner only).
        `keep`: the matrix changed in rows and columns >= keep only (W, D; not the fixed
        rows), so the factor's columns < keep are unchanged in every row and reused.
        `single`: computed in float32 (a preconditioner only; y is not updated)."""
        if j0 % self.chunk:
            a0 = (j0 // self.chunk) * self.chunk
            self._chunk_L = {b: v for b, v in self._chunk_L.items() if b < a0}
            self._chunk_L32 = {b: v for b, v in self._chunk_L32.items() if b < a0}
        dtype = np.float32 if single else np.float64
        for a in range(j0, self.n, self.chunk):
            c = min(a + self.chunk, self.n)
            F = int(self.first[a:c].min())
            w = (a - F) * B
            if self._chunk_A and a % self.chunk == 0:
                # a PCG solve made the matrix chunks (aligned ones): reuse and keep them
                S_left, C = self._matrix_chunk(a, c, F, self.D, self.fixed)
                S_left = S_left.astype(dtype, copy=False)
                C = C.astype(dtype)                 # a copy: updated in place below
            else:
                S_left, C = self._chunk_matrix(a, c, F, self.D, self.fixed, dtype)
            if not single:
                rhs = self.rhs[a:c].reshape(-1).copy()
                rhs[np.repeat(self.fixed[a:c], B)] = 0.0
            dense = np.empty((len(C), w + len(C)), dtype)   # the factor rows L[a:c, F:c]
            if w:
                X = self._left_factor_rows(S_left, a, c, F, keep, out=dense[:, :w],
                                           single=single)
                C -= X @ X.T
                if not single:
                    rhs -= X @ self.y[F:a].reshape(-1)
            try:
                Lc = np.linalg.cholesky(C)
            except np.linalg.LinAlgError:
                self.last_shifted_chunks += 1
                if shift:
                    # a preconditioner only (stale leading rows): shift to positive definite
                    lam = float(np.linalg.eigvalsh(C)[0])
                    d = max(-lam, 0.0) * 1.5 + np.abs(np.diag(C)).mean() * 1e-6 + 1e-12
                    Lc = np.linalg.cholesky(C + d * np.eye(len(C)))
                else:
                    Lc = _shifted_cholesky(C)
            dense[:, w:] = Lc
            d32 = None
            if single:       # the reused columns stay exact (float64) in the factor
                k = (min(max(keep, F), a) - F) * B if keep is not None and w else 0
                d32, dense = dense, dense.astype(np.float64)
                if k:
                    dense[:, :k] = self._kept_columns(a, c, F, k)
            else:
                self.y[a:c] = sla.solve_triangular(Lc, rhs, lower=True,
                                                   check_finite=False).reshape(-1, B)
            self._scatter_L(a, c, F, dense)
            self._keep_chunk(a, c, F, dense, d32)

    def _left_factor_rows(self, S_left: np.ndarray, a: int, c: int, F: int,
                          keep: int | None, out: np.ndarray | None = None,
                          single: bool = False) -> np.ndarray:
        """L[a:c, F:a] of a chunk from its matrix rows S[a:c, F:a]: X = S L[F:a, F:a]^-T, by
        block forward substitution over the factor's aligned chunks of rows b..e,
        X_b = (S_b - X[:, :b] L[b:e, :b]^T) L[b:e, b:e]^-T, with each chunk's cached dense
        rows as the operands in place (no dense copy of the window L[F:a, F:a]: measured
        15 % of a re-factorisation, docs/incremental_ba.md 3.9). The columns < `keep` are
        taken from the current factor (unchanged) and only the others solved for. Written
        into `out` ((c-a)*6, (a-F)*6) when given. `single`: in float32 (S_left and out too)."""
        s = F if keep is None else min(max(keep, F), a)
        X = np.empty((S_left.shape[0], (a - F) * B), S_left.dtype) if out is None else out
        cached = self._cached_chunk32 if single else self._cached_chunk
        k = (s - F) * B
        if k:
            X[:, :k] = self._kept_columns(a, c, F, k)
        lo = s
        while lo < a:
            b = (lo // self.chunk) * self.chunk
            e = min(b + self.chunk, a)
            got = cached(b)
            if got is not None and got[1] >= e:
                Fb, _, dense = got                     # L[b:cb, Fb:cb]
                rows = dense[(lo - b) * B:(e - b) * B]
            else:
                Fb, rows = F, self._gather(self.L, lo, e, F, None, X.dtype)
            f0 = max(F, Fb)                            # rows lo..e are zero left of Fb
            R = S_left[:, (lo - F) * B:(e - F) * B]
            if lo > f0:
                R = R - X[:, (f0 - F) * B:(lo - F) * B] @ rows[:, (f0 - Fb) * B:(lo - Fb) * B].T
            X[:, (lo - F) * B:(e - F) * B] = sla.solve_triangular(
                rows[:, (lo - Fb) * B:(e - Fb) * B], R.T, lower=True, check_finite=False).T
            lo = e
        return X

    def _kept_columns(self, a: int, c: int, F: int, k: int) -> np.ndarray:
        """The first k columns of the current factor rows L[a:c, F:] (float64): what a
        re-factorisation with `keep` reuses."""
        got = self._cached_chunk(a)
        if got is not None and got[0] <= F:
            return got[2][:, (F - got[0]) * B:(F - got[0]) * B + k]
        return self._gather(self.L, a, c, F, None)[:, :k]

    def _back_substitute(self, change: Callable | None, threshold: float) -> int:
        """x = L^-T y from the last row down; stops early (wildfire) once every row reaching
        below the current boundary changed by <= threshold. Returns the rows processed."""
        n = self.n
        x = self.x
        z = np.zeros((n, B))
        moved = np.zeros(n)
        c = n
        # chunk boundaries aligned to the factorisation's
        starts = list(range(0, n, self.chunk))
        for a in reversed(starts):
            c_end = min(a + self.chunk, n)
            F = int(self.first[a:c_end].min())
            Ld = self._dense_L(a, c_end, F)
            w = (a - F) * B
            xc = sla.solve_triangular(Ld[:, w:], (self.y[a:c_end] - z[a:c_end]).reshape(-1),
                                      lower=True, trans="T", check_finite=False)
            xc = xc.reshape(-1, B)
            xc[self.fixed[a:c_end]] = 0.0
            if change is not None:
                moved[a:c_end] = change(np.arange(a, c_end), xc - x[a:c_end])
            x[a:c_end] = xc
            if w:
                z[F:a] += (Ld[:, :w].T @ xc.reshape(-1)).reshape(-1, B)
            c = a
            if change is not None and threshold > 0 and a <= self.dirty_solve:
                reach = np.flatnonzero(self.first[a:] < a) + a
                if len(reach) == 0 or moved[reach].max() <= threshold:
                    break
        return n - c

    def solve(self, D: np.ndarray, rhs: np.ndarray, fixed: np.ndarray,
              change: Callable | None = None, threshold: float = 0.0,
              pcg: "StaleFactorPCG | None" = None) -> np.ndarray:
        """Solve (diag(D) - W) x = rhs over the non-fixed rows; returns x (n, 6) (0 for fixed).

        Rows of L before the first changed row (of W, D, fixed or rhs) are reused.
        `change(rows, dx) -> (len(rows),)`: how much a row's solution moved (e.g. in sigma);
        the back substitution stops when the rows reaching further back moved <= `threshold`
        (0: exact). `pcg`: when re-factorising from the first changed row would cost more
        than `pcg.cost_ratio` times a preconditioned CG solve, only the trailing rows are
        re-factorised and the system is solved by CG preconditioned with the partly stale
        factor, to `pcg.tolerance` (see `_solve_stale`); None: always the direct solve."""
        n = self.n
        D = np.asarray(D, float).reshape(n, B, B)
        rhs = np.asarray(rhs, float).reshape(n, B)
        fixed = np.asarray(fixed, bool).reshape(n)
        j0 = min(self.dirty, n)
        both = fixed & self.fixed                  # D and rhs of fixed rows do not enter
        for new, old in ((D, self.D), (fixed, self.fixed)):
            diff = np.flatnonzero((new != old).reshape(n, -1).any(axis=1) & ~both)
            if len(diff):
                j0 = min(j0, int(diff[0]))
        jr = np.flatnonzero((rhs != self.rhs).any(axis=1) & ~both)
        jr = int(jr[0]) if len(jr) else n
        self.last_pcg_iterations = 0
        self.last_shifted_chunks = 0
        same_fixed = np.array_equal(fixed, self.fixed)
        # rows from a float32 refresh are current but inexact (in their columns >=
        # single_from; it keeps the columns before its first row exact): a direct solve
        # re-factorises them too, from jd
        jd = j0 if self.single_from is None else min(j0, self.single_from)
        keep = jd if same_fixed else None
        if pcg is not None and jd < n and same_fixed:
            x = None
            refresh = self.refresh and j0 < n
            if not refresh:
                s = self._stale_split(j0, pcg, jd)
                if s is not None and (s > j0 or jd < j0):
                    x = self._solve_stale(s, j0, D, rhs, fixed, pcg, single=pcg.single_tail,
                                          keep=j0 if pcg.single_tail else None)
                    refresh = x is None and j0 < n      # CG did not converge: refresh now
            if refresh and pcg.single_refresh:
                # the refresh: every stale row re-factorised, in float32
                x = self._solve_stale((j0 // self.chunk) * self.chunk, j0, D, rhs, fixed,
                                      pcg, single=True, keep=j0)
            if x is not None:
                return x
        self.D[:] = D
        self.fixed[:] = fixed
        self.rhs[:] = rhs
        self.Z = None
        jy = min(jd, jr)
        self.dirty_solve = jy
        a0 = (jy // self.chunk) * self.chunk
        if jd < n or jr < n:
            # chunks aligned to multiples of `chunk`: the factor rows a0.. are recomputed
            # (those in a0..j0 unchanged, recomputed for alignment)
            if self.large_threads > 1 and n - a0 >= self.large_rows:
                # scipy's BLAS only (its triangular solves carry most of the flops; with
                # numpy's pool threaded too the two pools' workers spin against each other)
                with blas_threads(self.large_threads, scipy_only=True):
                    self._refactor(a0, keep=keep)
            else:
                self._refactor(a0, keep=keep)
        self.last_refactor_rows = n - a0 if (jd < n or jr < n) else 0
        self.dirty = n
        self.factored = n
        self.refresh = False
        self.single_from = None            # a0 <= jd <= every stale or float32 row
        self.last_backsub_rows = self._back_substitute(change, threshold)
        return self.x.copy()

    # ------------------------------------------------------------------ stale factor + PCG
    def _refactor_cost(self) -> np.ndarray:
        """Suffix sums of the re-factorisation cost per row (~ its envelope length squared),
        (n + 1,): cost[j] is the cost of re-factorising rows j..n-1."""
        span = (np.arange(self.n) - self.first + 1).astype(float)
        return np.r_[np.cumsum((span ** 2)[::-1])[::-1], 0.0]

    def _stale_split(self, j0: int, pcg: "StaleFactorPCG", jd: int) -> int | None:
        """First row to re-factorise when the rows j0..s-1 are left stale; None: solve
        directly (re-factorising from `jd` <= j0, the direct solve's first row, costs at most
        `pcg.cost_ratio` PCG solves). The trailing rows s.. (all rows without a factor row
        among them) are the longest tail whose re-factorisation costs at most one PCG
        solve's estimate."""
        cost = self._refactor_cost()
        envelope = float(np.sum(np.arange(self.n) - self.first + 1))
        pcg_cost = pcg.block_cost * envelope
        if cost[jd] <= pcg.cost_ratio * pcg_cost:
            return None
        s = int(np.searchsorted(-cost, -pcg_cost))        # first row with cost[s] <= pcg_cost
        return max(j0, min(s, self.factored))

    def _solve_stale(self, s: int, j0: int, D, rhs, fixed, pcg: "StaleFactorPCG",
                     single: bool = False, keep: int | None = None):
        """Re-factorise rows s.. only (rows < s keep their stale factor rows: L L^T = A except
        in the leading block, which is the matrix of the last full factorisation there) and
        solve A x = rhs by CG preconditioned with L L^T, from the last solution. Returns x,
        or None when CG did not converge within `pcg.max_iterations` (then solve directly).
        `single`: rows s.. in float32 (a preconditioner only), their columns < `keep` (<= j0)
        reused exact as `_refactor` does; for the refresh s <= j0, aligned to a chunk."""
        n = self.n
        self.D[s:] = D[s:]
        self.rhs[s:] = rhs[s:]
        self.Z = None
        self._refactor(s, shift=True, keep=keep, single=single)
        self.factored = n
        # rows j0..s-1 stay stale (a refresh, s <= j0, leaves none)
        self.dirty = j0 if s > j0 else n
        if single:      # inexact from row s, and in the columns >= keep of the rows after
            first = s if keep is None else min(s, keep)
            self.single_from = first if self.single_from is None else \
                min(self.single_from, first)
        self.last_refactor_rows = n - s
        chunks = self._dense_chunks(D, fixed, single=pcg.single_precondition)
        x = self.x.copy()
        x[fixed] = 0.0
        r = rhs - self._apply(chunks, x)
        r[fixed] = 0.0
        z = self._precondition(chunks, r, fixed)
        p_ = z.copy()
        rz = float(np.vdot(r, z))
        tol2 = pcg.tolerance ** 2
        for it in range(pcg.max_iterations + 1):
            if rz <= tol2:
                self.last_pcg_iterations += it
                # the stale rows drift further from A with every update: once CG needs many
                # iterations, the next solve re-factorises them (amortised refresh)
                self.refresh = it > pcg.refresh_iterations
                self.last_backsub_rows = n
                self.x[:] = x
                return x.copy()
            if it == pcg.max_iterations:
                break
            Ap = self._apply(chunks, p_)
            alpha = rz / float(np.vdot(p_, Ap))
            x += alpha * p_
            r -= alpha * Ap
            z = self._precondition(chunks, r, fixed)
            rz_new = float(np.vdot(r, z))
            p_ = z + (rz_new / rz) * p_
            rz = rz_new
        self.last_pcg_iterations += pcg.max_iterations
        return None

    def _dense_chunks(self, D, fixed, single: bool = False) -> list[tuple]:
        """Per chunk (a, c, F): the rows a..c-1, columns F..a-1 of A = diag(D) - W, the
        symmetric diagonal part A[a:c, a:c] (both `_matrix_chunk`) and the dense factor rows
        L[a:c, F:c] (float32 with `single`)."""
        out = []
        for a in range(0, self.n, self.chunk):
            c = min(a + self.chunk, self.n)
            F = int(self.first[a:c].min())
            Aw, Cd = self._matrix_chunk(a, c, F, D, fixed)
            Ld = self._dense_L32(a, c, F) if single else self._dense_L(a, c, F)
            out.append((a, c, F, Aw, Cd, Ld))
        return out

    def _matrix_chunk(self, a: int, c: int, F: int, D, fixed) -> tuple[np.ndarray, np.ndarray]:
        """(A[a:c, F:a], A[a:c, a:c] symmetric) of A = diag(D) - W (fixed rows and columns:
        identity) for an aligned chunk (a a multiple of `chunk`), read only: from the cache
        `_chunk_A` while it is valid (the same F, c, D[a:c] and fixed[F:c]; `_make_room` drops
        a chunk whose rows of W change), else gathered and kept there."""
        got = self._chunk_A.get(a)
        if got is not None:
            Fg, cg, Dg, fixg, Aw, Cd = got
            if Fg == F and cg == c and np.array_equal(Dg, D[a:c]) \
                    and np.array_equal(fixg, fixed[F:c]):
                return Aw, Cd
        Aw, Cd = self._chunk_matrix(a, c, F, D, fixed)
        self._chunk_A[a] = (F, c, D[a:c].copy(), fixed[F:c].copy(), Aw, Cd)
        return Aw, Cd

    def _dense_L32(self, a: int, c: int, F: int) -> np.ndarray:
        """`_dense_L(a, c, F)` of a whole aligned chunk (F its first column) in float32: the
        cached chunk's float32 copy (converted once, kept with it), else gathered as float32."""
        got = self._cached_chunk32(a)
        return got[2] if got is not None else self._gather(self.L, a, c, F, None, np.float32)

    @staticmethod
    def _apply(chunks, x, panel: int = 512) -> np.ndarray:
        """A x (n, 6) with A = diag(D) - W (fixed rows and columns: identity). Each chunk's
        rows left of its diagonal part are read once for both of their products, in panels of
        `panel` columns (192 x 512 float64: 0.8 MB, within the L2 cache; measured 0.67x the
        time of the two whole-width products)."""
        y = np.zeros_like(x)
        xf = x.reshape(-1)
        yf = y.reshape(-1)
        for a, c, F, Aw, Cd, _ in chunks:
            xc = xf[a * B:c * B]
            acc = Cd @ xc
            for s in range(0, Aw.shape[1], panel):
                P = Aw[:, s:s + panel]
                acc += P @ xf[F * B + s:F * B + s + P.shape[1]]
                yf[F * B + s:F * B + s + P.shape[1]] += xc @ P
            yf[a * B:c * B] += acc
        return y

    @staticmethod
    def _precondition(chunks, r, fixed) -> np.ndarray:
        """(L L^T)^-1 r (n, 6): forward then backward substitution over the dense chunks, in
        the factor chunks' precision (float32: the vectors too, the result float64)."""
        n = len(r)
        dtype = chunks[0][5].dtype if chunks else np.float64
        y = np.zeros(n * B, dtype)
        rf = r.reshape(-1).astype(dtype, copy=False)
        for a, c, F, _, _, Ld in chunks:
            w = (a - F) * B
            b = rf[a * B:c * B] - (Ld[:, :w] @ y[F * B:a * B] if w else 0.0)
            y[a * B:c * B] = sla.solve_triangular(Ld[:, w:], b, lower=True, check_finite=False)
        x = np.zeros(n * B, dtype)
        z = np.zeros(n * B, dtype)
        for a, c, F, _, _, Ld in reversed(chunks):
            w = (a - F) * B
            xc = sla.solve_triangular(Ld[:, w:], y[a * B:c * B] - z[a * B:c * B], lower=True,
                                      trans="T", check_finite=False)
            x[a * B:c * B] = xc
            if w:
                z[F * B:a * B] += Ld[:, :w].T @ xc
        x = x.astype(np.float64, copy=False).reshape(n, B)
        x[fixed] = 0.0
        return x

    # ------------------------------------------------------------------ inverse
    def inverse_envelope(self) -> None:
        """Z = A^-1 on the envelope (block Takahashi recurrence over chunks from the end):
        for chunk c and the rows N after it that reach into it,
        Z[N, c] = -Z[N, N] L[N, c] L[c, c]^-1 and
        Z[c, c] = L[c, c]^-T L[c, c]^-1 - Z[N, c]^T L[N, c] L[c, c]^-1. Fixed rows: 0.
        Requires a current factorisation (`solve` called after the last change)."""
        n = self.n
        Z = np.zeros_like(self.L)
        bounds = list(range(0, n, self.chunk)) + [n]
        for bi in range(len(bounds) - 2, -1, -1):
            a, c = bounds[bi], bounds[bi + 1]
            Lcc = self._gather(self.L, a, c, a, None)
            Linv = sla.solve_triangular(Lcc, np.eye(len(Lcc)), lower=True, check_finite=False)
            N = np.flatnonzero(self.first[c:] < c) + c
            Zcc = Linv.T @ Linv
            if len(N):
                LN = self._rows_cols(self.L, N, a, c)                # (|N|*6, (c-a)*6)
                ZNN = self._sym_sub(Z, N)
                ZNc = -(ZNN @ LN) @ Linv
                Zcc = Zcc - ZNc.T @ LN @ Linv
                self._put_rows_cols(Z, N, a, c, ZNc)
            Zcc = 0.5 * (Zcc + Zcc.T)
            self._put_rows_cols(Z, np.arange(a, c), a, c, Zcc, lower_only=True)
        fx = np.flatnonzero(self.fixed)
        if len(fx):
            self._zero_fixed(Z, fx)
        self.Z = Z

    def _pairs_index(self, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat index of block (max, min) of each pair and whether it is inside the envelope."""
        hi, lo = np.maximum(i, j), np.minimum(i, j)
        inside = lo >= self.first[hi]
        return self.off[hi] + lo - self.first[hi], inside

    def _rows_cols(self, arr, rows, a, c) -> np.ndarray:
        ri = np.repeat(rows, c - a)
        cj = np.tile(np.arange(a, c), len(rows))
        idx, inside = self._pairs_index(ri, cj)
        blk = np.where(inside[:, None, None], arr[np.where(inside, idx, 0)], 0.0)
        return blk.reshape(len(rows), c - a, B, B).transpose(0, 2, 1, 3).reshape(
            len(rows) * B, (c - a) * B)

    def _put_rows_cols(self, arr, rows, a, c, dense, lower_only=False) -> None:
        ri = np.repeat(rows, c - a)
        cj = np.tile(np.arange(a, c), len(rows))
        D = dense.reshape(len(rows), B, c - a, B).transpose(0, 2, 1, 3).reshape(-1, B, B)
        keep = (cj >= self.first[ri]) & (cj <= ri)
        idx = self.off[ri] + cj - self.first[ri]
        arr[idx[keep]] = D[keep]

    def _sym_sub(self, arr, rows) -> np.ndarray:
        """Dense symmetric submatrix arr[rows, rows] (pairs inside the envelope)."""
        m = len(rows)
        ii, jj = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
        ri, cj = rows[ii.ravel()], rows[jj.ravel()]
        idx, inside = self._pairs_index(ri, cj)
        blk = arr[np.where(inside, idx, 0)]
        blk = np.where((ri >= cj)[:, None, None], blk, np.swapaxes(blk, 1, 2))
        blk[~inside] = 0.0
        return blk.reshape(m, m, B, B).transpose(0, 2, 1, 3).reshape(m * B, m * B)

    def _zero_fixed(self, Z, fx) -> None:
        lens = np.arange(self.n) - self.first + 1
        ri = np.repeat(np.arange(self.n), lens)
        cj = self._ranges(self.first, lens)
        bad = self.fixed[ri] | self.fixed[cj]
        Z[(self.off[ri] + cj - self.first[ri])[bad]] = 0.0

    def inverse_blocks(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Blocks A^-1[i, j] (n, 6, 6) for pairs inside the envelope (`inverse_envelope`
        first)."""
        idx, inside = self._pairs_index(i, j)
        if not np.all(inside):
            raise ValueError("inverse_blocks: a pair outside the envelope was asked for")
        blk = self.Z[idx]
        return np.where((i >= j)[:, None, None], blk, np.swapaxes(blk, 1, 2))
