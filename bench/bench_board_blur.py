"""Measurement: the image blur of mvba's rendered calibration boards, as drawn and shifted.

Renders the sample calibration room (`configs/simulate/sample_calib.yaml`, frame sets 0, 3,
..., 21) with the board textures as drawn (squares on whole power-of-two texel blocks: exact
at every mip level) or rolled by `--shift` texels (edges off the levels' texel grids), and
fits the edge spread of the board edges seen (`mvba.calibration.blur.measure_blur`, at the
true corner pixels), optionally through a Gaussian lens PSF (`--psf`,
`render.psf_sigma_px`). Shows that the renderer's blur depends on where an edge falls on the
mip-map's texel grid, i.e. that the boards' 0.33 px is not the blur of its flights' textures
(docs/calibration.md, "The cameras' image blur").

    $PY bench/bench_board_blur.py [--shift 0|1|3] [--psf 1.0]
"""
from __future__ import annotations

import argparse
import copy
from types import SimpleNamespace

import numpy as np

from mvba.calibration.blur import measure_blur
from mvba.calibration.multiboard import with_extra_targets
from mvba.calibration.target import load_target
from mvba.synthetic.calibration import corner_truth
from mvba.synthetic.render import Renderer
from mvba.synthetic.stage import _scene, load_simulate_config, resolve_config_path

TRUTH = "sample_data/calib/truth"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shift", type=int, default=0, help="texels the board textures are rolled by")
    ap.add_argument("--psf", type=float, default=0.0, help="render.psf_sigma_px (px)")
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
                        anisotropy=cfg.render.anisotropy, psf_sigma_px=args.psf)
    target = with_extra_targets(load_target(f"{TRUTH}/target.yaml"),
                                [f"{TRUTH}/target_board{k}.yaml" for k in (1, 2, 3)])
    frames = list(range(0, len(sc.traj), 3))
    images, camera, frame, corner, pixel = {}, [], [], [], []
    for i, f in enumerate(frames):
        R_wr, t_wr = sc.traj.R[f], sc.traj.t[f]
        world_f = sc.posed(f)
        for c, img in enumerate(renderer.render((R_wr.T, -R_wr.T @ t_wr), frame=f,
                                                world=world_f)):
            images[c, i] = img
        truth = [corner_truth(world_f, sc.rig, R_wr, t_wr, j) for j in range(len(world_f.boards))]
        px = np.concatenate([p for p, _ in truth], axis=1)
        seen = np.concatenate([v for _, v in truth], axis=1)
        for c in range(len(sc.rig)):
            ids = np.flatnonzero(seen[c])
            camera += [c] * len(ids)
            frame += [i] * len(ids)
            corner += ids.tolist()
            pixel.append(px[c, ids])
    det = SimpleNamespace(camera_names=sc.rig.names, camera=np.array(camera),
                          frame=np.array(frame), corner_id=np.array(corner),
                          pixel=np.concatenate(pixel))
    result = measure_blur(lambda c, i: images[c, i], det, [rc.camera for rc in sc.rig.cameras],
                          target)
    print(f"board textures rolled by {args.shift} texels, lens PSF {args.psf} px; edge spread "
          "sigma per camera (px), at the true corners, as mvba calibrate measures it")
    for r in result:
        if r.sigma_px is None:
            print(f"  {r.camera}: not measured ({r.reason})")
            continue
        print(f"  {r.camera}: median {r.sigma_px:.3f} (quartiles {r.sigma_p25_px:.3f}-"
              f"{r.sigma_p75_px:.3f}), {r.edges} of {r.edges_tried} edges")


if __name__ == "__main__":
    main()
