"""Measurement: the tracks' systematic error against the renderer's truth by camera and track age.

Renders the `fault_clean` flight (`--frames`, `--seed`), tracks it (`mvba track`'s config,
`--set klt.template_px=15` etc. to vary it) and compares every observation with the projection
of its track's true point (`mvba.tracking.evaluate.true_points`: the first observation's ray
cast into the rendered world). Prints per camera and track age (frame sets since the track's
first row in that camera) the mean error in image x and y and its radial part (along the
direction from the principal point: positive outwards), over the observations within 1 px of
finite points. A bias that grows with the age and has one sign per camera is what a batch
cannot average out (docs/tracking.md, "Systematic track errors by age").
Then per stereo pair the inverse-depth error of the two cameras' rays of each (track, frame)
seen by both (triangulated in the rig frame against the true rays' depth), weighted by the
squared parallax (its information on the inverse depth): from both measured rays, from the
associated camera's alone (the born camera's ray true) and from the born camera's alone. A
non-zero weighted mean is a stereo scale bias the baselines hand to the whole trajectory
(positive: points too near; docs/tracking.md, "What sets the scale").

    $PY bench/bench_track_bias.py [--frames 40] [--seed 0] [--set klt.template_px=15] [--out DIR]
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

AGES = ((0, 0), (1, 3), (4, 8), (9, 16), (17, None))


def _ray_depth(cA: np.ndarray, a: np.ndarray, cB: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance along the rays a (N, 3) from the centres cA (N, 3) to the closest point of
    the rays b from cB (the two-ray triangulation's depth from A)."""
    w0 = cA - cB
    aa, bb, ab = (a * a).sum(1), (b * b).sum(1), (a * b).sum(1)
    d, e = (a * w0).sum(1), (b * w0).sum(1)
    return (ab * e - bb * d) / (aa * bb - ab ** 2)


def stereo_depth_bias(tr, tp, rig, ok: np.ndarray) -> list[dict]:
    """Per stereo pair: (track, frame) rows seen by both cameras (`ok` rows only), the median
    true depth, and the parallax^2-weighted mean inverse-depth error (relative) from both
    measured rays / the associated camera's alone / the born camera's alone."""
    R = np.stack([c.cam_from_rig.rotation_matrix for c in rig.cameras])
    t = np.stack([np.asarray(c.cam_from_rig.translation, float) for c in rig.cameras])
    centre = -np.einsum("cji,cj->ci", R, t)                       # camera centres, rig frame
    meas = np.einsum("nji,nj->ni", R[tr.camera], tr.ray.astype(float))
    true = np.einsum("nji,nj->ni", R[tr.camera], tp.cam_point)
    true /= np.linalg.norm(true, axis=1, keepdims=True)
    # the born camera: that of the row whose ray defines the track's true point
    born = tr.camera[tp.first][np.searchsorted(tp.track_ids, tr.track_id)]
    F = int(tr.frame.max()) + 1
    key = (tr.track_id * F + tr.frame) * 64 + tr.camera
    rows = np.flatnonzero(ok)
    ks = np.argsort(key[rows])
    skey = key[rows][ks]
    out = []
    for ca, cb in rig.stereo_pairs:
        A = rows[(tr.camera[rows] == born[rows]) & np.isin(tr.camera[rows], (ca, cb))]
        other = np.where(tr.camera[A] == ca, cb, ca)
        want = (tr.track_id[A] * F + tr.frame[A]) * 64 + other
        pos = np.clip(np.searchsorted(skey, want), 0, len(skey) - 1)
        hit = skey[pos] == want
        A, Bj = A[hit], rows[ks[pos[hit]]]
        cA, cB = centre[tr.camera[A]], centre[tr.camera[Bj]]
        depth = _ray_depth(cA, true[A], cB, true[Bj])
        base = cB - cA
        blen = np.linalg.norm(base, axis=1)
        parallax = blen * np.linalg.norm(np.cross(true[A], base / blen[:, None]), axis=1) / depth
        row = {"pair": (rig.cameras[ca].name, rig.cameras[cb].name), "n": len(A),
               "depth_median_m": float(np.median(depth)) if len(A) else float("nan")}
        for name, a, b in (("both", meas[A], meas[Bj]), ("associated", true[A], meas[Bj]),
                           ("born", meas[A], true[Bj])):
            e = depth / _ray_depth(cA, a, cB, b) - 1.0            # inverse-depth error
            use = np.isfinite(e) & (np.abs(e) < 0.5)
            w = parallax[use] ** 2
            row[name] = float(np.sum(w * e[use]) / np.sum(w)) if w.sum() > 0 else float("nan")
        out.append(row)
    return out


