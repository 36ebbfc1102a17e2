"""Study (issue 13, revisits): how many preconditioned CG iterations an update would need if
the Schur changes of long-track points were deferred (docs/incremental_ba.md 3.10).

Drives `bench_reconstruct.py`'s solver-only case (re-identified landmarks) to keyframe N,
keeps the solver's state before updates N - m, runs update N and takes its true reduced
camera system S (dense). For each m, P is S with the Schur changes since update N - m of
every point first observed more than `--back` keyframes before N - m taken out (their blocks
and pose sums as of the update before N - m; the points' set of factors may only have grown
by factors of the new keyframes), in two variants: (i) as it is, (ii) with the new keyframes'
own blocks (their rows and columns among themselves) exact. Prints the CG iterations
(preconditioned with P, from zero) until the error's energy norm sqrt(e^T S e) falls below
1e-2 / 1e-3 / 1e-6 (sigma units; the solver's PCG stops at 1e-3).

    .venv/bin/python bench/study_deferred_schur.py --keyframes 577 --defer 1,3,6,10

Dense algebra over all poses (the loop at 577 keyframes: 3,456 unknowns, ~5 min, 3 GB).
"""
from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np
import scipy.linalg as sla

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_reconstruct as br  # noqa: E402
from mvba.ba.blas import blas_threads  # noqa: E402
from mvba.ba.solver import RayBundleAdjuster, _wAtA  # noqa: E402


class _Reached(Exception):
    pass


def states_before(N: int, ms: list[int], pattern: str) -> dict:
    """{n: a copy of the solver before update n} for n = N and N - m."""
    want = {N} | {N - m for m in ms}
    snaps = {}
    update = RayBundleAdjuster.update

    def hooked(self, *a, **k):
        n = len(self.history)
        if n in want:
            snaps[n] = copy.deepcopy(self)
            if n == N:
                raise _Reached
        return update(self, *a, **k)

    RayBundleAdjuster.update = hooked
    try:
        br.run_solver_case(N + 1, pattern, 1, True, False, False)
    except _Reached:
        pass
    finally:
        RayBundleAdjuster.update = update
    return snaps


def true_system(before: RayBundleAdjuster):
    """(solver after the update, S, rhs, free poses) of the update that follows `before`."""
    got = {}
    schur = RayBundleAdjuster._schur_update

    def hooked(self, *a):
        out = schur(self, *a)
        got["S"], got["rhs"], got["free"] = self._reduced_system()
        return out

    RayBundleAdjuster._schur_update = hooked
    try:
        after = copy.deepcopy(before)
        after.update()
    finally:
        RayBundleAdjuster._schur_update = schur
    return after, got["S"], got["rhs"], got["free"]


