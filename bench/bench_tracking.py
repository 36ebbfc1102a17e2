"""Benchmark of `mvba track`: frame sets per second (4 cameras, 752x480, with association),
accuracy against the renderer's truth, and peak memory against sequence length.

Scenes (`--scene`): `uav`, the bundled `sample_data/uav` (40 frame sets of the 4-camera uav4
rig, 752x480), and `textured`, the same world, trajectory and rig with every ground, facade,
roof and crate texture replaced by a photograph-like dead-leaves texture of the original size
(`textures.photo_texture`: occluding random shapes with radii ~ r^-3, edges and corners at
every scale; rendered once, ~25 s, into `--textured-dir` or a temporary folder; nothing is
downloaded). Each is played forwards and backwards ("ping-pong", so the motion stays
continuous) up to `--frames` frame sets and tracked with the default config (detection, KLT +
forward-backward + template refinement, ray MSAC, three-view test, stereo association):

- `tracker`: the default tracker on images already in memory: `ProcessRigTracker` (one worker
             process per stereo pair, `processes: 2`), pipelined (`submit`/`collect`); its CPU
             time is that of all processes (main + workers, user + sys), its start-up (worker
             processes, field-of-view masks) is timed apart;
- `threaded`: `RigTracker` in this process with `threads` threads (the tracker before
             `processes`), same frames, same run; its observations must be identical;
- CPU per frame set per step: a third pass with the step clocks on (`RigTracker.profile`);
- `stage`:   the full `track()` stage on the same frames read from PNG files (symlinks), with
             start-up, decoding (in the worker processes, each its own cameras), checkpoints
             and the final write; also its tracking loop alone (the tracks file's
             `frame_sets_per_second`) and the CPU time of the main process and of the workers;
             the PNG decoding alone (CPU per frame set) is timed apart;
- `whole process`: `mvba track` as a fresh Python process on the 40 rendered frame sets as
             they are (imports, start-up, decoding, tracking, writing), run twice (the first
             fills the byte-code cache), and the accuracy of its tracks against the truth
             (`mvba.tracking.evaluate`: share within 0.3 / 1 px, per-track bias, association
             precision at 1 / 2 px and recall);
- reference, measured in the same run on the same frames: a bare forward-backward
  `cv2.calcOpticalFlowPyrLK` loop (forward, then backward from the result, per camera and
  frame set, as many points as the tracker has, same window, pyramid and stop criteria). The
  ratio tracker / reference is the machine-independent number: the load of the machine
  (printed) changes both. The reference also runs before the tracker (250 points); the CPU
  ratio to the mean of both runs (`cpu_ratio_bracketed`) follows a load that drifts.

Memory (`--memory`): the stage runs in fresh subprocesses on ping-pong sequences of 200 and
1800 frame sets (rendering 1,800 frames takes long; the 40 rendered frames are looped) and each
prints its peak RSS.

    .venv/bin/python bench/bench_tracking.py [--frames 200] [--scene both|uav|textured]
        [--textured-dir DIR] [--threads 2] [--processes 2] [--memory]
    .venv/bin/python bench/bench_tracking.py --cpu-only [--frames N] [--code DIR]

`--cpu-only`: the CPU per frame set of the tracker alone on `sample_data/uav` (one process with
`threads: 1` and one OpenCV thread; the worker processes) and a digest of its rows; with
`--code DIR` the tracker of another checkout (`git worktree add --detach DIR REV`) is timed on
the same frames, so that runs of two commits can be interleaved (docs/tracking.md, the
eighth session's bisection).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
# --code DIR: import mvba from another checkout (e.g. `git worktree add --detach DIR REV`), to
# time an older commit's tracker with this script (`--cpu-only`); the data stay this one's
CODE = Path(sys.argv[sys.argv.index("--code") + 1]).resolve() \
    if "--code" in sys.argv[:-1] else REPO
sys.path.insert(0, str(CODE))

from mvba.rig import Rig  # noqa: E402
from mvba.tracking import load_tracks, track  # noqa: E402
from mvba.tracking.config import TrackConfig  # noqa: E402
from mvba.tracking.parallel import ProcessRigTracker  # noqa: E402
from mvba.tracking.tracker import RigTracker  # noqa: E402


def ping_pong(n_src: int, n: int) -> list[int]:
    cycle = list(range(n_src)) + list(range(n_src - 2, 0, -1))
    return [cycle[i % len(cycle)] for i in range(n)]


def looped_sequence(src: Path, rig: Rig, n: int, dst: Path) -> Path:
    """A sequence folder of n frame sets made of symlinks to src's images (ping-pong order)."""
    names = sorted(p.stem for p in (src / rig.names[0]).glob("*.png"))
    order = ping_pong(len(names), n)
    for cam in rig.names:
        (dst / cam).mkdir(parents=True, exist_ok=True)
        for i, k in enumerate(order):
            os.symlink((src / cam / f"{names[k]}.png").resolve(), dst / cam / f"{i:06d}.png")
    (dst / "rig.yaml").write_text((src / "rig.yaml").read_text())
    return dst


