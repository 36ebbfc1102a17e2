"""Measurement: track accuracy and trajectory scale of rendered flights over seeds (issue 15).

Per seed: `simulate` the scenario (`--scenario`, default fault_clean; `--frames`), `track` with
the default config changed by `--set` (dotted keys, e.g. klt.blur_match=false), `reconstruct`
with the true rig, `compare_batch` (no reference, no mvba batch) and `evaluate_tracks`. Prints
one JSON line per seed (observations within 0.3 px, median error, per-track bias median / p90,
association precision at 1 px, incremental ATE % of the path, incremental Sim3 scale - 1 and the
Ceres batch's scale error, %, and per stereo pair the tracks' parallax^2-weighted inverse-depth
error from both cameras' rays, %: `bench_track_bias.stereo_depth_bias`) and then the RMS of the
two scale errors over the seeds. Renders are kept in `--out` (default: a temporary folder) and
reused; tracks are redone per `--set`.

    $PY bench/bench_flight_scale.py --seeds 0-7 [--set klt.blur_match=false] [--out DIR]
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import tempfile
from pathlib import Path


def seeds_arg(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def one_seed(root: Path, scenario: str, seed: int, frames: int, changes: dict) -> dict:
    import numpy as np
    from bench_track_bias import stereo_depth_bias
    from mvba.compare import CompareConfig, compare_batch
    from mvba.config import override
    from mvba.reconstruction import ReconstructConfig, reconstruct
    from mvba.rig import Rig
    from mvba.synthetic import load_simulate_config, simulate
    from mvba.synthetic.stage import load_world
    from mvba.tracking import TrackConfig, track
    from mvba.tracking.evaluate import evaluate_tracks, true_projections
    from mvba.tracking.store import load_tracks

    seq = root / f"{scenario}_s{seed}_f{frames}"
    if not (seq / "rig.yaml").exists():
        simulate(override(load_simulate_config(scenario), {"seed": seed, "frames": frames}), seq)
    work = root / f"{scenario}_s{seed}_f{frames}_run"
    if work.exists():
        shutil.rmtree(work)
    track(override(TrackConfig(), changes), seq, seq / "rig.yaml", work / "tracks")
    tr = load_tracks(work / "tracks")
    rig, world = Rig.load(seq / "rig.yaml"), load_world(seq)
    tp = true_projections(tr, seq, rig, world)
    ev = evaluate_tracks(tr, seq, rig, world, truth=tp)
    ok = (tp.valid & (tp.obs_points[:, 3] > 1e-9)
          & (np.linalg.norm(tr.pixel - tp.pixel, axis=1) < 1.0))
    stereo = {"-".join(r["pair"]): round(100 * r["both"], 3)
              for r in stereo_depth_bias(tr, tp, rig, ok)}
    rec = reconstruct(ReconstructConfig(), work / "tracks", seq / "rig.yaml", work / "rec",
                      groundtruth=seq / "groundtruth.txt")
    cfg = override(CompareConfig(), {"reference": False, "mvba_batch": False, "plots": False})
    g = json.loads(compare_batch(cfg, rec, sequence_dir=seq).read_text())["ground_truth"]
    rep = json.loads((Path(rec) / "report.json").read_text())
    bias = ev["track_bias"]["all"]
    return {"seed": seed, "within_0_3px": round(ev["within_0_3px"], 4),
            "median_error_px": round(ev["median_error_px"], 4),
            "track_bias_median_px": round(bias["median_px"], 4),
            "track_bias_p90_px": round(bias["p90_px"], 4),
            "association_precision_1px": round(ev["association_precision_1px"], 4),
            "incremental_ate_pct": round(rep["evaluation"]["ate_rmse_percent_of_path"], 4),
            "incremental_scale_pct": round(
                100 * (g["incremental"]["keyframes"]["ate_sim3"]["scale"] - 1), 4),
            "ceres_scale_pct": round(100 * g["ceres_batch"]["scale_error"]["relative"], 4),
            "stereo_inverse_depth_bias_pct": stereo}


def main() -> None:
    from _common import add_set_option, set_overrides

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="fault_clean")
    ap.add_argument("--seeds", type=seeds_arg, default=seeds_arg("0-3"), help="e.g. 0-7")
    ap.add_argument("--frames", type=int, default=40)
    add_set_option(ap, "klt.blur_match=false")
    ap.add_argument("--out", type=Path, default=None, help="folder (default: temporary)")
    a = ap.parse_args()
    changes = set_overrides(a.set)
    with tempfile.TemporaryDirectory() as tmp:
        root = a.out or Path(tmp)
        rows = []
        for s in a.seeds:
            rows.append(one_seed(root, a.scenario, s, a.frames, changes))
            print(json.dumps(rows[-1]), flush=True)

    def rms(key):
        return math.sqrt(sum(r[key] ** 2 for r in rows) / len(rows))
    print(json.dumps({"scenario": a.scenario, "frames": a.frames, "seeds": a.seeds,
                      "changes": changes, "ceres_scale_rms_pct": round(rms("ceres_scale_pct"), 4),
                      "incremental_scale_rms_pct": round(rms("incremental_scale_pct"), 4)}))


if __name__ == "__main__":
    main()
