"""The cameras' image blur, measured on the calibration boards' edges.

The tracker's blur-matched templates (`klt.blur_match`, docs/tracking.md) need the images' own
blur sigma_r: the Gaussian sigma (px) of what a pixel value integrates of the scene, lens PSF
and pixel area together, as seen when the image is sampled at its pixel centres. A board edge
between two adjacent corners is a straight edge in the world, so its image is the projection of
the great-circle arc between the two corners' rays; a pixel at signed distance d from that arc
reads ``a + b Phi((d - d0) / sigma)`` for a Gaussian blur of sigma (the edge spread function;
the slanted-edge idea of ISO 12233, here on the raw pixels, not resampled, so no interpolation
blur enters). Each usable edge (its middle 60 %, pixels within a band that stays on the two
squares beside it) is fitted on its own (a, b, d0, sigma; clipped pixels left out) and the
camera's value is the median over its edges.

Cost: O(pixels in the edge bands), one batched Gauss-Newton for all edges of a camera.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.special import erf

__all__ = ["EdgeBlur", "board_edges", "edge_band", "fit_edge_spread", "measure_blur"]

ARC_FRACTION = (0.2, 0.8)       # the part of an edge between its corners that is used
MAX_ALONG_PX = 24.0             # ... and at most this long (px, about its middle)
MAX_EDGES_PER_IMAGE = 40        # edges fitted per image (spread over the board)
MAX_HALF_WIDTH_PX = 5.0         # band half width (pixels either side of the edge)
MIN_HALF_WIDTH_PX = 2.5         # narrower bands (small squares) are not fitted
MIN_CONTRAST = 20.0             # grey levels between the two squares
MIN_PIXELS = 24
CLIP_LOW, CLIP_HIGH = 2, 253    # pixel values outside are clipped: left out of the fit


@dataclass(frozen=True)
class EdgeBlur:
    """The blur of one camera measured on its board edges."""
    camera: str
    sigma_px: float | None          # median sigma over the edges (None: no usable edge)
    sigma_p25_px: float | None
    sigma_p75_px: float | None
    edges: int                      # edges fitted and accepted
    edges_tried: int
    by_ray_angle: list[dict] = field(default_factory=list)   # median per ray-angle band

    def to_dict(self) -> dict:
        r = (lambda v: None if v is None else round(float(v), 4))
        return {"camera": self.camera, "sigma_px": r(self.sigma_px),
                "sigma_p25_px": r(self.sigma_p25_px), "sigma_p75_px": r(self.sigma_p75_px),
                "edges": self.edges, "edges_tried": self.edges_tried,
                "by_ray_angle": self.by_ray_angle}


def board_edges(target) -> tuple[np.ndarray, np.ndarray]:
    """The straight black/white edges between corners of a board (or `BoardSet`): pairs of
    corner ids (E, 2) and, per edge, the clear band on its dark and on its bright side (E, 2)
    as fractions of its length (how far the two squares reach before other ink: a
    chessboard's next edge, a ChArUco marker's margin, an AprilGrid tag's border and gap)."""
    parts = getattr(target, "targets", None)
    if parts is not None:
        out, clear = [], []
        for t, off in zip(parts, target.offsets):
            e, c = board_edges(t)
            out.append(e + off)
            clear.append(c)
        return np.concatenate(out), np.concatenate(clear)
    ij = target.grid_index()
    key = {(int(i), int(j)): k for k, (i, j) in enumerate(ij)}
    pairs = [(k, key[(i + di, j + dj)]) for (i, j), k in key.items()
             for di, dj in ((1, 0), (0, 1)) if (i + di, j + dj) in key]
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    if target.type == "aprilgrid":       # a tag's own four sides; between tags is white gap
        same_tag = pairs[:, 0] // 4 == pairs[:, 1] // 4
        pairs = pairs[same_tag]
        frac = (0.2, min(0.45, target.tag_spacing))   # a tag's 2-bit border of 10; the gap
    elif target.type == "charuco":                      # black square; white square's margin
        frac = (0.45, 0.5 * (target.square_size - target.marker_size) / target.square_size)
    else:
        frac = (0.45, 0.45)
    return pairs, np.tile(np.asarray(frac, float), (len(pairs), 1))


def edge_band(image: np.ndarray, camera, pixel_a: np.ndarray, pixel_b: np.ndarray,
              dark_half_px: float, bright_half_px: float | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Signed distances (P,) of the pixels near the image of the straight edge between pixels
    `pixel_a`, `pixel_b` (its middle `ARC_FRACTION`), and their values (P,): up to
    `dark_half_px` into the dark side, `bright_half_px` (None: the same) into the bright one
    (which side is which is read from the pixels next to the edge).

    The edge's image is the projection of the great-circle arc between the two corners' rays
    through `camera` (at most `MAX_ALONG_PX` of it); distances are measured along the arc's
    local normal (mvba pixel convention: pixel (0, 0)'s centre at 0.0)."""
    ra, rb = camera.unproject(np.stack([pixel_a, pixel_b]))
    angle = float(np.arccos(np.clip(ra @ rb, -1.0, 1.0)))
    length = float(np.linalg.norm(pixel_b - pixel_a))
    half = min(0.5 - ARC_FRACTION[0], 0.5 * MAX_ALONG_PX / max(length, 1e-9))
    k = max(8, int(4 * half * length) + 2)
    u = np.linspace(0.5 - half, 0.5 + half, k)[:, None]
    if angle < 1e-9:
        return np.empty(0), np.empty(0)
    rays = (np.sin((1 - u) * angle) * ra + np.sin(u * angle) * rb) / np.sin(angle)
    p, ok = camera.project(rays)
    if not ok.all() or not np.isfinite(p).all():
        return np.empty(0), np.empty(0)
    chord = p[-1] - p[0]
    c = chord / np.linalg.norm(chord)
    s_k = (p - p[0]) @ c
    if np.any(np.diff(s_k) <= 0):
        return np.empty(0), np.empty(0)
    tangent = np.gradient(p, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    bright_half_px = dark_half_px if bright_half_px is None else bright_half_px
    half_width_px = max(dark_half_px, bright_half_px)
    h, w = image.shape
    lo = np.floor(p.min(0) - half_width_px).astype(int)
    hi = np.ceil(p.max(0) + half_width_px).astype(int)
    lo, hi = np.maximum(lo, 0), np.minimum(hi, [w - 1, h - 1])
    if np.any(hi < lo):
        return np.empty(0), np.empty(0)
    ys, xs = np.mgrid[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
    x = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    s = (x - p[0]) @ c
    inside = (s >= s_k[0]) & (s <= s_k[-1])
    x, s = x[inside], s[inside]
    at = np.stack([np.interp(s, s_k, p[:, 0]), np.interp(s, s_k, p[:, 1])], axis=1)
    n = np.stack([np.interp(s, s_k, normal[:, 0]), np.interp(s, s_k, normal[:, 1])], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = np.einsum("pi,pi->p", x - at, n)
    xi = x.astype(int)
    v = image[xi[:, 1], xi[:, 0]].astype(np.float64)
    near = min(dark_half_px, bright_half_px)
    plus, minus = (d > 0.5) & (d <= near), (d < -0.5) & (d >= -near)
    if not plus.any() or not minus.any():
        return np.empty(0), np.empty(0)
    plus_bright = v[plus].mean() > v[minus].mean()
    hi_d = bright_half_px if plus_bright else dark_half_px
    lo_d = dark_half_px if plus_bright else bright_half_px
    keep = (d <= hi_d) & (d >= -lo_d)
    return d[keep], v[keep]


def _esf(d, a, b, d0, sigma):
    z = (d - d0) / sigma
    return a + b * 0.5 * (1.0 + erf(z / np.sqrt(2.0))), z


def fit_edge_spread(d: np.ndarray, v: np.ndarray, w: np.ndarray, iterations: int = 30
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit ``v = a + b Phi((d - d0) / sigma)`` to every row of the padded (S, P) arrays `d`
    (signed distances, px), `v` (values), `w` (1 for a pixel, 0 for padding) by damped
    Gauss-Newton, all rows at once. Returns sigma (S,) px, contrast b (S,), residual RMS (S,)
    (NaN where a fit failed)."""
    S = len(d)
    wsum = np.maximum(w.sum(1), 1.0)
    neg, pos = w * (d < -1.5), w * (d > 1.5)
    a = (neg * v).sum(1) / np.maximum(neg.sum(1), 1)
    b = (pos * v).sum(1) / np.maximum(pos.sum(1), 1) - a
    x = np.stack([a, b, np.zeros(S), np.log(np.full(S, 0.8))], axis=1)
    lam = np.full(S, 1e-3)

    def cost(x):
        f, _ = _esf(d, x[:, :1], x[:, 1:2], x[:, 2:3], np.exp(x[:, 3:4]))
        return (w * (f - v) ** 2).sum(1)

    c = cost(x)
    for _ in range(iterations):
        sigma = np.exp(x[:, 3:4])
        f, z = _esf(d, x[:, :1], x[:, 1:2], x[:, 2:3], sigma)
        phi = np.exp(-0.5 * z ** 2) / np.sqrt(2 * np.pi)
        J = np.stack([np.ones_like(d), 0.5 * (1 + erf(z / np.sqrt(2))),
                      -x[:, 1:2] * phi / sigma, -x[:, 1:2] * phi * z], axis=2)   # (S, P, 4)
        Jw = np.swapaxes(J * w[..., None], 1, 2)                             # (S, 4, P)
        H = Jw @ J
        g = (Jw @ (f - v)[..., None])[..., 0]
        Hd = H + lam[:, None, None] * (np.eye(4) * np.diagonal(H, axis1=1, axis2=2)[:, None, :]
                                       + 1e-9 * np.eye(4))
        try:
            step = -np.linalg.solve(Hd, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            break
        step[:, 3] = np.clip(step[:, 3], -0.7, 0.7)
        xn = x + step
        cn = cost(xn)
        better = cn < c
        x[better], c[better] = xn[better], cn[better]
        lam = np.where(better, lam * 0.3, lam * 10.0)
        if np.all(np.abs(step[:, 3]) < 1e-6):
            break
    sigma = np.exp(x[:, 3])
    rms = np.sqrt(c / wsum)
    bad = ~np.isfinite(sigma) | ~np.isfinite(rms)
    sigma[bad] = np.nan
    return sigma, x[:, 1], rms


def _fit_bands(bands: list[tuple[np.ndarray, np.ndarray]]):
    n = max(len(b[0]) for b in bands)
    S = len(bands)
    d, v, w = np.zeros((S, n)), np.zeros((S, n)), np.zeros((S, n))
    for i, (di, vi) in enumerate(bands):
        d[i, :len(di)], v[i, :len(vi)], w[i, :len(di)] = di, vi, 1.0
    return fit_edge_spread(d, v, w)


def measure_blur(read_image, det, cameras, target, max_images_per_camera: int = 40
                 ) -> list[EdgeBlur]:
    """Each camera's blur from its detected board corners.

    `read_image(c, f)` returns camera c's 8-bit grey image of frame f; `det` the `Detections`
    (corner pixels per image); `cameras` the calibrated models (list, one per camera of det);
    `target` the board (or `BoardSet`). At most `max_images_per_camera` images per camera,
    spread over its frames, are read."""
    pairs, clear = board_edges(target)
    out = []
    for c, name in enumerate(det.camera_names):
        if cameras[c] is None:
            continue
        frames = np.unique(det.frame[det.camera == c])
        if len(frames) > max_images_per_camera:
            frames = frames[np.linspace(0, len(frames) - 1, max_images_per_camera).astype(int)]
        bands, angle = [], []
        for f in frames:
            sel = (det.camera == c) & (det.frame == f)
            pix = dict(zip(det.corner_id[sel].tolist(), det.pixel[sel]))
            have = np.array([a in pix and b in pix for a, b in pairs.tolist()], bool)
            if not have.any():
                continue
            image = read_image(c, int(f))
            idx = np.flatnonzero(have)
            if len(idx) > MAX_EDGES_PER_IMAGE:
                idx = idx[np.linspace(0, len(idx) - 1, MAX_EDGES_PER_IMAGE).astype(int)]
            for (a, b), frac in zip(pairs[idx].tolist(), clear[idx]):
                pa, pb = pix[a], pix[b]
                length = float(np.linalg.norm(pb - pa))
                dark, bright = np.minimum(MAX_HALF_WIDTH_PX, 0.8 * frac * length)
                if dark + bright < 2 * MIN_HALF_WIDTH_PX or min(dark, bright) < 1.0:
                    continue
                dv = edge_band(image, cameras[c], pa, pb, dark, bright)
                ok = (dv[1] >= CLIP_LOW) & (dv[1] <= CLIP_HIGH)
                if ok.sum() < MIN_PIXELS:
                    continue
                bands.append((dv[0][ok], dv[1][ok]))
                mid = cameras[c].unproject(0.5 * (pa + pb))
                angle.append(float(np.degrees(np.arccos(np.clip(mid[2], -1, 1)))))
        out.append(_summary(name, bands, np.asarray(angle)))
    return out


def _summary(name: str, bands, angle: np.ndarray) -> EdgeBlur:
    if not bands:
        return EdgeBlur(name, None, None, None, 0, 0)
    sigma, contrast, rms = _fit_bands(bands)
    half = np.array([min(-b[0].min(), b[0].max()) for b in bands])
    good = (np.isfinite(sigma) & (np.abs(contrast) >= MIN_CONTRAST) & (sigma > 0.1)
            & (2.0 * sigma <= half) & (rms <= 0.15 * np.abs(contrast)))
    if not good.any():
        return EdgeBlur(name, None, None, None, 0, len(bands))
    s = sigma[good]
    rows = []
    for lo, hi in ((0, 30), (30, 60), (60, 90), (90, 180)):
        m = good & (angle >= lo) & (angle < hi)
        if m.sum() >= 5:
            rows.append({"ray_angle_deg": [lo, hi], "edges": int(m.sum()),
                         "sigma_px": round(float(np.median(sigma[m])), 4)})
    p25, p50, p75 = np.percentile(s, [25, 50, 75])
    return EdgeBlur(name, float(p50), float(p25), float(p75), int(good.sum()), len(bands), rows)
