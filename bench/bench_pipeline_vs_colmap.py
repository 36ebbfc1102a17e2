"""Benchmark: mvba (track + reconstruct) vs pycolmap (SIFT + matching + incremental mapping) on
the same images of a rendered 4-camera sequence, measured in the same run (target: mvba >= 20x
faster), with both trajectories' ATE against the ground truth over the same frame sets.

    .venv/bin/python bench/bench_pipeline_vs_colmap.py [--frames 40] [--sequence DIR]
        [--work DIR] [--features 2048] [--overlap 5] [--max-runtime 3600] [--refine-intrinsics]

Without --sequence a `uav4_short` sequence of --frames frame sets is rendered into the work
folder (not timed). What each side is given (printed in the table and in the JSON):
- mvba: the images of every frame set and the rig (intrinsics and cam_from_rig, held), KLT
  tracking with stereo association, incremental BA.
- pycolmap, the strongest fair configuration: the same images and the same rig as known values
  (`apply_rig_config`: cam_from_rig held; intrinsics held too unless --refine-intrinsics),
  sequential matching of --overlap neighbouring frame sets with rig expansion and loop detection
  off (a flight without revisits), COLMAP's own global-BA settings, mapping stopped after
  --max-runtime seconds. Its log goes to <work>/reference/colmap_reference.log.
The ATE (SE3 and Sim3) of both is computed over the frame sets both registered; each side's own
registered count and its ATE over all of its frame sets are given as well.
"""
from __future__ import annotations

import argparse
import json
import os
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
    ap.add_argument("--max-runtime", type=int, default=3600,
                    help="pycolmap mapping stopped after this many seconds (-1: no limit)")
    ap.add_argument("--refine-intrinsics", action="store_true",
                    help="let pycolmap refine focal lengths and distortion (mvba holds them)")
    args = ap.parse_args()

    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="mvba_bench_"))
    work.mkdir(parents=True, exist_ok=True)
    seq = Path(args.sequence) if args.sequence else _render(args, work)
    load = {"before": os.getloadavg()}
    c0 = _cpu_s()
    model, mvba_times = _run_mvba(seq, work)
    mvba_times["cpu_s"] = _cpu_s() - c0
    load["after_mvba"] = os.getloadavg()
    c1 = _cpu_s()
    ref_cfg, ref, ref_error, t_colmap = _run_pycolmap(model, seq, work, args)
    cpu_colmap = _cpu_s() - c1
    load["after_pycolmap"] = os.getloadavg()
    res = _results(args, seq, model, mvba_times, ref_cfg, ref, ref_error, t_colmap, work)
    res["pycolmap"]["cpu_s"] = cpu_colmap
    res["cpu_ratio_pycolmap_over_mvba"] = cpu_colmap / mvba_times["cpu_s"]
    res["load_average_1_5_15"] = load
    (work / "bench_pipeline_vs_colmap.json").write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))
    _print_table(res, ref, ref_error)
    return 0


def _cpu_s() -> float:
    """User + system CPU seconds of this process and of its finished children (the tracking
    workers), every thread counted."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _render(args, work: Path) -> Path:
    from mvba.config import override
    from mvba.synthetic.stage import load_simulate_config, simulate

    seq = work / "sequence"
    cfg = override(load_simulate_config(args.preset), {"frames": args.frames})
    t = time.perf_counter()
    simulate(cfg, seq)
    print(f"rendered {args.frames} frame sets of {args.preset} into {seq} "
          f"({time.perf_counter() - t:.1f} s, not timed)")
    return seq


def _run_mvba(seq: Path, work: Path):
    """mvba track + reconstruct with the sequence's rig: (SparseModel, times)."""
    from mvba.config import load_config
    from mvba.model import SparseModel
    from mvba.reconstruction import ReconstructConfig, reconstruct
    from mvba.tracking import TrackConfig, track

    rig_path = seq / "rig.yaml"
    t0 = time.perf_counter()
    tracks = track(load_config(TrackConfig, None), seq, rig_path, work / "tracks", overwrite=True)
    t_track = time.perf_counter() - t0
    t1 = time.perf_counter()
    ws = reconstruct(load_config(ReconstructConfig, None), tracks, rig_path, work / "recon",
                     groundtruth=seq / "groundtruth.txt", overwrite=True)
    t_recon = time.perf_counter() - t1
    return SparseModel.load(ws), {"track_s": t_track, "reconstruct_s": t_recon,
                                  "total_s": t_track + t_recon}


def _run_pycolmap(model, seq: Path, work: Path, args):
    """pycolmap's SfM on every image with the rig known: (config, result or None, error, s)."""
    from mvba.evaluation.reference import ReferenceConfig, run_reference

    # COLMAP's own mapping defaults (global BA iterations and refinements), not the lighter
    # settings compare-batch uses for its reference
    ref_cfg = ReferenceConfig(frames="all", max_num_features=args.features,
                              overlap=args.overlap, use_rig=True, refine_rig=False,
                              refine_intrinsics=args.refine_intrinsics,
                              ba_global_max_iterations=-1, ba_global_max_refinements=5,
                              max_runtime_s=args.max_runtime)
    t2 = time.perf_counter()
    ref_error = None
    try:
        ref = run_reference(model, seq, work / "reference", ref_cfg)
    except Exception as e:       # noqa: BLE001 - reported, not fatal for the benchmark
        ref, ref_error = None, str(e)
    return ref_cfg, ref, ref_error, time.perf_counter() - t2


