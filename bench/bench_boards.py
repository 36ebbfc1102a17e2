"""The boards people own against the 9x6 chessboard: rendered stereo2 sets, same views and rig.

    .venv/bin/python bench/bench_boards.py [--seeds 1,2,3,4,5,6] [--frames 16]
        [--boards chessboard,chessboard_8x6,aprilgrid_6x6]

Per seed `mvba simulate` renders `configs/simulate/calib_chessboard.yaml` with
``rig.preset: stereo2`` and each board (same board poses for every board: the seed fixes them)
into bench/results/ (git-ignored; reused when present); `detect_board` + `calibrate_detections`
(the stage's default config) calibrate each set. Printed per board and seed: corners detected
of those visible (truth/corners.npz), their error against the rendered truth (median / p95 px;
a symmetric board's views compared in the labelling nearer the truth), the views used of those
detected, for a symmetric board the frames whose final labels disagree between the cameras by
the truth (`label_errors`, must be 0), the errors of the calibrated rig against the true one
(relative rotation and translation cam1_from_cam0, focal %, principal point px; max over both
cameras) with the relative rotation's reported sigma; then per board the RMS over the seeds,
its ratio to the first board's with a 95 % bootstrap interval over the seeds (paired), and the
ratio of the reported sigmas (docs/calibration.md "Boards").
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


def _truth_labels(det, target, z) -> np.ndarray:
    """(N,) corner ids of the detections in the rendered truth's labelling: a symmetric board's
    view is taken in whichever of its two labellings lies nearer the true pixels."""
    from mvba.calibration.symmetric import flipped_ids

    row = {int(k): i for i, k in enumerate(z["ids"])}
    ids = det.corner_id.copy()
    if target.orientation_unique:
        return ids
    for c, f in set(zip(det.camera.tolist(), det.frame.tolist())):
        m = (det.camera == c) & (det.frame == f)
        err = [np.median(np.linalg.norm(det.pixel[m] - z["pixels"][f, c, [row[int(k)] for k in
                                                                        cand]], axis=1))
               for cand in (ids[m], flipped_ids(target, ids[m]))]
        if err[1] < err[0]:
            ids[m] = flipped_ids(target, ids[m])
    return ids


def _label_errors(res, target, z) -> int:
    """Frames in which the calibration's final labels are the truth's in one camera and turned
    by 180 degrees in another (the cameras' labels are then inconsistent)."""
    from mvba.calibration.symmetric import flipped_ids

    row = {int(k): i for i, k in enumerate(z["ids"])}
    verdict: dict[int, set[bool]] = {}
    for c, f in set(zip(res.obs.camera.tolist(), res.obs_frame.tolist())):
        m = (res.obs.camera == c) & (res.obs_frame == f)
        err = [np.median(np.linalg.norm(res.obs.pixel[m] - z["pixels"][f, c, [row[int(k)] for k
                                                                            in cand]], axis=1))
               for cand in (res.obs_corner[m], flipped_ids(target, res.obs_corner[m]))]
        verdict.setdefault(f, set()).add(bool(err[0] < err[1]))
    return sum(len(v) > 1 for v in verdict.values())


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
    truth_ids = _truth_labels(det, tg, z)
    true_px = z["pixels"][det.frame, det.camera, [row[int(k)] for k in truth_ids]]
    e = np.linalg.norm(det.pixel - true_px, axis=1)
    truth = Rig.load(out / "rig.yaml")
    rel_t = truth.cameras[1].cam_from_rig @ truth.cameras[0].cam_from_rig.inverse()
    rel_e = res.rig.cameras[1].cam_from_rig @ res.rig.cameras[0].cam_from_rig.inverse()
    sig = res.rig.cameras[1].sigma
    pairs = list(zip(res.rig.cameras, truth.cameras))
    used = {(int(c), int(f)) for c, f in zip(res.obs.camera, res.obs_frame)}
    return {"corners": int(len(e)), "visible": int(z["visible"].sum()),
            "median_px": float(np.median(e)), "p95_px": float(np.percentile(e, 95)),
            "views": len(used), "views_detected": int(det.found.sum()),
            **({} if tg.orientation_unique else
               {"label_errors": _label_errors(res, tg, z)}),
            "rot_deg": math.degrees(rel_t.angle_to(rel_e)),
            "rot_sigma_deg": math.degrees(float(np.linalg.norm(sig.rotation))),
            "t_mm": 1000 * rel_t.distance_to(rel_e),
            "focal_pct": max(100 * abs(a.camera.params[0] / b.camera.params[0] - 1)
                             for a, b in pairs),
            "pp_px": max(float(np.abs(a.camera.params[2:4] - b.camera.params[2:4]).max())
                         for a, b in pairs), "cpu_s": cpu}


def _rms(x: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(x ** 2, axis=-1))


def summarise(rows: dict[str, list[dict]], boards: list[str]) -> list[str]:
    """Per board: RMS over the seeds, ratio to the first board's with a 95 % bootstrap interval
    over the seeds (the same seeds resampled for both boards), sigma ratio, error / sigma."""
    keys = ("rot_deg", "t_mm", "focal_pct", "pp_px")
    val = {b: {k: np.array([r[k] for r in rows[b]]) for k in keys + ("rot_sigma_deg",)}
           for b in boards}
    boot = np.random.default_rng(0).integers(0, len(rows[boards[0]]),
                                             (10000, len(rows[boards[0]])))
    lines = []
    for b in boards:
        parts = []
        for k in keys:
            a, ref = val[b][k], val[boards[0]][k]
            q = np.percentile(_rms(a[boot]) / _rms(ref[boot]), [2.5, 97.5])
            parts.append(f"{k} {_rms(a):.4f} (x{_rms(a) / _rms(ref):.2f} [{q[0]:.2f}, {q[1]:.2f}])")
        zb = _rms(val[b]["rot_deg"] / val[b]["rot_sigma_deg"])
        sr = _rms(val[b]["rot_sigma_deg"]) / _rms(val[boards[0]]["rot_sigma_deg"])
        lines.append(
            f"{b}: RMS over {len(rows[b])} seeds " + ", ".join(parts)
            + f"; rotation sigma RMS {_rms(val[b]['rot_sigma_deg']):.4f} (x{sr:.2f}); "
            f"rotation error / sigma RMS {zb:.2f}; corners {sum(r['corners'] for r in rows[b])} "
            f"of {sum(r['visible'] for r in rows[b])}; views {sum(r['views'] for r in rows[b])} "
            f"of {sum(r['views_detected'] for r in rows[b])} detected"
            + (f"; frames with inconsistent labels {sum(r['label_errors'] for r in rows[b])}"
               if "label_errors" in rows[b][0] else ""))
    return lines


def _seeds(text: str) -> list[int]:
    """"1,2,5" or "1-48" (or both, "1-6,9")."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,2,3,4,5,6", help="e.g. 1,2,5 or 1-48")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--boards", default="chessboard,chessboard_8x6,aprilgrid_6x6")
    a = ap.parse_args()
    boards, seeds = a.boards.split(","), _seeds(a.seeds)
    rows: dict[str, list[dict]] = {b: [] for b in boards}
    for seed in seeds:
        for b in boards:
            r = measure(b, render(b, seed, a.frames))
            rows[b].append(r)
            print(b, seed, json.dumps({k: round(v, 4) for k, v in r.items()}), flush=True)
    for line in summarise(rows, boards):
        print(line)


if __name__ == "__main__":
    main()