def main() -> None:
    from _common import add_set_option, set_overrides
    from mvba.config import override
    from mvba.rig import Rig
    from mvba.synthetic import load_simulate_config, simulate
    from mvba.tracking import TrackConfig, track
    from mvba.tracking.evaluate import true_projections
    from mvba.tracking.store import load_tracks

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    add_set_option(ap, "klt.template_px=15")
    ap.add_argument("--out", type=Path, default=None, help="folder (default: temporary)")
    a = ap.parse_args()
    changes = set_overrides(a.set)
    with tempfile.TemporaryDirectory() as tmp:
        root = a.out or Path(tmp)
        seq = root / "seq"
        if not (seq / "rig.yaml").exists():
            simulate(override(load_simulate_config("fault_clean"),
                              {"seed": a.seed, "frames": a.frames}), seq)
        tdir = root / ("tracks_" + "_".join(a.set).replace("=", "-") if a.set else "tracks")
        if not (tdir / "tracks.npz").exists():
            track(override(TrackConfig(), changes), seq, seq / "rig.yaml", tdir)
        tr = load_tracks(tdir)
        rig = Rig.load(seq / "rig.yaml")
        tp = true_projections(tr, seq, rig)
        Xo, valid = tp.obs_points, tp.valid
        err = tr.pixel - tp.pixel
        key = tr.track_id * 64 + tr.camera
        o = np.lexsort((tr.frame, key))
        start = np.r_[True, key[o][1:] != key[o][:-1]]
        first = np.maximum.accumulate(np.where(start, np.arange(len(o)), 0))
        age = np.empty(len(o), np.int64)
        age[o] = tr.frame[o] - tr.frame[o][first]
        ok = valid & (np.linalg.norm(err, axis=1) < 1.0) & (Xo[:, 3] > 1e-9)
        print(f"fault_clean, {a.frames} frame sets, seed {a.seed}, track config changes "
              f"{changes or 'none'}; mean error (px) x / y / radial (+ outwards), n")
        for c, rc in enumerate(rig.cameras):
            pp = np.asarray(rc.camera.params[2:4], float)
            cells = []
            for lo, hi in AGES:
                m = ok & (tr.camera == c) & (age >= lo) & (age <= (hi if hi is not None
                                                                     else age.max()))
                u = tr.pixel[m] - pp
                u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-9)
                rad = np.sum(err[m] * u, axis=1)
                cells.append(f"{lo}-{hi if hi is not None else ''}: {err[m, 0].mean():+.4f} "
                             f"{err[m, 1].mean():+.4f} {rad.mean():+.4f} ({m.sum()})")
            print(f"  {rc.name}  " + " | ".join(cells))
        print("stereo inverse-depth error, parallax^2-weighted mean (+: too near), from the rays "
              "of: both cameras / the associated camera / the born camera")
        for r in stereo_depth_bias(tr, tp, rig, ok):
            print(f"  {r['pair'][0]}-{r['pair'][1]}: {r['both']:+.3%} / {r['associated']:+.3%} / "
                  f"{r['born']:+.3%}  ({r['n']} (track, frame) rows, depth median "
                  f"{r['depth_median_m']:.1f} m)")


if __name__ == "__main__":
    main()
