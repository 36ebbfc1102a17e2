"""Study (issue 13, revisits): the stale-factor PCG's cost model against the measured cost of
every reduced-system solve of a flight (docs/incremental_ba.md 3.11).

Runs `bench_reconstruct.py`'s solver-only case (re-identified landmarks) with the solver's
`ProfileCholesky.solve` and `_refactor` wrapped to record, per solve, the path taken (direct or
PCG), the model's cost units (`_refactor_cost`: a block row's length squared, summed over the
rows re-factorised; the envelope in blocks), the CPU of the re-factorisation and of the whole
solve, and the CG iterations. Fits the CPU per cost unit of a re-factorisation and of the CG
part ((g + c x (iterations + 1)) units per envelope block), compares the PCG solves with the
direct solve predicted at the same moment, and counts the refreshes after more than
`StaleFactorPCG.refresh_iterations` iterations: float32 re-factorisations (the default since
the nineteenth session, 3.12) or, with `--float64-refresh` (`single_refresh` off), float64
direct solves.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/study_pcg_cost.py --keyframes 1200 \\
        --pattern lawnmower [--float64-refresh] [--save solves.npz]

Times are CPU seconds of this process; the fit is what matters, not the absolute values.
"""
from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_reconstruct as br  # noqa: E402
import mvba.ba.solver as solver_module  # noqa: E402
from mvba.ba.blas import blas_threads  # noqa: E402
from mvba.ba.profile import ProfileCholesky, StaleFactorPCG  # noqa: E402

# one row per solve
FIELDS = ("j0", "s", "cost_j0", "cost_s", "cost_refactored", "envelope", "refactor_cpu",
          "solve_cpu", "iterations", "refactored_rows", "single")


def record_solves(keyframes: int, pattern: str, float64_refresh: bool = False
                  ) -> dict[str, np.ndarray]:
    """Run the flight with `ProfileCholesky` wrapped; its per-solve records by field."""
    rows: list[tuple] = []
    current: dict = {}
    solve, refactor, split = (ProfileCholesky.solve, ProfileCholesky._refactor,
                              ProfileCholesky._stale_split)

    def timed_refactor(self, j0, *a, **k):
        current.setdefault("refactored_from", j0)
        if k.get("single"):
            current["single"] = 1.0
        c0 = time.process_time()
        refactor(self, j0, *a, **k)
        current["refactor_cpu"] = current.get("refactor_cpu", 0.0) + time.process_time() - c0

    def seen_split(self, j0, pcg, jd):
        s = split(self, j0, pcg, jd)
        current.update(j0=j0, s=j0 if s is None else s)
        return s

    def timed_solve(self, *a, **k):
        current.clear()
        cost = self._refactor_cost()
        envelope = float(np.sum(np.arange(self.n) - self.first + 1))
        c0 = time.process_time()
        x = solve(self, *a, **k)
        cpu = time.process_time() - c0
        j0, s = current.get("j0", -1), current.get("s", -1)
        rows.append((j0, s, cost[j0] if j0 >= 0 else np.nan, cost[s] if s >= 0 else np.nan,
                     cost[current.get("refactored_from", self.n)], envelope,
                     current.get("refactor_cpu", 0.0), cpu, self.last_pcg_iterations,
                     self.last_refactor_rows, current.get("single", 0.0)))
        return x

    ProfileCholesky.solve, ProfileCholesky._refactor = timed_solve, timed_refactor
    ProfileCholesky._stale_split = seen_split
    if float64_refresh:
        solver_module.StaleFactorPCG = functools.partial(StaleFactorPCG, single_refresh=False)
    try:
        with blas_threads(1):
            br.run_solver_case(keyframes, pattern, 1, pattern != "line", False, False)
    finally:
        ProfileCholesky.solve, ProfileCholesky._refactor = solve, refactor
        ProfileCholesky._stale_split = split
        solver_module.StaleFactorPCG = StaleFactorPCG
    table = np.array(rows, float).reshape(-1, len(FIELDS))
    return {name: table[:, i] for i, name in enumerate(FIELDS)}


