"""The cameras' image blur, measured on the calibration boards' edges.

The tracker's blur-matched templates (`klt.blur_match`, docs/tracking.md) need the images' own
blur sigma_r: the Gaussian sigma (px) of what a pixel value integrates of the scene, lens PSF
and pixel area together, as seen when the image is sampled at its pixel centres. A board edge
between two adjacent corners is a straight edge in the world, so its image is the projection of
the great-circle arc between the two corners' rays; a pixel at signed distance d from that arc
reads ``a + b Phi((d - d0) / sigma)`` for a Gaussian blur of sigma (the edge spread function;
the slanted-edge idea of ISO 12233, here on the raw pixels, not resampled, so no interpolation
blur enters). Each usable edge (the middle of it, at most `MAX_ALONG_PX`; pixels within a band
that stays on the two squares beside it) is fitted on its own (a, b, d0, sigma; clipped pixels
left out). Where the white side is a strip (a ChArUco square's margin before its marker's black
border, an AprilGrid's gap before the next tag) the model is that strip's two edges,
``a + b (Phi(z1) - Phi(z2))``. The camera's value is the median over its accepted edges
(docs/calibration.md, "The cameras' image blur").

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
MIN_STRIP_PX = 1.5              # a ChArUco margin / AprilGrid gap narrower than this: not used
MIN_EDGES = 30                  # a camera's blur needs this many fitted edges ...
MIN_ACCEPTED_SHARE = 0.25       # ... and this share of the edges tried
MIN_CONTRAST = 20.0             # grey levels between the two squares
MIN_PIXELS = 24
CLIP_LOW, CLIP_HIGH = 2, 253    # pixel values outside are clipped: left out of the fit


@dataclass(frozen=True)
class EdgeBlur:
    """The blur of one camera measured on its board edges."""
    camera: str
    sigma_px: float | None          # median sigma over the edges (None: not measured, `reason`)
    sigma_p25_px: float | None
    sigma_p75_px: float | None
    edges: int                      # edges fitted and accepted
    edges_tried: int
    by_ray_angle: list[dict] = field(default_factory=list)   # median per ray-angle band
    reason: str = ""                # why sigma_px is None

    def to_dict(self) -> dict:
        def r(v):
            return None if v is None else round(float(v), 4)

        return {"camera": self.camera, "sigma_px": r(self.sigma_px),
                "sigma_p25_px": r(self.sigma_p25_px), "sigma_p75_px": r(self.sigma_p75_px),
                "edges": self.edges, "edges_tried": self.edges_tried,
                "by_ray_angle": self.by_ray_angle, **({"reason": self.reason}
                                                      if self.reason else {})}


def board_edges(target) -> tuple[np.ndarray, np.ndarray]:
    """The straight black/white edges between corners of a board (or `BoardSet`): pairs of
    corner ids (E, 2) and per edge, as fractions of its length (E, 4): the clear band on its
    dark side, the width of the white strip on its bright side (inf: a whole square, a
    chessboard's), and how far the black beyond that strip reaches (a ChArUco marker's or an
    AprilGrid neighbour tag's border; 0: none used)."""
    parts = getattr(target, "targets", None)
    if parts is not None:
        out, geom = [], []
        for t, off in zip(parts, target.offsets):
            e, g = board_edges(t)
            out.append(e + off)
            geom.append(g)
        return np.concatenate(out), np.concatenate(geom)
    ij = target.grid_index()
    key = {(int(i), int(j)): k for k, (i, j) in enumerate(ij)}
    pairs = [(k, key[(i + di, j + dj)]) for (i, j), k in key.items()
             for di, dj in ((1, 0), (0, 1)) if (i + di, j + dj) in key]
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    if target.type == "aprilgrid":       # a tag's own four sides; between tags is white gap
        pairs = pairs[pairs[:, 0] // 4 == pairs[:, 1] // 4]
        # a 36h11 tag: 6 data bits inside a 2-bit black border (Kalibr's print); the gap
        # (tagSpacing) up to the next tag's border
        geom = (0.2, min(0.45, target.tag_spacing), target.tag_spacing, 0.2)
    elif target.type == "charuco":       # a black square; a white square's margin around
        margin = 0.5 * (target.square_size - target.marker_size) / target.square_size
        border = target.marker_size / target.square_size / (_marker_bits(target.dictionary) + 2)
        geom = (0.45, margin, margin, border)    # its marker, whose black border follows
    else:
        geom = (0.45, 0.45, np.inf, 0.0)
    return pairs, np.tile(np.asarray(geom, float), (len(pairs), 1))


def _marker_bits(dictionary: str) -> int:
    """Data bits per side of an ArUco / AprilTag dictionary's markers (DICT_4X4_50: 4)."""
    import re

    m = re.match(r"DICT_(\d+)X\d+_", dictionary)
    if m:
        return int(m.group(1))
    tags = {"DICT_APRILTAG_16h5": 4, "DICT_APRILTAG_25h9": 5, "DICT_APRILTAG_36h10": 6,
            "DICT_APRILTAG_36h11": 6, "DICT_ARUCO_ORIGINAL": 5, "DICT_ARUCO_MIP_36h12": 6}
    return tags.get(dictionary, 4)


def edge_band(image: np.ndarray, camera, pixel_a: np.ndarray, pixel_b: np.ndarray,
              dark_half_px: float, bright_half_px: float | None = None,
              side_px: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Signed distances (P,) of the pixels near the image of the straight edge between pixels
    `pixel_a`, `pixel_b` (its middle `ARC_FRACTION`), and their values (P,): up to
    `dark_half_px` into the dark side, `bright_half_px` (None: the same) into the bright one
    (which side is which is read from the pixels within `side_px`, default the narrower
    band, of the edge; d > 0 on the bright side).

    The edge's image is the projection of the great-circle arc between the two corners' rays
    through `camera` (at most `MAX_ALONG_PX` of it); distances are measured along the arc's
    local normal (mvba pixel convention: pixel (0, 0)'s centre at 0.0)."""
    ra, rb = camera.unproject(np.stack([pixel_a, pixel_b]))
    angle = float(np.arccos(np.clip(ra @ rb, -1.0, 1.0)))
    if angle < 1e-9:
        return np.empty(0), np.empty(0)
    length = float(np.linalg.norm(pixel_b - pixel_a))
    half = min(0.5 - ARC_FRACTION[0], 0.5 * MAX_ALONG_PX / max(length, 1e-9))
    k = max(8, int(4 * half * length) + 2)
    u = np.linspace(0.5 - half, 0.5 + half, k)[:, None]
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
    near = min(dark_half_px, bright_half_px) if side_px is None else side_px
    plus, minus = (d > 0.5) & (d <= near), (d < -0.5) & (d >= -near)
    if not plus.any() or not minus.any():
        return np.empty(0), np.empty(0)
    if v[plus].mean() < v[minus].mean():
        d = -d
    keep = (d <= bright_half_px) & (d >= -dark_half_px)
    return d[keep], v[keep]


def _phi_cdf(z):
    return 0.5 * (1.0 + erf(z / np.sqrt(2.0)))


def _model(d, x):
    """Edge spread a + b (Phi(z1) - Phi(z2)) of the rows' parameters x (S, 5) = a, b, d0,
    log sigma, strip width m (z1 = (d - d0) / sigma, z2 = (d - d0 - m) / sigma)."""
    a, b, d0, sigma, m = x[:, :1], x[:, 1:2], x[:, 2:3], np.exp(x[:, 3:4]), x[:, 4:5]
    z1, z2 = (d - d0) / sigma, (d - d0 - m) / sigma
    return a + b * (_phi_cdf(z1) - _phi_cdf(z2)), z1, z2, sigma


def fit_edge_spread(d: np.ndarray, v: np.ndarray, w: np.ndarray,
                    strip_px: np.ndarray | None = None, iterations: int = 40
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit ``v = a + b (Phi((d - d0) / sigma) - Phi((d - d0 - m) / sigma))`` to every row of
    the padded (S, P) arrays `d` (signed distances, px, the bright side positive), `v`
    (values), `w` (1 for a pixel, 0 for padding) by damped Gauss-Newton, all rows at once.
    `strip_px` (S,): where finite, the bright side is a strip of about that width ending in
    black again (a ChArUco marker's margin; m is fitted from it); inf or None: a plain edge
    (m = inf). Returns sigma (S,) px, contrast b (S,), residual RMS (S,) (NaN where a fit
    failed)."""
    S = len(d)
    strip = np.full(S, np.inf) if strip_px is None else np.asarray(strip_px, float)
    has = np.isfinite(strip)
    wsum = np.maximum(w.sum(1), 1.0)
    neg = w * (d < -1.5)
    a = (neg * v).sum(1) / np.maximum(neg.sum(1), 1)
    b = np.where(w > 0, v, -np.inf).max(1) - a        # the bright side's level (a strip's peak)
    x = np.stack([a, b, np.zeros(S), np.log(np.full(S, 0.8)), np.where(has, strip, 1e6)],
                 axis=1)
    free = np.ones((S, 5))
    free[~has, 4] = 0.0                  # m stays at 1e6 (no second edge) on plain edges
    lam = np.full(S, 1e-3)

    def cost(x):
        return (w * (_model(d, x)[0] - v) ** 2).sum(1)

    c = cost(x)
    for _ in range(iterations):
        f, z1, z2, sigma = _model(d, x)
        p1, p2 = (np.exp(-0.5 * z ** 2) / np.sqrt(2 * np.pi) for z in (z1, z2))
        bb = x[:, 1:2]
        J = np.stack([np.ones_like(d), _phi_cdf(z1) - _phi_cdf(z2), bb * (p2 - p1) / sigma,
                      bb * (p2 * z2 - p1 * z1), bb * p2 / sigma], axis=2)   # (S, P, 5)
        J *= free[:, None, :]
        Jw = np.swapaxes(J * w[..., None], 1, 2)                           # (S, 5, P)
        H = Jw @ J
        g = (Jw @ (f - v)[..., None])[..., 0]
        Hd = H + lam[:, None, None] * np.eye(5) * np.diagonal(H, axis1=1, axis2=2)[:, None, :] \
            + np.eye(5) * (1e-9 + (1.0 - free))[:, None, :]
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
    strip_lost = has & ((x[:, 4] < 0.5) | (x[:, 4] > 2 * strip))     # m ran off: no strip
    bad = ~np.isfinite(sigma) | ~np.isfinite(rms) | strip_lost
    sigma[bad] = np.nan
    return sigma, x[:, 1], rms


def _fit_bands(bands: list[tuple[np.ndarray, np.ndarray]], strip_px: np.ndarray | None = None):
    n = max(len(b[0]) for b in bands)
    S = len(bands)
    d, v, w = np.zeros((S, n)), np.zeros((S, n)), np.zeros((S, n))
    for i, (di, vi) in enumerate(bands):
        d[i, :len(di)], v[i, :len(vi)], w[i, :len(di)] = di, vi, 1.0
    return fit_edge_spread(d, v, w, strip_px)


def measure_blur(read_image, det, cameras, target, max_images_per_camera: int = 40
                 ) -> list[EdgeBlur]:
    """Each camera's blur from its detected board corners.

    `read_image(c, f)` returns camera c's 8-bit grey image of frame f; `det` the `Detections`
    (corner pixels per image); `cameras` the calibrated models (list, one per camera of det);
    `target` the board (or `BoardSet`). At most `max_images_per_camera` images per camera,
    spread over its frames, are read."""
    pairs, geom = board_edges(target)
    out = []
    for c, name in enumerate(det.camera_names):
        if cameras[c] is None:
            continue
        frames = np.unique(det.frame[det.camera == c])
        if len(frames) > max_images_per_camera:
            frames = frames[np.linspace(0, len(frames) - 1, max_images_per_camera).astype(int)]
        bands, strips, limit, angle = [], [], [], []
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
            for (a, b), (fd, fb, fs, fo) in zip(pairs[idx].tolist(), geom[idx]):
                pa, pb = pix[a], pix[b]
                length = float(np.linalg.norm(pb - pa))
                dark = min(MAX_HALF_WIDTH_PX, 0.8 * fd * length)
                if np.isfinite(fs):          # a white strip, then black (a marker's border)
                    strip = fs * length
                    bright = strip + min(MAX_HALF_WIDTH_PX, 0.8 * fo * length)
                    side, usable = min(dark, 0.8 * strip), strip >= MIN_STRIP_PX
                else:
                    strip, bright = np.inf, min(MAX_HALF_WIDTH_PX, 0.8 * fb * length)
                    side, usable = min(dark, bright), min(dark, bright) >= 1.0
                if not usable or dark + min(bright, dark) < 2 * MIN_HALF_WIDTH_PX:
                    continue
                dv = edge_band(image, cameras[c], pa, pb, dark, bright, side)
                ok = (dv[1] >= CLIP_LOW) & (dv[1] <= CLIP_HIGH)
                if ok.sum() < MIN_PIXELS:
                    continue
                bands.append((dv[0][ok], dv[1][ok]))
                strips.append(strip)
                limit.append(min(dark, bright) if np.isinf(strip) else min(dark, strip))
                mid = cameras[c].unproject(0.5 * (pa + pb))
                angle.append(float(np.degrees(np.arccos(np.clip(mid[2], -1, 1)))))
        out.append(_summary(name, bands, np.asarray(strips), np.asarray(limit),
                            np.asarray(angle)))
    return out


def _summary(name: str, bands, strips: np.ndarray, limit: np.ndarray, angle: np.ndarray
             ) -> EdgeBlur:
    """The accepted fits of one camera's bands: contrast >= `MIN_CONTRAST`, residual RMS
    within 15 % of it, and 2 sigma inside the narrower clear side (`limit`, px; a strip
    edge's: its dark side or its strip). Fewer than `MIN_EDGES` accepted, or fewer than
    `MIN_ACCEPTED_SHARE` of those tried (the clear bands too narrow for this blur, so the
    edges kept would be the ones that came out sharp): not measured, with the reason."""
    if not bands:
        return EdgeBlur(name, None, None, None, 0, 0, reason="no board edge long enough")
    sigma, contrast, rms = _fit_bands(bands, strips)
    good = (np.isfinite(sigma) & (contrast >= MIN_CONTRAST) & (sigma > 0.1)
            & (2.0 * sigma <= limit) & (rms <= 0.15 * contrast))
    if good.sum() < MIN_EDGES or good.mean() < MIN_ACCEPTED_SHARE:
        return EdgeBlur(name, None, None, None, int(good.sum()), len(bands),
                        reason=f"{good.sum()} of {len(bands)} board edges fitted (at least "
                               f"{MIN_EDGES} and {MIN_ACCEPTED_SHARE:.0%} needed): the "
                               "boards' clear bands are too narrow for this blur; larger "
                               "squares or a chessboard measure it")
    s = sigma[good]
    rows = []
    for lo, hi in ((0, 30), (30, 60), (60, 90), (90, 180)):
        m = good & (angle >= lo) & (angle < hi)
        if m.sum() >= 5:
            rows.append({"ray_angle_deg": [lo, hi], "edges": int(m.sum()),
                         "sigma_px": round(float(np.median(sigma[m])), 4)})
    p25, p50, p75 = np.percentile(s, [25, 50, 75])
    return EdgeBlur(name, float(p50), float(p25), float(p75), int(good.sum()), len(bands), rows)