def _run(tracker, imgs, order) -> tuple[list, list]:
    """Track the frame sets (pipelined as far as the tracker allows): (features per frame set,
    committed row chunks)."""
    feats, rows = [], []
    for i, k in enumerate(order):
        tracker.submit(i, imgs[k])
        while tracker.pending > tracker.lookahead:
            feats.append(tracker.collect()["features"])
            r = tracker.pop_committed()
            if r is not None:
                rows.append(r)
    while tracker.pending:
        feats.append(tracker.collect()["features"])
    tracker.flush()
    rows.append(tracker.pop_committed())
    return feats, rows


def _reference_fb_lk(imgs: list, order: list[int], n: int, n_pts: int, kc
                     ) -> tuple[float, float]:
    """Bare forward-backward LK over the same frames: (wall s, CPU s). As many points per
    camera as the tracker has, same window, pyramid and stop criteria; the backward pass
    starts from the forward result (as the tracker's)."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, kc.max_iterations, kc.epsilon)
    C = len(imgs[0])
    pts = [cv2.goodFeaturesToTrack(imgs[0][c], n_pts, 0.001, 5).astype(np.float32)
           for c in range(C)]
    lk = {"winSize": (kc.window_px,) * 2, "maxLevel": kc.levels, "criteria": crit}
    w0, c0 = time.perf_counter(), time.process_time()
    for i in range(1, n):
        a, b = imgs[order[i - 1]], imgs[order[i]]
        for c in range(C):
            p1, _, _ = cv2.calcOpticalFlowPyrLK(a[c], b[c], pts[c], None, **lk)
            cv2.calcOpticalFlowPyrLK(b[c], a[c], p1, None, **lk)
    return time.perf_counter() - w0, time.process_time() - c0


def _decode_cpu(src: Path, rig: Rig, names: list[str]) -> float:
    """CPU s per frame set of decoding the PNG files (all cameras, once each)."""
    c0 = time.process_time()
    for nm in names:
        for c in rig.names:
            cv2.imread(str(src / c / f"{nm}.png"), cv2.IMREAD_GRAYSCALE)
    return (time.process_time() - c0) / len(names)


def _time_process_tracker(cams, R, t, rig: Rig, cfg, processes: int, imgs, order) -> dict:
    """The default tracker (worker processes) on the images in memory: start-up and loop wall
    and CPU times (main process and each worker), features per frame set and the rows."""
    w0, c0 = time.perf_counter(), time.process_time()
    tracker = ProcessRigTracker(cams, R, t, rig.stereo_pairs, cfg, processes=processes)
    t_start, cpu_start = time.perf_counter() - w0, time.process_time() - c0
    cpu_start += tracker.cpu_seconds()
    wk0 = tracker.worker_clocks()
    w0, c0 = time.perf_counter(), time.process_time()
    feats, rows = _run(tracker, imgs, order)
    t_tracker, cpu_main = time.perf_counter() - w0, time.process_time() - c0
    wk1 = tracker.worker_clocks()
    tracker.close()
    return {"t_start": t_start, "cpu_start": cpu_start, "t_tracker": t_tracker,
            "cpu_main": cpu_main, "cpu_workers": [b[0] - a[0] for a, b in zip(wk0, wk1)],
            "waited": [b[1] - a[1] for a, b in zip(wk0, wk1)], "feats": feats, "rows": rows}


def _step_profile(cams, R, t, rig: Rig, cfg, imgs, order, n: int) -> dict[str, float]:
    """CPU s per frame set by step, in a pass with the (slightly costly) step clocks on."""
    prof = RigTracker(cams, R, t, rig.stereo_pairs, cfg)
    prof.profile = True
    for i, k in enumerate(order[:min(n, 80)]):
        prof.process(i, imgs[k])
        prof.pop_committed()
    prof.close()
    return {k: v / min(n, 80) for k, v in sorted(prof.timing.items(), key=lambda kv: -kv[1])}


def _time_stage(src: Path, rig: Rig, n: int, threads: int, processes: int
                ) -> tuple[float, float, float, dict]:
    """The whole stage from PNG files: (wall s, main process CPU s, workers' CPU s, the
    tracks' summary)."""
    with tempfile.TemporaryDirectory() as tmp:
        seq = looped_sequence(src, rig, n, Path(tmp) / "seq")
        t0, c0 = time.perf_counter(), time.process_time()
        k0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        out = track({"threads": threads, "processes": processes}, seq, None,
                    Path(tmp) / "out")
        t_stage, cpu_stage_main = time.perf_counter() - t0, time.process_time() - c0
        k1 = resource.getrusage(resource.RUSAGE_CHILDREN)       # the workers (ended, waited)
        cpu_stage_workers = (k1.ru_utime + k1.ru_stime) - (k0.ru_utime + k0.ru_stime)
        s = load_tracks(out).stats["summary"]
    return t_stage, cpu_stage_main, cpu_stage_workers, s


def bench_speed(src: Path, n: int, threads: int, processes: int = 2) -> dict:
    rig = Rig.load(src / "rig.yaml")
    names = sorted(p.stem for p in (src / rig.names[0]).glob("*.png"))
    imgs = [[cv2.imread(str(src / c / f"{nm}.png"), cv2.IMREAD_GRAYSCALE) for c in rig.names]
            for nm in names]
    order = ping_pong(len(imgs), n)
    cfg = TrackConfig()
    cfg.threads = threads
    cfg.processes = processes
    R, t = rig.cam_from_rig_arrays()
    cams = [c.camera for c in rig.cameras]

    # the reference runs before and after the tracker (the machine's load drifts)
    ref1 = _reference_fb_lk(imgs, order, n, 250, cfg.klt)
    pt = _time_process_tracker(cams, R, t, rig, cfg, processes, imgs, order)
    t_tracker, cpu_workers = pt["t_tracker"], pt["cpu_workers"]
    cpu_tracker = pt["cpu_main"] + sum(cpu_workers)
    # the threaded tracker in this process, same frames
    thr = RigTracker(cams, R, t, rig.stereo_pairs, cfg)
    w0, c0 = time.perf_counter(), time.process_time()
    _, rows_t = _run(thr, imgs, order)
    t_thr, cpu_thr = time.perf_counter() - w0, time.process_time() - c0
    thr.close()
    cat = [{k: np.concatenate([r[k] for r in rows if r is not None]) for k in rows[0]}
           for rows in (pt["rows"], rows_t)]
    identical = all(np.array_equal(cat[0][k], cat[1][k]) for k in cat[0])
    steps = _step_profile(cams, R, t, rig, cfg, imgs, order, n)
    n_pts = int(np.mean(pt["feats"]))
    t_ref, cpu_ref = _reference_fb_lk(imgs, order, n, n_pts, cfg.klt)
    t_decode = _decode_cpu(src, rig, names)
    t_stage, cpu_stage_main, cpu_stage_workers, s = _time_stage(src, rig, n, threads,
                                                                processes)
    sample = bench_sample(src, processes)
    return {"sample_40": sample, "decode_cpu_ms_per_frame_set": 1e3 * t_decode,
            "observations_per_frame_set": len(cat[0]["frame"]) / n,
            "frame_sets": n, "cameras": len(rig), "image": [rig.cameras[0].camera.width,
                                                           rig.cameras[0].camera.height],
            "threads": threads, "processes": processes, "points_per_camera": n_pts,
            "tracker_fps": n / t_tracker, "stage_fps": n / t_stage,
            "stage_loop_fps": s["frame_sets_per_second"],
            "stage_main_cpu_ms_per_frame_set": 1e3 * cpu_stage_main / n,
            "stage_workers_cpu_ms_per_frame_set": 1e3 * cpu_stage_workers / n,
            "stage_over_tracker": (n / t_stage) / (n / t_tracker),
            "tracker_start_seconds": pt["t_start"], "tracker_start_cpu_seconds": pt["cpu_start"],
            "tracker_fps_with_start": n / (t_tracker + pt["t_start"]),
            "worker_cpu_ms_per_frame_set": [round(1e3 * c / n, 2) for c in cpu_workers],
            "worker_waited_fraction": [round(w / t_tracker, 3) for w in pt["waited"]],
            "main_cpu_ms_per_frame_set": 1e3 * pt["cpu_main"] / n,
            "threaded_fps": n / t_thr, "threaded_cpu_seconds_per_frame_set": cpu_thr / n,
            "threaded_over_reference": (n / t_thr) / ((n - 1) / t_ref),
            "identical_to_threaded": bool(identical),
            "observations": int(len(cat[0]["frame"])),
            "reference_lk_fps": (n - 1) / t_ref,
            "reference_lk_fps_before": (n - 1) / ref1[0],
            "tracker_over_reference": (n / t_tracker) / ((n - 1) / t_ref),
            "tracker_cpu_seconds_per_frame_set": cpu_tracker / n,
            "reference_cpu_seconds_per_frame_set": cpu_ref / (n - 1),
            "cpu_ratio": (cpu_ref / (n - 1)) / (cpu_tracker / n),
            # the reference's CPU before the tracker (250 points) too: on a loaded machine the
            # CPU time of the same work drifts between the two; their mean brackets the tracker
            "reference_cpu_seconds_per_frame_set_before": ref1[1] / (n - 1),
            "cpu_ratio_bracketed": (0.5 * (ref1[1] + cpu_ref) / (n - 1)) / (cpu_tracker / n),
            "cpu_ms_per_frame_set_by_step": {k: round(1e3 * v, 2) for k, v in steps.items()},
            "new_associations_per_frame": float(np.sum(s["new_associations"]) / 2 / n),
            "mean_occupied_cells": s["mean_occupied_cells"], "usable_cells": s["usable_cells"]}


def bench_cpu_only(src: Path, n: int, processes: int) -> dict:
    """CPU per frame set of the tracker code being imported (`--code`) on fixed frames: the
    single-process tracker (`threads: 1`, OpenCV one thread) and the worker-process tracker
    (all processes), with the sha256 of the committed rows (equal rows: equal results)."""
    import hashlib

    rig = Rig.load(src / "rig.yaml")
    names = sorted(p.stem for p in (src / rig.names[0]).glob("*.png"))
    imgs = [[cv2.imread(str(src / c / f"{nm}.png"), cv2.IMREAD_GRAYSCALE) for c in rig.names]
            for nm in names]
    order = ping_pong(len(imgs), n)
    R, t = rig.cam_from_rig_arrays()
    cams = [c.camera for c in rig.cameras]
    cfg = TrackConfig()
    cfg.threads, cfg.processes = 1, processes

    def digest(rows) -> str:
        rows = [r for r in rows if r is not None]
        h = hashlib.sha256()
        for k in sorted(rows[0]):                   # values, whatever the dtypes
            v = np.concatenate([r[k] for r in rows]).astype(np.float64)
            h.update(k.encode() + np.ascontiguousarray(v).tobytes())
        return h.hexdigest()[:16]

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    single = RigTracker(cams, R, t, rig.stereo_pairs, cfg)
    c0 = time.process_time()
    _, rows_single = _run(single, imgs, order)
    cpu_single = time.process_time() - c0
    single.close()
    cv2.setNumThreads(threads)
    pt = _time_process_tracker(cams, R, t, rig, cfg, processes, imgs, order)
    cpu_workers = pt["cpu_main"] + sum(pt["cpu_workers"])
    return {"code": str(CODE), "frame_sets": n,
            "single_process_cpu_ms_per_frame_set": 1e3 * cpu_single / n,
            "workers_cpu_ms_per_frame_set": 1e3 * cpu_workers / n,
            "per_worker_cpu_ms_per_frame_set": [round(1e3 * c / n, 2)
                                                for c in pt["cpu_workers"]],
            "rows": int(sum(len(r["frame"]) for r in rows_single if r is not None)),
            "rows_sha256": digest(rows_single), "workers_rows_sha256": digest(pt["rows"])}


def bench_sample(seq: Path, processes: int) -> dict:
    """The whole `mvba track` process (a fresh Python process: imports, start-up, decoding,
    tracking, writing) on a rendered sequence as it is (40 frame sets), then its accuracy
    against the renderer's truth (`mvba.tracking.evaluate`)."""
    from mvba.tracking.evaluate import evaluate_tracks

    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "track.yaml"
        cfg.write_text(f"processes: {processes}\n")
        code = ("import sys; sys.path.insert(0, %r); from cli.main import main; "
                "sys.argv = ['mvba', 'track', %r, '--out', %r, '--quiet', '--config', %r]; "
                "main()") % (str(REPO), str(seq), str(Path(tmp) / "out"), str(cfg))
        runs = []
        for _ in range(2):           # the first one fills the byte-code cache (cold start)
            shutil.rmtree(Path(tmp) / "out", ignore_errors=True)
            k0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            w0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
            wall = time.perf_counter() - w0
            k1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            runs.append((wall, (k1.ru_utime + k1.ru_stime) - (k0.ru_utime + k0.ru_stime)))
        tracks = load_tracks(Path(tmp) / "out")
        ev = evaluate_tracks(tracks, seq)
    F = int(tracks.frame_status.shape[0])
    (wall0, _), (wall, cpu) = runs
    b = ev["track_bias"]
    return {"frame_sets": F, "process_fps": F / wall, "process_seconds": wall,
            "process_fps_cold": F / wall0,
            "process_cpu_ms_per_frame_set": 1e3 * cpu / F,
            "observations_per_frame_set": ev["observations"] / F,
            "within_1px": ev["within_tol"], "within_0_3px": ev["within_0_3px"],
            "median_error_px": ev["median_error_px"], "p95_error_px": ev["p95_error_px"],
            "association_precision_2px": ev["association_precision"],
            "association_precision_1px": ev["association_precision_1px"],
            "association_recall": ev["association_recall"],
            "track_bias_median_px": b["all"]["median_px"],
            "track_bias_median_px_first_camera": b["first_camera"]["median_px"],
            "track_bias_median_px_associated_camera": b["associated_camera"]["median_px"]}


def textured_sequence(dst: Path, src: Path = REPO / "sample_data" / "uav", seed: int = 7
                      ) -> Path:
    """The richly textured scene: `src`'s world, trajectory and rig (40 frame sets, 4 x 752 x
    480) with every ground, facade, roof and crate texture replaced by a photograph-like
    dead-leaves texture of the original size (2048^2 ground, 512^2 facades;
    `textures.photo_texture`), rendered with the same noise and vignetting as `mvba simulate`.
    The truth folder is `src`'s (same geometry), so `evaluate_tracks` works on it. Kept in
    `dst` (rendered once, ~25 s)."""
    done = dst / ".complete"
    if done.is_file() and done.read_text() == str(seed):
        return dst
    from mvba.io.tum import read_tum
    from mvba.synthetic import textures as tx
    from mvba.synthetic.render import Renderer, retextured
    from mvba.synthetic.stage import load_world

    world = load_world(src)
    rng = np.random.default_rng(seed)
    images = {"ground": tx.photo_texture(rng, 2048), "roof": tx.photo_texture(rng, 512),
              "crate": tx.photo_texture(rng, 256),
              "facade": [tx.photo_texture(rng, 512) for _ in range(4)]}
    rig = Rig.load(src / "truth" / "rig.yaml")
    traj = read_tum(src / "groundtruth.txt")
    renderer = Renderer(retextured(world, images), rig, noise_sigma=1.0, vignetting=0.15,
                        threads=2, seed=0)
    for name in rig.names:
        (dst / name).mkdir(parents=True, exist_ok=True)
    R, t = traj.world_from_rig_R, traj.positions
    for f in range(len(R)):
        for name, img in zip(rig.names, renderer.render((R[f].T, -R[f].T @ t[f]), frame=f)):
            cv2.imwrite(str(dst / name / f"{f:06d}.png"), img)
    renderer.close()
    for name in ("rig.yaml", "timestamps.txt", "groundtruth.txt"):
        shutil.copy(src / name, dst / name)
    shutil.copytree(src / "truth", dst / "truth", dirs_exist_ok=True)
    done.write_text(str(seed))
    return dst


def bench_memory(src: Path, lengths: list[int], threads: int, processes: int = 2
                 ) -> list[dict]:
    """Peak RSS of the stage's main process (VmHWM of /proc/self/status: its own address
    space; `ru_maxrss` is not, Linux carries the RSS peak of the process that spawned it over
    the exec, here the bench process' ~230 MB) and of its largest worker process
    (RUSAGE_CHILDREN; at least the main process' RSS when it started them, ~55 MB), taken
    before the result is loaded to count its observations (loading 1.87 M rows of 1,800 frame
    sets takes ~70 MB, which the earlier figures included). Linux only."""
    rig = Rig.load(src / "rig.yaml")
    rows = []
    for n in lengths:
        with tempfile.TemporaryDirectory() as tmp:
            seq = looped_sequence(src, rig, n, Path(tmp) / "seq")
            code = ("import json, resource, sys, time; sys.path.insert(0, %r);"
                    "from mvba.tracking import track, load_tracks;"
                    "t0 = time.perf_counter();"
                    "p = track({'threads': %d, 'processes': %d}, %r, None, %r);"
                    "dt = time.perf_counter() - t0;"
                    "st = open('/proc/self/status').read().split('VmHWM:')[1].split();"
                    "rss = int(st[0]) / 1024;"
                    "wrss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024;"
                    "n = load_tracks(p).stats['summary']['observations'];"
                    "print(json.dumps({'peak_rss_mb': rss, 'worker_peak_rss_mb': wrss, "
                    "'seconds': dt, 'observations': n}))") % (
                str(REPO), threads, processes, str(seq), str(Path(tmp) / "o"))
            r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                               check=True)
            row = json.loads(r.stdout.strip().splitlines()[-1])
            row["frame_sets"] = n
            rows.append(row)
    return rows


