"""Benchmark of `mvba calibrate` on a rendered 4-camera, 100-frame chessboard set.

    .venv/bin/python bench/bench_calibrate.py [--images DIR] [--frames 100] [--runs 3]
        [--rig uav4|stereo2] [--target chessboard|charuco_10x7|charuco] [--seed 7]

Without --images the set is rendered once with `mvba simulate` into bench/results/ (git-ignored;
a few minutes) from a copy of configs/simulate/sample_calib.yaml with the rig preset, target,
frames and seed changed (ChArUco: min_visible_fraction 0.6, partial boards). Timed,
median of `--runs` runs, on the machine's cores (the target: <= 60 s on 2 cores):

- stage:       the whole `mvba.calibration.calibrate` (detection, calibration, report, plots);
- detection:   `detect_board` (classic finder on every image, SB where predicted);
- calibration: `calibrate_detections` on those detections (init + calibrating rig BA);
- references measured in the same run: `cv2.findChessboardCorners` (ChArUco: the
  CharucoDetector) on every image in one thread (detection)
  and `cv2.fisheye.calibrate` of every camera on the same detections (per-camera intrinsics only;
  mvba also estimates cam_from_rig and the shared board poses).

Prints the times, the ratios against the references and against the 60 s budget, and the
errors against the set's ground truth (rig.yaml of the set).
"""
from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def render_set(frames: int, out: Path, rig: str = "uav4", target: str = "chessboard",
               seed: int = 7) -> Path:
    import yaml

    cfg = yaml.safe_load((REPO / "configs" / "simulate" / "sample_calib.yaml").read_text())
    cfg["frames"] = frames
    cfg["seed"] = seed
    cfg["rig"]["preset"] = rig
    cfg["calibration"]["target"] = target
    if target.startswith("charuco"):
        cfg["calibration"]["min_visible_fraction"] = 0.6
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as f:
        yaml.safe_dump(cfg, f)
    print(f"rendering {frames} frames into {out} (once) ...", flush=True)
    subprocess.run([sys.executable, "-c", "from cli.main import main; main()", "simulate",
                    f.name, str(out), "--overwrite", "--quiet"], check=True, cwd=REPO)
    os.unlink(f.name)
    return out


def cv2_fisheye_time(det, target) -> float:
    import cv2

    obj = target.object_points()
    t0 = time.perf_counter()
    for c in range(det.num_cameras):
        frames = list(np.flatnonzero(det.found[c]))
        while frames:
            sel = [(det.camera == c) & (det.frame == f) for f in frames]
            op = [obj[det.corner_id[s]].reshape(-1, 1, 3).astype(np.float64) for s in sel]
            ip = [det.pixel[s].reshape(-1, 1, 2).astype(np.float64) for s in sel]
            try:
                cv2.fisheye.calibrate(op, ip, det.image_sizes[c], np.zeros((3, 3)), np.zeros(4),
                                      flags=cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC
                                      | cv2.fisheye.CALIB_FIX_SKEW | cv2.fisheye.CALIB_CHECK_COND,
                                      criteria=(3, 100, 1e-12))
                break
            except cv2.error as e:
                m = re.search(r"input array (\d+)", str(e))
                if not m:
                    break
                frames.pop(int(m.group(1)))
    return time.perf_counter() - t0


def cv2_detect_time(images, target) -> float:
    import cv2

    from mvba.calibration.detect import read_gray

    from mvba.calibration.detect import detect_charuco

    t0 = time.perf_counter()
    for row in images.paths:
        for p in row:
            if p is None:
                continue
            if target.type == "charuco":
                detect_charuco(read_gray(p), target, 0)
            else:
                cv2.findChessboardCorners(read_gray(p), tuple(target.inner_corners),
                                          flags=cv2.CALIB_CB_ADAPTIVE_THRESH
                                          | cv2.CALIB_CB_NORMALIZE_IMAGE)
    return time.perf_counter() - t0


def truth_errors(images_dir: Path, rig) -> list[str]:
    from mvba.geometry import so3_log
    from mvba.rig import Rig

    truth = Rig.load(images_dir / "rig.yaml")
    R0 = truth.cameras[0].cam_from_rig.rotation_matrix
    t0 = truth.cameras[0].cam_from_rig.translation
    lines = []
    for a, b in zip(truth.cameras, rig.cameras):
        Ra = a.cam_from_rig.rotation_matrix @ R0.T
        ta = a.cam_from_rig.translation - Ra @ t0
        dr = np.degrees(np.linalg.norm(so3_log(b.cam_from_rig.rotation_matrix @ Ra.T)))
        dt = 1000 * np.linalg.norm(b.cam_from_rig.translation - ta)
        pa, pb = a.camera.params, b.camera.params
        lines.append(f"  {a.name}: focal {100 * np.abs(pb[:2] / pa[:2] - 1).max():.4f} %, "
                     f"principal point {np.abs(pb[2:4] - pa[2:4]).max():.3f} px, "
                     f"cam_from_rig {dr:.4f} deg / {dt:.3f} mm")
    return lines


