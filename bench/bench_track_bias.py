"""Measurement: the tracks' systematic error against the renderer's truth by camera and track age.

Renders the `fault_clean` flight (`--frames`, `--seed`), tracks it (`mvba track`'s config,
`--set klt.template_px=15` etc. to vary it) and compares every observation with the projection
of its track's true point (`mvba.tracking.evaluate.true_points`: the first observation's ray
cast into the rendered world). Prints per camera and track age (frame sets since the track's
first row in that camera) the mean error in image x and y and its radial part (along the
direction from the principal point: positive outwards), over the observations within 1 px of
finite points. A bias that grows with the age and has one sign per camera is what a batch
cannot average out (docs/tracking.md, "Systematic track errors by age").

    $PY bench/bench_track_bias.py [--frames 40] [--seed 0] [--set klt.template_px=15] [--out DIR]
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

AGES = ((0, 0), (1, 3), (4, 8), (9, 16), (17, None))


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


if __name__ == "__main__":
    main()
