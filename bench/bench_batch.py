"""Benchmark: mvba's calibrating batch vs a bare pycolmap bundle adjustment of the same problem,
to the same tolerance (targets: equal final cost to 1e-6 relative, time <= 1.2x).

The problem: a synthetic 4-camera 185-deg fisheye rig (`mvba.evaluation.synthetic_model`), an
"incremental" estimate off by ~1 cm, restricted to what a bare pycolmap BA can hold: finite
points, observations within `max_ray_angle_deg` (88 deg; the wider ones and the points at
infinity are taken out of the model, counted in the printout). On it mvba's problem *is*
pycolmap's (no prior, no wide rays, no far points), so final costs and parameters must agree.

- **mvba batch** = `run_ceres_batch`: hand-over (SparseModel -> pycolmap), the Ceres solve
  (pycolmap's adjuster, `pyceres.solve`), covariances of poses, intrinsics and cam_from_rig,
  read-back -- everything `compare-batch` pays for the calibrating BA.
- **bare pycolmap BA** = only `create_default_ceres_bundle_adjuster(...).solve()` on the same,
  already built Reconstruction with the same options, tolerance and gauge.

Both are timed in the same process, alternately, `--repeat` times; printed: final costs and
their relative difference, the largest parameter differences (poses, intrinsics,
cam_from_rig), the time ratios (best of each, per run) and the load. `--full` also times mvba's
batch on the unrestricted model (wide rays through Python costs, points at infinity as
directions): not comparable with a bare BA, for the record.

    .venv/bin/python bench/bench_batch.py [--frames 30] [--points 4000] [--repeat 3] [--full]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def parameter_differences(model, res, ho, rec) -> dict:
    """Largest differences between mvba's result and the bare solve's reconstruction `rec`."""
    import numpy as np

    from mvba.geometry import Rigid3
    from mvba.io.colmap import read_back

    bare = read_back(model, ho, rec)
    m = res.model
    kf = ho.frames
    dp = dr = 0.0
    for f in kf:
        a = Rigid3.from_matrix(np.c_[m.rig_from_world_R[f], m.rig_from_world_t[f]])
        b = Rigid3.from_matrix(np.c_[bare.rig_from_world_R[f], bare.rig_from_world_t[f]])
        d = b.local(a)
        dr, dp = max(dr, float(np.linalg.norm(d[:3]))), max(dp, float(np.linalg.norm(d[3:])))
    di = max(float(np.max(np.abs(np.asarray(x.camera.params) - np.asarray(y.camera.params))))
             for x, y in zip(m.rig.cameras, bare.rig.cameras))
    dt = max(float(np.linalg.norm(y.cam_from_rig.local(x.cam_from_rig)[3:]))
             for x, y in zip(m.rig.cameras, bare.rig.cameras))
    return {"pose_mm": 1e3 * dp, "pose_mgon": dr * 200e3 / np.pi, "intrinsics_px": di,
            "cam_from_rig_mm": 1e3 * dt}


def timed_runs(model, cfg, repeat: int):
    """`repeat` alternated runs of mvba's batch and the bare pycolmap BA on `model`; prints one
    line per run. Returns (mvba wall, bare wall, mvba CPU, bare CPU lists, last mvba result,
    parameter differences, relative cost difference) of the last run."""
    import pycolmap

    from mvba.ba.colmap_batch import (bundle_adjustment_config, bundle_adjustment_options,
                                      run_ceres_batch, scale_camera_index)
    from mvba.io.colmap import native_output_captured, to_colmap

    mvba_t, bare_t, mvba_cpu, bare_cpu = [], [], [], []
    for r in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        res = run_ceres_batch(model, cfg)
        mvba_t.append(time.perf_counter() - t0)
        mvba_cpu.append(time.process_time() - c0)
        s = res.summary
        assert s.wide_observations == 0 and s.far_points_as_directions == 0
        # bare: same reconstruction, same options and gauge, one solve, nothing else
        ho = to_colmap(model, cfg.handover_options())
        opts = bundle_adjustment_options(cfg, len(ho.frames))
        bcfg = bundle_adjustment_config(ho, int(ho.frames[0]), scale_camera_index(model.rig))
        with native_output_captured():
            t1, c1 = time.perf_counter(), time.process_time()
            ba = pycolmap.create_default_ceres_bundle_adjuster(opts, bcfg, ho.reconstruction)
            bs = ba.solve().ceres_summary
            bare_t.append(time.perf_counter() - t1)
            bare_cpu.append(time.process_time() - c1)
        diff = parameter_differences(model, res, ho, ho.reconstruction)
        rel = abs(s["final_cost"] - bs.final_cost) / bs.final_cost
        print(f"  run {r + 1}: mvba batch {mvba_t[-1]:.2f} s (CPU {mvba_cpu[-1]:.2f}), "
              f"{s['iterations']} iterations, final cost {s['final_cost']:.10g}; bare pycolmap "
              f"BA {bare_t[-1]:.2f} s (CPU {bare_cpu[-1]:.2f}), "
              f"{bs.num_successful_steps + bs.num_unsuccessful_steps} iterations, final cost "
              f"{bs.final_cost:.10g}; relative cost difference {rel:.1e}")
    return mvba_t, bare_t, mvba_cpu, bare_cpu, res, diff, rel


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--points", type=int, default=4000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--intrinsics-noise", type=float, default=0.1,
                    help="px std of the initial intrinsics error (an incremental solution "
                         "starts from a calibration)")
    ap.add_argument("--no-covariance", action="store_true")
    ap.add_argument("--full", action="store_true",
                    help="also time mvba's batch on the unrestricted model (for the record)")
    args = ap.parse_args()

    import numpy as np

    from mvba.ba.colmap_batch import CeresBatchConfig, run_ceres_batch
    from mvba.evaluation.synthetic_model import make_sparse_model

    full, _ = make_sparse_model(seed=args.seed, num_frames=args.frames,
                                num_points=args.points, intrinsics_noise=args.intrinsics_noise)
    cfg = CeresBatchConfig(rig_prior="none", covariance=not args.no_covariance)
    from mvba.evaluation.synthetic_model import colmap_holdable

    model, removed = colmap_holdable(full, cfg.max_ray_angle_deg)
    load0 = os.getloadavg()[0]
    print(f"problem: {len(model.rig)} cameras, {len(model.keyframes)} keyframes, "
          f"{len(model.points)} points, {len(model.obs_frame)} observations (of the full "
          f"model: {removed['observations_removed']} beyond {cfg.max_ray_angle_deg} deg or of "
          f"the {removed['points_at_infinity_removed']} points at infinity removed); Ceres "
          f"function_tolerance {cfg.function_tolerance:g}, gradient_tolerance "
          f"{cfg.gradient_tolerance:g}, max {cfg.max_iterations} iterations for both")
    mvba_t, bare_t, mvba_cpu, bare_cpu, res, diff, rel = timed_runs(model, cfg, args.repeat)
    s = res.summary
    print(f"parameter differences mvba - bare: poses {diff['pose_mm']:.2e} mm / "
          f"{diff['pose_mgon']:.2e} mgon, intrinsics {diff['intrinsics_px']:.2e} px, "
          f"cam_from_rig {diff['cam_from_rig_mm']:.2e} mm")
    print("mvba batch parts (last run): " + ", ".join(f"{k} {v:.2f}"
                                                      for k, v in s.times.items()))
    ratios = np.array(mvba_t) / np.array(bare_t)
    print("EQUAL COST: relative difference %.1e (target <= 1e-6)" % rel)
    print("RATIO mvba batch / bare pycolmap BA = %.2f (best of each; target <= 1.2)"
          % (min(mvba_t) / min(bare_t)))
    print("RATIO per run (back to back): min %.2f, median %.2f, max %.2f" % (
        ratios.min(), np.median(ratios), ratios.max()))
    cr = np.array(mvba_cpu) / np.array(bare_cpu)
    print("RATIO of CPU times per run: min %.2f, median %.2f, max %.2f" % (
        cr.min(), np.median(cr), cr.max()))
    if args.full:
        t0 = time.perf_counter()
        fr = run_ceres_batch(full, cfg)
        fs = fr.summary
        print(f"full model (for the record): {time.perf_counter() - t0:.2f} s, "
              f"{fs.iterations} iterations, {fs.wide_observations} wide observations "
              f"({fs.handover['observations_used_beyond_90deg']} beyond 90 deg), "
              f"{fs.far_points_as_directions} directions; parts " +
              ", ".join(f"{k} {v:.2f}" for k, v in fs.times.items()))
    print("load average (1 min) at start %.1f, at end %.1f (2 cores: ratios are noisy above 2)"
          % (load0, os.getloadavg()[0]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
