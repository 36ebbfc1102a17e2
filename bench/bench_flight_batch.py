"""Benchmark: `mvba compare-batch --no-reference` on the 501-keyframe geometric flight (issue 12).

The flight of `bench/bench_reconstruct.py` (`ObservationConfig(frames=9000, seed=1)`, no
outliers: 4 fisheye cameras, 521 m, 501 keyframes, the true rig) is reconstructed once
(~20 min; pass `--workspace` of an earlier run to reuse it), then `mvba compare-batch WS
--no-reference --overwrite` runs as a child process, timed. Printed against the targets:

- wall time <= 120 s and peak RSS <= 2 GB of the compare-batch process (with user CPU, the
  load average, and the stage's own timings: hand-over, Ceres solve, linearisation,
  covariance, mvba's batch);
- incremental vs Ceres batch: max |dpos| <= 1 cm, max angle <= 0.01 gon (shared datum);
- keyframe ATE (SE3) of the Ceres batch <= the incremental's.

    .venv/bin/python bench/bench_flight_batch.py [--workspace WS] [--frames 9000] [--seed 1]
                                                 [--config compare_batch.yaml]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def reconstruct_flight(frames: int, seed: int, work: Path) -> Path:
    """Simulate the geometric flight and run `mvba reconstruct` on it; returns the workspace."""
    from mvba.reconstruction import ReconstructConfig, reconstruct
    from mvba.synthetic.observations import ObservationConfig, simulate_observations

    seq = simulate_observations(ObservationConfig(frames=frames, seed=seed, outlier_fraction=0.0))
    paths = seq.write(work / "seq")
    return reconstruct(ReconstructConfig(), paths["tracks"], paths["rig"], work / "ws",
                       groundtruth=paths["groundtruth"], overwrite=True)


def run_compare(ws: Path, config: Path | None) -> dict:
    """`mvba compare-batch WS --no-reference --overwrite` in a child process: wall, user CPU,
    peak RSS of the child (MB)."""
    cmd = [sys.executable, "-c", "from cli.main import main; main()", "compare-batch", str(ws),
           "--no-reference", "--overwrite"] + (["--config", str(config)] if config else [])
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise SystemExit(f"compare-batch failed ({done.returncode}):\n{done.stderr[-2000:]}")
    return {"wall_s": wall, "user_cpu_s": after.ru_utime - before.ru_utime,
            "peak_rss_mb": after.ru_maxrss / 1024, "stdout": done.stdout}


def summary(ws: Path) -> dict:
    """The figures of comparison.json the targets are about."""
    c = json.loads((ws / "comparison.json").read_text())
    dev = c["incremental_vs_batch"]["ceres_batch"]["summary"]
    gt = c["ground_truth"]
    ate = {k: gt[k]["keyframes"]["ate_se3"]["rmse"] for k in ("incremental", "ceres_batch",
                                                              "mvba_batch") if k in gt}
    ceres = c["solutions"]["ceres_batch"]
    return {"dpos_mm": 1e3 * max(dev[k]["max_abs"] for k in ("dx", "dy", "dz")),
            "angle_mgon": 1e3 * dev["angle_gon"]["max_abs"], "ate_m": ate,
            "timings_s": c["timings_s"], "final_cost": ceres.get("final_cost"),
            "iterations": ceres.get("iterations"), "termination": ceres.get("termination")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workspace", type=Path, help="an earlier `mvba reconstruct` of the flight")
    ap.add_argument("--frames", type=int, default=9000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--config", type=Path, help="compare-batch --config YAML")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="mvba_flight_batch_") as tmp:
        ws = args.workspace
        if ws is None:
            t0 = time.perf_counter()
            ws = reconstruct_flight(args.frames, args.seed, Path(tmp))
            print(f"reconstructed in {time.perf_counter() - t0:.0f} s: {ws}")
        load0 = os.getloadavg()[0]
        run = run_compare(ws, args.config)
        s = summary(ws)
    t = s["timings_s"]
    print(run["stdout"].rstrip())
    print(f"load average {load0:.1f} -> {os.getloadavg()[0]:.1f} (2 cores)")
    print(f"compare-batch wall {run['wall_s']:.1f} s (target <= 120), user CPU "
          f"{run['user_cpu_s']:.1f} s, peak RSS {run['peak_rss_mb']:.0f} MB (target <= 2048)")
    print("  ceres batch: " + ", ".join(f"{k[12:]} {v:.1f} s" for k, v in t.items()
                                        if k.startswith("ceres_batch_") and v is not None))
    print(f"  mvba batch {t.get('mvba_batch_s') or float('nan'):.1f} s")
    print(f"Ceres: {s['iterations']} iterations, {s['termination']}, final cost "
          f"{s['final_cost']:.4f}")
    print(f"incremental vs Ceres batch: {s['dpos_mm']:.1f} mm (target <= 10), "
          f"{s['angle_mgon']:.1f} mgon (target <= 10)")
    a = s["ate_m"]
    print("ATE (keyframes, SE3): " + ", ".join(f"{k} {100 * v:.3f} cm" for k, v in a.items()) +
          ("  (Ceres <= incremental: met)" if a["ceres_batch"] <= a["incremental"] else
           "  (Ceres <= incremental: NOT met)"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