def print_speed(r: dict) -> None:
    print(f"{r['cameras']} cameras {r['image'][0]}x{r['image'][1]}, {r['frame_sets']} frame "
          f"sets, {r['points_per_camera']} features per camera, "
          f"{r['observations_per_frame_set']:.0f} observations per frame set, processes="
          f"{r['processes']}, threads={r['threads']}, "
          f"{r['new_associations_per_frame']:.1f} new associations per frame set")
    print(f"tracker (images in memory)   {r['tracker_fps']:7.1f} frame sets/s   (worker "
          f"processes; {r['tracker_fps_with_start']:.1f}/s with the start-up of "
          f"{r['tracker_start_seconds']:.2f} s, {r['tracker_start_cpu_seconds']:.2f} s CPU)")
    print(f"   workers: CPU {r['worker_cpu_ms_per_frame_set']} ms per frame set, waiting "
          f"for work {r['worker_waited_fraction']} of the time; main process CPU "
          f"{r['main_cpu_ms_per_frame_set']:.1f} ms per frame set")
    print(f"threaded tracker (one proc.) {r['threaded_fps']:7.1f} frame sets/s, CPU "
          f"{1e3 * r['threaded_cpu_seconds_per_frame_set']:.1f} ms per frame set; ratio to "
          f"the reference {r['threaded_over_reference']:.3f}; observations identical to the "
          f"worker processes': {r['identical_to_threaded']} ({r['observations']})")
    print(f"stage (PNG decode + write)   {r['stage_fps']:7.1f} frame sets/s   (ratio to the "
          f"tracker {r['stage_over_tracker']:.3f}; {r['stage_loop_fps']:.1f}/s without start-up "
          f"and final write; CPU per frame set: main process "
          f"{r['stage_main_cpu_ms_per_frame_set']:.1f} ms, workers "
          f"{r['stage_workers_cpu_ms_per_frame_set']:.1f} ms, start-up included; PNG decoding "
          f"alone {r['decode_cpu_ms_per_frame_set']:.1f} ms)")
    print(f"reference: bare FB-LK loop   {r['reference_lk_fps']:7.1f} frame sets/s "
          f"(before the tracker: {r['reference_lk_fps_before']:.1f})")
    print(f"ratio tracker / reference    {r['tracker_over_reference']:7.3f}   (wall clock)")
    print(f"CPU time per frame set: tracker {1e3 * r['tracker_cpu_seconds_per_frame_set']:.1f} "
          f"ms (all processes), reference {1e3 * r['reference_cpu_seconds_per_frame_set']:.1f} "
          f"ms; ratio {r['cpu_ratio']:.3f} (CPU time does not count other processes: the "
          f"steadier number on a shared machine); reference before the tracker "
          f"{1e3 * r['reference_cpu_seconds_per_frame_set_before']:.1f} ms, ratio to the mean "
          f"of both {r['cpu_ratio_bracketed']:.3f}")
    print("CPU ms per frame set by step: " + ", ".join(
        f"{k} {v:.1f}" for k, v in r["cpu_ms_per_frame_set_by_step"].items()))
    cpu_fps = 1e3 / max(max(r['worker_cpu_ms_per_frame_set']),
                        1e3 * r['tracker_cpu_seconds_per_frame_set'] / 2)
    print(f"=> on 2 idle cores at most {cpu_fps:.1f} frame sets/s (the busier worker's CPU "
          f"time per frame set, or all CPU time / 2)")
    a = r["sample_40"]
    print(f"whole process on the {a['frame_sets']} rendered frame sets: {a['process_fps']:.1f} "
          f"frame sets/s ({a['process_seconds']:.2f} s, CPU {a['process_cpu_ms_per_frame_set']:.1f}"
          f" ms per frame set, all included; {a['process_fps_cold']:.1f}/s at the first, cold "
          f"start); {a['observations_per_frame_set']:.0f} "
          f"observations per frame set")
    print(f"   accuracy: {100 * a['within_0_3px']:.1f} % within 0.3 px, "
          f"{100 * a['within_1px']:.2f} % within 1 px, median {a['median_error_px']:.3f} px, "
          f"p95 {a['p95_error_px']:.3f} px; per-track bias median "
          f"{a['track_bias_median_px']:.3f} px (first camera "
          f"{a['track_bias_median_px_first_camera']:.3f}, associated "
          f"{a['track_bias_median_px_associated_camera']:.3f}); association "
          f"precision {100 * a['association_precision_1px']:.2f} % at 1 px, "
          f"{100 * a['association_precision_2px']:.2f} % at 2 px, recall "
          f"{100 * a['association_recall']:.1f} %")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", type=Path, default=REPO / "sample_data" / "uav")
    ap.add_argument("--scene", choices=("uav", "textured", "both"), default="both",
                    help="the bundled sequence (--sequence), the richly textured one, or both")
    ap.add_argument("--textured-dir", type=Path, default=None,
                    help="folder for the rendered textured scene (kept; default: temporary)")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--memory", action="store_true", help="also peak RSS at 200 / 1800 frames")
    ap.add_argument("--cpu-only", action="store_true",
                    help="only the CPU per frame set of the tracker (one process, threads 1; "
                         "worker processes) and a digest of its rows, on --sequence")
    ap.add_argument("--code", type=Path, default=None,
                    help="import mvba from this checkout (an older commit's worktree)")
    args = ap.parse_args()
    if args.cpu_only:
        r = bench_cpu_only(args.sequence, args.frames, args.processes)
        print(f"{r['code']}: {r['frame_sets']} frame sets, one process "
              f"{r['single_process_cpu_ms_per_frame_set']:.1f} ms CPU per frame set, worker "
              f"processes {r['workers_cpu_ms_per_frame_set']:.1f} ms "
              f"({r['per_worker_cpu_ms_per_frame_set']}), {r['rows']} rows, sha256 "
              f"{r['rows_sha256']} / {r['workers_rows_sha256']}, load "
              f"{os.getloadavg()[0]:.1f}")
        print(json.dumps(r))
        return
    pycache = None
    if os.environ.pop("PYTHONDONTWRITEBYTECODE", None):
        # worker processes and the whole-process runs would compile every module at each
        # start (~1 s CPU here); a user's Python caches the byte code: so do they, elsewhere
        pycache = tempfile.TemporaryDirectory(prefix="mvba_pycache_")
        os.environ["PYTHONPYCACHEPREFIX"] = pycache.name
        print(f"(PYTHONDONTWRITEBYTECODE was set: child processes cache byte code in "
              f"{pycache.name})")
    load0 = os.getloadavg()[0]
    print(f"machine: {os.cpu_count()} cores, load average {load0:.1f} "
          f"(other processes slow both the tracker and the reference)")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        scenes = []
        if args.scene in ("uav", "both"):
            scenes.append(("uav", args.sequence))
        if args.scene in ("textured", "both"):
            scenes.append(("textured", textured_sequence(args.textured_dir or Path(tmp) / "tex")))
        for name, seq in scenes:
            print(f"--- scene {name}: {seq}")
            r = bench_speed(seq, args.frames, args.threads, args.processes)
            print_speed(r)
            r["load_average_after"] = round(os.getloadavg()[0], 2)
            results[name] = r
    if args.memory:
        for row in bench_memory(args.sequence, [200, 1800], args.threads, args.processes):
            print(f"memory: {row['frame_sets']:5d} frame sets  peak RSS "
                  f"{row['peak_rss_mb']:7.1f} MB main, {row['worker_peak_rss_mb']:7.1f} MB "
                  f"largest worker  "
                  f"({row['observations']} observations, {row['seconds']:.0f} s)")
    results["load_average_before_after"] = [round(load0, 2), round(os.getloadavg()[0], 2)]
    print(f"load average before / after: {load0:.1f} / {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} cores")
    print(json.dumps(results))


if __name__ == "__main__":
    main()
