"""Paper-scale benchmark of `mvba reconstruct` (Schneider, Läbe & Förstner 2013, Sec. 5):
4 fisheye cameras (uav4 rig), 1,800 frame sets at 14 Hz (~104 m), a keyframe every metre
(~100 keyframes), geometric synthetic tracks (mvba/synthetic/observations.py), 0.3 px noise.

Runs the stage function on files (tracks.npz, rig.yaml, groundtruth.txt in a temporary folder)
and prints, against the targets of issue #5:

- per-keyframe incremental update time: median <= 100 ms, max <= 500 ms, and its growth with
  the sequence: the work per update (affected points) of the last third of the keyframes over
  the middle third (the first third is the warm-up while tracks accumulate observations); the
  same ratio of wall times is printed too, but it is noisy on a shared machine;
- the whole stage <= 180 s;
- references measured in the same run: the batch mode of the same solver on the same factors
  (total and per iteration) and one full Gauss-Newton step of all variables at the end (what a
  non-incremental update would cost): printed as ratios;
- accuracy: incremental vs batch max deviation <= 1 cm and <= 0.02 gon; ATE vs ground truth
  (SE(3)) <= 0.1% of the path; points at infinity: median direction error <= 1 mrad;
- with 10% gross outlier tracks (``--outliers``, on by default): accuracy within 1.5x of clean.

    .venv/bin/python bench/bench_reconstruct.py [--frames 1800] [--no-outliers] [--out DIR]
                                                [--set ba.relin_threshold=1.0 ...]

Writes DIR/summary.json and DIR/bench_update_times.png (default bench/results/, gitignored).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mvba.reconstruction import ReconstructConfig, reconstruct  # noqa: E402
from mvba.synthetic.observations import (ObservationConfig, evaluate_against_truth,  # noqa: E402
                                         simulate_observations)


def full_step_seconds(solver) -> float:
    """One non-incremental Gauss-Newton step on the final problem: re-linearise every factor,
    rebuild every point's Schur contribution, solve, back-substitute every point."""
    s = solver.copy()
    t0 = time.perf_counter()
    from mvba.ba._blas import blas_threads

    with blas_threads(s.opt.blas_threads):
        s._fold_delta()
        s._rebuild_all()
        dp = s._solve_poses()
        s.poses.dp[:s.num_poses] = dp
        s._back_substitute(np.arange(s.num_points))
    return time.perf_counter() - t0


