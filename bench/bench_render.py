"""Benchmark: render one 4-camera 752x480 frame set of the uav4 rig (target <= 1 s on 2 cores).

Prints the median over runs of the full `Renderer.render` call (ray rotation, casting, shading
with trilinear mip-mapped textures, edge anti-aliasing, noise) and, measured in the same run,
a reference: one plain `cv2.remap` (bilinear) of the same number of pixels (4 x 752 x 480) from
a texture of the same size as the world's atlas. The ratio renderer / reference is the
machine-independent number to compare across machines.

    .venv/bin/python bench/bench_render.py [--runs 7] [--threads 2]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mvba.synthetic.rigs import rig_preset  # noqa: E402
from mvba.synthetic.render import Renderer  # noqa: E402
from mvba.synthetic.trajectories import TrajectorySpec, make_trajectory  # noqa: E402
from mvba.synthetic.world import WorldSpec, build_world  # noqa: E402


def median_time(fn, runs: int) -> float:
    fn()                                             # warm-up (caches, thread pools)
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)

    traj = make_trajectory(TrajectorySpec(), n_frames=1800, rate_hz=14.0)
    world = build_world(WorldSpec(), seed=0, path_xy=traj.path_xy)
    rig = rig_preset("uav4")
    ren = Renderer(world, rig, noise_sigma=1.0, vignetting=0.15, supersample_edges=True,
                   threads=args.threads)
    poses = [traj.rig_from_world(k) for k in range(0, 1800, 200)]
    it = iter(range(10 ** 9))

    def render():
        ren.render(poses[next(it) % len(poses)])

    t_render = median_time(render, args.runs)
    n_valid = sum(c.n for c in ren.cams)

    # reference: one bilinear cv2.remap of 4 x 752 x 480 pixels from an atlas-sized texture
    atlas = world.atlas.atlas
    h, w = atlas.shape
    rng = np.random.default_rng(0)
    npx = 4 * 752 * 480
    yy, xx = np.divmod(np.arange(npx, dtype=np.float32), np.float32(1024))
    mx = (xx * 1.7 + rng.uniform(0, 1, npx).astype(np.float32)) % (w - 2)
    my = (yy * 0.9) % (h - 2)
    mx = mx.reshape(-1, 1024)
    my = my.reshape(-1, 1024)

    def remap():
        cv2.remap(atlas, mx, my, cv2.INTER_LINEAR)

    t_ref = median_time(remap, args.runs)
    ren.close()
    print(f"render uav4 frame set (4 x 752x480, {n_valid} valid pixels, {args.threads} threads): "
          f"median {t_render * 1e3:.0f} ms over {args.runs} runs (target <= 1000 ms)")
    print(f"reference cv2.remap of {npx} pixels: median {t_ref * 1e3:.1f} ms")
    print(f"ratio render / remap = {t_render / t_ref:.1f}")


if __name__ == "__main__":
    main()