def deferred_change(after, old, N: int, m: int, back: int, row_of: np.ndarray):
    """(change of S since `old` of the deferred points (dense, S's rows), their count)."""
    f, fo = after.factors, old.factors
    ins_n = np.flatnonzero(f.in_schur[:f.n])
    ins_o = np.flatnonzero(fo.in_schur[:fo.n])
    first = np.full(after.points.n, np.iinfo(np.int64).max)
    np.minimum.at(first, f.pt[ins_n], f.kf[ins_n])
    cnt_n = np.bincount(f.pt[ins_n], minlength=after.points.n)
    cnt_o = np.bincount(fo.pt[ins_o], minlength=after.points.n)
    cand = np.flatnonzero((cnt_o > 0) & (cnt_n > cnt_o) & (first < N - m - back))
    by_n, by_o = ins_n[np.argsort(f.pt[ins_n], kind="stable")], \
        ins_o[np.argsort(fo.pt[ins_o], kind="stable")]
    pn, po = f.pt[by_n], fo.pt[by_o]
    n6 = 6 * int((row_of >= 0).sum())
    dS = np.zeros((n6, n6))
    count = 0
    for p in cand:
        fn = by_n[np.searchsorted(pn, p):np.searchsorted(pn, p, "right")]
        fo_ = by_o[np.searchsorted(po, p):np.searchsorted(po, p, "right")]
        extra = np.setdiff1d(fn, fo_)
        if not np.all(np.isin(fo_, fn)) or not np.all(f.kf[extra] >= N - m):
            continue
        count += 1
        blocks = []
        for src, ids in ((f, fn), (fo, fo_)):
            rows = row_of[f.kf[ids]]
            ok = rows >= 0
            M = np.zeros((n6 // 6, 6, 3))
            np.add.at(M, rows[ok], src.B[ids][ok])
            blocks.append(M.reshape(n6, 3))
        Mn, Mo = blocks
        nz = np.flatnonzero(np.any(Mn != 0, axis=1) | np.any(Mo != 0, axis=1))
        dS[np.ix_(nz, nz)] -= Mn[nz] @ Mn[nz].T - Mo[nz] @ Mo[nz].T     # S = D - W
        for src, ids, sgn in ((f, fn, 1.0), (fo, fo_, -1.0)):       # pose sums H_pp
            a = ids[src.active[ids] & src.in_pose[ids]]
            for r, h in zip(row_of[f.kf[a]], _wAtA(src.w[a], src.Ap[a], src.Ap[a])):
                if r >= 0:
                    dS[6 * r:6 * r + 6, 6 * r:6 * r + 6] += sgn * h
    return dS, count


def pcg_iterations(S, rhs, P, x_true, tols=(1e-2, 1e-3, 1e-6), limit=300) -> list:
    """CG iterations on S x = rhs preconditioned with P until sqrt(e^T S e) < each tol."""
    cP = sla.cho_factor(P, lower=True)
    x = np.zeros_like(rhs)
    r = rhs.copy()
    z = sla.cho_solve(cP, r)
    d = z.copy()
    rz = r @ z
    hit = {}
    for it in range(1, limit + 1):
        Sd = S @ d
        alpha = rz / (d @ Sd)
        x += alpha * d
        r -= alpha * Sd
        e = x - x_true
        en = np.sqrt(max(e @ S @ e, 0.0))
        for t in tols:
            if en < t and t not in hit:
                hit[t] = it
        if en < min(tols):
            break
        z = sla.cho_solve(cP, r)
        rz, rz_old = r @ z, rz
        d = z + (rz / rz_old) * d
    return [hit.get(t) for t in tols]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--keyframes", type=int, default=577, help="the update studied (N)")
    ap.add_argument("--defer", default="1,3,6,10", help="updates deferred (m), comma-separated")
    ap.add_argument("--back", type=int, default=50,
                    help="defer points first observed more than this many keyframes back")
    ap.add_argument("--pattern", default="loop", choices=["loop", "lawnmower"])
    args = ap.parse_args()
    N = args.keyframes
    try:
        ms = [int(v) for v in args.defer.split(",")]
    except ValueError:
        ms = []
    if not ms or not all(0 < m < N for m in ms):
        raise SystemExit(f"--defer: comma-separated integers in 1..{N - 1} expected, found "
                         f"{args.defer!r}")
    t0 = time.perf_counter()
    with blas_threads(1):
        snaps = states_before(N, ms, args.pattern)
        after, S, rhs, free = true_system(snaps[N])
    print(f"{args.pattern}, update {N}: {len(free)} free poses, driven in "
          f"{time.perf_counter() - t0:.0f} s")
    row_of = np.full(after.poses.n, -1)
    row_of[free] = np.arange(len(free))
    x_true = sla.cho_solve(sla.cho_factor(S, lower=True), rhs)
    new_from = {m: np.concatenate([6 * row_of[k] + np.arange(6) for k in range(N - m, N + 1)
                                   if row_of[k] >= 0]) for m in ms}
    print("m | deferred points | CG iterations to 1e-2 / 1e-3 / 1e-6: (i) P as it is; "
          "(ii) new keyframes' own blocks exact")
    for m in ms:
        dS, count = deferred_change(after, snaps[N - m], N, m, args.back, row_of)
        P1 = S - dS
        P2 = P1.copy()
        rows = new_from[m]
        P2[np.ix_(rows, rows)] = S[np.ix_(rows, rows)]
        res = []
        for P in (P1, P2):
            try:
                res.append(pcg_iterations(S, rhs, P, x_true))
            except np.linalg.LinAlgError:
                res.append("P not positive definite")
        print(f"{m} | {count} | (i) {res[0]}; (ii) {res[1]}", flush=True)


if __name__ == "__main__":
    main()
