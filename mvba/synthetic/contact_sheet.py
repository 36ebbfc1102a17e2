"""Contact sheet: the views of one frame set side by side, labelled (docs/images/contact_sheet.png).

Regenerate the README image (frame set 300 of configs/simulate/uav4_paper.yaml)::

    .venv/bin/python -m mvba.synthetic.contact_sheet docs/images/contact_sheet.png
"""
from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from mvba.io.atomic import atomic_write_bytes


def contact_sheet(images: list[np.ndarray], labels: list[str], cols: int = 2) -> np.ndarray:
    """Tile grey images (same size) into a grid with a label in each corner."""
    h, w = images[0].shape
    rows = -(-len(images) // cols)
    sheet = np.full((rows * h + (rows - 1) * 4, cols * w + (cols - 1) * 4), 60, np.uint8)
    for i, (img, lab) in enumerate(zip(images, labels)):
        r, c = divmod(i, cols)
        y, x = r * (h + 4), c * (w + 4)
        tile = img.copy()
        cv2.putText(tile, lab, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, 255, 2, cv2.LINE_AA)
        sheet[y:y + h, x:x + w] = tile
    return sheet


def corner_counts(images: list[np.ndarray], masks: list[np.ndarray]) -> list[int]:
    """Shi-Tomasi corners per image (cv2.goodFeaturesToTrack, quality 0.01, min distance 7)."""
    out = []
    for img, m in zip(images, masks):
        m8 = cv2.erode(m.astype(np.uint8), np.ones((7, 7), np.uint8))
        pts = cv2.goodFeaturesToTrack(img, maxCorners=5000, qualityLevel=0.01, minDistance=7,
                                      mask=m8)
        out.append(0 if pts is None else len(pts))
    return out


def render_sheet(config: str = "uav4_paper", frame: int = 300):
    """(sheet, images, rig) of frame set `frame` of a simulate config."""
    from mvba.config import override
    from mvba.synthetic.render import Renderer
    from mvba.synthetic.stage import build_scene, load_simulate_config

    cfg = load_simulate_config(config)
    cfg = override(cfg, {"frames": max(cfg.frames, frame + 1)})
    rig, traj, world, _ = build_scene(cfg)
    r = cfg.render
    ren = Renderer(world, rig, noise_sigma=r.noise_sigma, vignetting=r.vignetting,
                   supersample_edges=r.supersample_edges, anisotropy=r.anisotropy,
                   supersample=r.supersample, psf_sigma_px=r.psf_sigma_px,
                   threads=r.threads, seed=cfg.seed)
    try:
        images = ren.render(traj.rig_from_world(frame), frame=frame)
    finally:
        ren.close()
    labels = [f"{c.name} ({'forward' if i < 2 else 'backward'})"
              for i, c in enumerate(rig.cameras)] if len(rig) == 4 else rig.names
    return contact_sheet(images, labels), images, rig


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0]) if argv else Path("docs/images/contact_sheet.png")
    sheet, images, rig = render_sheet()
    ok, buf = cv2.imencode(".png", sheet, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    atomic_write_bytes(out, buf.tobytes())
    counts = corner_counts(images, [c.camera.valid_mask() for c in rig.cameras])
    sys.stdout.write(f"wrote {out}; Shi-Tomasi corners per view: "
                     f"{dict(zip(rig.names, counts))}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
