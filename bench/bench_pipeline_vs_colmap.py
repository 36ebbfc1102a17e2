"""Benchmark: mvba (track + reconstruct) vs pycolmap (SIFT + matching + incremental mapping) on
the same images of a rendered 4-camera sequence, measured in the same run (target: mvba >= 20x
faster), with both trajectories' ATE against the ground truth.

    .venv/bin/python bench/bench_pipeline_vs_colmap.py [--frames 40] [--sequence DIR]
        [--work DIR] [--features 2048] [--overlap 5]

Without --sequence a `uav4_short` sequence of --frames frame sets is rendered into the work
folder (not timed). pycolmap gets every image of every frame set (as mvba tracks every frame
set), mvba's calibrated rig as known intrinsics and cam_from_rig (held, as in mvba), sequential
matching with rig expansion; its log goes to <work>/reference/colmap_reference.log.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--sequence", type=str, default=None)
    ap.add_argument("--work", type=str, default=None)
    ap.add_argument("--features", type=int, default=2048)
    ap.add_argument("--overlap", type=int, default=5)
    ap.add_argument("--preset", type=str, default="uav4_short")
    args = ap.parse_args()

    from mvba.config import load_config, override
    from mvba.evaluation.metrics import ate, centres
    from mvba.evaluation.reference import ReferenceConfig, run_reference
    from mvba.io.tum import associate, read_tum
    from mvba.model import SparseModel
    from mvba.reconstruction import ReconstructConfig, reconstruct
    from mvba.tracking import TrackConfig, track

    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="mvba_bench_"))
    work.mkdir(parents=True, exist_ok=True)
    if args.sequence:
        seq = Path(args.sequence)
    else:
        from mvba.synthetic.stage import load_simulate_config, simulate

        seq = work / "sequence"
        cfg = override(load_simulate_config(args.preset), {"frames": args.frames})
        t = time.perf_counter()
        simulate(cfg, seq)
        print(f"rendered {args.frames} frame sets of {args.preset} into {seq} "
              f"({time.perf_counter() - t:.1f} s, not timed)")
    rig_path = seq / "rig.yaml"

    # ---- mvba: track + reconstruct
    t0 = time.perf_counter()
    tracks = track(load_config(TrackConfig, None), seq, rig_path, work / "tracks", overwrite=True)
    t_track = time.perf_counter() - t0
    t1 = time.perf_counter()
    ws = reconstruct(load_config(ReconstructConfig, None), tracks, rig_path, work / "recon",
                     groundtruth=seq / "groundtruth.txt", overwrite=True)
    t_recon = time.perf_counter() - t1
    t_mvba = t_track + t_recon
    model = SparseModel.load(ws)

    # ---- pycolmap on the same images
    # COLMAP's own mapping defaults (global BA iterations and refinements), not the lighter
    # settings compare-batch uses for its reference
    ref_cfg = ReferenceConfig(frames="all", max_num_features=args.features,
                              overlap=args.overlap, ba_global_max_iterations=-1,
                              ba_global_max_refinements=5)
    t2 = time.perf_counter()
    ref_error = None
    try:
        ref = run_reference(model, seq, work / "reference", ref_cfg)
    except Exception as e:       # noqa: BLE001 - reported, not fatal for the benchmark
        ref, ref_error = None, str(e)
    t_colmap = time.perf_counter() - t2

    # ---- ATE vs ground truth (all frame sets each registered)
    gt = read_tum(seq / "groundtruth.txt")
    idx = associate(model.timestamps, gt.timestamps, 0.02)
    R_gt, t_gt = gt.rig_from_world()

    def ate_of(R, t, reg):
        ok = reg & (idx >= 0)
        c = centres(R[ok], t[ok])
        g = gt.positions[idx[ok]]
        return {"se3_rmse_m": ate(c, g, "se3")["rmse"], "sim3_rmse_m": ate(c, g, "sim3")["rmse"],
                "sim3_scale": ate(c, g, "sim3")["scale"], "frame_sets": int(ok.sum())}

    res = {"sequence": str(seq), "frame_sets": model.num_frames, "cameras": len(model.rig),
           "images": model.num_frames * len(model.rig),
           "mvba": {"track_s": t_track, "reconstruct_s": t_recon, "total_s": t_mvba,
                    "ate": ate_of(model.rig_from_world_R, model.rig_from_world_t,
                                  model.registered)},
           "pycolmap": {"total_s": t_colmap, "settings": {"max_num_features": args.features,
                                                          "overlap": args.overlap,
                                                          "matcher": "sequential"}}}
    if ref is not None:
        res["pycolmap"].update(ref.times)
        res["pycolmap"]["registered_images"] = ref.num_registered_images
        res["pycolmap"]["ate"] = ate_of(ref.rig_from_world_R, ref.rig_from_world_t,
                                        ref.registered)
    else:
        res["pycolmap"]["error"] = ref_error
    log = work / "reference" / "colmap_reference.log"
    capped = log.is_file() and "Reached maximum runtime" in log.read_text(errors="replace")
    res["pycolmap"]["stopped_at_max_runtime_s"] = ref_cfg.max_runtime_s if capped else None
    res["speed_ratio_pycolmap_over_mvba"] = t_colmap / t_mvba
    (work / "bench_pipeline_vs_colmap.json").write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))
    print(f"\nmvba track + reconstruct: {t_mvba:.1f} s ({t_track:.1f} + {t_recon:.1f}); "
          f"ATE SE3 {100 * res['mvba']['ate']['se3_rmse_m']:.2f} cm")
    if ref is not None:
        print(f"pycolmap SIFT + matching + mapping: {t_colmap:.1f} s "
              f"(extract {ref.times['extract_s']:.1f}, match {ref.times['match_s']:.1f}, "
              f"map {ref.times['map_s']:.1f}); ATE SE3 "
              f"{100 * res['pycolmap']['ate']['se3_rmse_m']:.2f} cm "
              f"({res['pycolmap']['ate']['frame_sets']} frame sets registered)")
    else:
        print(f"pycolmap failed after {t_colmap:.1f} s: {ref_error}")
    if capped:
        print(f"(pycolmap's mapping was stopped at its max_runtime_s = {ref_cfg.max_runtime_s} s "
              "before registering every frame set: the ratio is a lower bound)")
    print(f"RATIO pycolmap / mvba = {t_colmap / t_mvba:.1f}x (target >= 20x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
