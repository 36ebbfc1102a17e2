"""Measurement: the perturbed backward pair on rendered fault_clean flights of any length (issue 12)

The user's path, as `tests/test_compare_ceres.py::perturbed_flight` but with `--frames` frame
sets and noise/world `--seed`: `simulate` (fault_clean) -> `track` -> `reconstruct` with the
true rig -> rig.yaml's cam2/cam3 rotated by 0.05 deg and shifted by 2 mm, with sigma blocks that
admit it (`mvba.synthetic.faults.misaligned_rig`, as that test) -> `compare_batch` (default
CompareConfig, `reference: false`). Prints one JSON line: per backward camera the rotation
error (deg, total and per axis of log(R_est R_true^T)), translation error (mm), sigma_post,
sigma_ratio, determined, and whether every component is within 3 sigma_post; the stages'
times.

`--diagnose V1,V2,...` then runs compare-batch (no mvba batch, no plots) on variants of the
same workspace: `tracks_prior` (the default again), `tracks_none` (`rig_prior: none`: the
data's own minimum), `exact_prior`, `exact_none` (every track row replaced by the projection
of its true point -- mvba.tracking.evaluate.true_points, the first observation's ray cast
into the rendered world -- and reconstructed again); `V:key=val;key=val` adds Ceres options;
`pixels` prints the tracks' errors against those projections per camera: mean (px), RMS, and
their part along the true image motion (`lag_k`: error = k x flow, least squares).
docs/compare_batch.md 6f' has the numbers.

    .venv/bin/python bench/bench_perturbed_pair.py --frames 240 --seed 1 [--out DIR]
        [--diagnose tracks_none,exact_prior]
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mvba.compare import CompareConfig, compare_batch  # noqa: E402
from mvba.config import override  # noqa: E402
from mvba.geometry.rotation import so3_log  # noqa: E402
from mvba.model import SparseModel  # noqa: E402
from mvba.reconstruction import ReconstructConfig, reconstruct  # noqa: E402
from mvba.rig import Rig  # noqa: E402
from mvba.synthetic import load_simulate_config, simulate  # noqa: E402
from mvba.tracking import TrackConfig, track  # noqa: E402

PAIR = ("cam2", "cam3")
NAMES = ("rx", "ry", "rz", "tx", "ty", "tz")


def pair_errors(comp: dict, ws: Path, true_rig: Rig) -> dict:
    """Per backward camera: errors against the truth and the batch's report of them."""
    cb = comp["solutions"]["ceres_batch"]
    refined = SparseModel.load(ws / "batch_ceres").rig
    out = {}
    for name in PAIR:
        c = true_rig.index(name)
        est, tru = refined.cameras[c].cam_from_rig, true_rig.cameras[c].cam_from_rig
        axes = np.degrees(so3_log(est.rotation_matrix @ tru.rotation_matrix.T))
        dt = np.asarray(est.translation) - np.asarray(tru.translation)
        mine = {e["param"]: e for e in cb["self_calibration"]["parameters"]
                if e["camera"] == name and e["group"] == "cam_from_rig"}
        sp = np.array([mine[p]["sigma_post"] for p in NAMES])
        err = np.r_[np.radians(axes), dt]
        rot = float(np.degrees(est.angle_to(tru)))
        out[name] = {
            "rot_deg": rot, "rot_axes_deg": axes.round(4).tolist(),
            "trans_mm": float(1e3 * np.linalg.norm(dt)),
            "trans_axes_mm": (1e3 * dt).round(2).tolist(),
            "sigma_post_rot_deg": np.degrees(sp[:3]).round(4).tolist(),
            "sigma_post_trans_mm": (1e3 * sp[3:]).round(2).tolist(),
            "ratio": [None if mine[p]["sigma_ratio"] is None else round(mine[p]["sigma_ratio"], 3)
                      for p in NAMES],
            "determined": [mine[p]["determined"] for p in NAMES],
            "within_3sigma": bool(np.all(np.abs(err) < 3 * sp)
                                  and np.radians(rot) < 3 * np.linalg.norm(sp[:3]))}
    return out


def exact_tracks(root: Path, seq: Path, true_rig: Rig) -> Path:
    """root/rec_exact: the tracks replaced by the projections of their true points, and
    reconstructed."""
    from mvba.tracking.evaluate import true_projections
    from mvba.tracking.store import load_tracks

    if (root / "rec_exact" / "model.npz").exists():
        return root / "rec_exact"
    tr = load_tracks(root / "tracks")
    tp = true_projections(tr, seq, true_rig)
    pix, valid, Xc = tp.pixel, tp.valid, tp.cam_point
    tr.pixel[valid] = pix[valid].astype(np.float32)
    tr.ray[valid] = (Xc / np.linalg.norm(Xc, axis=1, keepdims=True))[valid].astype(np.float32)
    (root / "tracks_exact").mkdir(exist_ok=True)
    tr.select(np.flatnonzero(valid)).sorted().save(root / "tracks_exact" / "tracks.npz")
    return reconstruct(ReconstructConfig(), root / "tracks_exact", seq / "rig.yaml",
                       root / "rec_exact", groundtruth=seq / "groundtruth.txt")


