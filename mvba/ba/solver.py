"""Ray bundle adjustment of a camera rig with homogeneous points: incremental (iSAM2-style) and
batch.

Unknowns: keyframe rig poses ``rig_from_world`` (SE(3), left perturbation ``xi = [omega, v]``,
as `Rigid3.retract`) and homogeneous points ``X`` on S^3 (reduced coordinates ``dx`` (3,), as
`mvba.geometry.sphere.retract`; points at infinity are ordinary points with ``Xh ~ 0``).
``cam_from_rig`` is fixed. One factor per ray observation: the whitened 2-vector
``J(m)^T N(d) / sigma`` of `mvba.estimation.residuals` (docs/formats.md §1). Gauge: pose 0 fixed.

Design (docs/incremental_ba.md gives the reasons and the numbers):

- **Linearisation point and delta, as in iSAM2.** Every variable has a linearisation point
  ``theta`` and a current update ``delta``; the estimate is ``theta (+) delta``. Each factor is
  linearised once at the ``theta`` of its two variables and its whitened, robust-weighted
  Jacobian blocks are cached (numpy, all factors of an update at once).
- **Fluid re-linearisation.** A variable is re-linearised (``theta <- theta (+) delta``, its
  factors recomputed) only when ``delta`` moves its rays by more than `relin_threshold` standard
  deviations (RMS over its factors: ``sqrt(delta^T H_vv delta / n)``); a scale-free test, unlike a
  fixed step in S^3 coordinates whose metric meaning depends on the point's distance. As
  iSAM2's ``relinearizeSkip`` (`relin_skip`), the check runs at every N-th update; in between
  only the variables of the new factors (and second looks) over the threshold are
  re-linearised, and the point wildfire is deferred to the update before the next check.
- **Points eliminated by Schur complement.** Per point, ``H_ll`` (3x3) is factorised and the
  blocks ``B_f = H_pl,f H_ll^-1/2`` are cached per factor; the reduced camera system
  ``S = H_pp - sum_i H_pl,i H_ll,i^-1 H_lp,i`` (K x K blocks of 6x6) is kept up to date by
  removing the old and adding the new contribution of the *affected* points only (points with
  new or re-linearised factors), as dense GEMMs over the few pose rows those points touch.
- **Solve and back-substitution.** S is kept as a block profile (co-visible keyframe pairs only,
  keyframes in the order they come) whose Cholesky factor is re-factorised from the first changed
  row on (`mvba.ba.profile`); the pose back-substitution stops below `pose_wildfire_threshold`;
  the point updates are back-substituted only for affected points and for points seen by poses
  whose update changed by more than `wildfire_threshold` (iSAM2's "wildfire" rule).
- **Batch mode** (`solve_batch`): Levenberg-Marquardt over all variables, all factors re-linearised
  every iteration, same factors, kernel, Schur machinery and gauge — for like-for-like comparison.

Points at infinity (option `hold_at_infinity`, off by default): the constraint Xh >= 0 as an
active set per point: a step that would take Xh below 0 is clipped onto the plane at infinity,
the point is re-linearised there and held with 2 dof (its H_ll^-1 restricted to the plane) while
the constraint's Lagrange multiplier is positive, and freed when it turns negative.

Robust loss: IRLS weights of the configured kernel, evaluated when a factor is (re)linearised;
factors whose whitened residual exceeds `reject_sigma` (or whose point is behind the ray) are
switched off at that linearisation (they may come back at a later one). A point whose active
factors no longer fix it (fewer than two rays, or H_ll singular) is switched off as a whole:
its remaining rays leave the Schur complement *and* the pose sums H_pp, g_p (`_sync_pose_sums`),
else each would tie its pose to a point position that nothing estimates any more.
"""
from __future__ import annotations

import functools
import logging
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.linalg.blas import dsyrk

from mvba.ba.blas import blas_threads
from mvba.ba.index import FactorIndex
from mvba.ba.profile import ProfileCholesky, StaleFactorPCG
from mvba.errors import ConfigError
from mvba.estimation.residuals import linearize_rays
from mvba.estimation.robust import robust_rho, robust_weight
from mvba.geometry import (null_space, se3_exp, skew, so3_left_jacobian_inverse,
                           so3_log)
from mvba.geometry import orthonormalize as _orthonormalize

logger = logging.getLogger(__name__)

__all__ = ["SolverOptions", "RayBundleAdjuster", "UpdateStats", "BatchStats"]


@dataclass
class SolverOptions:
    """Numerical options of the ray bundle adjuster (part of the reconstruct config)."""
    # IRLS kernel on whitened ray residuals
    robust_kernel: Literal["huber", "cauchy", "tukey", "none"] = "huber"
    # kernel constant (sigma; inliers (Rayleigh) stay at weight 1)
    robust_k: float = 4.0
    # factors with |residual| above this many sigma are switched off
    reject_sigma: float = 8.0
    readmit_sigma: float = 4.0            # a switched-off factor comes back below this many sigma
    # re-linearise a variable when delta moves its rays by > this (sigma, RMS)
    relin_threshold: float = 0.5
    # back-substitute points of poses whose update changed by > this (sigma)
    wildfire_threshold: float = 0.05
    # re-linearise + solve rounds per incremental update (iSAM2: 1)
    max_iterations_per_update: int = 1
    # H_ll eigenvalue ratio below which a point is singular (off)
    min_point_conditioning: float = 1e-12
    batch_max_iterations: int = 50        # Levenberg-Marquardt iterations of the batch mode
    # batch stops when the relative cost decrease is below this
    batch_tolerance: float = 1e-10
    # points grouped by first/last keyframe // this for the Schur GEMMs
    schur_bucket: int = 8
    # BLAS threads for the dense algebra (None: library default)
    blas_threads: int | None = 1
    # revisits: the Schur buckets are refined by the 32-keyframe bins their points touch, and
    # buckets that span nearly the same keyframes are summed in one dense block set before the
    # profile when their blocks sum to more than this many times their union's (0: neither,
    # the plain (first, last) buckets; docs/incremental_ba.md §3.7)
    schur_merge: float = 1.5
    # BLAS threads (scipy's) for the re-factorisations of at least `refactor_threads_rows`
    # rows of the reduced system (1: `blas_threads` throughout). 2 cut such a solve 1.35x on an
    # otherwise idle 2-core machine and slowed it 1.4x with one other process on the other core
    # (docs/incremental_ba.md §3.7): for a dedicated machine only
    refactor_threads: int = 1
    refactor_threads_rows: int = 256
    pose_wildfire_threshold: float = 1e-3  # pose back-substitution stops below this change (sigma)
    profile_chunk: int = 32               # keyframes per dense chunk of the profile Cholesky
    reduced_system: Literal["profile", "dense"] = "profile"  # "dense": the reference solver
    # CG with a partly stale factor where cheaper than re-factorising: tolerance (sigma); 0: off.
    # Chosen where re-factorising reaches far back (revisits, deep re-linearisations; never on
    # the 1,000-keyframe line, first at update 179 of the loop); side by side with it off: the
    # 1,200-keyframe lawnmower's updates over 1 s 96 -> 31, all updates 0.86x; the 600-keyframe
    # loop's 0.91x (docs/incremental_ba.md 3.10)
    pcg_tolerance: float = 1e-3
    # "relative": a variable over `relin_threshold` is re-linearised only when its factors'
    # predicted residual change |Ap dp + Al dl| (pose and point together, RMS, sigma) also
    # exceeds it or its own shift exceeds `relin_absolute_limit` (a common motion of poses and
    # points, e.g. a segment about the gauge, leaves the linearisation valid); "absolute": iSAM2
    # (docs/incremental_ba.md §3.4: the default since relin_skip)
    relin_test: Literal["absolute", "relative"] = "relative"
    relin_absolute_limit: float = 4.0
    # the constraint Xh >= 0: a point whose step would take Xh below 0 is held on the plane at
    # infinity (a direction) while its data ask for negative parallax (docs/incremental_ba.md
    # §2); off by default: over 8 noise seeds it raised the rotation errors by 25 % (RMS)
    hold_at_infinity: bool = False
    # a point held on the plane at infinity (Xh = 0, a direction) is freed when its data ask
    # for a parallax above this many sigma (the free optimum's Xh / sigma(Xh) given the poses);
    # 0: as soon as they ask for any (the constraint alone). 3 (the classification of
    # intersection and model) doubled the 501-keyframe flight's ATE (docs/compare_batch.md 6g)
    infinity_release_sigma: float = 0.0
    # iSAM2's relinearizeSkip: the re-linearisation check runs at every N-th update only (the
    # others linearise the new factors alone); `update(relinearize=True)` forces it
    relin_skip: int = 10
    # at most this many factors re-linearised per update (0: no limit): the variables most over
    # the threshold first, the rest at the next update (a burst is spread over updates); not
    # in forced updates (`update(relinearize=True)`, `robust_recheck`: the finishing flush)
    relin_budget: int = 0
    # a check's re-linearisation spread over the following updates, newest keyframes first, in
    # batches of contiguous keyframes of at most this much work each (factor units: the
    # re-linearised factors + the factors of the points they affect + 60 per re-factorised
    # row; ~3.5 us each here); 0: all at the check. Not in forced updates (the flush). On the
    # corrected keyframe-level scenes the max 0.30-0.51x, the median +0-11 %, all CPU +3-5 %
    # (docs/incremental_ba.md §3.5)
    relin_spread: int = 100_000
    # ... over at most this many following updates; batches left over wait for the next
    # check, which tests them again (so the spread never fills the whole `relin_skip` cycle)
    relin_spread_updates: int = 3

    def validate(self) -> None:
        if not self.schur_merge >= 0:
            raise ConfigError(f"ba.schur_merge must be >= 0 (0: never merge), found "
                              f"{self.schur_merge}")
        if self.refactor_threads < 1:
            raise ConfigError(f"ba.refactor_threads must be >= 1, found "
                              f"{self.refactor_threads}")
        if self.refactor_threads_rows < 1:
            raise ConfigError(f"ba.refactor_threads_rows must be >= 1, found "
                              f"{self.refactor_threads_rows}")


@dataclass
class UpdateStats:
    """What one incremental update did (the paper's Fig. 18 quantities and more)."""
    time_s: float = 0.0                   # wall time of `update`
    new_factors: int = 0                  # factors added since the previous update
    new_points: int = 0                   # points added since the previous update
    relinearized_poses: int = 0           # poses whose linearisation point moved
    relinearized_points: int = 0          # points whose linearisation point moved
    relinearized_factors: int = 0         # old factors linearised again
    affected_points: int = 0              # points whose Schur contribution was recomputed
    affected_poses: int = 0               # pose blocks (rows of S) touched by those contributions
    backsubstituted_points: int = 0       # points whose update was recomputed
    rejected_factors: int = 0             # factors switched off (robust rejection), total
    inactive_points: int = 0              # points not constrained by their active factors, total
    iterations: int = 0                   # re-linearise + solve rounds
    refactored_rows: int = 0              # rows of the reduced system re-factorised
    backsubstituted_poses: int = 0        # rows of the reduced system back-substituted
    pcg_iterations: int = 0               # CG iterations with a stale factor (0: direct solve)
    shifted_chunks: int = 0               # chunks of the reduced system not numerically
    #                                       positive definite, solved with a diagonal shift
    held_poses: int = 0                   # free poses without information (no active ray, no
    #                                       prior): held at their estimate (step 0)
    relin_checked: bool = False           # the re-linearisation check ran (`relin_skip`)
    deferred_variables: int = 0           # over the threshold, left for later (budget, spread)
    times: dict = field(default_factory=dict)  # seconds per phase

    @property
    def relinearized_variables(self) -> int:
        return self.relinearized_poses + self.relinearized_points


@dataclass
class BatchStats:
    """Result summary of `solve_batch`."""
    iterations: int = 0
    initial_cost: float = 0.0
    final_cost: float = 0.0
    time_s: float = 0.0
    converged: bool = False
    rejected_factors: int = 0


def _scatter_sum(index: np.ndarray, values: np.ndarray, size: int) -> np.ndarray:
    """Sum rows of `values` (N, ...) into (size, ...) by `index` (N,) (sparse matrix product)."""
    n = len(index)
    shape = (size,) + values.shape[1:]
    if n == 0:
        return np.zeros(shape)
    M = sp.csr_matrix((np.ones(n), (index, np.arange(n))), shape=(size, n))
    return np.asarray(M @ values.reshape(n, -1)).reshape(shape)


@functools.lru_cache(maxsize=512)
def _tril_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """`np.tril_indices(n)`, cached (read-only)."""
    ii, jj = np.tril_indices(n)
    ii.flags.writeable = False
    jj.flags.writeable = False
    return ii, jj


_BACKSUB_FACTORS = 1 << 16    # factors per pass of a point back-substitution


def _unique_ids(n: int, *ids: np.ndarray) -> np.ndarray:
    """Sorted unique values of the id arrays (each in 0..n-1), by a mask: the wildfire's ids
    repeat up to the whole map's factors, where a sort costs tens of ms."""
    mask = np.zeros(n, bool)
    for a in ids:
        mask[a] = True
    return np.flatnonzero(mask)

