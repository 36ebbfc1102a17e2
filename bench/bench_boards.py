"""The boards people own against the 9x6 chessboard: rendered stereo2 sets, same views and rig.

    .venv/bin/python bench/bench_boards.py [--seeds 1,2,3,4,5,6] [--frames 16]
        [--boards chessboard,chessboard_8x6,aprilgrid_6x6]

Per seed `mvba simulate` renders `configs/simulate/calib_chessboard.yaml` with
``rig.preset: stereo2`` and each board (same board poses for every board: the seed fixes them)
into bench/results/ (git-ignored; reused when present); `detect_board` + `calibrate_detections`
(the stage's default config) calibrate each set. Printed per board and seed: corners detected
of those visible (truth/corners.npz), their error against the rendered truth (median / p95 px;
not for a symmetric board, whose labels are fixed later), the errors of the calibrated rig
against the true one (relative rotation and translation cam1_from_cam0, focal %, principal
point px; max over both cameras) with the relative rotation's reported sigma; then per board
the RMS over the seeds and its ratio to the first board's (docs/calibration.md "Boards").
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def render(board: str, seed: int, frames: int) -> Path:
    """The rendered set of `board` and `seed` in bench/results/ (rendered once)."""
    from mvba.config import override
    from mvba.synthetic.stage import load_simulate_config, simulate

    out = REPO / "bench" / "results" / f"boards_{board}_{frames}_s{seed}"
    if not (out / "rig.yaml").is_file():
        cfg = override(load_simulate_config("calib_chessboard"),
                       {"frames": frames, "rig.preset": "stereo2", "calibration.target": board,
                        "seed": seed})
        simulate(cfg, out)
    return out


def measure(board: str, out: Path) -> dict:
    """Detect and calibrate one set; its errors against the truth."""
    from mvba.calibration.config import CalibrationConfig
    from mvba.calibration.detect import list_images
    from mvba.calibration.pipeline import calibrate_detections, detect_board
    from mvba.calibration.target import load_target
    from mvba.rig import Rig

    tg = load_target(REPO / "configs" / "targets" / f"{board}.yaml")
    cfg = CalibrationConfig()
    t0 = time.process_time()
    det, _ = detect_board(list_images(out, None), tg, cfg)
    res = calibrate_detections(det, tg, cfg)
    cpu = time.process_time() - t0
    z = np.load(out / "truth" / "corners.npz")
    row = {int(k): i for i, k in enumerate(z["ids"])}
    true_px = z["pixels"][det.frame, det.camera, [row[int(k)] for k in det.corner_id]]
    e = np.linalg.norm(det.pixel - true_px, axis=1)
    truth = Rig.load(out / "rig.yaml")
    rel_t = truth.cameras[1].cam_from_rig @ truth.cameras[0].cam_from_rig.inverse()
    rel_e = res.rig.cameras[1].cam_from_rig @ res.rig.cameras[0].cam_from_rig.inverse()
    sig = res.rig.cameras[1].sigma
    pairs = list(zip(res.rig.cameras, truth.cameras))
    return {"corners": int(len(e)), "visible": int(z["visible"].sum()),
            "median_px": float(np.median(e)), "p95_px": float(np.percentile(e, 95)),
            "rot_deg": math.degrees(rel_t.angle_to(rel_e)),
            "rot_sigma_deg": math.degrees(float(np.linalg.norm(sig.rotation))),
            "t_mm": 1000 * rel_t.distance_to(rel_e),
            "focal_pct": max(100 * abs(a.camera.params[0] / b.camera.params[0] - 1)
                             for a, b in pairs),
            "pp_px": max(float(np.abs(a.camera.params[2:4] - b.camera.params[2:4]).max())
                         for a, b in pairs), "cpu_s": cpu}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,2,3,4,5,6")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--boards", default="chessboard,chessboard_8x6,aprilgrid_6x6")
    a = ap.parse_args()
    boards, seeds = a.boards.split(","), [int(s) for s in a.seeds.split(",")]
    rows: dict[str, list[dict]] = {b: [] for b in boards}
    for seed in seeds:
        for b in boards:
            r = measure(b, render(b, seed, a.frames))
            rows[b].append(r)
            print(b, seed, json.dumps({k: round(v, 4) for k, v in r.items()}), flush=True)
    keys = ("rot_deg", "t_mm", "focal_pct", "pp_px")
    rms = {b: {k: math.sqrt(np.mean([r[k] ** 2 for r in rows[b]])) for k in keys}
           for b in boards}
    for b in boards:
        z = math.sqrt(np.mean([(r["rot_deg"] / r["rot_sigma_deg"]) ** 2 for r in rows[b]]))
        print(f"{b}: RMS over seeds " + ", ".join(
            f"{k} {rms[b][k]:.4f} (x{rms[b][k] / rms[boards[0]][k]:.2f})" for k in keys)
            + f"; rotation error / sigma RMS {z:.2f}; corners "
            f"{sum(r['corners'] for r in rows[b])} of {sum(r['visible'] for r in rows[b])}")


if __name__ == "__main__":
    main()