def _ate_over(model, seq: Path, R, t, reg):
    """ATE (SE3, Sim3) of rig_from_world (F,3,3), (F,3) over the frame sets `reg` (F,) that
    have a ground-truth pose (matched by timestamp)."""
    from mvba.evaluation.metrics import ate, centres
    from mvba.io.tum import associate, read_tum

    gt = read_tum(seq / "groundtruth.txt")
    idx = associate(model.timestamps, gt.timestamps, 0.02)
    ok = reg & (idx >= 0)
    c = centres(R[ok], t[ok])
    g = gt.positions[idx[ok]]
    sim3 = ate(c, g, "sim3")
    return {"se3_rmse_m": ate(c, g, "se3")["rmse"], "sim3_rmse_m": sim3["rmse"],
            "sim3_scale": sim3["scale"], "frame_sets": int(ok.sum())}


def _results(args, seq, model, mvba_times, ref_cfg, ref, ref_error, t_colmap, work) -> dict:
    mv = (model.rig_from_world_R, model.rig_from_world_t, model.registered)
    res = {"sequence": str(seq), "frame_sets": model.num_frames, "cameras": len(model.rig),
           "images": model.num_frames * len(model.rig),
           "mvba": {**mvba_times, "registered_frame_sets": int(model.registered.sum()),
                    "ate_own_frame_sets": _ate_over(model, seq, *mv),
                    "given": "images of every frame set; rig intrinsics and cam_from_rig held; "
                             "KLT + stereo association; incremental BA"},
           "pycolmap": {"total_s": t_colmap,
                        "given": "images of every frame set; rig cam_from_rig held, intrinsics "
                                 + ("refined" if args.refine_intrinsics else "held")
                                 + f"; SIFT ({args.features} features); sequential matching, "
                                 f"overlap {args.overlap}, rig expansion, loop detection off; "
                                 "COLMAP's global-BA defaults; mapping stopped after "
                                 f"{args.max_runtime} s",
                        "settings": {"max_num_features": args.features, "overlap": args.overlap,
                                     "matcher": "sequential", "loop_detection": False,
                                     "refine_intrinsics": args.refine_intrinsics,
                                     "refine_rig": False, "max_runtime_s": args.max_runtime}}}
    if ref is not None:
        both = model.registered & ref.registered
        res["pycolmap"].update(ref.times)
        res["pycolmap"]["registered_images"] = ref.num_registered_images
        res["pycolmap"]["registered_frame_sets"] = int(ref.registered.sum())
        res["pycolmap"]["ate_own_frame_sets"] = _ate_over(
            model, seq, ref.rig_from_world_R, ref.rig_from_world_t, ref.registered)
        res["common_frame_sets"] = int(both.sum())
        res["mvba"]["ate"] = _ate_over(model, seq, *mv[:2], both)
        res["pycolmap"]["ate"] = _ate_over(model, seq, ref.rig_from_world_R,
                                           ref.rig_from_world_t, both)
    else:
        res["pycolmap"]["error"] = ref_error
        res["mvba"]["ate"] = res["mvba"]["ate_own_frame_sets"]
    log = work / "reference" / "colmap_reference.log"
    capped = log.is_file() and "Reached maximum runtime" in log.read_text(errors="replace")
    res["pycolmap"]["stopped_at_max_runtime_s"] = ref_cfg.max_runtime_s if capped else None
    res["speed_ratio_pycolmap_over_mvba"] = t_colmap / mvba_times["total_s"]
    return res


def _print_table(res: dict, ref, ref_error) -> None:
    m, p = res["mvba"], res["pycolmap"]
    print(f"\nmvba track + reconstruct: {m['total_s']:.1f} s ({m['track_s']:.1f} + "
          f"{m['reconstruct_s']:.1f}), {m['registered_frame_sets']} of {res['frame_sets']} "
          f"frame sets; given: {m['given']}")
    if ref is not None:
        print(f"pycolmap SIFT + matching + mapping: {p['total_s']:.1f} s "
              f"(extract {ref.times['extract_s']:.1f}, match {ref.times['match_s']:.1f}, "
              f"map {ref.times['map_s']:.1f}), {p['registered_frame_sets']} frame sets; "
              f"given: {p['given']}")
        print(f"ATE SE3 over the {res['common_frame_sets']} frame sets both registered: mvba "
              f"{100 * m['ate']['se3_rmse_m']:.2f} cm, pycolmap "
              f"{100 * p['ate']['se3_rmse_m']:.2f} cm")
    else:
        print(f"pycolmap failed after {p['total_s']:.1f} s: {ref_error}")
    if p["stopped_at_max_runtime_s"]:
        print(f"(pycolmap's mapping was stopped at its max_runtime_s = "
              f"{p['stopped_at_max_runtime_s']} s before registering every frame set: the ratio "
              "is a lower bound)")
    print(f"RATIO pycolmap / mvba = {res['speed_ratio_pycolmap_over_mvba']:.1f}x wall, "
          f"{res['cpu_ratio_pycolmap_over_mvba']:.1f}x CPU (mvba {m['cpu_s']:.1f} s, pycolmap "
          f"{p['cpu_s']:.1f} s; target >= 20x); load average (1, 5, 15 min) "
          f"{res['load_average_1_5_15']}")


if __name__ == "__main__":
    raise SystemExit(main())
