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
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import add_set_option, set_overrides  # noqa: E402
from mvba.reconstruction import ReconstructConfig, reconstruct  # noqa: E402
from mvba.synthetic.observations import (ObservationConfig, evaluate_against_truth,  # noqa: E402
                                         simulate_observations)


def full_step_seconds(solver) -> float:
    """One non-incremental Gauss-Newton step on the final problem: re-linearise every factor,
    rebuild every point's Schur contribution, solve, back-substitute every point."""
    s = solver.copy()
    t0 = time.perf_counter()
    from mvba.ba.blas import blas_threads

    with blas_threads(s.opt.blas_threads):
        s._fold_delta()
        s._rebuild_all()
        dp = s._solve_poses()
        s.poses.dp[:s.num_poses] = dp
        s._back_substitute(np.arange(s.num_points))
    return time.perf_counter() - t0


def solve_references(solver, dense_max_keyframes: int = 1500) -> dict:
    """Seconds of one solve of the final reduced camera system: the dense Cholesky of the whole
    6K x 6K system (the solver before issue 13; skipped above `dense_max_keyframes`) and a full
    re-factorisation of the block profile (an update re-factorises only its trailing part)."""
    from mvba.ba.blas import blas_threads

    out = {}
    with blas_threads(solver.opt.blas_threads):
        if solver.num_poses <= dense_max_keyframes:
            t0 = time.perf_counter()
            solver._solve_poses_dense()
            out["dense_solve_s"] = time.perf_counter() - t0
        s = solver.copy()
        s._sys.dirty = 0
        t0 = time.perf_counter()
        s._solve_poses(exact=True)
        out["profile_full_solve_s"] = time.perf_counter() - t0
    return out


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
    ref = solve_references(res.solver)
    return dict(**ref, **_thirds(ts), peak_rss_mb=_rss_mb(),
        frames=frames, outlier_fraction=outliers, simulate_s=t_sim, stage_s=t_stage,
        observations=len(seq.tracks), path_length_m=ev["path_length_m"],
        keyframes=len(ts), counts=rep["counts"], timing=rep["timing"],
        update_p90_s=float(np.percentile(ts, 90)),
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


def _rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_solver_case(keyframes: int, pattern: str, seed: int, reidentify: bool,
                    dense_reference: bool, batch: bool, overrides=None,
                    progress: Path | None = None, ray_weighting: str = "isotropic") -> dict:
    """The incremental solver alone on a keyframe-level sequence (no tracker, no resection):
    per keyframe its pose (the estimate of the previous keyframe moved by the true relative
    motion and 1 cm / 1 mrad noise), points of landmarks seen from two keyframes (truth moved
    into the current estimate's datum, 2 % depth noise), all rays of mapped landmarks, one
    `update`."""
    from mvba.ba.solver import RayBundleAdjuster, SolverOptions
    from mvba.config import load_config
    from mvba.geometry import se3_exp
    from mvba.synthetic.observations import (KeyframeSequenceConfig,
                                             simulate_keyframe_observations)

    t0 = time.perf_counter()
    seq = simulate_keyframe_observations(KeyframeSequenceConfig(
        keyframes=keyframes, pattern=pattern, seed=seed, reidentify=reidentify))
    t_sim = time.perf_counter() - t0
    rng = np.random.default_rng(seed + 1)
    Rc, tc = seq.rig.cam_from_rig_arrays()
    opt = load_config(SolverOptions, dict(overrides or {}), source="--set")
    ba = RayBundleAdjuster(Rc, tc, opt)
    Rt, tt = seq.rig_from_world_R, seq.rig_from_world_t
    K, P = len(Rt), len(seq.landmarks)
    order = np.argsort(seq.kf, kind="stable")
    starts = np.searchsorted(seq.kf[order], np.arange(K + 1))
    point = np.full(P, -1, np.int64)
    pend: list[np.ndarray] = []                 # observations of landmarks not mapped yet
    times, cpu, rss = [], [], []
    for k in range(K):
        if k == 0:
            R, t = Rt[0], tt[0]
        else:   # previous estimate moved by the true relative motion, plus noise
            Rp, tp = ba.pose_estimates()
            dR = Rt[k] @ Rt[k - 1].T
            dt = tt[k] - dR @ tt[k - 1]
            nR, nt = se3_exp(np.r_[rng.normal(0, 1e-3, 3), rng.normal(0, 1e-2, 3)])
            R, t = nR @ dR @ Rp[-1], nR @ (dR @ tp[-1] + dt) + nt
        ba.add_pose(R, t)
        rows = order[starts[k]:starts[k + 1]]
        pend.append(rows[point[seq.landmark[rows]] < 0])
        allp = np.concatenate(pend)
        lm = seq.landmark[allp]
        nkf = np.bincount(lm, minlength=P)
        # landmarks seen from >= 2 keyframes (distinct rows of distinct keyframes)
        first_kf = np.full(P, K, np.int64)
        np.minimum.at(first_kf, lm, seq.kf[allp])
        new = np.flatnonzero((nkf >= 2) & (first_kf < k) & (point < 0))
        if len(new):
            point[new] = _add_points_from_truth(ba, seq.landmarks[new], Rt[k], tt[k], R, t, rng)
        use = allp[point[seq.landmark[allp]] >= 0]
        mapped_now = rows[point[seq.landmark[rows]] >= 0]
        use = np.union1d(use, mapped_now)
        pend = [allp[point[seq.landmark[allp]] < 0]]
        if ray_weighting == "exact":
            ba.add_factors(seq.kf[use], seq.cam[use], point[seq.landmark[use]], seq.ray[use],
                           sqrt_information=_exact_weights(seq, use))
        else:
            ba.add_factors(seq.kf[use], seq.cam[use], point[seq.landmark[use]], seq.ray[use],
                           opt_sigma(seq))
        c0 = time.process_time()
        st = ba.update()
        cpu.append(time.process_time() - c0)
        times.append(st.time_s)
        rss.append(_rss_mb())
        if progress is not None and (k + 1) % 100 == 0:   # partial results of long runs
            progress.write_text(json.dumps(dict(keyframes_done=k + 1, update_times_s=times,
                                                cpu_s=cpu, rss_mb=rss, simulate_s=t_sim)))
    out = dict(keyframes=K, pattern=pattern, reidentify=reidentify, simulate_s=t_sim,
               factors=ba.num_factors, points=ba.num_points, path_length_m=seq.path_length,
               update_times_s=times, rss_mb=rss, peak_rss_mb=max(rss))
    out.update(_thirds(np.asarray(times)))
    out.update(_cpu_and_phases(np.asarray(cpu), ba.history))
    R, t = ba.pose_estimates()
    out["ate"] = _keyframe_ate(R, t, Rt, tt)
    if dense_reference:
        out.update(_final_solve_references(ba, opt))
    if batch:
        out.update(_batch_reference(ba, R, t, Rt, tt))
    return out


def _add_points_from_truth(ba, Xt, Rk, tk, Re, te, rng) -> np.ndarray:
    """Add landmarks `Xt` (n, 4) as points: the truth in the datum of the current estimate
    (Re, te) of keyframe k (truth Rk, tk), finite ones with 2 % depth noise; anchored at the
    estimate's centre. Returns the point ids."""
    # the truth in the datum of the current estimate (rig k), with 2 % depth noise
    Xc = np.concatenate([Xt[:, :3] @ Rk.T + Xt[:, 3:] * tk, Xt[:, 3:]], axis=1)
    Xc[:, :3] *= (1 + rng.normal(0, 0.02, len(Xt)))[:, None] ** (Xt[:, 3:] > 0)
    Xw = np.concatenate([(Xc[:, :3] - Xc[:, 3:] * te) @ Re, Xc[:, 3:]], axis=1)
    return ba.add_points(Xw / np.linalg.norm(Xw, axis=1, keepdims=True), -Re.T @ te)


def _final_solve_references(ba, opt) -> dict:
    """Seconds of the dense Cholesky solve and of a full profile re-factorisation + solve of the
    final reduced system (solver-only case)."""
    from mvba.ba.blas import blas_threads

    out = {}
    with blas_threads(opt.blas_threads):
        t0 = time.perf_counter()
        ba._solve_poses_dense()
        out["dense_solve_s"] = time.perf_counter() - t0
        ba._sys.dirty = 0
        t0 = time.perf_counter()
        ba._solve_poses(exact=True)
        out["profile_full_solve_s"] = time.perf_counter() - t0
    return out


def _batch_reference(ba, R, t, Rt, tt) -> dict:
    """The batch LM of a copy of the final incremental state: time, iterations, incremental vs
    batch (max centre distance, mm), the batch's keyframe ATE, peak RSS after it."""
    b = ba.copy()
    bst = b.solve_batch()
    Rb, tb = b.pose_estimates()
    cb, ci = _centres(Rb, tb), _centres(R, t)
    return dict(batch_s=bst.time_s, batch_iterations=bst.iterations,
                inc_vs_batch_mm=1e3 * float(np.linalg.norm(cb - ci, axis=1).max()),
                batch_ate=_keyframe_ate(Rb, tb, Rt, tt), peak_rss_mb=_rss_mb())


def opt_sigma(seq) -> float:
    return 2e-3


def _exact_weights(seq, rows: np.ndarray) -> np.ndarray:
    """(n, 2, 2) 2x2 ray weights of `rows` (`CameraModel.ray_sqrt_information` of the ray's
    pixel in its camera: the fisheye's anisotropy), scaled to the isotropic case's ray sigma
    `opt_sigma` (``ray_weighting: exact`` of the reconstruction, same noise level)."""
    W = np.zeros((len(rows), 2, 2))
    cam = seq.cam[rows]
    for c, rc in enumerate(seq.rig.cameras):
        m = cam == c
        if np.any(m):
            px, _ = rc.camera.project(seq.ray[rows[m]])
            Wc = rc.camera.ray_sqrt_information(px, 1.0)
            sig = rc.camera.ray_sigma(px, 1.0)
            W[m] = Wc * (sig / opt_sigma(seq))[:, None, None]
    bad = ~np.all(np.isfinite(W), axis=(1, 2)) | ~np.any(W != 0, axis=(1, 2))
    W[bad] = np.eye(2) / opt_sigma(seq)
    return W


def _centres(R, t):
    return -np.einsum("kji,kj->ki", R, t)


def _keyframe_ate(R, t, Rt, tt) -> dict:
    from mvba.evaluation.metrics import ate

    a = ate(_centres(R, t), _centres(Rt, tt), align="se3")
    path = float(np.sum(np.linalg.norm(np.diff(_centres(Rt, tt), axis=0), axis=1)))
    return dict(rmse_m=a["rmse"], percent=100 * a["rmse"] / path)


# per-update work counts of `UpdateStats`, printed per third (what grows with the map)
_COUNTS = ("backsubstituted_points", "relinearized_poses", "relinearized_points",
           "relinearized_factors", "affected_points", "affected_poses", "refactored_rows",
           "backsubstituted_poses")


def _cpu_and_phases(cpu: np.ndarray, history: list) -> dict:
    """CPU seconds of each update (this process only: less sensitive to the load of a shared
    machine than wall time) and the phase split of the last third (median per phase, s)."""
    n = len(cpu)
    third = max(1, n // 3)
    parts = [cpu[:third], cpu[third:2 * third], cpu[2 * third:]]
    last = history[-(n - 2 * third):]
    names = sorted({k for h in last for k in h.times})
    thirds = [history[:third], history[third:2 * third], history[2 * third:n]]
    counts = {c: [[float(np.median([getattr(h, c) for h in t])), float(max(getattr(h, c)
                                                                            for h in t))]
                  for t in thirds] for c in _COUNTS}
    checked = np.array([bool(getattr(h, "relin_checked", True)) for h in history[:n]])
    split = {name: [float(np.median(cpu[m])), float(cpu[m].max()), int(m.sum())]
             for name, m in (("checked", checked), ("not_checked", ~checked)) if m.any()}
    hc = [h for h, m in zip(history[:n], checked) if m]
    return dict(update_cpu_s=cpu.tolist(), cpu_median_s=float(np.median(cpu)),
                cpu_by_relin_check_median_max_count=split,
                phases_checked_median_s={k: float(np.median([h.times.get(k, 0.0) for h in hc]))
                                         for k in names} if hc else {},
                counts_thirds_median_max=counts,
                cpu_max_s=float(cpu.max()),
                cpu_thirds_median_s=[float(np.median(p)) for p in parts],
                cpu_thirds_max_s=[float(p.max()) for p in parts],
                cpu_growth=float(np.median(parts[2]) / np.median(parts[1])),
                phases_last_third_median_s={k: float(np.median([h.times.get(k, 0.0)
                                                                for h in last])) for k in names})


def _thirds(ts: np.ndarray) -> dict:
    """Median and max update time per third of the run and the growth last / middle third."""
    n = len(ts)
    third = max(1, n // 3)
    parts = [ts[:third], ts[third:2 * third], ts[2 * third:]]
    return dict(update_median_s=float(np.median(ts)), update_max_s=float(ts.max()),
                thirds_median_s=[float(np.median(p)) for p in parts],
                thirds_max_s=[float(p.max()) for p in parts],
                update_growth=float(np.median(parts[2]) / np.median(parts[1])))


def print_solver_case(c: dict) -> None:
    ms = lambda s: 1e3 * s   # noqa: E731
    big = c["keyframes"] >= 3000
    med_t, max_t = (0.050, 0.500) if big else (0.030, 0.300)
    if c["pattern"] != "line":
        med_t, max_t = (None, 1.0)
    print(f"\nsolver only: {c['keyframes']} keyframes ({c['pattern']}, re-identified "
          f"landmarks: {c['reidentify']}), {c['factors']} rays, {c['points']} points, path "
          f"{c['path_length_m']:.0f} m, simulated in {c['simulate_s']:.0f} s")
    print("  update per third: median " + " / ".join(f"{ms(v):.1f}" for v in c["thirds_median_s"])
          + " ms, max " + " / ".join(f"{ms(v):.0f}" for v in c["thirds_max_s"]) + " ms")
    print("  CPU time per update (this process) per third: median "
          + " / ".join(f"{ms(v):.1f}" for v in c["cpu_thirds_median_s"]) + " ms, max "
          + " / ".join(f"{ms(v):.0f}" for v in c["cpu_thirds_max_s"]) + " ms")
    print("  CPU per update by re-linearisation check: " + "; ".join(
        f"{k.replace('_', ' ')}: median {ms(m):.1f} ms, max {ms(x):.0f} ms ({n} updates)"
        for k, (m, x, n) in c["cpu_by_relin_check_median_max_count"].items()))
    for name, v in c["counts_thirds_median_max"].items():
        print(f"  {name} per third: median " + " / ".join(f"{m:.0f}" for m, _ in v)
              + ", max " + " / ".join(f"{x:.0f}" for _, x in v))
    print("  phases, last third (median ms): " + ", ".join(
        f"{k} {ms(v):.1f}" for k, v in c["phases_last_third_median_s"].items()))
    print("  phases, updates with the re-linearisation check (median ms): " + ", ".join(
        f"{k} {ms(v):.1f}" for k, v in c["phases_checked_median_s"].items()))
    rows = [("update median", f"{ms(c['update_median_s']):.1f} ms",
             f"<= {ms(med_t):.0f} ms" if med_t else "information",
             med_t is None or c["update_median_s"] <= med_t),
            ("update max", f"{ms(c['update_max_s']):.0f} ms", f"<= {ms(max_t):.0f} ms",
             c["update_max_s"] <= max_t),
            ("wall-time growth (median last / middle third)", f"{c['update_growth']:.2f}x",
             "<= 1.25", c["update_growth"] <= 1.25),
            ("CPU-time growth (median last / middle third)", f"{c['cpu_growth']:.2f}x",
             "<= 1.25", c["cpu_growth"] <= 1.25),
            ("peak RSS", f"{c['peak_rss_mb']:.0f} MB", "<= 4096 MB", c["peak_rss_mb"] <= 4096),
            ("keyframe ATE (SE3) / path", f"{c['ate']['percent']:.4f} % "
             f"({100 * c['ate']['rmse_m']:.2f} cm)", "<= 0.05 %", c["ate"]["percent"] <= 0.05)]
    if "batch_s" in c:
        rows.append(("inc vs batch (max over keyframes)", f"{c['inc_vs_batch_mm']:.2f} mm",
                     "<= 10 mm", c["inc_vs_batch_mm"] <= 10))
    w = max(len(r[0]) for r in rows)
    for name, val, target, ok in rows:
        print(f"  {name:<{w}}  {val:>26}  target {target:<18} {verdict(ok)}")
    if "dense_solve_s" in c:
        print(f"  reference at the end: dense Cholesky solve {ms(c['dense_solve_s']):.0f} ms, "
              f"full profile re-factorisation + solve {ms(c['profile_full_solve_s']):.0f} ms")
    if "batch_s" in c:
        print(f"  batch LM on the same system: {c['batch_s']:.1f} s "
              f"({c['batch_iterations']} iterations), ATE {c['batch_ate']['percent']:.4f} %")


def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def _arguments():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=1800)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-outliers", action="store_true", help="skip the 10%% outlier run")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    add_set_option(ap, "ba.relin_threshold=1.0")
    ap.add_argument("--keyframes", type=int, default=0,
                    help="solver-only case on a keyframe-level sequence of this many keyframes")
    ap.add_argument("--pattern", default="line", choices=["line", "lawnmower", "loop"])
    ap.add_argument("--reidentify", action="store_true",
                    help="solver-only: a landmark seen again keeps its point (revisits)")
    ap.add_argument("--dense-reference", action="store_true",
                    help="solver-only: time the dense solve of the final system too")
    ap.add_argument("--batch", action="store_true", help="solver-only: batch LM at the end")
    ap.add_argument("--ray-weighting", default="isotropic", choices=["isotropic", "exact"],
                    help="solver-only: ray factors with the scalar sigma or the 2x2 weights")
    return ap.parse_args()


def _ms(s):
    return 1e3 * s


def _target_rows(results: dict) -> list[tuple[str, str, str, bool]]:
    """(figure, value, target, met) of the clean run (and the outlier run's ratios)."""
    c = results["clean"]
    ev = c["evaluation"]
    ms = _ms
    # paper scale (issue 5) / flight scale (issue 13: 1,000 keyframes, 18,000 frame sets)
    med_t, max_t, stage_t = (0.1, 0.5, 180.0) if c["frames"] < 9000 else (0.03, 0.3, 600.0)
    rows = [
        ("update median", f"{ms(c['update_median_s']):.1f} ms", f"<= {ms(med_t):.0f} ms",
         c["update_median_s"] <= med_t),
        ("update max", f"{ms(c['update_max_s']):.1f} ms", f"<= {ms(max_t):.0f} ms",
         c["update_max_s"] <= max_t),
        ("wall-time growth (median, last/middle third)", f"{c['update_growth']:.2f}x",
         "<= 1.25", c["update_growth"] <= 1.25),
        ("  (work: affected points, same ratio)", f"{c['work_growth']:.2f}x", "information",
         True),
        ("peak RSS", f"{c['peak_rss_mb']:.0f} MB", "<= 4096 MB", c["peak_rss_mb"] <= 4096),
        ("whole stage", f"{c['stage_s']:.1f} s", f"<= {stage_t:.0f} s", c["stage_s"] <= stage_t),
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
    return rows


def _print_results(results: dict) -> None:
    c = results["clean"]
    ms = _ms
    print(f"\nclean: {c['frames']} frame sets, {c['observations']} observations, "
          f"{c['keyframes']} keyframes, {c['counts']['points']} points "
          f"({c['counts']['points_at_infinity']} at infinity), path {c['path_length_m']:.1f} m")
    rows = _target_rows(results)
    w = max(len(r[0]) for r in rows)
    print("  update per third: median " + " / ".join(f"{ms(v):.1f}" for v in c["thirds_median_s"])
          + " ms, max " + " / ".join(f"{ms(v):.0f}" for v in c["thirds_max_s"]) + " ms")
    for name, val, target, ok in rows:
        print(f"  {name:<{w}}  {val:>26}  target {target:<18} {verdict(ok)}")
    print("\nreferences measured in the same run (same factors, same solver):")
    if "dense_solve_s" in c:
        print(f"  dense Cholesky of the final reduced camera system: {ms(c['dense_solve_s']):.0f}"
              f" ms; full profile re-factorisation + solve {ms(c['profile_full_solve_s']):.0f} ms")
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


def _plot(results: dict, out: Path) -> None:
    c = results["clean"]
    ms = _ms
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
        fig.savefig(out / "bench_update_times.png", dpi=110)
        print(f"\nwrote {out / 'summary.json'} and {out / 'bench_update_times.png'}")
    except Exception as e:  # noqa: BLE001 - the numbers above are the result
        print(f"(plot not written: {e})")


def main() -> int:
    a = _arguments()
    overrides = set_overrides(a.set)
    a.out.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()
    print(f"machine: {os.cpu_count()} cores, load average {load[0]:.1f} {load[1]:.1f} "
          f"{load[2]:.1f}; BLAS single-threaded in the solver")
    if a.keyframes:
        c = run_solver_case(a.keyframes, a.pattern, a.seed, a.reidentify, a.dense_reference,
                            a.batch, {k.split(".", 1)[-1]: v for k, v in overrides.items()},
                            progress=a.out / f"solver_{a.pattern}_{a.keyframes}_progress.json",
                            ray_weighting=a.ray_weighting)
        print_solver_case(c)
        tag = "" if a.ray_weighting == "isotropic" else f"_{a.ray_weighting}"
        (a.out / f"solver_{a.pattern}_{a.keyframes}{tag}.json").write_text(
            json.dumps(c, indent=1, default=float))
        return 0
    results = {}
    with tempfile.TemporaryDirectory() as td:
        results["clean"] = run_case(a.frames, 0.0, a.seed, Path(td) / "clean", overrides)
        if not a.no_outliers:
            results["outliers"] = run_case(a.frames, 0.10, a.seed, Path(td) / "outliers",
                                           overrides)
    _print_results(results)
    (a.out / "summary.json").write_text(json.dumps(results, indent=1, default=float))
    _plot(results, a.out)
    return 0

if __name__ == "__main__":
    sys.exit(main())