def pixel_errors(root: Path, seq: Path, true_rig: Rig) -> dict:
    """Per camera: the tracks' errors against the projections of their true points (rows < 2 px
    off, not a track's first row), their mean, RMS, and the least-squares k of error = k x the
    true image motion since the previous frame set (a lag of the tracker)."""
    from mvba.tracking.evaluate import project_points, true_projections
    from mvba.tracking.store import load_tracks

    tr = load_tracks(root / "tracks")
    tp = true_projections(tr, seq, true_rig)
    pix, valid, first = tp.pixel, tp.valid, tp.first
    pix0, valid0, _ = project_points(tp.obs_points, np.maximum(tr.frame - 1, 0), tr.camera,
                                     true_rig, tp.world_from_rig_R, tp.world_from_rig_t)
    e, flow = tr.pixel - pix, pix - pix0
    ok = valid & valid0 & (tr.frame > 0) & (np.linalg.norm(e, axis=1) < 2)
    ok[first] = False
    out = {}
    for c, rc in enumerate(true_rig.cameras):
        m = ok & (tr.camera == c)
        out[rc.name] = {"n": int(m.sum()), "mean_px": e[m].mean(0).round(4).tolist(),
                        "rms_px": round(float(np.sqrt((e[m] ** 2).sum(1).mean())), 3),
                        "median_flow_px": round(float(np.median(np.linalg.norm(flow[m],
                                                                                axis=1))), 2),
                        "lag_k": round(float((e[m] * flow[m]).sum() / (flow[m] ** 2).sum()), 4)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temp dir)")
    ap.add_argument("--diagnose", default="", help="comma-separated variants (module docstring)")
    a = ap.parse_args()
    if a.out is None:
        import tempfile
        a.out = Path(tempfile.mkdtemp(prefix="perturbed_pair_"))
    from mvba.synthetic.faults import misaligned_rig

    root = a.out
    t, t0 = {}, time.time()
    seq = simulate(override(load_simulate_config("fault_clean"),
                            {"seed": a.seed, "frames": a.frames}), root / "seq")
    t["simulate"], t0 = time.time() - t0, time.time()
    if not (root / "tracks" / "tracks.npz").exists():
        track(TrackConfig(), seq, seq / "rig.yaml", root / "tracks")
    t["track"], t0 = time.time() - t0, time.time()
    if not (root / "rec" / "model.npz").exists():
        reconstruct(ReconstructConfig(), root / "tracks", seq / "rig.yaml", root / "rec",
                    groundtruth=seq / "groundtruth.txt")
    t["reconstruct"], t0 = time.time() - t0, time.time()
    true_rig = Rig.load(seq / "rig.yaml")
    off = misaligned_rig(true_rig, PAIR, 0.05, 2e-3)
    work = root / "rec_off"
    if work.exists():
        shutil.rmtree(work)
    shutil.copytree(root / "rec", work)
    off.save(work / "rig.yaml")
    cfg = CompareConfig()
    cfg.reference = False
    comp = json.loads(compare_batch(cfg, work, sequence_dir=seq).read_text())
    t["compare"] = time.time() - t0
    cb = comp["solutions"]["ceres_batch"]
    out = {"seed": a.seed, "frames": a.frames,
           "keyframes": comp["solutions"]["incremental"].get("keyframes"),
           "status": cb["status"], "termination": cb.get("termination"),
           "times": {k: round(v, 1) for k, v in t.items()}, **pair_errors(comp, work, true_rig)}
    out["all_within_3sigma"] = all(out[n]["within_3sigma"] for n in PAIR)
    print(json.dumps(out), flush=True)

    for v in filter(None, a.diagnose.split(",")):
        if v == "pixels":
            print(json.dumps({"variant": v, **pixel_errors(root, seq, true_rig)}), flush=True)
            continue
        base, _, extra = v.partition(":")
        src = exact_tracks(root, seq, true_rig) if base.startswith("exact") else root / "rec"
        ceres = {"rig_prior": "none"} if base.endswith("none") else {}
        for kv in filter(None, extra.split(";")):
            k, val = kv.split("=")
            ceres[k] = float(val) if val[0].isdigit() else val
        ws = root / ("ws_" + "".join(ch if ch.isalnum() else "_" for ch in v))
        if ws.exists():
            shutil.rmtree(ws)
        shutil.copytree(src, ws)
        off.save(ws / "rig.yaml")
        cfg = override(CompareConfig(), {"reference": False, "mvba_batch": False,
                                         "plots": False, "ceres": ceres})
        t0 = time.time()
        comp = json.loads(compare_batch(cfg, ws, sequence_dir=seq).read_text())
        print(json.dumps({"variant": v, "s": round(time.time() - t0, 1),
                          **pair_errors(comp, ws, true_rig)}), flush=True)


if __name__ == "__main__":
    main()