# `schur_merge`: buckets touching fewer keyframes are always scattered directly (their
# blocks are few); a group's union of keyframes is at most this many (its dense accumulator
# (6n)^2 doubles: 104 MB at 600)
_MERGE_MIN_ROWS = 32
_MERGE_MAX_ROWS = 600
_MERGE_BIN_FACTOR = 4          # refined buckets: bins of this many `schur_bucket` widths (32)
_TILE = 8                      # keyframes per tile of a merged group's Schur product
# the cost model choosing a merged group's product (flop equivalents, fitted to replayed
# updates of the loop): bucket by bucket, per entry of a bucket's (6 nb)^2 square its memory
# traffic (+ 6 flops per point for the two sides' SYRKs); by tiles, per unit and tile pair
# (the GEMM's 2 x 48^2 x 3 flops and the gathers), per tile pair (the Python loop)
_COST_BUCKET_ENTRY = 135.0
_COST_TILE_UNIT = 40e3
_COST_TILE_PAIR = 1.5e6


def _lower_blocks(C: np.ndarray, nb: int, ii: np.ndarray, jj: np.ndarray) -> np.ndarray:
    """Blocks (ii, jj) (ii >= jj) of the lower triangle of a symmetric (6 nb, 6 nb) matrix
    `C` in Fortran order (dsyrk's: its upper triangle not referenced), (len(ii), 6, 6), the
    diagonal blocks made symmetric."""
    # C.T is a C-ordered view; block (i, j) of C is block (j, i) of C.T transposed: no copy
    G = C.T.reshape(nb, 6, nb, 6).transpose(2, 0, 3, 1)[ii, jj]
    d = np.flatnonzero(ii == jj)
    Gd = np.tril(G[d])
    G[d] = Gd + np.swapaxes(np.tril(Gd, -1), 1, 2)
    return G