def corner_errors(images_dir: Path, det) -> str:
    """Detected corners against the exact ones of the rendered set (truth/corners.npz): median
    error and mean radial error (outward positive, px) per ray-angle bin of the true corner."""
    from mvba.rig import Rig

    tr = np.load(images_dir / "truth" / "corners.npz")
    truth = tr["pixels"][det.frame, det.camera, det.corner_id]
    rig = Rig.load(images_dir / "rig.yaml")
    angle = np.zeros(len(truth))
    radial = np.zeros(len(truth))
    for c, rc in enumerate(rig.cameras):
        m = det.camera == c
        angle[m] = np.degrees(np.arccos(np.clip(rc.camera.unproject(truth[m])[:, 2], -1, 1)))
        r = truth[m] - rc.camera.params[2:4]
        radial[m] = np.sum((det.pixel[m] - truth[m]) * r, 1) / np.linalg.norm(r, axis=1)
    err = np.linalg.norm(det.pixel - truth, axis=1)
    bins = [0, 30, 60, 75, 90, 180]
    parts = [f"{lo}-{hi} deg: {np.mean(radial[(angle >= lo) & (angle < hi)]):+.3f} "
             f"({int(np.sum((angle >= lo) & (angle < hi)))})"
             for lo, hi in zip(bins[:-1], bins[1:]) if np.any((angle >= lo) & (angle < hi))]
    return (f"  detected corners vs truth: median {np.median(err):.3f} px, 95 % "
            f"{np.percentile(err, 95):.3f} px; mean radial error (corners) " + ", ".join(parts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=Path, default=None, help="existing calibration set")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--rig", default="uav4", help="rig preset of mvba simulate")
    ap.add_argument("--target", default="chessboard",
                    help="chessboard, charuco_10x7 (recommended ChArUco board), charuco (old 6x4)")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()

    from mvba.calibration import CalibrationConfig
    from mvba.calibration.detect import list_images
    from mvba.calibration.pipeline import calibrate_detections, detect_board
    from mvba.calibration.stage import calibrate
    from mvba.calibration.target import load_target

    name = f"calib_{args.rig}_{args.target}_{args.frames}_s{args.seed}"
    images_dir = args.images or REPO / "bench" / "results" / name
    if args.images is None and not (images_dir / "truth" / "target.yaml").is_file():
        render_set(args.frames, images_dir, args.rig, args.target, args.seed)
    target_path = images_dir / "truth" / "target.yaml"
    target = load_target(target_path)
    cfg = CalibrationConfig()
    images = list_images(images_dir)
    print(f"set: {images_dir} ({len(images.camera_names)} cameras, {len(images.frame_names)} "
          f"frames, {images.num_images} images), {os.cpu_count()} cores")

    t_stage, t_det, t_cal, t_cvdet, t_cvcal = [], [], [], [], []
    for run in range(args.runs):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            calibrate(cfg, images_dir, target_path, Path(tmp) / "rig.yaml", overwrite=True)
            t_stage.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        det, info = detect_board(images, target, cfg)
        t_det.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        res = calibrate_detections(det, target, cfg)
        t_cal.append(time.perf_counter() - t0)
        t_cvdet.append(cv2_detect_time(images, target))
        t_cvcal.append(cv2_fisheye_time(det, target))
        print(f"run {run + 1}: stage {t_stage[-1]:.1f} s, detection {t_det[-1]:.1f} s, "
              f"calibration {t_cal[-1]:.1f} s | cv2 classic finder {t_cvdet[-1]:.1f} s "
              f"(1 process), cv2.fisheye.calibrate {t_cvcal[-1]:.1f} s", flush=True)
    med = statistics.median
    print(f"\nmedian of {args.runs} runs ({os.cpu_count()} cores):")
    print(f"  stage        {med(t_stage):7.1f} s   ratio to the 60 s budget "
          f"{med(t_stage) / 60:.2f}")
    print(f"  detection    {med(t_det):7.1f} s   ratio to one OpenCV finder pass over every "
          f"image (one thread) {med(t_det) / med(t_cvdet):.2f}")
    print(f"  calibration  {med(t_cal):7.1f} s   ratio to cv2.fisheye.calibrate per camera "
          f"{med(t_cal) / max(med(t_cvcal), 1e-9):.2f}")
    print(f"  detection passes: {info}")
    print(f"  views {int(det.found.sum())}, corners "
          f"{len(res.obs)}, beyond 90 deg {int(np.sum(res.ray_angle_deg > 90))}, RMS "
          f"{np.sqrt(np.mean(np.sum(res.pixel_residual ** 2, 1))):.3f} px")
    if (images_dir / "truth" / "corners.npz").is_file():
        print(corner_errors(images_dir, det))
    if (images_dir / "rig.yaml").is_file():
        print("errors against the ground truth (rig frame = cam0):")
        print("\n".join(truth_errors(images_dir, res.rig)))


if __name__ == "__main__":
    main()
