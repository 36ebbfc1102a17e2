"""Preview pictures of `mvba track --preview DIR`, for a person to look at.

`frame_NNNNNN.png`: every camera of the frame set in a mosaic; the eroded valid field of view in
blue, the bucketing grid faint, each feature with its tail over the look-back window. Colours:
green = detected in this frame, yellow = tracked in one camera only, any other colour = shares its
track id with a feature of a stereo partner (the same colour in both cameras).
`pair_<A>_<B>_NNNNNN.png`: the two images of a stereo pair side by side with a line joining the
two observations of associated tracks (an even subset of at most 60, to stay readable).
"""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from mvba.io.atomic import atomic_write_bytes


def _id_colours(ids: np.ndarray) -> np.ndarray:
    """A bright BGR colour per track id (deterministic hash), avoiding green and yellow."""
    if len(ids) == 0:
        return np.zeros((0, 3), int)
    h = (np.asarray(ids, np.uint64) * np.uint64(2654435761)) % np.uint64(360)
    hue = ((h.astype(np.int64) + 150) % 360) // 2          # OpenCV hue 0..179
    hsv = np.stack([hue, np.full_like(hue, 255), np.full_like(hue, 255)], -1).astype(np.uint8)
    return cv2.cvtColor(hsv[None], cv2.COLOR_HSV2BGR)[0].astype(int)


class PreviewWriter:
    """Writes preview PNGs from the tracker's current state (see the module docstring)."""

    def __init__(self, folder: Path, rig, tracker, max_lines: int = 60):
        self.max_lines = max_lines
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.rig = rig
        self.tracker = tracker

    def _contours(self, cam: int):
        cs, _ = cv2.findContours((self.tracker.masks[cam] > 0).astype(np.uint8),
                                 cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        return cs

    def _tails(self, cam: int) -> dict:
        pts: dict[int, list] = {}
        for obs in self.tracker.window:
            for i, p in zip(obs.ids[cam].tolist(), obs.pix[cam]):
                pts.setdefault(i, []).append(p)
        return pts

    def camera_image(self, t: int, cam: int, image) -> np.ndarray:
        tr = self.tracker
        H, W = tr.masks[cam].shape
        if image is None:
            out = np.zeros((H, W, 3), np.uint8)
            cv2.putText(out, "missing", (W // 3, H // 2), cv2.FONT_HERSHEY_SIMPLEX, 1.2,
                        (0, 0, 255), 2, cv2.LINE_AA)
            return out
        out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        g = tr.grids[cam]
        for k in range(1, g.cols):
            x = int(round(k * W / g.cols))
            cv2.line(out, (x, 0), (x, H - 1), (70, 70, 70), 1)
        for k in range(1, g.rows):
            y = int(round(k * H / g.rows))
            cv2.line(out, (0, y), (W - 1, y), (70, 70, 70), 1)
        cv2.drawContours(out, self._contours(cam), -1, (255, 120, 0), 1, cv2.LINE_AA)
        st = tr.state[cam]
        colours = _id_colours(st.ids)
        tails = self._tails(cam)
        for k in range(len(st)):
            p = st.pts[k]
            if st.born[k] == t:
                col = (0, 255, 0)
            elif st.assoc[k] == 0:
                col = (0, 230, 255)
            else:
                col = tuple(int(v) for v in colours[k])
            tail = tails.get(int(st.ids[k]))
            if tail and len(tail) > 1:
                poly = np.rint(np.asarray(tail) * 4).astype(np.int32).reshape(-1, 1, 2)
                cv2.polylines(out, [poly], False, col, 1, cv2.LINE_AA, shift=2)
            cv2.circle(out, (int(round(p[0] * 4)), int(round(p[1] * 4))), 8, col, 1,
                       cv2.LINE_AA, shift=2)
        n_assoc = int(np.count_nonzero(st.assoc))
        label = f"{self.rig.names[cam]}  t={t}  features {len(st)}  associated {n_assoc}"
        (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
        cv2.rectangle(out, (4, 4), (12 + tw, 12 + th), (0, 0, 0), -1)
        cv2.putText(out, label, (8, 8 + th), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
        return out

    def write(self, t: int, images: list) -> list[Path]:
        C = len(images)
        tiles = [self.camera_image(t, c, images[c]) for c in range(C)]
        H = max(x.shape[0] for x in tiles)
        W = max(x.shape[1] for x in tiles)
        cols = int(math.ceil(math.sqrt(C)))
        rows = int(math.ceil(C / cols))
        mosaic = np.zeros((rows * H, cols * W, 3), np.uint8)
        for c, tile in enumerate(tiles):
            r, q = divmod(c, cols)
            mosaic[r * H:r * H + tile.shape[0], q * W:q * W + tile.shape[1]] = tile
        written = [self._save(self.folder / f"frame_{t:06d}.png", mosaic)]
        for a, b in self.rig.stereo_pairs:
            if images[a] is None or images[b] is None:
                continue
            sa, sb = self.tracker.state[a], self.tracker.state[b]
            ta, tb = tiles[a], tiles[b]
            h = max(ta.shape[0], tb.shape[0])
            side = np.zeros((h, ta.shape[1] + tb.shape[1], 3), np.uint8)
            side[:ta.shape[0], :ta.shape[1]] = ta
            side[:tb.shape[0], ta.shape[1]:] = tb
            common, ia, ib = np.intersect1d(sa.ids, sb.ids, return_indices=True)
            if len(common) > self.max_lines:      # an even subset stays readable
                keep = np.linspace(0, len(common) - 1, self.max_lines).astype(int)
                common, ia, ib = common[keep], ia[keep], ib[keep]
            cols_ = _id_colours(common)
            for k in range(len(common)):
                pa = sa.pts[ia[k]]
                pb = sb.pts[ib[k]] + np.array([ta.shape[1], 0])
                cv2.line(side, (int(round(pa[0] * 4)), int(round(pa[1] * 4))),
                         (int(round(pb[0] * 4)), int(round(pb[1] * 4))),
                         tuple(int(v) for v in cols_[k]), 1, cv2.LINE_AA, shift=2)
            name = f"pair_{self.rig.names[a]}_{self.rig.names[b]}_{t:06d}.png"
            written.append(self._save(self.folder / name, side))
        return written

    @staticmethod
    def _save(path: Path, image: np.ndarray) -> Path:
        ok, buf = cv2.imencode(".png", image)
        if not ok:  # pragma: no cover
            raise OSError(f"cannot encode {path}")
        return atomic_write_bytes(path, buf.tobytes())