def report(r: dict[str, np.ndarray]) -> None:
    it, cpu = r["iterations"], r["solve_cpu"]
    single = r["single"] > 0
    pcg = (it > 0) & ~single
    direct = (it == 0) & (r["refactored_rows"] > 0)
    large = (r["cost_refactored"] > 1e6) & ~single
    unit = float(np.median(r["refactor_cpu"][large] / r["cost_refactored"][large]))
    print(f"solves {len(it)}: direct {direct.sum()}, PCG {pcg.sum()}")
    print(f"re-factorisation: {unit * 1e9:.2f} ns per cost unit (solves of > 1e6 units)")
    direct_ratio = float(np.median(cpu[direct] / (r["cost_refactored"][direct] * unit)))
    print(f"direct solves: CPU / their re-factorisation's estimate, median {direct_ratio:.2f}")
    if not pcg.any():
        print("PCG never chosen")
        return
    cg = cpu[pcg] - r["refactor_cpu"][pcg]
    env = r["envelope"][pcg]
    g, c = np.linalg.lstsq(np.c_[env, env * (it[pcg] + 1)], cg, rcond=None)[0]
    model = StaleFactorPCG().block_cost
    q1, q2, q3 = np.quantile(it[pcg], [.25, .5, .75])
    print(f"CG part per envelope block: ({g / unit:.1f} + {c / unit:.1f} x (iterations + 1)) "
          f"units; iterations median {q2:.0f} (quartiles {q1:.0f}-{q3:.0f})")
    print(f"  = {np.median(cg / unit / env) / model:.2f}x the model's {model:g} (median)")
    # a direct solve at the same moment: its re-factorisation's estimate times what the
    # measured direct solves cost per estimate (back substitution, gathers)
    direct_then = r["cost_j0"][pcg] * unit * direct_ratio
    print(f"PCG solves: {cpu[pcg].sum():.1f} s; the direct solve at the same moments, "
          f"predicted (x {direct_ratio:.2f}): {direct_then.sum():.1f} s; the cheaper of the two "
          f"in each: "
          f"{np.minimum(cpu[pcg], direct_then).sum():.1f} s")
    limit = StaleFactorPCG().max_iterations
    before = np.r_[0, it[:-1]]
    refresh = direct & (before > StaleFactorPCG().refresh_iterations) & (before < limit)
    big = cpu > 0.5
    print(f"refreshes {refresh.sum()} ({cpu[refresh].sum():.1f} s of solve CPU); solves over "
          f"0.5 s {big.sum()}: refreshes {(big & refresh).sum()}, PCG {(big & pcg).sum()}")
    print(f"PCG solves not converged in {limit} iterations: {(it >= limit).sum()}")
    if single.any():
        q = np.quantile(it[single], [0.5, 1.0])
        print(f"float32 refreshes {single.sum()} ({cpu[single].sum():.1f} s of solve CPU, "
              f"re-factorisation {r['refactor_cpu'][single].sum():.1f} s; {unit * 1e9 / 2:.2f} "
              f"ns per unit would be 2x): "
              f"{np.median(r['refactor_cpu'][single] / r['cost_refactored'][single]) * 1e9:.2f} "
              f"ns per cost unit; CG iterations median {q[0]:.0f}, max {q[1]:.0f}; "
              f"over 0.5 s {(big & single).sum()}; after an unconverged PCG solve "
              f"{(single & (it > limit)).sum()}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--keyframes", type=int, default=1200)
    ap.add_argument("--pattern", default="lawnmower", choices=("line", "loop", "lawnmower"))
    ap.add_argument("--float64-refresh", action="store_true",
                    help="refresh by a float64 direct solve (as before the float32 refresh)")
    ap.add_argument("--save", type=Path, help="also write the per-solve records (.npz)")
    a = ap.parse_args()
    r = record_solves(a.keyframes, a.pattern, a.float64_refresh)
    if a.save:
        np.savez(a.save, **r)
    report(r)


if __name__ == "__main__":
    main()