def run_case(frames: int, outliers: float, seed: int, work: Path, overrides=None) -> dict:
    cfg = ObservationConfig(frames=frames, seed=seed, outlier_fraction=outliers)
    t0 = time.perf_counter()
    seq = simulate_observations(cfg)
    t_sim = time.perf_counter() - t0
    paths = seq.write(work / "seq")
    # the stage, timed as a user runs it (reads files, writes the workspace and plots)
    import mvba.reconstruction as rec

    captured = {}
    orig = rec.run_reconstruction

    def keep(*a, **k):
        captured["result"] = r = orig(*a, **k)
        return r

    rec.run_reconstruction = keep
    try:
        t0 = time.perf_counter()
        from mvba.config import override

        rcfg = override(ReconstructConfig(), dict(overrides or {}), source="--set")
        out = reconstruct(rcfg, paths["tracks"], paths["rig"], work / "ws",
                          groundtruth=paths["groundtruth"], overwrite=True)
        t_stage = time.perf_counter() - t0
    finally:
        rec.run_reconstruction = orig
    res = captured["result"]
    rep = json.loads((out / "report.json").read_text())
    ev = evaluate_against_truth(res.model, seq)
    ts = np.array([k["update_time_s"] for k in rep["keyframes"]])
    third = max(1, len(ts) // 3)
    b = rep["batch"]
    t_full = full_step_seconds(res.solver)
    return dict(
        frames=frames, outlier_fraction=outliers, simulate_s=t_sim, stage_s=t_stage,
        observations=len(seq.tracks), path_length_m=ev["path_length_m"],
        keyframes=len(ts), counts=rep["counts"], timing=rep["timing"],
        update_median_s=float(np.median(ts)), update_max_s=float(ts.max()),
        update_p90_s=float(np.percentile(ts, 90)),
        # growth after the warm-up (the first ~20 keyframes fill the map): last vs middle third
        update_growth=float(np.median(ts[-third:]) / np.median(ts[third:2 * third])),
        update_warmup_ratio=float(np.median(ts[:third]) / np.median(ts[third:2 * third])),
        update_times_s=ts.tolist(),
        affected_points=[k["affected_points"] for k in rep["keyframes"]],
        affected_poses=[k["affected_poses"] for k in rep["keyframes"]],
        work_growth=float(np.median([k["affected_points"] for k in rep["keyframes"]][-third:])
                          / np.median([k["affected_points"]
                                       for k in rep["keyframes"]][third:2 * third])),
        relinearized=[k["relinearized_variables"] for k in rep["keyframes"]],
        new_factors=[k["new_factors"] for k in rep["keyframes"]],
        batch_s=b["time_s"], batch_iterations=b["iterations"], full_step_s=t_full,
        inc_vs_batch_mm=1e3 * b["max_position_deviation_m"],
        inc_vs_batch_mgon=1e3 * b["max_rotation_deviation_gon"],
        online_vs_batch_mm=1e3 * b["online_max_position_deviation_m"],
        online_vs_batch_mgon=1e3 * b["online_max_rotation_deviation_gon"],
        evaluation=ev, stage_evaluation=rep["evaluation"],
        outlier_tracks=int(len(seq.outlier_tracks)),
        rejected_factors=rep["counts"]["rejected_factors"])


def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=1800)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-outliers", action="store_true", help="skip the 10%% outlier run")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override, e.g. --set ba.relin_threshold=1.0 (repeatable)")
    a = ap.parse_args()
    import yaml

    overrides = {kv.split("=", 1)[0]: yaml.safe_load(kv.split("=", 1)[1]) for kv in a.set}
    a.out.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()
    print(f"machine: {os.cpu_count()} cores, load average {load[0]:.1f} {load[1]:.1f} "
          f"{load[2]:.1f}; BLAS single-threaded in the solver")
    results = {}
    with tempfile.TemporaryDirectory() as td:
        results["clean"] = run_case(a.frames, 0.0, a.seed, Path(td) / "clean", overrides)
        if not a.no_outliers:
            results["outliers"] = run_case(a.frames, 0.10, a.seed, Path(td) / "outliers",
                                           overrides)
    c = results["clean"]
    ev = c["evaluation"]
    ms = lambda s: 1e3 * s   # noqa: E731
    print(f"\nclean: {c['frames']} frame sets, {c['observations']} observations, "
          f"{c['keyframes']} keyframes, {c['counts']['points']} points "
          f"({c['counts']['points_at_infinity']} at infinity), path {c['path_length_m']:.1f} m")
    rows = [
        ("update median", f"{ms(c['update_median_s']):.1f} ms", "<= 100 ms",
         c["update_median_s"] <= 0.1),
        ("update max", f"{ms(c['update_max_s']):.1f} ms", "<= 500 ms", c["update_max_s"] <= 0.5),
        ("work growth (affected points, last/middle third)", f"{c['work_growth']:.2f}x",
         "no growth (~1x)", c["work_growth"] < 1.25),
        ("  (wall-time ratio, noisy under load)", f"{c['update_growth']:.2f}x", "information", True),
        ("whole stage", f"{c['stage_s']:.1f} s", "<= 180 s", c["stage_s"] <= 180),
        ("inc vs batch position", f"{c['inc_vs_batch_mm']:.2f} mm", "<= 10 mm",
         c["inc_vs_batch_mm"] <= 10),
        ("inc vs batch rotation", f"{c['inc_vs_batch_mgon']:.2f} mgon", "<= 20 mgon",
         c["inc_vs_batch_mgon"] <= 20),
        ("ATE (SE3) / path", f"{ev['ate_rmse_percent']:.4f} % ({100 * ev['ate_rmse_m']:.2f} cm)",
         "<= 0.1 %", ev["ate_rmse_percent"] <= 0.1),
        ("points at infinity: median direction error",
         f"{1e3 * ev['inf_direction_median_rad']:.3f} mrad", "<= 1 mrad",
         ev["inf_direction_median_rad"] <= 1e-3),
        ("registered frame sets", f"{100 * ev['registered_fraction']:.1f} %", ">= 95 %",
         ev["registered_fraction"] >= 0.95),
    ]
    if "outliers" in results:
        o = results["outliers"]
        eo = o["evaluation"]
        r_ate = eo["ate_rmse_m"] / ev["ate_rmse_m"]
        r_inf = eo["inf_direction_median_rad"] / ev["inf_direction_median_rad"]
        rows += [("10% outlier tracks: ATE ratio to clean", f"{r_ate:.2f}x", "<= 1.5x",
                  r_ate <= 1.5),
                 ("10% outlier tracks: inf. direction ratio", f"{r_inf:.2f}x", "<= 1.5x",
                  r_inf <= 1.5),
                 ("10% outlier tracks: inc vs batch", f"{o['inc_vs_batch_mm']:.2f} mm, "
                  f"{o['inc_vs_batch_mgon']:.2f} mgon", "<= 10 mm, 20 mgon",
                  o["inc_vs_batch_mm"] <= 10 and o["inc_vs_batch_mgon"] <= 20)]
    w = max(len(r[0]) for r in rows)
    for name, val, target, ok in rows:
        print(f"  {name:<{w}}  {val:>26}  target {target:<18} {verdict(ok)}")
    print("\nreferences measured in the same run (same factors, same solver):")
    print(f"  batch LM of all variables: {c['batch_s']:.2f} s ({c['batch_iterations']} iterations)"
          f" -> median incremental update = 1/{c['batch_s'] / c['update_median_s']:.0f} of it")
    print(f"  one full Gauss-Newton step (re-linearise all, all points' Schur, solve): "
          f"{ms(c['full_step_s']):.0f} ms -> median update = "
          f"{c['update_median_s'] / c['full_step_s']:.2f}x, max update = "
          f"{c['update_max_s'] / c['full_step_s']:.2f}x of a full step")
    print(f"  sum of incremental updates: {sum(c['update_times_s']):.2f} s for "
          f"{c['keyframes']} keyframes; a full step per keyframe would cost at least "
          f"~{c['keyframes'] * c['full_step_s'] / 2:.0f} s (cost grows with the map)")
    print(f"  online (before the final flush) vs batch: {c['online_vs_batch_mm']:.2f} mm, "
          f"{c['online_vs_batch_mgon']:.2f} mgon")
    t = c["timing"]
    print(f"  stage time split: loop {t['incremental_loop_s']:.1f} s (BA updates "
          f"{t['ba_updates_s']:.1f} s), batch {t.get('batch_s', 0):.1f} s, refine frames "
          f"{t['refine_frames_s']:.1f} s, model/covariances {t['model_s']:.1f} s")
    (a.out / "summary.json").write_text(json.dumps(results, indent=1, default=float))
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
        k = np.arange(c["keyframes"])
        ax[0].plot(k, ms(np.asarray(c["update_times_s"])), "b.-", ms=3, label="clean")
        if "outliers" in results:
            o = results["outliers"]
            ax[0].plot(np.arange(o["keyframes"]), ms(np.asarray(o["update_times_s"])), "r.-",
                       ms=2, alpha=0.5, label="10% outlier tracks")
        ax[0].axhline(100, color="g", ls="--", lw=1, label="median target")
        ax[0].set_ylabel("update (ms)")
        ax[0].legend(fontsize=8)
        ax[0].set_title(f"per-keyframe incremental BA, {c['frames']} frame sets, 4 cameras")
        ax[1].plot(k, c["relinearized"], "g.-", ms=3)
        ax[1].set_ylabel("re-linearised vars")
        ax[2].plot(k, c["new_factors"], "m.-", ms=3)
        ax[2].set_ylabel("new factors")
        ax[2].set_xlabel("keyframe")
        fig.tight_layout()
        fig.savefig(a.out / "bench_update_times.png", dpi=110)
        print(f"\nwrote {a.out / 'summary.json'} and {a.out / 'bench_update_times.png'}")
    except Exception as e:  # noqa: BLE001 - the numbers above are the result
        print(f"(plot not written: {e})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
