"""Measurement: the image blur of mvba's rendered calibration boards, as drawn and shifted.

Renders the sample calibration room (`configs/simulate/sample_calib.yaml`, frame sets 0, 3,
..., 21) with the board textures as drawn (squares on whole power-of-two texel blocks: exact
at every mip level) or rolled by `--shift` texels (edges off the levels' texel grids), and
fits the edge spread of every board edge seen (`mvba.calibration.blur`, at the true corner
pixels). Shows that the renderer's blur depends on where an edge falls on the mip-map's texel
grid, i.e. that the boards' 0.32 px is not the blur of its flights' textures
(docs/calibration.md, "The cameras' image blur").

    $PY bench/bench_board_blur.py [--shift 0|1|3]
"""
from __future__ import annotations

import argparse
import copy

import numpy as np

from mvba.calibration.blur import MAX_HALF_WIDTH_PX, board_edges, edge_band, fit_edge_spread
from mvba.calibration.multiboard import with_extra_targets
from mvba.calibration.target import load_target
from mvba.synthetic.calibration import corner_truth
from mvba.synthetic.render import Renderer
from mvba.synthetic.stage import _scene, load_simulate_config, resolve_config_path

TRUTH = "sample_data/calib/truth"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shift", type=int, default=0, help="texels the board textures are rolled by")
    args = ap.parse_args()
    cfg = load_simulate_config(resolve_config_path("sample_calib"))
    sc = _scene(cfg)
    if args.shift:
        world = copy.copy(sc.world)
        world.atlas = sc.world.atlas.with_replaced({
            sc.world.tex["board"][j]: np.roll(b.image, (args.shift, args.shift), (0, 1))
            for j, b in enumerate(sc.world.boards)})
        sc.world = world
    renderer = Renderer(sc.world, sc.rig, noise_sigma=cfg.render.noise_sigma,
                        anisotropy=cfg.render.anisotropy)
    target = with_extra_targets(load_target(f"{TRUTH}/target.yaml"),
                                [f"{TRUTH}/target_board{k}.yaml" for k in (1, 2, 3)])
    pairs, clear = board_edges(target)
    bands = {c: [] for c in range(len(sc.rig))}
    for f in range(0, len(sc.traj), 3):
        R_wr, t_wr = sc.traj.R[f], sc.traj.t[f]
        world_f = sc.posed(f)
        images = renderer.render((R_wr.T, -R_wr.T @ t_wr), frame=f, world=world_f)
        truth = [corner_truth(world_f, sc.rig, R_wr, t_wr, j) for j in range(len(world_f.boards))]
        px = np.concatenate([p for p, _ in truth], axis=1)
        seen = np.concatenate([v for _, v in truth], axis=1)
        for c, rc in enumerate(sc.rig.cameras):
            for (a, b), frac in zip(pairs, clear):
                if not (seen[c, a] and seen[c, b]):
                    continue
                dark, bright = np.minimum(MAX_HALF_WIDTH_PX,
                                          0.8 * frac * np.linalg.norm(px[c, b] - px[c, a]))
                if dark + bright < 5 or min(dark, bright) < 1:
                    continue
                d, v = edge_band(images[c], rc.camera, px[c, a], px[c, b], dark, bright)
                ok = (v >= 2) & (v <= 253)
                if ok.sum() >= 24:
                    bands[c].append((d[ok], v[ok]))
    print(f"board textures rolled by {args.shift} texels; edge spread sigma per camera (px)")
    for c, rc in enumerate(sc.rig.cameras):
        n = max(len(d) for d, _ in bands[c])
        D, V, W = (np.zeros((len(bands[c]), n)) for _ in range(3))
        for i, (d, v) in enumerate(bands[c]):
            D[i, :len(d)], V[i, :len(d)], W[i, :len(d)] = d, v, 1.0
        s, k, rms = fit_edge_spread(D, V, W)
        good = np.isfinite(s) & (np.abs(k) > 20) & (rms < 0.15 * np.abs(k))
        p25, p50, p75 = np.percentile(s[good], [25, 50, 75])
        print(f"  {rc.name}: median {p50:.3f} (quartiles {p25:.3f}-{p75:.3f}), {good.sum()} edges")


if __name__ == "__main__":
    main()
