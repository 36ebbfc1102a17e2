"""Benchmark: mvba's calibrating batch step vs a bare pycolmap bundle adjustment of the same
problem (target: <= 1.2x).

The problem: a synthetic 4-camera 185-deg fisheye rig (`mvba.evaluation.synthetic_model`),
~100k ray observations, 10% points at infinity, an "incremental" estimate off by ~1 cm.

- **mvba batch step** = `run_ceres_batch`: hand-over (SparseModel -> pycolmap), Ceres solve(s)
  (far points held; after one re-estimation of their directions, by default one Gauss-Newton
  step on the reduced system instead of a second Ceres solve, if they moved; further steps
  while one lowers the cost by more than gauss_newton_ceres_tolerance; with --prior the
  calibration's a-priori observations in them), covariances of poses, intrinsics and
  cam_from_rig, read-back -- everything `compare-batch` pays for the calibrating BA.
- **bare pycolmap BA** = only `create_default_ceres_bundle_adjuster(...).solve()` on the same,
  already built Reconstruction with the same options and gauge (one solve, nothing else); and,
  for the record, the same with COLMAP's default solver options (its linear-solver choice and
  tolerances), which is what one gets calling pycolmap directly.

Both are timed in the same process, alternately, `--repeat` times; the minimum of each is
compared (the machine may be shared), and the per-run ratios (min, median). Prints one table
and the ratios.

    .venv/bin/python bench/bench_batch.py [--frames 30] [--points 4000] [--repeat 3]
        [--gn-max-steps 1] [--prior]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--points", type=int, default=4000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--far-rounds", type=int, default=None,
                    help="override CeresBatchConfig.far_point_rounds")
    ap.add_argument("--resolve", choices=("gauss_newton", "ceres"), default=None,
                    help="override CeresBatchConfig.far_point_resolve")
    ap.add_argument("--no-covariance", action="store_true")
    ap.add_argument("--backend", choices=("pycolmap", "numpy"), default=None,
                    help="override CeresBatchConfig.covariance_backend")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--intrinsics-noise", type=float, default=0.1,
                    help="px std of the initial intrinsics error (an incremental solution "
                         "starts from a calibration)")
    ap.add_argument("--gn-max-steps", type=int, default=None,
                    help="override CeresBatchConfig.gauss_newton_max_steps (1: one step, the "
                         "behaviour before the steps were iterated)")
    ap.add_argument("--prior", action="store_true",
                    help="give the rig sigma blocks centred on the start, with the std of the "
                         "start's own errors (intrinsics --intrinsics-noise px on fx fy cx cy, "
                         "cam_from_rig 5e-4 rad / 2 mm): the calibration prior in the "
                         "Gauss-Newton steps and the covariance")
    ap.add_argument("--independent-far", action="store_true",
                    help="keep far directions perturbed independently of the poses")
    args = ap.parse_args()

    import numpy as np
    import pycolmap

    from mvba.ba.colmap_batch import (CeresBatchConfig, bundle_adjustment_config,
                                      bundle_adjustment_options, run_ceres_batch,
                                      scale_camera_index)
    from mvba.evaluation.synthetic_model import make_sparse_model
    from mvba.io.colmap import native_output_captured, to_colmap

    model, _ = make_sparse_model(seed=args.seed, num_frames=args.frames,
                                 num_points=args.points, intrinsics_noise=args.intrinsics_noise)
    if not args.independent_far:
        # as an incremental solver leaves them: far directions consistent with its own poses
        from mvba.ba.colmap_batch import far_directions

        ho = to_colmap(model)
        rows, dirs = far_directions(model, ho)
        pts = model.points.copy()
        pts[rows] = np.c_[dirs, np.zeros(len(rows))]
        model.points = pts
    cfg = CeresBatchConfig()
    if args.far_rounds is not None:
        cfg.far_point_rounds = args.far_rounds
    if args.resolve:
        cfg.far_point_resolve = args.resolve
    if args.no_covariance:
        cfg.covariance = False
    if args.backend:
        cfg.covariance_backend = args.backend
    if args.gn_max_steps is not None:
        cfg.gauss_newton_max_steps = args.gn_max_steps
    if args.prior:      # consistent with the start's errors (make_sparse_model's noise)
        from mvba.rig import CalibrationSigma

        for c, rc in enumerate(model.rig.cameras):
            p = np.full(len(rc.camera.params), np.nan)
            p[:4] = args.intrinsics_noise
            model.rig = model.rig.replace_camera(c, sigma=CalibrationSigma(
                p, np.full(3, 5e-4), np.full(3, 2e-3)))
    import os

    load0 = os.getloadavg()[0]
    print(f"covariance backend: {cfg.covariance_backend if cfg.covariance else 'off'}, far-point "
          f"re-solve: {cfg.far_point_resolve} ({cfg.far_point_rounds} round(s), at most "
          f"{cfg.gauss_newton_max_steps} Gauss-Newton steps), calibration prior: "
          f"{'rig sigma blocks' if args.prior else 'none'}")
    print(f"problem: {len(model.rig)} cameras, {len(model.keyframes)} keyframes, "
          f"{len(model.points)} points ({int(model.at_infinity().sum())} at infinity), "
          f"{len(model.obs_frame)} observations")
    mvba_t, bare_t, bare_default_t = [], [], []
    mvba_cpu, bare_cpu = [], []
    parts = None
    for r in range(args.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        res = run_ceres_batch(model, cfg)
        mvba_t.append(time.perf_counter() - t0)
        mvba_cpu.append(time.process_time() - c0)
        if parts is None or mvba_t[-1] == min(mvba_t):
            parts = res.summary["times"]
            iters = [f"{r['method']} {r['iterations']}" for r in res.summary["rounds"]]
        # bare: same reconstruction, same options and gauge, one solve, nothing else
        ho = to_colmap(model, cfg.handover_options())
        opts = bundle_adjustment_options(cfg, len(ho.frames))
        bcfg = bundle_adjustment_config(ho, int(ho.frames[0]), scale_camera_index(model.rig))
        with native_output_captured():
            t1, c1 = time.perf_counter(), time.process_time()
            ba = pycolmap.create_default_ceres_bundle_adjuster(opts, bcfg, ho.reconstruction)
            s = ba.solve()
            bare_t.append(time.perf_counter() - t1)
            bare_cpu.append(time.process_time() - c1)
        bare_iters = s.ceres_summary.num_successful_steps + s.ceres_summary.num_unsuccessful_steps
        # for the record: pycolmap's bundle_adjustment() with COLMAP's default options
        ho2 = to_colmap(model, cfg.handover_options())
        o2 = pycolmap.BundleAdjustmentOptions()
        o2.print_summary = False
        o2.refine_principal_point = True
        with native_output_captured():
            t2 = time.perf_counter()
            ba2 = pycolmap.create_default_ceres_bundle_adjuster(o2, bundle_adjustment_config(
                ho2, int(ho2.frames[0]), scale_camera_index(model.rig)), ho2.reconstruction)
            ba2.solve()
            bare_default_t.append(time.perf_counter() - t2)
        print(f"  run {r + 1}: mvba batch step {mvba_t[-1]:.2f} s (CPU {mvba_cpu[-1]:.2f}), "
              f"bare pycolmap BA {bare_t[-1]:.2f} s (CPU {bare_cpu[-1]:.2f}), pycolmap defaults "
              f"{bare_default_t[-1]:.2f} s")
    m, b, d = min(mvba_t), min(bare_t), min(bare_default_t)
    ratios = np.array(mvba_t) / np.array(bare_t)       # per run: measured back to back
    print("\nmvba batch step (best of %d): %.2f s  [%s], rounds: %s" % (
        args.repeat, m, ", ".join(f"{k} {v:.2f}" for k, v in parts.items()), ", ".join(iters)))
    print("bare pycolmap BA (same options, one solve): %.2f s, %d iterations" % (b, bare_iters))
    print("pycolmap BA with COLMAP's default solver options: %.2f s" % d)
    print("RATIO mvba batch step / bare pycolmap BA (same solver options) = %.2f "
          "(best of each; target <= 1.2)" % (m / b))
    print("RATIO per run (same run, back to back): min %.2f, median %.2f, max %.2f" % (
        ratios.min(), np.median(ratios), ratios.max()))
    cr = np.array(mvba_cpu) / np.array(bare_cpu)
    print("RATIO of CPU times (process time, all threads; less sensitive to load) per run: "
          "min %.2f, median %.2f, max %.2f" % (cr.min(), np.median(cr), cr.max()))
    print("RATIO mvba batch step / bare pycolmap BA (COLMAP's default solver options) = %.2f"
          % (m / d))
    print("load average (1 min) at start %.1f, at end %.1f (2 cores: ratios are noisy above 2)"
          % (load0, os.getloadavg()[0]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