def _runs(pos: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs [s, e) of consecutive values in `pos` (sorted, unique), as index ranges."""
    cut = np.flatnonzero(np.diff(pos) != 1) + 1
    b = np.r_[0, cut, len(pos)]
    return list(zip(b[:-1].tolist(), b[1:].tolist()))


class _Scratch:
    """Dense work matrices of the Schur updates, reused from bucket to bucket and from update
    to update (Fortran order views of flat buffers). A fresh (6 nb)^2 SYRK result per bucket
    costs its page faults and zeroing every time (measured: 11.3 ms vs 4.3 ms for a 2,544 x
    2,544 rank-27 SYRK into a reused buffer, 5.9 vs 0.9 ms at 1,500 rank 12); a fresh merge
    accumulator per update put the 1,200-keyframe lawnmower's Schur phase over 0.3 s in 30 of
    its last 400 updates, kept in 2 (docs/incremental_ba.md 3.13; peak RSS +6 %). Buffers
    over `keep_bytes` are dropped after their update (`trim`)."""

    keep_bytes = 1 << 28

    def __init__(self):
        self._buf: dict[str, np.ndarray] = {}

    def trim(self) -> None:
        """Drop the buffers larger than `keep_bytes`."""
        self._buf = {k: b for k, b in self._buf.items() if b.nbytes <= self.keep_bytes}

    def matrix(self, name: str, n: int, zero: bool = False) -> np.ndarray:
        """An (n, n) Fortran-ordered work matrix (finite, otherwise undefined unless `zero`);
        `reserve` first for the largest n to allocate once."""
        return self.array(name, (n, n), zero=zero, order="F")

    def array(self, name: str, shape: tuple, dtype=np.float64, zero: bool = False,
              order: str = "C") -> np.ndarray:
        """A work array of `shape` (finite, otherwise undefined unless `zero`)."""
        size = int(np.prod(shape))
        buf = self._buf.get(name)
        fresh = buf is None or buf.dtype != dtype or len(buf) < size
        if fresh:
            # zeroed by the allocator: its pages are faulted in only where written (a fill
            # would touch all of them: 0.2 s for the 104 MB accumulator on a VM whose
            # fresh pages come from the host, docs/incremental_ba.md 3.9)
            buf = self._buf[name] = np.zeros(size, dtype)
        out = buf[:size].reshape(shape, order=order)
        if zero and not fresh:
            out.fill(0)
        return out

    def reserve(self, name: str, n: int) -> None:
        self.matrix(name, n)


class _BlockAccumulator:
    """The Schur contributions of a merged group of points over the keyframes `union`
    (sorted), summed in one dense (6 nu, 6 nu) matrix (`add_points`) and scattered into the
    profile once (`flush`): only the block pairs some point links (the envelope grows as
    the points' buckets one by one would grow it). The sums differ from adding the points'
    blocks one bucket after the other by rounding only."""

    def __init__(self, union: np.ndarray, scratch: _Scratch | None = None):
        self.union = union
        self.scratch = scratch if scratch is not None else _Scratch()
        nu = len(union)
        self.A = self.scratch.matrix("accumulator", 6 * nu, zero=True)
        self.pairs = np.zeros((nu, nu), bool)     # block pairs spanned (lower triangle)

    def add(self, tk: np.ndarray, C: np.ndarray) -> None:
        """A[tk, tk] += C (one bucket's SYRK result, Fortran order; only its lower triangle
        is used), one slice add per pair of runs of consecutive keyframes; marks all the
        block pairs of `tk`."""
        pos = np.searchsorted(self.union, tk)
        runs = _runs(pos)
        A = self.A
        for ra, (sa, ea) in enumerate(runs):
            pa = int(pos[sa])
            for sb, eb in runs[:ra + 1]:
                pb = int(pos[sb])
                # (a diagonal square's upper triangle is summed too, never read: `flush`
                # takes blocks on or below the diagonal, their lower triangles)
                A[6 * pa:6 * pa + 6 * (ea - sa), 6 * pb:6 * pb + 6 * (eb - sb)] += \
                    C[6 * sa:6 * ea, 6 * sb:6 * eb]
                self.pairs[pa:pa + ea - sa, pb:pb + eb - sb] = True

    def add_points(self, pos: np.ndarray, unit: np.ndarray, B: np.ndarray, nunits: int,
                   nsub: int) -> None:
        """A += sum over units u of s_u B_u B_u^T, tile by tile; s_u = -1 for the first `nsub`
        units, +1 for the others.

        A unit is one side of a point (its old contribution, removed, or its new one): pos
        (n,) the union positions of its (keyframe, unit) pairs, unit (n,) their unit
        (0..nunits-1), B (n, 6, 3) their blocks. The union is cut into tiles of `_TILE`
        keyframes; tile pair (I, J) gets one GEMM over the units that touch both, so each
        entry of A is written once per update however many points span it (bucket by
        bucket, a revisit's single points of ~100 keyframes wrote their squares one after
        the other: 20x the union's entries). Marks the block pairs some unit links (those
        of an old side included: its blocks are in the profile and must be removed)."""
        T, nu = _TILE, len(self.union)
        seen = self.scratch.array("seen", (nunits, nu), np.float32, zero=True)
        seen[unit, pos] = 1.0
        self.pairs |= (seen.T @ seen) > 0
        # per (tile, unit) in tile-major order, the units of a tile ascending (the
        # subtracted ones first): its rows of B^T, [column, keyframe, row]
        tq, g = np.unique((pos // T) * nunits + unit, return_inverse=True)
        Z = self.scratch.array("tiles", (len(tq), 3, T, 6), zero=True)
        Z[g, :, pos % T, :] = np.swapaxes(B, 1, 2)
        Z = Z.reshape(len(tq), 3 * 6 * T)
        unit_of = tq % nunits
        nt = -(-nu // T)
        starts = np.searchsorted(tq // nunits, np.arange(nt + 1))
        where = np.full(nunits, -1, np.int64)          # a unit's row of Z in tile I
        A = self.A
        for I in range(nt):
            a, b = starts[I], starts[I + 1]
            if a == b:
                continue
            where[unit_of[a:b]] = np.arange(a, b)
            hI = 6 * (min(nu, T * (I + 1)) - T * I)
            for J in range(I + 1):
                c, d = starts[J], starts[J + 1]
                if c == d:
                    continue
                gi = where[unit_of[c:d]]
                common = np.flatnonzero(gi >= 0)
                if not len(common):
                    continue
                X = Z[gi[common]].reshape(-1, 6 * T)
                Y = Z[c + common].reshape(-1, 6 * T)
                Y[:3 * int(np.searchsorted(unit_of[c + common], nsub))] *= -1.0
                hJ = 6 * (min(nu, T * (J + 1)) - T * J)
                # (Y^T X)^T = X^T Y, in A's Fortran order
                A[6 * T * I:6 * T * I + hI, 6 * T * J:6 * T * J + hJ] += (Y.T @ X).T[:hI, :hJ]
            where[unit_of[a:b]] = -1

    def flush(self, system: ProfileCholesky) -> None:
        system.add_dense(self.union, self.pairs, self.A)


def _wAtA(w: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """sum_a w A[:, a, :]^T B[:, a, :] for 2-row blocks: (n, 2, i), (n, 2, j) -> (n, i, j).
    (Batched matmul: measured 8x faster than einsum or broadcast products for 10k 6x6 blocks.)"""
    return (np.swapaxes(A, 1, 2) * w[:, None, None]) @ B


def _wAte(w: np.ndarray, A: np.ndarray, e: np.ndarray) -> np.ndarray:
    """sum_a w A[:, a, :] e[:, a]: (n, 2, i), (n, 2) -> (n, i)."""
    return w[:, None] * (A[:, 0, :] * e[:, 0:1] + A[:, 1, :] * e[:, 1:2])


def _factor_weights(n: int, sigma, sqrt_information) -> tuple[np.ndarray, np.ndarray]:
    """(sigma (n,), W (n, 2, 2)) of n new ray factors from exactly one of an angular std
    `sigma` (scalar or (n,), rad; W = I / sigma) and `sqrt_information` ((n, 2, 2); sigma
    NaN: "whitened by W")."""
    if (sigma is None) == (sqrt_information is None):
        raise ValueError("add_factors: give exactly one of sigma and sqrt_information")
    if sqrt_information is not None:
        W = np.asarray(sqrt_information, float)
        if W.shape != (n, 2, 2):
            raise ValueError(f"add_factors: sqrt_information must have shape ({n}, 2, 2), "
                             f"got {W.shape}")
        return np.full(n, np.nan), W
    sig = np.broadcast_to(np.asarray(sigma, float), (n,))
    return sig, np.eye(2) / sig[:, None, None]


def _quadratic_norm(d: np.ndarray, H: np.ndarray, n: np.ndarray) -> np.ndarray:
    """sqrt(d^T H d / max(n, 1)) per row: RMS shift of a variable's rays in sigma units."""
    q = np.einsum("ni,nij,nj->n", d, H, d)
    return np.sqrt(np.maximum(q, 0.0) / np.maximum(n, 1))


# a point estimate whose homogeneous part (unit vector, its anchor frame) is at most this lies on
# the plane at infinity: it gets Xh = 0 exactly (1e-14: 1e14 anchor-frame units away)
_XH_INFINITY = 1e-14


def _xh_gradient(X: np.ndarray) -> np.ndarray:
    """(n, 3): the change of Xh of the retraction ``X + J(X) dl`` per reduced coordinate
    (the last row of ``J(X) = null_space(X)``; ``-X0`` for unit X with Xh >= 0)."""
    return null_space(X)[:, 3, :]


def _on_plane_at_infinity(X: np.ndarray) -> np.ndarray:
    """[X0 / |X0|, 0] of homogeneous points (n, 4): their direction (the nearest point of S^3
    on the plane at infinity)."""
    d = X[:, :3] / np.linalg.norm(X[:, :3], axis=1, keepdims=True)
    return np.concatenate([d, np.zeros((len(X), 1))], axis=1)


def _held_inverse_sqrt(H: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Linv (n, 3, 3), eigenvalues (n, 2)) of points held on the plane at infinity: their
    reduced coordinates restricted to ``a^T dl = 0`` (a (n, 3): `_xh_gradient`, i.e. Xh stays
    0), ``Linv^T Linv = P (P^T H P)^-1 P^T`` with P (n, 3, 2) an orthonormal basis of that
    plane; Linv's last row is zero, so ``B = H_pl Linv^T``, ``z = Linv g`` and the
    back-substituted ``dl = -Linv^T (z + B^T dp)`` all stay in it."""
    P = null_space(a)
    PT = np.swapaxes(P, 1, 2)
    lam, V = np.linalg.eigh(PT @ H @ P)
    L2 = np.swapaxes(V, 1, 2) / np.sqrt(np.maximum(lam, 1e-300))[:, :, None]
    Linv = np.zeros((len(H), 3, 3))
    Linv[:, :2, :] = L2 @ PT
    return Linv, lam


def _multiplier(H: np.ndarray, g: np.ndarray, a: np.ndarray, dl: np.ndarray) -> np.ndarray:
    """(n,) Lagrange multiplier ``a^T (H dl + g)`` of the constraint ``a^T dl >= 0`` (Xh >= 0)
    at steps dl (n, 3) on ``a^T dl = 0`` of quadratics with Hessians H (n, 3, 3) and gradients
    g (n, 3) (a unit for points on the plane at infinity): > 0, the constraint holds the point
    (its unconstrained optimum lies beyond infinity); < 0, it would move to Xh > 0."""
    return np.einsum("ni,ni->n", a, (H @ dl[:, :, None])[:, :, 0] + g)


def _free_parallax(H: np.ndarray, g: np.ndarray, a: np.ndarray, dl: np.ndarray) -> np.ndarray:
    """(n,) Xh / sigma(Xh) of the unconstrained optimum of points held at steps dl (n, 3) on
    the plane at infinity (`_multiplier`'s arguments): the free step from there is ``-H^-1 mu
    a``, so ``Xh = -mu a^T H^-1 a`` and ``sigma(Xh) = sqrt(a^T H^-1 a)``; 0 where H is
    singular."""
    mu = _multiplier(H, g, a, dl)
    lam, V = np.linalg.eigh(H)
    va = np.einsum("nji,nj->ni", V, a)
    ok = lam[:, 0] > 1e-12 * np.maximum(lam[:, 2], 1e-300)
    aHa = np.sum(va ** 2 / np.where(ok[:, None], lam, 1.0), axis=1)
    return np.where(ok, -mu * np.sqrt(aHa), 0.0)


class _Grow:
    """A set of equally long numpy arrays with amortised O(1) append (capacity doubling)."""

    def __init__(self, specs: dict[str, tuple[tuple, object, float]]):
        self._specs = specs
        self.n = 0
        self._cap = 0
        for name, (shape, dtype, fill) in specs.items():
            setattr(self, name, np.full((0,) + shape, fill, dtype=dtype))

    def reserve(self, extra: int) -> None:
        need = self.n + extra
        if need <= self._cap:
            return
        cap = max(need, 2 * self._cap, 64)
        for name, (shape, dtype, fill) in self._specs.items():
            old = getattr(self, name)
            new = np.full((cap,) + shape, fill, dtype=dtype)
            new[:self.n] = old[:self.n]
            setattr(self, name, new)
        self._cap = cap

    def append(self, count: int) -> slice:
        self.reserve(count)
        s = slice(self.n, self.n + count)
        self.n += count
        return s


@dataclass(frozen=True)
class _PositionPriors:
    """Position priors of `RayBundleAdjuster.add_position_priors`."""
    k: np.ndarray          # (M,) pose indices
    g: np.ndarray          # (M, 3) world positions of the antenna (m)
    W: np.ndarray          # (M, 3, 3) square-root information
    antenna: np.ndarray    # (3,) antenna in the rig frame (m)
    huber_k: float


@dataclass(frozen=True)
class _AttitudePriors:
    """Attitude priors of `RayBundleAdjuster.add_attitude_priors`."""
    k: np.ndarray          # (M,) pose indices
    world_from_rig: np.ndarray  # (M, 3, 3) observed attitudes (an INS)
    W: np.ndarray          # (M, 3, 3) square-root information (per rad, rig axes)
    huber_k: float


class RayBundleAdjuster:
    """Incremental / batch ray bundle adjustment of a rig with fixed ``cam_from_rig``.

    Parameters
    ----------
    cam_from_rig_R : (C, 3, 3) rotations and `cam_from_rig_t` (C, 3) translations (m) of the
        cameras.
    options : SolverOptions.

    Usage: `add_pose` / `add_points` / `add_factors`, then `update()` once per keyframe; read
    `pose_estimates()` / `point_estimates()`. `solve_batch()` re-solves everything (in place; use
    `copy()` first to keep the incremental state).
    """

    def __init__(self, cam_from_rig_R: np.ndarray, cam_from_rig_t: np.ndarray,
                 options: SolverOptions | None = None):
        self.opt = options or SolverOptions()
        self.cam_R = np.asarray(cam_from_rig_R, float).reshape(-1, 3, 3)
        self.cam_t = np.asarray(cam_from_rig_t, float).reshape(-1, 3)
        self.poses = _Grow({
            "R": ((3, 3), float, 0.0), "t": ((3,), float, 0.0), "dp": ((6,), float, 0.0),
            "dp_ref": ((6,), float, 0.0), "H": ((6, 6), float, 0.0), "g": ((6,), float, 0.0),
            "nf": ((), np.int64, 0), "fixed": ((), bool, False),
            # relative re-linearisation test: passed at delta dp_rel (`_relin_variables`)
            "dp_rel": ((6,), float, 0.0), "rel_ok": ((), bool, False)})
        self.points = _Grow({
            "X": ((4,), float, 0.0), "A": ((3,), float, 0.0), "dl": ((3,), float, 0.0),
            "H": ((3, 3), float, 0.0),
            "g": ((3,), float, 0.0), "Linv": ((3, 3), float, 0.0), "z": ((3,), float, 0.0),
            "nf": ((), np.int64, 0), "active": ((), bool, False), "in_schur": ((), bool, False),
            # on the plane at infinity (theta's Xh = 0) and held there: 2 dof (`_decide_held`)
            "held": ((), bool, False),
            # first and last keyframe of the point's factors (`_spread`)
            "k0": ((), np.int64, np.iinfo(np.int64).max), "k1": ((), np.int64, -1)})
        self.factors = _Grow({
            "kf": ((), np.int64, 0), "cam": ((), np.int64, 0), "pt": ((), np.int64, 0),
            "ray": ((3,), float, 0.0), "sigma": ((), float, 1.0), "W": ((2, 2), float, 0.0),
            "active": ((), bool, False),
            "w": ((), float, 0.0), "e": ((2,), float, 0.0), "Ap": ((2, 6), float, 0.0),
            "Al": ((2, 3), float, 0.0), "B": ((6, 3), float, 0.0),
            "in_schur": ((), bool, False), "linearized": ((), bool, False),
            "looks": ((), np.int64, 0), "in_pose": ((), bool, False)})
        # sum of point Schur contributions W (6K x 6K, block profile) and its factorisation
        self._sys = ProfileCholesky(self.opt.profile_chunk)
        self._sys.large_threads = self.opt.refactor_threads
        self._sys.large_rows = self.opt.refactor_threads_rows
        self._v = np.zeros(0)             # sum of B_f z_i per pose row, (6K,)
        self._scratch = _Scratch()         # Schur work matrices, kept between updates
        self._pending_factors = 0
        self._pending_points = 0
        # factor ids by point and by pose; factors not linearised yet; factors linearised once
        # (their second look is due); points whose delta changed since the last relinearisation
        # check; points whose estimate changed since `take_changed_points`
        self._by_point = FactorIndex()
        self._by_pose = FactorIndex()
        self._unlinearized: list[np.ndarray] = []
        self._looks1 = np.zeros(0, np.int64)
        self._dl_changed: list[np.ndarray] = []
        self._relin_backlog = False       # the last check left variables over the budget
        self._held_poses = 0              # free poses without information at the last solve
        # the batches (poses, points) of the last check still to re-linearise (`relin_spread`)
        self._relin_queue: list[tuple[np.ndarray, np.ndarray]] = []
        self._spread_taken = 0            # queued batches taken since the last check
        self._changed: list[np.ndarray] | None = []
        self._scale_prior: tuple[int, float, float] | None = None
        self._position_priors: _PositionPriors | None = None
        self._attitude_priors: _AttitudePriors | None = None
        self.history: list[UpdateStats] = []

    def set_scale_prior(self, k: int, distance: float, sigma: float) -> None:
        """Fix the scale gauge (central rigs initialised from a relative pose): a prior on the
        distance (m) between the centres of pose `k` and pose 0, with std `sigma` (m)."""
        self._scale_prior = (int(k), float(distance), float(sigma))

    def _scale_prior_terms(self, R: np.ndarray, t: np.ndarray):
        """(k, r, J (6,)) of the scale prior at poses (R, t), or None."""
        if self._scale_prior is None:
            return None
        k, d, s = self._scale_prior
        c0 = -R[0].T @ t[0]
        ck = -R[k].T @ t[k]
        dist = float(np.linalg.norm(ck - c0))
        u = (ck - c0) / max(dist, 1e-12)
        J = np.zeros(6)
        J[3:] = -(R[k] @ u) / s          # d|c_k - c_0| / dv = -u^T R^T  (left perturbation)
        return k, (dist - d) / s, J

    def add_position_priors(self, k: np.ndarray, antenna_in_rig, position: np.ndarray,
                            sqrt_information: np.ndarray, huber_k: float = 3.0) -> None:
        """Priors on the world position of a point fixed on the rig (a GNSS antenna at
        `antenna_in_rig` (3,) m) at poses `k` (M,): `position` (M, 3) m, whitened by
        `sqrt_information` (M, 3, 3) (``W^T W = Sigma^-1``); residual ``W (R^T (a - t) - g)``,
        Huber at `huber_k` sigma. They enter the pose rows of the reduced system (diagonal
        blocks), so they cost what a pose's own factors cost."""
        k = np.asarray(k, np.int64).reshape(-1)
        g = np.asarray(position, float).reshape(len(k), 3)
        W = np.asarray(sqrt_information, float).reshape(len(k), 3, 3)
        a = np.asarray(antenna_in_rig, float).reshape(3)
        old = self._position_priors
        if old is not None:
            if not np.allclose(old.antenna, a):
                raise ValueError("position priors of one solver share one antenna_in_rig")
            k, g, W = np.r_[old.k, k], np.r_[old.g, g], np.r_[old.W, W]
        self._position_priors = _PositionPriors(k, g, W, a, float(huber_k))

    def add_attitude_priors(self, k: np.ndarray, world_from_rig_R: np.ndarray,
                            sqrt_information: np.ndarray, huber_k: float = 3.0) -> None:
        """Priors on the attitude of poses `k` (M,): observed `world_from_rig_R` (M, 3, 3) (an
        INS, boresight-calibrated to the rig axes), whitened by `sqrt_information` (M, 3, 3)
        per rad about the rig axes; residual ``W log(rig_from_world world_from_rig_obs)``,
        Huber at `huber_k` sigma. Like the position priors they enter the pose rows'
        diagonal blocks."""
        k = np.asarray(k, np.int64).reshape(-1)
        Ro = np.asarray(world_from_rig_R, float).reshape(len(k), 3, 3)
        W = np.asarray(sqrt_information, float).reshape(len(k), 3, 3)
        old = self._attitude_priors
        if old is not None:
            k, Ro, W = np.r_[old.k, k], np.r_[old.world_from_rig, Ro], np.r_[old.W, W]
        self._attitude_priors = _AttitudePriors(k, Ro, W, float(huber_k))

    def transform_world(self, R: np.ndarray, t: np.ndarray, free_first: bool = True) -> None:
        """Move the whole problem into a new world frame ``x_new = R x_old + t`` (rigid): poses
        ``rig_from_new = rig_from_old old_from_new``, anchors ``R A + t``, local points' X0
        rotated (Xh unchanged); every factor is re-linearised (O(map), once). `free_first`:
        the gauge pose 0 becomes a variable (the datum then comes from the pose priors), and
        the position and attitude priors given so far are dropped (they were in the old
        frame)."""
        R = np.asarray(R, float).reshape(3, 3)
        t = np.asarray(t, float).reshape(3)
        self._fold_delta()
        p, q = self.poses, self.points
        K, P = p.n, q.n
        p.R[:K] = p.R[:K] @ R.T
        p.t[:K] = p.t[:K] - np.einsum("kab,b->ka", p.R[:K], t)
        q.A[:P] = q.A[:P] @ R.T + t
        q.X[:P, :3] = q.X[:P, :3] @ R.T
        if free_first:
            p.fixed[:K] = False
        self._position_priors = None
        self._attitude_priors = None
        self._scale_prior = None if free_first else self._scale_prior
        self._rebuild_all()
        self._changed = None                       # every point estimate changed

    def _position_prior_terms(self, R: np.ndarray, t: np.ndarray):
        """(k (M,), r (M, 3), J (M, 3, 6), robust weight (M,)) of the position priors at poses
        (R, t) (J for the left perturbation [omega, v] of rig_from_world), or None."""
        pp = self._position_priors
        if pp is None:
            return None
        Rk = R[pp.k]
        RT = np.swapaxes(Rk, 1, 2)
        r = np.einsum("mij,mj->mi", pp.W, np.einsum("mij,mj->mi", RT, pp.antenna - t[pp.k])
                      - pp.g)
        J = np.concatenate([RT @ skew(pp.antenna), -RT], axis=2)      # d p / d [omega, v]
        J = pp.W @ J
        w = robust_weight(np.linalg.norm(r, axis=1), "huber", pp.huber_k)
        return pp.k, r, J, w

    def _attitude_prior_terms(self, R: np.ndarray):
        """(k (M,), r (M, 3), J (M, 3, 6), robust weight (M,)) of the attitude priors at the
        pose rotations R, or None. With ``R' = exp(omega) R`` the residual's rotation
        ``R R_obs`` turns by exp(omega) on the left: d r / d omega = W Jl^-1(log(R R_obs))."""
        ap = self._attitude_priors
        if ap is None:
            return None
        e = so3_log(R[ap.k] @ ap.world_from_rig)
        r = np.einsum("mij,mj->mi", ap.W, e)
        J = np.zeros((len(ap.k), 3, 6))
        J[:, :, :3] = ap.W @ so3_left_jacobian_inverse(e)
        w = robust_weight(np.linalg.norm(r, axis=1), "huber", ap.huber_k)
        return ap.k, r, J, w

    def _pose_prior_terms(self, R: np.ndarray, t: np.ndarray) -> list[tuple]:
        """[(k, r, J, w, huber_k)] of the position and attitude priors present at (R, t)."""
        out = []
        if self._position_priors is not None:
            out.append((*self._position_prior_terms(R, t), self._position_priors.huber_k))
        if self._attitude_priors is not None:
            out.append((*self._attitude_prior_terms(R), self._attitude_priors.huber_k))
        return out

    # ------------------------------------------------------------------ building the problem
    @property
    def num_poses(self) -> int:
        return self.poses.n

    @property
    def num_points(self) -> int:
        return self.points.n

    @property
    def num_factors(self) -> int:
        return self.factors.n

    def add_pose(self, rig_from_world_R: np.ndarray, rig_from_world_t: np.ndarray,
                 fixed: bool | None = None) -> int:
        """Add a keyframe pose (initial value); the first pose is fixed (gauge). Returns its
        index."""
        k = self.poses.n
        self.poses.append(1)
        self.poses.R[k] = rig_from_world_R
        self.poses.t[k] = rig_from_world_t
        self.poses.fixed[k] = (k == 0) if fixed is None else bool(fixed)
        K = self.poses.n
        self._sys.grow(K)
        if 6 * K > len(self._v):
            v = np.zeros(max(6 * K, 2 * len(self._v), 60))
            v[:len(self._v)] = self._v
            self._v = v
        return k

    def add_points(self, X: np.ndarray, anchor: np.ndarray | None = None) -> np.ndarray:
        """Add homogeneous world points (n, 4) (initial values) with anchors (n, 3) or (3,) (m,
        world; default the origin). Returns their indices.

        A point is stored and updated in the frame of its anchor, ``X_local = [X0 - A Xh; Xh]``
        (normalised): S^3 reduced coordinates are well conditioned only near the origin of the
        frame they are taken in (far from it, the weakly determined depth direction mixes X0 and
        Xh and linear steps become very nonlinear). The rig centre of the keyframe that creates
        a point is a good anchor. A point in front of the cameras has Xh >= 0: one given "beyond
        infinity" (Xh < 0) enters on the plane at infinity, in the direction ``X0 - A Xh``.
        """
        X = np.asarray(X, float).reshape(-1, 4)
        A = np.zeros((len(X), 3)) if anchor is None else \
            np.broadcast_to(np.asarray(anchor, float), (len(X), 3))
        Xh = np.maximum(X[:, 3:], 0.0) if self.opt.hold_at_infinity else X[:, 3:]
        Xl = np.concatenate([X[:, :3] - A * X[:, 3:], Xh], axis=1)
        s = self.points.append(len(X))
        self.points.X[s] = Xl / np.linalg.norm(Xl, axis=1, keepdims=True)
        self.points.A[s] = A
        self._pending_points += len(X)
        self._note_changed(np.arange(s.start, s.stop))
        return np.arange(s.start, s.stop)

    def add_factors(self, kf: np.ndarray, cam: np.ndarray, pt: np.ndarray, rays: np.ndarray,
                    sigma: np.ndarray | float | None = None,
                    sqrt_information: np.ndarray | None = None) -> np.ndarray:
        """Add ray observations: pose index, camera index, point index, unit ray (camera frame),
        and their weight: an angular std `sigma` (rad; scalar or (n,)) or a square-root
        information `sqrt_information` (n, 2, 2) in the tangent basis `null_space(ray)` of
        `mvba.estimation.residuals` (`CameraModel.ray_sqrt_information`); exactly one of the
        two. They are linearised at the next `update`. Returns their indices."""
        kf = np.asarray(kf, np.int64).reshape(-1)
        n = len(kf)
        sig, W = _factor_weights(n, sigma, sqrt_information)
        s = self.factors.append(n)
        f = self.factors
        f.kf[s] = kf
        f.cam[s] = np.asarray(cam, np.int64).reshape(n)
        f.pt[s] = np.asarray(pt, np.int64).reshape(n)
        rays = np.asarray(rays, float).reshape(n, 3)
        f.ray[s] = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        f.sigma[s] = sig
        f.W[s] = W
        f.active[s] = True
        f.linearized[s] = False
        f.looks[s] = 0
        f.in_schur[s] = False
        self._pending_factors += n
        ids = np.arange(s.start, s.stop)
        self._by_point.add(f.pt[s], ids)
        self._by_pose.add(f.kf[s], ids)
        np.minimum.at(self.points.k0, f.pt[s], kf)
        np.maximum.at(self.points.k1, f.pt[s], kf)
        self._unlinearized.append(ids)
        return ids

    def _note_changed(self, pts: np.ndarray | None) -> None:
        if pts is None:
            self._changed = None
        elif self._changed is not None:
            self._changed.append(np.asarray(pts, np.int64))

    def take_changed_points(self) -> np.ndarray | None:
        """Ids of the points whose estimate, conditional covariance or activity may have
        changed since the last call (sorted), or None for "all" (after a batch solve)."""
        ch = self._changed
        self._changed = []
        if ch is None:
            return None
        return np.unique(np.concatenate(ch)) if ch else np.zeros(0, np.int64)

    # ------------------------------------------------------------------ estimates
    def pose_estimates(self, ids: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Current rig_from_world of every pose: (K, 3, 3), (K, 3) = theta (+) delta.
        `ids`: only these poses (n, 3, 3), (n, 3)."""
        p = self.poses
        ids = slice(0, p.n) if ids is None else np.asarray(ids, np.int64)
        dR, dt = se3_exp(p.dp[ids])
        R = dR @ p.R[ids]
        t = (dR @ p.t[ids][:, :, None])[..., 0] + dt
        return R, t

    def point_estimates(self, local: bool = False, ids: np.ndarray | None = None) -> np.ndarray:
        """Current homogeneous world points (P, 4), unit norm. With `hold_at_infinity` Xh >= 0
        (points held on the plane at infinity, and estimates within `_XH_INFINITY` of it, have
        Xh = 0 exactly); else the sign as estimated (Xh may be slightly negative for points at
        infinity). `local=True`: in their anchor frames. `ids`: only these points (n, 4)."""
        q = self.points
        ids = np.arange(q.n) if ids is None else np.asarray(ids, np.int64)
        if len(ids) == 0:
            return np.zeros((0, 4))
        X = q.X[ids] + (null_space(q.X[ids]) @ q.dl[ids][:, :, None])[..., 0]
        if self.opt.hold_at_infinity:
            X[:, 3] = np.where(q.held[ids] | (X[:, 3] <= _XH_INFINITY), 0.0, X[:, 3])
        X /= np.linalg.norm(X, axis=1, keepdims=True)
        return X if local else self._to_world(X, ids)

    def _to_world(self, Xl: np.ndarray, ids: np.ndarray | None = None) -> np.ndarray:
        A = self.points.A[:len(Xl)] if ids is None else self.points.A[ids]
        Xw = np.concatenate([Xl[:, :3] + A * Xl[:, 3:], Xl[:, 3:]], axis=1)
        return Xw / np.linalg.norm(Xw, axis=1, keepdims=True)

    def point_conditional_covariances(self, ids: np.ndarray | None = None) -> np.ndarray:
        """(P, 3, 3) covariances of the points' local reduced coordinates given the poses
        (H_ll^-1 at the current linearisation; zero for inactive points). Cheap (cached).
        `ids`: only these points."""
        L = self.points.Linv[:self.points.n] if ids is None else self.points.Linv[ids]
        return np.swapaxes(L, 1, 2) @ L

    def point_anchors(self) -> np.ndarray:
        return self.points.A[:self.points.n].copy()

    def point_active(self) -> np.ndarray:
        return self.points.active[:self.points.n].copy()

    def factor_active(self) -> np.ndarray:
        return self.factors.active[:self.factors.n].copy()

    def copy(self) -> "RayBundleAdjuster":
        """A deep copy (e.g. to run `solve_batch` without touching this incremental state),
        with work matrices of its own (not copies of these)."""
        import copy as _copy

        scratch, self._scratch = self._scratch, _Scratch()
        try:
            return _copy.deepcopy(self)
        finally:
            self._scratch = scratch

    # ------------------------------------------------------------------ linearisation
    def _linearize(self, idx: np.ndarray) -> None:
        """(Re)linearise factors `idx` at theta. Their old pose-sum contributions (H_pp, g_p)
        are removed here; the new ones are added by `_refresh_points` of their points, which
        decides whether the point is active (a factor of an inactive point pulls no pose)."""
        if len(idx) == 0:
            return
        f, p, q = self.factors, self.poses, self.points
        moved = self._settle_at_infinity(np.unique(f.pt[idx])) if self.opt.hold_at_infinity \
            else idx[:0]
        if len(moved):                 # their theta moved: every factor of theirs is re-linearised
            idx = np.union1d(idx, self._by_point.of(moved))
        kf = f.kf[idx]
        # remove the old contributions of factors linearised before
        old = idx[f.in_pose[idx]]
        if len(old):
            self._pose_sums(old, sign=-1.0)
            f.in_pose[old] = False
        R = p.R[kf]
        t = p.t[kf] + (R @ q.A[f.pt[idx]][:, :, None])[:, :, 0]     # rig_from_anchor
        lin = linearize_rays(q.X[f.pt[idx]], R, t, self.cam_R[f.cam[idx]],
                             self.cam_t[f.cam[idx]], f.ray[idx], **self._weights(idx))
        s = np.linalg.norm(lin.residual, axis=1)
        # hard rejection only from a factor's second linearisation on: at its first one the
        # point may be weakly determined and the new ray is what corrects it (robust weight only)
        seen = f.looks[idx] >= 1
        # hysteresis: an active factor is switched off above reject_sigma, a switched-off one
        # comes back only below readmit_sigma (borderline factors do not flip between
        # linearisations, so incremental and batch mode take the same decisions)
        limit = np.where(f.active[idx], self.opt.reject_sigma, self.opt.readmit_sigma)
        ok = (lin.cos_angle > 0.0) & ((s <= limit) | ~seen)
        w = robust_weight(s, self.opt.robust_kernel, self.opt.robust_k) * ok
        f.e[idx] = lin.residual
        f.Ap[idx] = lin.d_pose
        f.Al[idx] = lin.d_point
        f.w[idx] = w
        f.active[idx] = ok
        f.linearized[idx] = True
        f.looks[idx] += 1
        keep = self._looks1[~np.isin(self._looks1, idx)] if len(self._looks1) else self._looks1
        self._looks1 = np.union1d(keep, idx[f.looks[idx] == 1])

    def _settle_at_infinity(self, pts: np.ndarray) -> np.ndarray:
        """Keep theta of points `pts` at Xh >= 0 before their factors are linearised: a held
        point's theta gets Xh = 0 exactly (a re-linearisation step leaves rounding there); a
        free point whose estimate reached the plane at infinity (a back-substituted step clipped
        at Xh = 0) is re-linearised there (theta <- estimate, delta <- 0). Returns the latter
        (their other factors must be re-linearised too)."""
        q = self.points
        held = q.held[pts]
        fix = pts[held & (q.X[pts, 3] != 0.0)]
        if len(fix):
            q.X[fix] = _on_plane_at_infinity(q.X[fix])
        est = self.point_estimates(local=True, ids=pts)
        move = ~held & (est[:, 3] == 0.0) & ((q.X[pts, 3] != 0.0) | np.any(q.dl[pts] != 0.0,
                                                                          axis=1))
        mv = pts[move]
        if len(mv):
            q.X[mv] = est[move]
            q.dl[mv] = 0.0
            self._note_changed(mv)
        return mv

    def _decide_held(self, pts: np.ndarray, act: np.ndarray, la: np.ndarray) -> np.ndarray:
        """Which of points `pts` (their active factors `act` with local point index `la`; H_ll
        and g_l just summed at theta) are held on the plane at infinity: those whose theta lies
        on it (Xh = 0) unless, given the current pose estimates, their data ask for a parallax
        of more than `infinity_release_sigma` (`_free_parallax`: the free optimum's Xh / sigma;
        with 0, any positive parallax, i.e. the constraint's multiplier turning negative)."""
        q = self.points
        held = np.zeros(len(pts), bool)
        i = np.flatnonzero(q.X[pts, 3] == 0.0)
        if len(i) == 0:
            return held
        sel = np.isin(la, i)
        g = self._point_gradients(pts, act[sel], la[sel])[i]
        H = q.H[pts[i]]
        a = _xh_gradient(q.X[pts[i]])
        Linv, _ = _held_inverse_sqrt(H, a)
        dl_c = -(np.swapaxes(Linv, 1, 2) @ (Linv @ g[:, :, None]))[:, :, 0]
        held[i] = ~(_free_parallax(H, g, a, dl_c) > self.opt.infinity_release_sigma)
        return held

    def _point_gradients(self, pts: np.ndarray, fid: np.ndarray, la: np.ndarray) -> np.ndarray:
        """(len(pts), 3): the gradient ``g_l + H_lp dp`` of the points' linearised cost at
        dl = 0 and the poses' current deltas, over their factors `fid` (local index `la`)."""
        f, p, q = self.factors, self.poses, self.points
        dpe = (f.Ap[fid] @ p.dp[f.kf[fid]][:, :, None])[:, :, 0]
        return q.g[pts] + _scatter_sum(la, _wAte(f.w[fid], f.Al[fid], dpe), len(pts))

    def _due_for_release(self, pts: np.ndarray, dl: np.ndarray) -> np.ndarray:
        """The held points among `pts` (back-substituted steps `dl`) whose data now ask for a
        parallax above `infinity_release_sigma` at the current estimate (`_free_parallax`)."""
        f, q = self.factors, self.points
        i = np.flatnonzero(q.held[pts] & q.active[pts])
        if len(i) == 0:
            return i
        fid = self._factors_of_points(pts[i])
        fid = fid[f.in_schur[fid]]
        local = np.full(q.n, -1, np.int64)
        local[pts[i]] = np.arange(len(i))
        g = self._point_gradients(pts[i], fid, local[f.pt[fid]])
        z = _free_parallax(q.H[pts[i]], g, _xh_gradient(q.X[pts[i]]), dl[i])
        return pts[i][z > self.opt.infinity_release_sigma]

    def _weights(self, idx: np.ndarray) -> dict:
        """Whitening of factors `idx` for `linearize_rays` / `ray_residuals`: their scalar
        sigma when all have one (the exact arithmetic of the scalar path), else W."""
        f = self.factors
        if np.any(np.isnan(f.sigma[idx])):
            return {"sqrt_information": f.W[idx]}
        return {"sigma": f.sigma[idx]}

    def _pose_sums(self, idx: np.ndarray, sign: float) -> None:
        f, p = self.factors, self.poses
        w = f.w[idx]
        Ap = f.Ap[idx]
        H = _wAtA(w, Ap, Ap)
        g = _wAte(w, Ap, f.e[idx])
        kf = f.kf[idx]
        uk, inv = np.unique(kf, return_inverse=True)
        p.H[uk] += sign * _scatter_sum(inv, H, len(uk))
        p.g[uk] += sign * _scatter_sum(inv, g, len(uk))
        p.nf[uk] += int(sign) * np.bincount(inv, weights=f.active[idx], minlength=len(uk)
                                            ).astype(np.int64)

    def _sync_pose_sums(self, fid: np.ndarray) -> None:
        """Factors `fid` contribute to the pose sums H_pp, g_p exactly when they and their point
        are active. A factor of a point switched off (fewer than two active rays, or H_ll
        singular) must not stay in H_pp: it would act as a ray to a *fixed* point, a stiff prior
        on its pose at a position nothing estimates any more (measured on fault_clean with 10 %
        outlier tracks: one such ray, 0.3 m from keyframe 1, held the whole trajectory 1.7 cm
        off the optimum of the other 9,613 rays)."""
        f, q = self.factors, self.points
        want = f.active[fid] & q.active[f.pt[fid]]
        drop = fid[f.in_pose[fid] & ~want]
        add = fid[~f.in_pose[fid] & want]
        if len(drop):
            self._pose_sums(drop, sign=-1.0)
            f.in_pose[drop] = False
        if len(add):
            self._pose_sums(add, sign=1.0)
            f.in_pose[add] = True

    # ------------------------------------------------------------------ Schur complement
    def _factors_of_points(self, pts: np.ndarray) -> np.ndarray:
        """Sorted ids of all factors of points `pts` (sorted, unique)."""
        return self._by_point.of(pts)

    def _refresh_points(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Recompute H_ll, g_l, factorisation and B blocks of points `pts`; returns
        (old factor ids in the Schur complement, their old B blocks), for removal."""
        f, q = self.factors, self.points
        fid = self._factors_of_points(pts)
        old_ids = fid[f.in_schur[fid]]
        old_B = f.B[old_ids].copy()
        # per-point sums over active factors
        act = fid[f.active[fid]]
        local = np.full(q.n, -1, np.int64)
        local[pts] = np.arange(len(pts))
        la = local[f.pt[act]]
        w = f.w[act]
        Al = f.Al[act]
        Hll = _scatter_sum(la, _wAtA(w, Al, Al), len(pts))
        gl = _scatter_sum(la, _wAte(w, Al, f.e[act]), len(pts))
        nf = np.bincount(la, minlength=len(pts))
        q.H[pts] = Hll
        q.g[pts] = gl
        held = self._decide_held(pts, act, la) if self.opt.hold_at_infinity else \
            np.zeros(len(pts), bool)
        q.held[pts] = held
        lam, V = np.linalg.eigh(Hll)
        floor = self.opt.min_point_conditioning * np.maximum(lam[:, 2], 1e-300)
        good = (nf >= 2) & (lam[:, 0] > floor) & (lam[:, 2] > 0)
        lam_safe = np.where(good[:, None], lam, 1.0)
        Linv = np.swapaxes(V, 1, 2) / np.sqrt(lam_safe)[:, :, None]      # Linv^T Linv = H^-1
        if np.any(held):               # 2 dof: H^-1 restricted to the plane at infinity
            Lh, lam2 = _held_inverse_sqrt(Hll[held], _xh_gradient(q.X[pts[held]]))
            floor2 = self.opt.min_point_conditioning * np.maximum(lam2[:, 1], 1e-300)
            good[held] = (nf[held] >= 2) & (lam2[:, 0] > floor2) & (lam2[:, 1] > 0)
            Linv[held] = Lh
        Linv[~good] = 0.0
        q.Linv[pts] = Linv
        q.z[pts] = (Linv @ gl[:, :, None])[:, :, 0]
        q.nf[pts] = nf
        q.active[pts] = good
        self._sync_pose_sums(fid)
        # new B blocks of all factors of these points (zero for inactive factors / points)
        Hpl = _wAtA(f.w[fid], f.Ap[fid], f.Al[fid])
        B = Hpl @ np.swapaxes(q.Linv[f.pt[fid]], 1, 2)
        use = f.active[fid] & q.active[f.pt[fid]]
        B[~use] = 0.0
        f.B[fid] = B
        f.in_schur[fid] = use
        q.in_schur[pts] = good
        return old_ids, old_B

    def _schur_update(self, pts: np.ndarray, old_ids: np.ndarray, old_B: np.ndarray,
                      old_z: np.ndarray, old_pts_ok: np.ndarray) -> int:
        """Replace the Schur contributions of points `pts`: remove the old ones (factor ids
        `old_ids` with their cached blocks `old_B`, point vectors `old_z` where `old_pts_ok`),
        add the current ones. Returns the number of pose blocks touched."""
        f, q = self.factors, self.points
        new_ids = self._factors_of_points(pts)
        new_ids = new_ids[f.in_schur[new_ids]]
        if len(old_ids) + len(new_ids) == 0:
            return 0
        sides = self._schur_sides(pts, ((old_ids, old_B, old_z, old_pts_ok),
                                        (new_ids, f.B[new_ids], q.z[pts], q.in_schur[pts])))
        used, bounds, side_data, col = self._schur_buckets(len(pts), sides)
        nbk = len(bounds) - 1
        # the keyframes each bucket's points touch (the rows of its GEMM), sorted
        K = self.poses.n
        key = np.unique(np.concatenate([np.repeat(np.arange(nbk), np.diff(sd[3])) * K + sd[0]
                                        for sd in side_data]))
        tks = np.split(key % K, np.searchsorted(key // K, np.arange(1, nbk)))
        group_of, unions = self._schur_groups(tks)
        scratch = self._scratch
        direct = np.flatnonzero(group_of < 0)
        scratch.reserve("syrk", 6 * max((len(tks[b]) for b in direct), default=0))
        touched = np.zeros(self.poses.n, bool)
        for b_i in direct.tolist():
            sel = used[bounds[b_i]:bounds[b_i + 1]]
            self._schur_bucket(b_i, sel, side_data, col, touched, tks[b_i], scratch)
        for g, union in unions.items():
            touched[union] = True
            acc = _BlockAccumulator(union, scratch)
            members = np.flatnonzero(group_of == g)
            if not self._schur_group(group_of, g, side_data, acc, tks, bounds):
                for b_i in members.tolist():
                    sel = used[bounds[b_i]:bounds[b_i + 1]]
                    self._schur_bucket(b_i, sel, side_data, col, touched, tks[b_i], scratch,
                                       acc)
            acc.flush(self._sys)
        scratch.trim()
        return int(touched.sum())

    def _schur_group(self, group_of: np.ndarray, g: int, side_data: list[tuple],
                     acc: "_BlockAccumulator", tks: list[np.ndarray],
                     bounds: np.ndarray) -> bool:
        """Add the buckets of merged group `g` (`group_of`; their keyframes `tks`, their
        points' bounds `bounds`) to `acc` by tiles and to v (per pose: + B z new, - B z old),
        if the cost model (`_COST_*`) says that is cheaper than bucket by bucket (the
        caller's fallback). Tiles pay on revisits, where most
        buckets hold one point of many keyframes; buckets pay where few buckets hold many
        points of similar keyframes (by tiles, a point's keyframes are rounded out to whole
        tiles and squared; a bucket's SYRK fills the lower triangle only). Returns whether
        it added them."""
        union = acc.union
        npts = len(side_data[0][4])
        entries, pos, unit = [], [], []
        for side, (pk, pl, _, starts, _, _) in enumerate(side_data):
            bucket = np.repeat(np.arange(len(starts) - 1), np.diff(starts))
            e = np.flatnonzero(group_of[bucket] == g)
            entries.append(e)
            pos.append(np.searchsorted(union, pk[e]))
            unit.append(side * npts + pl[e])        # units: old sides, then new sides
        pos, unit = np.concatenate(pos), np.concatenate(unit)
        used, unit = np.unique(unit, return_inverse=True)
        unit = unit.reshape(-1)
        tiles_of = np.bincount(np.unique((pos // _TILE) * len(used) + unit) % len(used))
        nt = len(np.unique(pos // _TILE))
        by_tiles = _COST_TILE_UNIT * float(np.sum(tiles_of * (tiles_of + 1) / 2)) + \
            _COST_TILE_PAIR * nt * (nt + 1) / 2
        members = np.flatnonzero(group_of == g)
        nb = np.array([len(tks[b]) for b in members.tolist()], float)
        by_buckets = float(np.sum(36 * nb ** 2 * (
            _COST_BUCKET_ENTRY + 6 * (bounds[members + 1] - bounds[members]))))
        if by_tiles >= by_buckets:
            return False
        K = self.poses.n
        v = np.zeros((K, 6))
        for side, (pk, pl, Bp, _, zz, ok) in enumerate(side_data):
            e = entries[side]
            z = np.where(ok[pl[e]][:, None], zz[pl[e]], 0.0)
            sgn = 1.0 if side else -1.0
            v += sgn * _scatter_sum(pk[e], np.einsum("nac,nc->na", Bp[e], z), K)
        self._v[:6 * K] += v.reshape(-1)
        blocks = np.concatenate([side_data[side][2][entries[side]] for side in (0, 1)])
        acc.add_points(pos, unit, blocks, len(used), int(np.searchsorted(used, npts)))
        return True

    def _schur_groups(self, tks: list[np.ndarray]) -> tuple[np.ndarray, dict]:
        """Buckets whose blocks are better summed in a dense accumulator first
        (`schur_merge`): on revisits many buckets span nearly the same keyframes, and the
        blocks they scatter into the profile one by one sum to several times their union.
        Buckets in their order (by first keyframe) are swept into groups whose union of
        keyframes stays within `_MERGE_MAX_ROWS`; a group is merged when its buckets' blocks
        sum to more than `schur_merge` times its union's. Returns (group of each bucket, -1:
        scattered directly; {group: its union of keyframes})."""
        group = np.full(len(tks), -1, np.int64)
        ratio = self.opt.schur_merge
        if ratio <= 0 or len(tks) < 2:
            return group, {}
        cand: list[tuple[list[int], np.ndarray]] = []
        cur: list[int] = []
        in_union = np.zeros(self.poses.n, bool)      # the current group's union, its size
        size = 0
        for b, tk in enumerate(tks):
            if len(tk) < _MERGE_MIN_ROWS:
                continue
            extra = int(np.count_nonzero(~in_union[tk]))
            if cur and size + extra > _MERGE_MAX_ROWS:
                cand.append((cur, np.flatnonzero(in_union)))
                in_union[:] = False
                cur, size, extra = [], 0, len(tk)
            cur.append(b)
            in_union[tk] = True
            size += extra
        if cur:
            cand.append((cur, np.flatnonzero(in_union)))
        unions = {}
        for members, u in cand:
            blocks = sum(len(tks[b]) ** 2 for b in members)
            if len(members) > 1 and blocks > ratio * len(u) ** 2:
                g = len(unions)
                group[members] = g
                unions[g] = u
        return group, unions

    def _schur_sides(self, pts: np.ndarray, sides_in: tuple) -> list[tuple]:
        """Per side (old, new) of a Schur update: the (pose, point) pairs with their B blocks
        summed (stereo rays of one keyframe share a pair): (pose ids, local point ids (index
        into `pts`), blocks (n, 6, 3), point vectors z (len(pts), 3), point in the complement)."""
        f, q = self.factors, self.points
        local = np.full(q.n, -1, np.int64)
        local[pts] = np.arange(len(pts))
        P = q.n
        sides = []
        for ids, Bf, zz, ok in sides_in:
            key = f.kf[ids] * P + f.pt[ids]
            uk, inv = np.unique(key, return_inverse=True)
            sides.append((uk // P, local[uk % P], _scatter_sum(inv, Bf, len(uk)), zz, ok))
        return sides

    def _schur_buckets(self, npts: int, sides: list[tuple]) -> tuple:
        """Bucket points by the (first, last) pose they touch (and, with `schur_merge`, the
        coarse bins of all poses they touch), so that each dense GEMM spans only a short
        window of pose rows (long-lived points get their own buckets). Returns
        (points in bucket order, bucket bounds into it, per side (pose ids, local point ids,
        blocks, bucket starts, z, ok) sorted by bucket, each point's column in its bucket)."""
        lp = np.concatenate([sides[0][1], sides[1][1]])
        kk = np.concatenate([sides[0][0], sides[1][0]])
        o = np.lexsort((kk, lp))
        lp, kk = lp[o], kk[o]
        st_ = np.flatnonzero(np.r_[True, lp[1:] != lp[:-1]])
        used = lp[st_]
        kmin = np.zeros(npts, np.int64)
        kmax = np.zeros(npts, np.int64)
        kmin[used] = kk[st_]
        kmax[used] = kk[np.r_[st_[1:], len(kk)] - 1]
        K = self.poses.n
        w = self.opt.schur_bucket
        key = (kmin[used] // w) * (K // w + 1) + kmax[used] // w
        if self.opt.schur_merge > 0:
            # refined by the set of coarser bins (4 w keyframes) each point touches: on
            # revisits a point's keyframes are a few segments, one per pass, and points with
            # the same first and last keyframe but other passes in between would span the
            # union of all of them (measured: 12.7x the flops of the points' own blocks)
            wb = _MERGE_BIN_FACTOR * w
            bins = np.zeros((npts, K // wb + 1), bool)
            bins[lp, kk // wb] = True
            sig = np.c_[key, np.packbits(bins[used], axis=1)]
            _, key = np.unique(sig, axis=0, return_inverse=True)
            key = key.reshape(-1)
        order = np.argsort(key, kind="stable")
        used, key = used[order], key[order]
        bounds = np.flatnonzero(np.r_[True, key[1:] != key[:-1], True])
        nbk = len(bounds) - 1
        col = np.full(npts, -1, np.int64)
        bucket_of = np.full(npts, -1, np.int64)
        for b_i in range(nbk):
            sel = used[bounds[b_i]:bounds[b_i + 1]]
            col[sel] = np.arange(len(sel))
            bucket_of[sel] = b_i
        side_data = []
        for pk, pl, Bp, zz, ok in sides:
            bo = bucket_of[pl]
            o = np.argsort(bo, kind="stable")
            side_data.append((pk[o], pl[o], Bp[o], np.searchsorted(bo[o], np.arange(nbk + 1)),
                              zz, ok))
        return used, bounds, side_data, col

    def _schur_bucket(self, b_i: int, sel: np.ndarray, side_data: list[tuple],
                      col: np.ndarray, touched: np.ndarray, tk: np.ndarray,
                      scratch: _Scratch | None = None,
                      acc: "_BlockAccumulator | None" = None) -> None:
        """Add bucket `b_i` (points `sel`, touching keyframes `tk`, sorted) to W and v: per
        side a dense rank-3n update (SYRK, lower triangle only) over the keyframes its points
        touch. Its blocks go to `acc` when given (summed there, scattered once), else into
        the profile. Marks them in `touched`."""
        npt = len(sel)
        touched[tk] = True
        nb = len(tk)
        rows = (6 * tk[:, None] + np.arange(6)).reshape(-1)
        C = None
        for side, (pk, pl, Bp, starts, zz, ok) in enumerate(side_data):
            a0, a1 = starts[b_i], starts[b_i + 1]
            if a1 <= a0:
                continue
            M4 = np.zeros((nb, 6, npt, 3))
            M4[np.searchsorted(tk, pk[a0:a1]), :, col[pl[a0:a1]], :] = Bp[a0:a1]
            M = M4.reshape(6 * nb, 3 * npt)
            z = np.where(ok[sel][:, None], zz[sel], 0.0).reshape(-1)
            # W = sum of point contributions B B^T: the old side removed, the new one added;
            # v = sum B z likewise (side 0: old, side 1: new)
            sgn = 1.0 if side else -1.0
            if C is None and scratch is not None:
                # into the reused work matrix (its upper triangle is left as it was)
                C = dsyrk(sgn, M.T, c=scratch.matrix("syrk", 6 * nb), beta=0.0, trans=1,
                          lower=1, overwrite_c=1)
            else:
                C = dsyrk(sgn, M.T, c=C, beta=1.0, trans=1, lower=1, overwrite_c=1) \
                    if C is not None else dsyrk(sgn, M.T, trans=1, lower=1)
            self._v[rows] += sgn * (M @ z)
        if C is None:
            return
        if acc is not None:
            acc.add(tk, C)
            return
        ii, jj = _tril_pairs(nb)
        self._sys.add_blocks(tk[ii], tk[jj], _lower_blocks(C, nb, ii, jj))

    # ------------------------------------------------------------------ solve
    def _system_terms(self, damping: float = 0.0):
        """(D (K, 6, 6), rhs (K, 6), held (K,)): the per-pose diagonal terms H_pp (Marquardt
        damping `damping`) with the scale prior, the right-hand side -g_p + sum B z, and the
        poses held out of the solve (step 0): the fixed ones and those without information (no
        active ray and no prior: their sums hold only round-off, and a step from it would throw
        the pose anywhere; a pose with a few rays stays in, damped where it is not positive
        definite, since holding it would make its rays pull their points). The reduced camera
        system is S = diag(D) - W over the others."""
        p = self.poses
        K = p.n
        informed = p.nf[:K] > 0
        D = p.H[:K].copy()
        if damping > 0:
            D += damping * np.einsum("nii->ni", D)[:, :, None] * np.eye(6)
        rhs = -p.g[:K] + self._v[:6 * K].reshape(K, 6)
        sp_terms = self._scale_prior_terms(p.R[:K], p.t[:K])
        if sp_terms is not None and not p.fixed[sp_terms[0]]:
            k, r, J = sp_terms
            # linear model at theta: r + J dp_k
            D[k] += np.outer(J, J)
            rhs[k] -= J * r
            informed[k] = True
        for k, r, J, w, _ in self._pose_prior_terms(p.R[:K], p.t[:K]):   # IRLS at theta
            np.add.at(D, k, w[:, None, None] * np.einsum("mai,maj->mij", J, J))
            np.add.at(rhs, k, -w[:, None] * np.einsum("mai,ma->mi", J, r))
            informed[k] = True
        return D, rhs, p.fixed[:K] | ~informed

    def _reduced_system(self, damping: float = 0.0):
        """(S, rhs, free): the dense reduced camera system over the free poses (reference for
        tests and benchmarks; the solver itself uses the block profile)."""
        D, rhs, held = self._system_terms(damping)
        free = np.flatnonzero(~held)
        rows = (6 * free[:, None] + np.arange(6)).reshape(-1)
        S = self._sys.dense(D)[np.ix_(rows, rows)]
        return S, rhs[free].reshape(-1), free

    def _solve_poses_dense(self, damping: float = 0.0) -> np.ndarray:
        """The dense Cholesky solve of the reduced camera system (reference), (K, 6)."""
        K = self.poses.n
        dp = np.zeros((K, 6))
        S, rhs, free = self._reduced_system(damping)
        if len(free):
            try:
                c = sla.cho_factor(S, lower=True, check_finite=False)
                dp[free] = sla.cho_solve(c, rhs, check_finite=False).reshape(-1, 6)
            except np.linalg.LinAlgError:
                d = np.abs(np.diag(S)).mean() * 1e-9 + 1e-12
                dp[free] = sla.solve(S + d * np.eye(len(S)), rhs, assume_a="sym",
                                     check_finite=False).reshape(-1, 6)
        return dp

    def _solve_poses(self, damping: float = 0.0, exact: bool = False) -> np.ndarray:
        """Solve the reduced camera system for all pose updates (K, 6); fixed poses get 0.
        Partial re-factorisation of the block profile; the back substitution stops below
        `pose_wildfire_threshold` (sigma) unless `exact`."""
        p = self.poses
        K = p.n
        if not np.any(~p.fixed[:K]):
            return np.zeros((K, 6))
        if self.opt.reduced_system == "dense":
            return self._solve_poses_dense(damping)
        D, rhs, held = self._system_terms(damping)
        self._held_poses = int(np.count_nonzero(held & ~p.fixed[:K]))
        thr = 0.0 if exact else self.opt.pose_wildfire_threshold
        pcg = None if exact or self.opt.pcg_tolerance <= 0 else \
            StaleFactorPCG(tolerance=self.opt.pcg_tolerance)

        def change(rows, dx):
            return _quadratic_norm(dx, p.H[rows], p.nf[rows])

        return self._sys.solve(D, rhs, held, change, thr, pcg)

    def _back_substitute(self, pts: np.ndarray) -> None:
        f, q, p = self.factors, self.points, self.poses
        if len(pts) == 0:
            return
        self._dl_changed.append(np.asarray(pts, np.int64))
        self._note_changed(pts)
        fid = self._factors_of_points(pts)
        fid = fid[f.in_schur[fid]]
        local = np.full(q.n, -1, np.int64)
        local[pts] = np.arange(len(pts))
        # B^T dp summed per point, in passes of `_BACKSUB_FACTORS` factors: a wildfire reaches
        # the whole map's factors, and its temporaries in one pass (~200 MB on the 1,200-
        # keyframe lawnmower) cost their page faults every time (measured: 590 vs 135 ms)
        s = np.zeros((len(pts), 3))
        for a in range(0, len(fid), _BACKSUB_FACTORS):
            fc = fid[a:a + _BACKSUB_FACTORS]
            Btdp = (np.swapaxes(f.B[fc], 1, 2) @ p.dp[f.kf[fc]][:, :, None])[:, :, 0]
            s += _scatter_sum(local[f.pt[fc]], Btdp, len(pts))
        dl = -(np.swapaxes(q.Linv[pts], 1, 2) @ (q.z[pts] + s)[:, :, None])[:, :, 0]
        dl[~q.active[pts]] = 0.0
        if not self.opt.hold_at_infinity:
            q.dl[pts] = dl
            return
        dl, clipped = self._clip_at_infinity(pts, dl)
        q.dl[pts] = dl
        # the constraint's active set changes: their factors are due at the next update
        # (`_settle_at_infinity` moves a clipped point onto the plane, `_decide_held` decides)
        due = np.union1d(clipped, self._due_for_release(pts, dl))
        if len(due):
            self._looks1 = np.union1d(self._looks1, self._by_point.of(due))

    def _clip_at_infinity(self, pts: np.ndarray, dl: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
        """The point steps `dl` (n, 3) of free points `pts` that would take Xh below 0, moved to
        Xh = 0 along the point's own metric (the minimum of its conditional quadratic
        ``(dl - dl0)^T H (dl - dl0)`` on ``Xh + a^T dl = 0``); held points' steps keep Xh = 0
        by construction. The point is re-linearised on the plane (and held there while its
        data ask for it) at its next linearisation (`_settle_at_infinity`). Returns (the steps,
        the clipped points)."""
        q = self.points
        X = q.X[pts]
        a = _xh_gradient(X)
        xh = X[:, 3] + np.einsum("ni,ni->n", a, dl)
        neg = np.flatnonzero((xh < 0.0) & q.active[pts] & ~q.held[pts])
        if len(neg):
            L = q.Linv[pts[neg]]
            Ha = (np.swapaxes(L, 1, 2) @ (L @ a[neg][:, :, None]))[:, :, 0]      # H^-1 a
            dl[neg] -= Ha * (xh[neg] / np.einsum("ni,ni->n", a[neg], Ha))[:, None]
        return dl, pts[neg]

    # ------------------------------------------------------------------ incremental update
    def update(self, robust_recheck: bool = False, relinearize: bool | None = None
               ) -> UpdateStats:
        """One incremental step: linearise new factors, re-linearise variables whose delta exceeds
        the threshold, update the Schur complement of affected points, solve, back-substitute.

        `robust_recheck`: also re-linearise every factor outside the quadratic regime (robust
        weight < 1 or switched off), so that their weights and rejections are decided again at
        the current estimate, as the batch mode does at every iteration (used when finishing).
        `relinearize`: run the re-linearisation check (None: at every `relin_skip`-th update,
        counted as iSAM2 does, and whenever `robust_recheck`)."""
        t_start = time.perf_counter()
        st = UpdateStats(new_factors=self._pending_factors, new_points=self._pending_points)
        count, skip = len(self.history) + 1, max(1, self.opt.relin_skip)
        forced = robust_recheck or bool(relinearize)
        relinearize = forced or (relinearize is None and (count % skip == 0
                                                          or self._relin_backlog))
        # the wildfire back-substitution of points seen by poses that moved runs before each
        # check (it tests the points' deltas) and in forced updates; between checks only the
        # affected points are back-substituted (iSAM2 updates delta lazily, `updateDelta`)
        wildfire = forced or (count + 1) % skip == 0
        with blas_threads(self.opt.blas_threads):
            for it in range(max(1, self.opt.max_iterations_per_update)):
                self._step(st, first=(it == 0), robust_recheck=robust_recheck and it == 0,
                           relinearize=relinearize or it > 0, wildfire=wildfire or it > 0,
                           budget=0 if forced else self.opt.relin_budget,
                           spread=0 if forced else self.opt.relin_spread)
                st.iterations += 1
                if it + 1 < self.opt.max_iterations_per_update and not self._needs_relin().any():
                    break
        self._pending_factors = 0
        self._pending_points = 0
        f, q = self.factors, self.points
        st.rejected_factors = int(np.count_nonzero(~f.active[:f.n]))
        st.inactive_points = int(np.count_nonzero(~q.active[:q.n]))
        st.time_s = time.perf_counter() - t_start
        self.history.append(st)
        return st

    def _relin_variables(self, budget: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(poses, points) to re-linearise: delta over `relin_threshold` (sigma, RMS over the
        variable's rays; points: only those whose delta or H_ll changed since the last check),
        filtered by the relative test when `relin_test` is "relative"; at most `budget`
        factors' worth (0: all)."""
        p, q = self.poses, self.points
        K = p.n
        thr = self.opt.relin_threshold
        # batches of the last check not processed yet: tested again (poses always are)
        self._dl_changed += [b[1] for b in self._relin_queue]
        self._relin_queue = []
        ap = _quadratic_norm(p.dp[:K], p.H[:K], p.nf[:K])
        rp_ids = np.flatnonzero((~p.fixed[:K]) & (ap > thr))
        cand = np.unique(np.concatenate(self._dl_changed)) if self._dl_changed else \
            np.zeros(0, np.int64)
        self._dl_changed = []
        cand = cand[q.active[cand]]
        al = _quadratic_norm(q.dl[cand], q.H[cand], q.nf[cand])
        rl = cand[al > thr]
        al = al[al > thr]
        if self.opt.relin_test == "relative":
            # variables with new factors are re-linearised as before: a new factor is
            # linearised at theta (its robust weight decided on that residual), which must
            # then be close to the estimate the new point was initialised from
            new = np.concatenate(self._unlinearized) if self._unlinearized else \
                np.zeros(0, np.int64)
            f = self.factors
            lim = self.opt.relin_absolute_limit
            force = np.isin(rp_ids, f.kf[new]) | (ap[rp_ids] > lim)
            rp_ids = np.union1d(rp_ids[force],
                                self._relative_poses(rp_ids[~force], thr))
            force = np.isin(rl, f.pt[new]) | (al > lim)
            rel = self._relative_shift(self._by_point.of(rl[~force]), f.pt, rl[~force])
            rl = np.union1d(rl[force], rl[~force][rel > thr])
        if budget > 0:
            rp_ids, rl = self._within_budget(rp_ids, rl, budget)
        return rp_ids, rl

    def _relin_touched(self) -> tuple[np.ndarray, np.ndarray]:
        """Between checks (`relin_skip`): the poses and points of this update's new factors and
        second looks whose delta is over `relin_threshold`. Their factors are linearised at
        theta and their robust weights and rejections decided on the residual there, so theta
        must be close to the estimate (else a good ray of a corrected point looks like an
        outlier at its second look)."""
        f, p, q = self.factors, self.poses, self.points
        fid = np.concatenate(list(self._unlinearized) + [self._looks1])
        if len(fid) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        thr = self.opt.relin_threshold
        kp = np.unique(f.kf[fid])
        kp = kp[~p.fixed[kp]]
        rp = kp[_quadratic_norm(p.dp[kp], p.H[kp], p.nf[kp]) > thr]
        lp = np.unique(f.pt[fid])
        lp = lp[q.active[lp]]
        rl = lp[_quadratic_norm(q.dl[lp], q.H[lp], q.nf[lp]) > thr]
        return rp, rl

    def _within_budget(self, rp_ids: np.ndarray, rl: np.ndarray, budget: int
                       ) -> tuple[np.ndarray, np.ndarray]:
        """The poses and points (sorted) to re-linearise now: by their shift over the
        threshold (largest first) while their factors fit in `budget` (at least one). The
        points left out are checked again at the next update (`_relin_backlog`)."""
        p, q = self.poses, self.points
        score = np.r_[_quadratic_norm(p.dp[rp_ids], p.H[rp_ids], p.nf[rp_ids]),
                      _quadratic_norm(q.dl[rl], q.H[rl], q.nf[rl])]
        cost = np.r_[p.nf[rp_ids], q.nf[rl]]
        order = np.argsort(-score, kind="stable")
        keep = np.zeros(len(score), bool)
        keep[order[np.cumsum(cost[order]) <= budget]] = True
        if len(order):
            keep[order[0]] = True
        kp, kl = keep[:len(rp_ids)], keep[len(rp_ids):]
        self._relin_backlog = not keep.all()
        self._deferred = int(np.count_nonzero(~keep))
        if not kl.all():
            self._dl_changed.append(rl[~kl])
        return rp_ids[kp], rl[kl]

    def _spread(self, rp_ids: np.ndarray, rl: np.ndarray, budget: int
                ) -> tuple[np.ndarray, np.ndarray]:
        """A check's selection (poses `rp_ids`, points `rl`, sorted) cut into batches of
        contiguous keyframes (a pose: its index; a point: its newest keyframe), newest first,
        each of at most `budget` work (`_batch_cuts`; at least one keyframe; the first, done
        in the check's own update after the selection, half of it). Returns the first batch;
        the others are queued, one per following update (`_relin_queue`)."""
        f, q = self.factors, self.points
        fp = self._by_pose.of(rp_ids)
        key_l = q.k1[rl]
        # (keyframe key, affected point) pairs: a pose's points, a point itself
        kk = np.r_[f.kf[fp], key_l]
        aff, la = np.unique(np.r_[f.pt[fp], rl], return_inverse=True)
        own = np.r_[np.ones(len(fp), np.int64), q.nf[rl]]
        cuts = self._batch_cuts(kk, la, own, q.nf[aff], q.k0[aff], budget)
        batches = [(rp_ids[(rp_ids <= hi) & (rp_ids >= lo)], rl[(key_l <= hi) & (key_l >= lo)])
                   for hi, lo in cuts]
        self._relin_queue = batches[1:]
        self._spread_taken = 0
        self._deferred = sum(len(a) + len(b) for a, b in batches[1:])
        return batches[0] if batches else (rp_ids, rl)

    def _batch_cuts(self, kk: np.ndarray, la: np.ndarray, own: np.ndarray,
                    nf_aff: np.ndarray, first: np.ndarray, budget: int) -> list[tuple[int, int]]:
        """Keyframe ranges (newest, oldest) of the batches of `_spread`, greedily from the
        newest key down. Pairs (key `kk`, affected point `la`) with their own linearisation
        work `own`; a batch's work: `own` summed, plus the factors `nf_aff` of its affected
        points (each once), plus 60 per row re-factorised (from the oldest `first` keyframe
        of its affected points); the first batch gets half the budget."""
        K = self.poses.n
        if len(kk) == 0:
            return []
        o = np.argsort(-kk, kind="stable")
        kk, la, own = kk[o], la[o], own[o]
        starts = np.flatnonzero(np.r_[True, kk[1:] != kk[:-1], True])
        mark = np.full(len(nf_aff), -1, np.int64)
        cuts, b, work, j0, hi = [], 0, 0, K, None
        for s, e in zip(starts[:-1], starts[1:]):
            pts = la[s:e]
            new = np.unique(pts[mark[pts] != b])
            add = int(own[s:e].sum()) + int(nf_aff[new].sum())
            j = min(j0, int(first[new].min())) if len(new) else j0
            if hi is not None and work + add + 60 * (K - j) > (budget if b else budget // 2):
                cuts.append((hi, int(kk[s - 1])))
                b, work, j0, hi = b + 1, 0, K, None
                new = np.unique(pts)
                add = int(own[s:e].sum()) + int(nf_aff[new].sum())
                j = int(first[new].min()) if len(new) else K
            mark[new] = b
            work, j0 = work + add, j
            hi = int(kk[s]) if hi is None else hi
        if hi is not None:
            cuts.append((hi, int(kk[-1])))
        return cuts

    def _relative_poses(self, ids: np.ndarray, thr: float) -> np.ndarray:
        """The poses `ids` (delta over the threshold) that fail the relative test.
        A pose that passed it keeps passing until its delta moves by more than
        `wildfire_threshold` (then its points were back-substituted and it is tested again)."""
        p = self.poses
        moved = _quadratic_norm(p.dp[ids] - p.dp_rel[ids], p.H[ids], p.nf[ids])
        test = ids[~p.rel_ok[ids] | (moved > self.opt.wildfire_threshold)]
        rel = self._relative_shift(self._by_pose.of(test), self.factors.kf, test)
        bad = test[rel > thr]
        ok = test[rel <= thr]
        p.rel_ok[ok] = True
        p.dp_rel[ok] = p.dp[ok]
        return bad

    def _relative_shift(self, fid: np.ndarray, key: np.ndarray, ids: np.ndarray) -> np.ndarray:
        """Per variable `ids` (sorted; `key` the factors' pose or point index): the RMS over its
        factors `fid` (active ones in the pose sums) of the linear model's residual change
        |Ap dp + Al dl| (sigma) — the rays' shift relative to the points they see."""
        f, p, q = self.factors, self.poses, self.points
        fid = fid[f.in_pose[fid]]
        if len(ids) == 0:
            return np.zeros(0)
        # (einsum: ~2x faster than the batched matmul of 2x6 blocks)
        d = np.einsum("nij,nj->ni", f.Ap[fid], p.dp[f.kf[fid]])
        d += np.einsum("nij,nj->ni", f.Al[fid], q.dl[f.pt[fid]])
        e2 = f.w[fid] * np.einsum("ni,ni->n", d, d)
        loc = np.searchsorted(ids, key[fid])
        s = np.bincount(loc, weights=e2, minlength=len(ids))
        n = np.bincount(loc, minlength=len(ids))
        return np.sqrt(s / np.maximum(n, 1))

    def _needs_relin(self) -> np.ndarray:
        p = self.poses
        return _quadratic_norm(p.dp[:p.n], p.H[:p.n], p.nf[:p.n]) > self.opt.relin_threshold

    def _wildfire_points(self) -> np.ndarray:
        """Points (ids, may repeat) seen by the poses whose update moved by more than
        `wildfire_threshold` (sigma) since their points were last back-substituted; those
        poses' reference updates `dp_ref` are set to the current ones."""
        p, f = self.poses, self.factors
        K = p.n
        change = _quadratic_norm(p.dp[:K] - p.dp_ref[:K], p.H[:K], p.nf[:K])
        marked = change > self.opt.wildfire_threshold
        p.dp_ref[:K][marked] = p.dp[:K][marked]
        if not np.any(marked):
            return np.zeros(0, np.int64)
        return f.pt[self._by_pose.of(np.flatnonzero(marked))]

    def _select_relinearization(self, st: UpdateStats, relinearize: bool, budget: int,
                                spread: int) -> tuple[np.ndarray, np.ndarray]:
        """(poses, points) to re-linearise: at a check those over the threshold (from the
        current delta; points only where delta or H_ll changed since the last check), cut by
        `budget` / `spread`; between checks the touched ones plus one queued spread batch."""
        self._deferred = 0
        if relinearize:
            rp_ids, rl = self._relin_variables(budget)
            if spread > 0:
                rp_ids, rl = self._spread(rp_ids, rl, spread)
        else:
            rp_ids, rl = self._relin_touched()
            if self._relin_queue and self._spread_taken < self.opt.relin_spread_updates:
                self._spread_taken += 1
                qp, ql = self._relin_queue.pop(0)
                rp_ids, rl = np.union1d(rp_ids, qp), np.union1d(rl, ql)
        st.relin_checked |= relinearize
        st.deferred_variables += self._deferred
        st.relinearized_poses += len(rp_ids)
        st.relinearized_points += len(rl)
        return rp_ids, rl

    def _move_linearization_points(self, rp_ids: np.ndarray, rl: np.ndarray) -> None:
        """theta <- theta (+) delta for poses `rp_ids` and points `rl` (their delta <- 0)."""
        p, q = self.poses, self.points
        if len(rp_ids):
            dR, dt = se3_exp(p.dp[rp_ids])
            p.R[rp_ids] = _orthonormalize(dR @ p.R[rp_ids])
            p.t[rp_ids] = (dR @ p.t[rp_ids][:, :, None])[:, :, 0] + dt
            p.dp[rp_ids] = 0.0
            p.dp_ref[rp_ids] = 0.0
            p.rel_ok[rp_ids] = False
        if len(rl):
            X = q.X[rl]
            X = X + (null_space(X) @ q.dl[rl][:, :, None])[:, :, 0]
            q.X[rl] = X / np.linalg.norm(X, axis=1, keepdims=True)
            q.dl[rl] = 0.0

    def _factors_to_linearize(self, st: UpdateStats, rp_ids: np.ndarray, rl: np.ndarray,
                              robust_recheck: bool) -> np.ndarray:
        """Factor ids to (re)linearise: new ones, those of re-linearised variables, the second
        look at the last update's new factors (and, with `robust_recheck`, the down-weighted
        ones)."""
        f = self.factors
        F = f.n
        parts = list(self._unlinearized) + [self._by_pose.of(rp_ids), self._by_point.of(rl),
                                            self._looks1]
        self._unlinearized = []
        nnew = int(sum(len(u) for u in parts[:-3]))
        if robust_recheck:
            parts.append(np.flatnonzero(f.linearized[:F] & (f.w[:F] < 1.0)))
        idx = np.unique(np.concatenate(parts))
        st.relinearized_factors += len(idx) - nnew
        return idx

    def _step(self, st: UpdateStats, first: bool, robust_recheck: bool = False,
              relinearize: bool = True, wildfire: bool = True, budget: int = 0,
              spread: int = 0) -> None:
        f, p, q = self.factors, self.poses, self.points
        K = p.n
        tm = st.times
        t0 = time.perf_counter()
        if relinearize and wildfire and self.opt.relin_skip > 1:
            # a forced check between scheduled ones: the deferred point wildfire first
            moved = _unique_ids(q.n, self._wildfire_points())
            self._back_substitute(moved)
            st.backsubstituted_points += len(moved)
        # 1. variables to re-linearise, their linearisation points moved to the estimate
        rp_ids, rl = self._select_relinearization(st, relinearize, budget, spread)
        self._move_linearization_points(rp_ids, rl)
        # 2. factors to (re)linearise
        idx = self._factors_to_linearize(st, rp_ids, rl, robust_recheck)
        t1 = time.perf_counter()
        self._linearize(idx)
        t2 = time.perf_counter()
        # 3. affected points: those with changed factors
        pts = np.unique(f.pt[idx])
        old_z = q.z[pts].copy()
        old_ok = q.in_schur[pts].copy()
        old_ids, old_B = self._refresh_points(pts)
        t3 = time.perf_counter()
        touched = self._schur_update(pts, old_ids, old_B, old_z, old_ok)
        st.affected_points += len(pts)
        st.affected_poses += touched
        t4 = time.perf_counter()
        # 4. solve the reduced camera system
        dp_new = self._solve_poses()
        st.refactored_rows += self._sys.last_refactor_rows
        st.backsubstituted_poses += self._sys.last_backsub_rows
        st.pcg_iterations += self._sys.last_pcg_iterations
        st.shifted_chunks += self._sys.last_shifted_chunks
        st.held_poses = self._held_poses
        t5 = time.perf_counter()
        # 5. back-substitution: affected points + points of poses whose update changed
        p.dp[:K] = dp_new
        bs = pts
        if wildfire:
            moved = self._wildfire_points()
            if len(moved):
                bs = _unique_ids(q.n, pts, moved)
        self._back_substitute(bs)
        st.backsubstituted_points += len(bs)
        t6 = time.perf_counter()
        for name, dt_ in (("select", t1 - t0), ("linearize", t2 - t1), ("points", t3 - t2),
                          ("schur", t4 - t3), ("solve", t5 - t4), ("backsub", t6 - t5)):
            tm[name] = tm.get(name, 0.0) + dt_

    # ------------------------------------------------------------------ batch mode
    def _fold_delta(self) -> None:
        """theta <- theta (+) delta for every variable (delta <- 0; nothing left queued)."""
        p, q = self.poses, self.points
        self._relin_queue = []
        R, t = self.pose_estimates()
        p.R[:p.n], p.t[:p.n] = R, t
        p.dp[:p.n] = 0.0
        p.dp_ref[:p.n] = 0.0
        p.rel_ok[:p.n] = False
        q.X[:q.n] = self.point_estimates(local=True)
        q.dl[:q.n] = 0.0

    def _rebuild_all(self) -> None:
        """Linearise every factor at theta and rebuild all sums and the Schur complement."""
        f, p, q = self.factors, self.poses, self.points
        F = f.n
        p.H[:p.n] = 0.0
        p.g[:p.n] = 0.0
        p.nf[:p.n] = 0
        f.linearized[:F] = False
        f.in_pose[:F] = False
        f.in_schur[:F] = False
        q.in_schur[:q.n] = False
        self._sys.reset()
        self._v[:] = 0.0
        self._linearize(np.arange(F))
        self._unlinearized = []
        pts = np.arange(q.n)
        old_z = q.z[pts].copy()
        old_ok = q.in_schur[pts].copy()
        old_ids, old_B = self._refresh_points(pts)
        self._schur_update(pts, old_ids, old_B, old_z, old_ok)

    def cost(self) -> float:
        """Robust cost sum rho(|r|) over active factors at the current estimate."""
        return float(self._cost_at(*self.pose_estimates(), self.point_estimates(local=True)))

    def _cost_at(self, R: np.ndarray, t: np.ndarray, X: np.ndarray,
                 active: np.ndarray | None = None) -> float:
        from mvba.estimation.residuals import ray_residuals

        f = self.factors
        F = f.n
        act = f.active[:F] if active is None else active
        act = act & self.points.active[f.pt[:F]]
        i = np.flatnonzero(act)
        Rk = R[f.kf[i]]
        tk = t[f.kf[i]] + (Rk @ self.points.A[f.pt[i]][:, :, None])[:, :, 0]
        r = ray_residuals(X[f.pt[i]], Rk, tk, self.cam_R[f.cam[i]],
                          self.cam_t[f.cam[i]], f.ray[i], **self._weights(i))
        cost = float(np.sum(robust_rho(np.linalg.norm(r, axis=1), self.opt.robust_kernel,
                                       self.opt.robust_k)))
        sp_terms = self._scale_prior_terms(R, t)
        if sp_terms is not None:
            cost += 0.5 * sp_terms[1] ** 2
        for _, r, _, _, huber_k in self._pose_prior_terms(R, t):
            cost += float(np.sum(robust_rho(np.linalg.norm(r, axis=1), "huber", huber_k)))
        return cost

    def solve_batch(self, max_iterations: int | None = None,
                    tolerance: float | None = None) -> BatchStats:
        """Levenberg-Marquardt over all poses and points, all factors re-linearised every
        iteration (robust IRLS weights and rejection as in the incremental mode). In place."""
        t0 = time.perf_counter()
        max_it = self.opt.batch_max_iterations if max_iterations is None else max_iterations
        tol = self.opt.batch_tolerance if tolerance is None else tolerance
        st = BatchStats()
        p, q, f = self.poses, self.points, self.factors
        lam = 1e-6
        self._note_changed(None)
        with blas_threads(self.opt.blas_threads):
            self._fold_delta()
            self._rebuild_all()
            cost = self._cost_at(p.R[:p.n], p.t[:p.n], q.X[:q.n])
            st.initial_cost = cost
            for it in range(max_it):
                st.iterations = it + 1
                accepted = False
                for _ in range(10):
                    dp, dl = self._damped_solution(lam)
                    dR, dt = se3_exp(dp)
                    R = _orthonormalize(dR @ p.R[:p.n])
                    t = (dR @ p.t[:p.n, :, None])[:, :, 0] + dt
                    X = q.X[:q.n] + (null_space(q.X[:q.n]) @ dl[:, :, None])[:, :, 0]
                    X /= np.linalg.norm(X, axis=1, keepdims=True)
                    new_cost = self._cost_at(R, t, X)
                    if new_cost <= cost:
                        accepted = True
                        break
                    lam *= 10.0
                if not accepted:
                    st.converged = True
                    break
                p.R[:p.n], p.t[:p.n], q.X[:q.n] = R, t, X
                rel = (cost - new_cost) / max(cost, 1e-300)
                cost = new_cost
                lam = max(lam / 10.0, 1e-12)
                self._rebuild_all()
                # the active set may change at re-linearisation: re-evaluate the cost there
                cost = self._cost_at(p.R[:p.n], p.t[:p.n], q.X[:q.n])
                if rel < tol:
                    st.converged = True
                    break
            # leave the state consistent for further incremental updates (delta = 0)
            p.dp[:p.n] = 0.0
            q.dl[:q.n] = 0.0
        st.final_cost = cost
        st.rejected_factors = int(np.count_nonzero(~f.active[:f.n]))
        st.time_s = time.perf_counter() - t0
        return st

    def _damped_solution(self, lam: float) -> tuple[np.ndarray, np.ndarray]:
        """LM step with Marquardt damping lam * diag(H) on poses and points (rebuilt Schur)."""
        f, p, q = self.factors, self.poses, self.points
        if lam <= 0:
            dp = self._solve_poses(exact=True)
            saved = p.dp[:p.n].copy()
            p.dp[:p.n] = dp
            self._back_substitute(np.arange(q.n))
            p.dp[:p.n] = saved
            dl = q.dl[:q.n].copy()
            return dp, dl
        # damped point blocks change the Schur complement: recompute it with damped H_ll
        saved_H = q.H[:q.n].copy()
        Wsave, vsave = self._sys.state(), self._v.copy()
        Bsave = f.B[:f.n].copy()
        zsave = q.z[:q.n].copy()
        Lsave = q.Linv[:q.n].copy()
        act_save = q.active[:q.n].copy()
        fis_save = f.in_schur[:f.n].copy()
        qis_save = q.in_schur[:q.n].copy()
        try:
            self._sys.reset()
            self._v[:] = 0.0
            self._refresh_points_damped(lam)
            pts = np.arange(q.n)
            self._schur_update(pts, np.zeros(0, np.int64), np.zeros((0, 6, 3)),
                               np.zeros((q.n, 3)), np.zeros(q.n, bool))
            dp = self._solve_poses(damping=lam, exact=True)
            saved = p.dp[:p.n].copy()
            p.dp[:p.n] = dp
            self._back_substitute(pts)
            p.dp[:p.n] = saved
            dl = q.dl[:q.n].copy()
            q.dl[:q.n] = 0.0
        finally:
            q.H[:q.n] = saved_H
            self._sys.restore(Wsave)
            self._v[:] = vsave
            f.B[:f.n] = Bsave
            q.z[:q.n] = zsave
            q.Linv[:q.n] = Lsave
            q.active[:q.n] = act_save
            f.in_schur[:f.n] = fis_save
            q.in_schur[:q.n] = qis_save
        return dp, dl

    def _refresh_points_damped(self, lam: float) -> None:
        """Like `_refresh_points` for all points, with H_ll + lam diag(H_ll) (batch LM)."""
        f, q = self.factors, self.points
        P = q.n
        H = q.H[:P] + lam * np.einsum("nii->ni", q.H[:P])[:, :, None] * np.eye(3)
        good = q.active[:P].copy()
        lam_e, V = np.linalg.eigh(np.where(good[:, None, None], H, np.eye(3)))
        Linv = np.swapaxes(V, 1, 2) / np.sqrt(np.maximum(lam_e, 1e-300))[:, :, None]
        held = np.flatnonzero(q.held[:P] & good)
        if len(held):
            Linv[held] = _held_inverse_sqrt(H[held], _xh_gradient(q.X[held]))[0]
        Linv[~good] = 0.0
        q.Linv[:P] = Linv
        q.z[:P] = (Linv @ q.g[:P, :, None])[:, :, 0]
        F = f.n
        Hpl = _wAtA(f.w[:F], f.Ap[:F], f.Al[:F])
        B = Hpl @ np.swapaxes(Linv[f.pt[:F]], 1, 2)
        use = f.active[:F] & good[f.pt[:F]]
        B[~use] = 0.0
        f.B[:F] = B
        f.in_schur[:F] = use
        q.in_schur[:P] = good

    # ------------------------------------------------------------------ uncertainty
    def covariances(self) -> tuple[np.ndarray, np.ndarray]:
        """Marginal covariances at the current linearisation: poses (K, 6, 6) of [omega, v]
        (zero for fixed poses) and points (P, 3, 3) in S^3 reduced coordinates (NaN if inactive),
        both relative to the gauge (pose 0 fixed)."""
        p, q, f = self.poses, self.points, self.factors
        K, P, F = p.n, q.n, f.n
        with blas_threads(self.opt.blas_threads):
            free = np.flatnonzero(~p.fixed[:K])
            pose_cov = np.zeros((K, 6, 6))
            if len(free):
                D, rhs, _ = self._system_terms()
                self._sys.solve(D, rhs, p.fixed[:K])      # factor at the current state
                self._sys.inverse_envelope()
                pose_cov[free] = self._sys.inverse_blocks(free, free)
            # point marginal: H^-1 + Linv^T (B_i^T Sinv B_i) Linv, with B_i the (6K x 3) column
            act = np.flatnonzero(f.in_schur[:F])
            pt = f.pt[act]
            kf = f.kf[act]
            Bf = f.B[act]
            # sum over factor pairs (a, b) of the same point: B_a^T Sinv[k_a, k_b] B_b
            order = np.argsort(pt, kind="stable")
            pt, kf, Bf = pt[order], kf[order], Bf[order]
            starts = np.flatnonzero(np.r_[True, pt[1:] != pt[:-1]])
            ends = np.r_[starts[1:], len(pt)]
            extra = np.zeros((P, 3, 3))
            counts = ends - starts
            # no free pose (a single keyframe): the points' marginal is their own block
            for m in (np.unique(counts) if len(free) and len(act) else []):
                sel = starts[counts == m]
                ids = sel[:, None] + np.arange(m)                   # (n, m)
                kk = kf[ids]
                Bm = Bf[ids]                                        # (n, m, 6, 3)
                ka = np.broadcast_to(kk[:, :, None], (len(sel), m, m)).reshape(-1)
                kb = np.broadcast_to(kk[:, None, :], (len(sel), m, m)).reshape(-1)
                Sm = self._sys.inverse_blocks(ka, kb).reshape(len(sel), m, m, 6, 6)
                extra[pt[sel]] = np.einsum("naic,nabij,nbjd->ncd", Bm, Sm, Bm)
            Linv = q.Linv[:P]
            Hinv = np.swapaxes(Linv, 1, 2) @ Linv
            point_cov = Hinv + np.swapaxes(Linv, 1, 2) @ extra @ Linv
            point_cov[~q.active[:P]] = np.nan
        return pose_cov, point_cov
