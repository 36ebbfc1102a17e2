"""Procedural textures and a mip-mapped texture atlas sampled with the pixel footprint.

Every texture is a uint8 grey image generated deterministically from a `numpy.random.Generator`:
multi-octave (1/f^beta) noise synthesised in the Fourier domain (hence seamlessly periodic) plus
structured patterns drawn with OpenCV (slabs, stones, bricks, windows) that give trackable corners.

`MipAtlas` packs all textures and their mip levels (2x box-filtered) into one uint8 image with
wrap- or edge-padding, so that a whole frame of texture look-ups is two `cv2.remap` calls
(trilinear filtering: bilinear inside two adjacent levels, blended by the fractional level).

Texture coordinates are in level-0 texels: texel i of a row covers [i, i+1), its centre is i+0.5.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.fft

_PAD = 2  # atlas padding around every level (texels); bilinear reads at most one beyond


# ----------------------------------------------------------------------------- noise

def fbm_noise(rng: np.random.Generator, height: int, width: int, beta: float = 2.0,
              min_period: float = 2.0, max_period: float | None = None) -> np.ndarray:
    """Periodic fractal noise (power spectrum ~ 1/f^beta), zero mean, unit std, float32.

    `min_period`/`max_period` (texels) band-limit the spectrum: features smaller than
    `min_period` are suppressed (no aliasing inside the texture), larger than `max_period` too.
    Synthesised directly in the Fourier domain (random complex spectrum, one inverse FFT).
    """
    fy = np.fft.fftfreq(height).astype(np.float32)[:, None]
    fx = np.fft.rfftfreq(width).astype(np.float32)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = 1.0
    amp = f ** np.float32(-beta / 2.0)
    amp *= np.exp(-(f * np.float32(min_period / 1.5)) ** 2)       # soft low-pass
    if max_period is not None:
        amp *= 1.0 - np.exp(-(f * np.float32(max_period)) ** 2)   # soft high-pass
    amp[0, 0] = 0.0
    shape = amp.shape
    spec = (rng.standard_normal(shape, dtype=np.float32)
            + 1j * rng.standard_normal(shape, dtype=np.float32)).astype(np.complex64)
    spec *= amp
    out = scipy.fft.irfft2(spec, s=(height, width), workers=2).astype(np.float32)
    out -= out.mean()
    std = out.std()
    return out / (std if std > 0 else 1.0)


def _smoothstep(x: np.ndarray, a: float, b: float) -> np.ndarray:
    t = np.clip((x - a) / (b - a), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _to_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _fill_poly_wrapped(img: np.ndarray, pts: np.ndarray, value: float) -> None:
    """Fill polygon `pts` (K,2) float texel coords into `img` with periodic wrap-around."""
    h, w = img.shape
    lo = pts.min(axis=0)
    hi = pts.max(axis=0)
    shifts_x = [0] + ([w] if lo[0] < 0 else []) + ([-w] if hi[0] >= w else [])
    shifts_y = [0] + ([h] if lo[1] < 0 else []) + ([-h] if hi[1] >= h else [])
    for sx in shifts_x:
        for sy in shifts_y:
            p = np.rint((pts + (sx, sy)) * 16).astype(np.int32)
            cv2.fillPoly(img, [p], float(value), lineType=cv2.LINE_AA, shift=4)


def _rect_pts(cx, cy, hw, hh, ang):
    c, s = math.cos(ang), math.sin(ang)
    corners = np.array([[-hw, -hh], [hw, -hh], [hw, hh], [-hw, hh]])
    rot = np.array([[c, -s], [s, c]])
    return corners @ rot.T + (cx, cy)


# ----------------------------------------------------------------------------- textures

def ground_texture(rng: np.random.Generator, size: int, texel: float) -> np.ndarray:
    """Ground: asphalt/grass/gravel regions, paving slabs, markings, stones (periodic)."""
    m_per = 1.0 / texel                                   # texels per metre
    base = 120 + 22 * fbm_noise(rng, size, size, beta=2.2, min_period=2)
    region = fbm_noise(rng, size, size, beta=3.0, min_period=4 * m_per)
    grass = _smoothstep(region, 0.2, 0.5)
    fine = fbm_noise(rng, size, size, beta=0.8, min_period=2)
    img = base + grass * (-25 + 20 * fine) + (1 - grass) * 8 * fine
    img = img.astype(np.float32)
    # paving slabs and patches (rotated rectangles, sharp corners)
    n_slabs = int(0.25 * (size / m_per) ** 2)
    for _ in range(n_slabs):
        cx, cy = rng.uniform(0, size, 2)
        hw, hh = rng.uniform(0.15, 0.9, 2) * m_per
        ang = rng.uniform(0, math.pi)
        _fill_poly_wrapped(img, _rect_pts(cx, cy, hw, hh, ang), rng.uniform(40, 220))
    # markings: long thin bright stripes
    for _ in range(int(0.02 * (size / m_per) ** 2)):
        cx, cy = rng.uniform(0, size, 2)
        ang = rng.choice([0.0, math.pi / 2]) + rng.normal(0, 0.05)
        _fill_poly_wrapped(img, _rect_pts(cx, cy, rng.uniform(1.0, 3.0) * m_per,
                                          0.06 * m_per, ang), 235)
    # stones: small dark/bright blobs
    for _ in range(int(1.5 * (size / m_per) ** 2)):
        cx, cy = rng.uniform(0, size, 2)
        r = rng.uniform(0.03, 0.12) * m_per
        k = rng.integers(5, 8)
        a = np.sort(rng.uniform(0, 2 * math.pi, k))
        rr = r * rng.uniform(0.6, 1.2, k)
        pts = np.stack([cx + rr * np.cos(a), cy + rr * np.sin(a)], axis=1)
        _fill_poly_wrapped(img, pts, rng.choice([rng.uniform(20, 70), rng.uniform(170, 230)]))
    img += 6 * fbm_noise(rng, size, size, beta=1.0, min_period=2)
    return _to_u8(img)


def facade_texture(rng: np.random.Generator, size: int, texel: float, variant: int) -> np.ndarray:
    """Facade tile (periodic): wall with bricks or panels, a grid of windows with frames.

    The tile is `size` texels square; windows repeat every tile/2 (two bays, two storeys).
    Row 0 is the top of the tile (texture v grows downwards = -z).
    """
    m_per = 1.0 / texel
    wall = [150, 185, 120, 165][variant % 4]
    img = wall + 14 * fbm_noise(rng, size, size, beta=2.0, min_period=2)
    img = img.astype(np.float32)
    if variant % 2 == 0:                                  # bricks
        bh = max(3, int(round(0.075 * m_per)))
        bw = max(6, int(round(0.24 * m_per)))
        nrow = size // bh
        for r in range(nrow):
            y = r * bh
            img[y:y + 1, :] -= 35
            off = (bw // 2) * (r % 2)
            for x in range(off, size, bw):
                img[y:y + bh, x:x + 1] -= 30
                img[y + 1:y + bh, x + 1:x + bw] += rng.normal(0, 9)
    else:                                                 # concrete panels
        pw = size // 4
        for x in range(0, size, pw):
            img[:, x:x + 2] -= 40
        for y in range(0, size, size // 4):
            img[y:y + 2, :] -= 40
    half = size // 2
    for by in range(2):
        for bx in range(2):
            # window of a bay: about 1.3 x 1.5 m, sill ~0.9 m above the storey floor
            ww = int(rng.uniform(0.45, 0.6) * half)
            wh = int(rng.uniform(0.45, 0.55) * half)
            x0 = bx * half + (half - ww) // 2
            y0 = by * half + int(0.18 * half)
            fr = max(2, int(0.06 * m_per))
            img[y0 - fr:y0 + wh + fr, x0 - fr:x0 + ww + fr] = 225 if variant % 2 else 200
            glass = rng.uniform(25, 90) + 25 * fbm_noise(rng, wh, ww, beta=3.0,
                                                         min_period=4).astype(np.float32)
            img[y0:y0 + wh, x0:x0 + ww] = glass
            # mullions
            img[y0:y0 + wh, x0 + ww // 2 - fr // 2:x0 + ww // 2 + fr // 2 + 1] = 210
            if rng.random() < 0.5:
                img[y0 + wh // 3:y0 + wh // 3 + fr, x0:x0 + ww] = 210
            # curtain in some windows
            if rng.random() < 0.4:
                cw = int(ww * rng.uniform(0.2, 0.45))
                img[y0:y0 + wh, x0:x0 + cw] = rng.uniform(150, 230)
            img[y0 + wh + fr:y0 + wh + 3 * fr, x0 - 2 * fr:x0 + ww + 2 * fr] = 235  # sill
    return _to_u8(img)


def roof_texture(rng: np.random.Generator, size: int, texel: float) -> np.ndarray:
    """Flat roof: gravel noise, seams and a few rooftop boxes (periodic)."""
    m_per = 1.0 / texel
    img = 105 + 25 * fbm_noise(rng, size, size, beta=1.5, min_period=2)
    img = img.astype(np.float32)
    for y in range(0, size, size // 3):
        img[y:y + 3, :] = 70
    for _ in range(6):
        cx, cy = rng.uniform(0, size, 2)
        hw, hh = rng.uniform(0.3, 1.0, 2) * m_per
        _fill_poly_wrapped(img, _rect_pts(cx, cy, hw, hh, rng.uniform(0, 0.3)),
                           rng.uniform(170, 230))
    return _to_u8(img)


def crate_texture(rng: np.random.Generator, size: int, texel: float) -> np.ndarray:
    """Containers / small objects: corrugated stripes, labels, rust noise (periodic)."""
    m_per = 1.0 / texel
    img = 140 + 20 * fbm_noise(rng, size, size, beta=2.0, min_period=2)
    x = np.arange(size)
    period = size / max(1, round(size / (0.25 * m_per)))
    img += (18 * np.sin(2 * np.pi * x / period))[None, :]
    img = img.astype(np.float32)
    for _ in range(5):
        cx, cy = rng.uniform(0, size, 2)
        hw, hh = rng.uniform(0.2, 0.6, 2) * m_per
        _fill_poly_wrapped(img, _rect_pts(cx, cy, hw, hh, 0.0), rng.choice([30.0, 235.0]))
    return _to_u8(img)


def mountain_texture(rng: np.random.Generator, width: int, height: int,
                     profile_rows: np.ndarray) -> np.ndarray:
    """Far mountains: rock and snow with haze; `profile_rows[x]` = row of the ridge at column x.

    Wraps in u (azimuth); rows are heights (row 0 = top).  Rows above the ridge are never seen.
    """
    rock = fbm_noise(rng, height, width, beta=2.4, min_period=2)
    detail = fbm_noise(rng, height, width, beta=1.2, min_period=2)
    rows = np.arange(height, dtype=np.float32)[:, None]
    depth = rows - profile_rows[None, :].astype(np.float32)   # texels below the ridge
    snow = _smoothstep(-rows / height + 0.55 + 0.15 * rock, 0.0, 0.12)
    img = 95 + 30 * rock + 12 * detail
    img = img * (1 - snow) + (215 + 12 * detail) * snow
    img -= 18 * np.exp(-np.maximum(depth, 0) / 6.0)           # dark ridge line
    haze = 0.35
    img = (1 - haze) * img + haze * 200
    return _to_u8(img)


def sky_texture(rng: np.random.Generator, size: int, theta_max: float,
                cloud_cover: float) -> np.ndarray:
    """Sky at infinity in azimuthal-equidistant layout (centre = zenith, radius = theta_max).

    Brightness grows towards the horizon; clouds from thresholded fractal noise.
    """
    c = (size - 1) / 2.0
    y, x = np.mgrid[0:size, 0:size].astype(np.float32)
    r = np.hypot(x - c, y - c) / (size / 2.0)                # = theta / theta_max
    theta = r * theta_max
    base = 165 + 50 * np.clip(theta / (math.pi / 2), 0, 1.2) ** 2
    n = fbm_noise(rng, size, size, beta=3.2, min_period=6, max_period=size / 3)
    n2 = fbm_noise(rng, size, size, beta=2.0, min_period=2)
    n = n + 0.35 * n2
    thr = float(np.quantile(n, 1.0 - cloud_cover)) if cloud_cover > 0 else 1e9
    cloud = _smoothstep(n, thr, thr + 0.35)
    shade = 1.0 - 0.25 * _smoothstep(n, thr + 0.5, thr + 2.0)  # darker cores
    img = base * (1 - cloud) + 245 * shade * cloud
    return _to_u8(img)


def plain_texture(rng: np.random.Generator, size: int, level: float = 120.0) -> np.ndarray:
    """Low-contrast noise (back side of a board)."""
    return _to_u8(level + 10 * fbm_noise(rng, size, size, beta=2.0, min_period=2))


def photo_texture(rng: np.random.Generator, size: int, min_radius: float = 3.0,
                  max_radius: float | None = None, coverage: float = 4.0) -> np.ndarray:
    """A photograph-like periodic texture (size, size): the *dead-leaves* model of natural
    images (Matheron; Lee, Mumford & Huang 2001), i.e. occluding random shapes (ellipses and
    polygons) whose radii follow p(r) ~ r^-3 between `min_radius` and `max_radius` texels (a
    scale-invariant, edge- and corner-rich image at every scale, like a photograph of
    clutter), each with its own grey level and an internal shading, plus fine grain.
    `coverage`: total shape area / texture area (4 covers ~98 % of the texture)."""
    r_max = float(max_radius or size / 8)
    a, b = float(min_radius), r_max
    mean_area = math.pi * math.log(b / a) / (0.5 * (a ** -2 - b ** -2))
    n = int(coverage * size * size / mean_area)
    u = rng.uniform(0.0, 1.0, n)
    radii = (a ** -2 - u * (a ** -2 - b ** -2)) ** -0.5          # inverse CDF of r^-3
    order = np.argsort(-radii)                                   # large first: small on top
    img = np.full((size, size), 128.0, np.float32)
    for r in radii[order]:
        cx, cy = rng.uniform(0, size, 2)
        value = float(np.clip(rng.normal(128.0, 55.0), 5.0, 250.0))
        if rng.uniform() < 0.5:
            k = int(rng.integers(3, 7))
            ang = np.sort(rng.uniform(0, 2 * math.pi, k))
            rr = r * rng.uniform(0.5, 1.0, k)
            pts = np.stack([cx + rr * np.cos(ang), cy + rr * np.sin(ang)], axis=1)
        else:
            ang = rng.uniform(0, 2 * math.pi)
            t = np.linspace(0, 2 * math.pi, max(8, min(64, int(2 * r))), endpoint=False)
            e = rng.uniform(0.35, 1.0)
            x, y = r * np.cos(t), e * r * np.sin(t)
            pts = np.stack([cx + x * math.cos(ang) - y * math.sin(ang),
                            cy + x * math.sin(ang) + y * math.cos(ang)], axis=1)
        _fill_poly_wrapped(img, pts, value)
    shading = fbm_noise(rng, size, size, beta=2.5, min_period=8)
    grain = fbm_noise(rng, size, size, beta=1.0, min_period=2)
    img = img * (1.0 + 0.12 * shading) + 7.0 * grain
    return _to_u8(img)


def texture_from_image(path, size: tuple[int, int] | int) -> np.ndarray:
    """A grey uint8 texture of `size` (width, height) or (size, size) texels from an image
    file (any format OpenCV reads; colour becomes grey, 16-bit is scaled to 8 bits), resized
    with area filtering. The texture tiles periodically: a photograph's opposite edges then
    meet at a visible seam, as in a real tiled texture."""
    from mvba.errors import InputError

    w, h = (size, size) if isinstance(size, int) else size
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{path}: cannot read the texture image (expected a PNG/JPEG/... "
                         f"file OpenCV reads); pass an image file")
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2GRAY)
    if img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0)
    img = np.asarray(img, np.float32)
    return _to_u8(cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if
                             img.shape[1] >= w else cv2.INTER_CUBIC))


# ----------------------------------------------------------------------------- atlas

@dataclass
class _Tex:
    levels: list[np.ndarray]
    wrap_u: bool
    wrap_v: bool


class MipAtlas:
    """All textures with their mip levels packed into one padded uint8 atlas.

    `add(image, wrap_u, wrap_v)` returns a texture index; after `build()`,
    `sample(tex, u, v, lod)` returns float32 grey values (trilinear, footprint-filtered).
    """

    def __init__(self, max_width: int = 8192):
        self._texs: list[_Tex] = []
        self.max_width = max_width
        self.atlas: np.ndarray | None = None

    def add(self, image: np.ndarray, wrap_u: bool = True, wrap_v: bool = True) -> int:
        img = np.ascontiguousarray(image, dtype=np.uint8)
        levels = [img]
        while (levels[-1].shape[0] % 2 == 0 and levels[-1].shape[1] % 2 == 0
               and min(levels[-1].shape) >= 8):
            h, w = levels[-1].shape
            levels.append(cv2.resize(levels[-1], (w // 2, h // 2), interpolation=cv2.INTER_AREA))
        self._texs.append(_Tex(levels, wrap_u, wrap_v))
        self.atlas = None
        return len(self._texs) - 1

    def with_replaced(self, images: dict[int, np.ndarray]) -> "MipAtlas":
        """A new, built atlas with textures `images` {index: uint8 image} in place of those
        indices (same wrap modes; the other textures shared)."""
        out = MipAtlas(self.max_width)
        for ti, t in enumerate(self._texs):
            if ti in images:
                out.add(images[ti], t.wrap_u, t.wrap_v)
            else:
                out._texs.append(t)
        out.build()
        return out

    def size(self, tex: int) -> tuple[int, int]:
        """(width, height) of level 0 of texture `tex`."""
        h, w = self._texs[tex].levels[0].shape
        return w, h

    def build(self) -> None:
        rects = []
        for ti, t in enumerate(self._texs):
            for li, lev in enumerate(t.levels):
                h, w = lev.shape
                rects.append((h + 2 * _PAD, w + 2 * _PAD, ti, li))
        rects.sort(key=lambda r: (-r[0], -r[1], r[2], r[3]))
        width = max(min(self.max_width, 8192), max(r[1] for r in rects))
        x = y = shelf = 0
        pos = {}
        for h, w, ti, li in rects:
            if x + w > width:
                x, y, shelf = 0, y + shelf, 0
            pos[(ti, li)] = (x, y)
            x += w
            shelf = max(shelf, h)
        height = y + shelf
        if height > 32000 or width > 32000:
            raise ValueError("texture atlas too large for cv2.remap")
        atlas = np.zeros((height, width), np.uint8)
        nt = len(self._texs)
        nl = max(len(t.levels) for t in self._texs) + 1
        self.off_x = np.zeros((nt, nl), np.float32)
        self.off_y = np.zeros((nt, nl), np.float32)
        self.lev_w = np.ones((nt, nl), np.float32)
        self.lev_h = np.ones((nt, nl), np.float32)
        self.n_levels = np.array([len(t.levels) for t in self._texs], np.int32)
        self.wrap_u = np.array([t.wrap_u for t in self._texs])
        self.wrap_v = np.array([t.wrap_v for t in self._texs])
        for (ti, li), (px, py) in pos.items():
            t = self._texs[ti]
            lev = t.levels[li]
            h, w = lev.shape
            padded = np.pad(lev, ((_PAD, _PAD), (0, 0)), mode="wrap" if t.wrap_v else "edge")
            padded = np.pad(padded, ((0, 0), (_PAD, _PAD)), mode="wrap" if t.wrap_u else "edge")
            atlas[py:py + h + 2 * _PAD, px:px + w + 2 * _PAD] = padded
            self.off_x[ti, li] = px + _PAD
            self.off_y[ti, li] = py + _PAD
            self.lev_w[ti, li] = w
            self.lev_h[ti, li] = h
        # levels beyond a texture's last one repeat the last one
        for ti, t in enumerate(self._texs):
            last = len(t.levels) - 1
            for li in range(last + 1, nl):
                for arr in (self.off_x, self.off_y, self.lev_w, self.lev_h):
                    arr[ti, li] = arr[ti, last]
        self.atlas = atlas
        self._maxlev_f = (self.n_levels - 1).astype(np.float32)
        self._w_flat = self.lev_w.reshape(-1).copy()
        self._h_flat = self.lev_h.reshape(-1).copy()
        self._iw_flat = (1.0 / self.lev_w).reshape(-1).astype(np.float32)
        self._ih_flat = (1.0 / self.lev_h).reshape(-1).astype(np.float32)
        self._ox_flat = (self.off_x - 0.5).reshape(-1).copy()
        self._oy_flat = (self.off_y - 0.5).reshape(-1).copy()

    def sample(self, tex: np.ndarray, u: np.ndarray, v: np.ndarray,
               lod: np.ndarray) -> np.ndarray:
        """Trilinear sample of textures `tex` (N,) at level-0 texel coords (u, v), level `lod`.

        `lod` = log2(footprint in level-0 texels); values < 0 magnify (bilinear on level 0).
        Coordinates wrap with the texture period; non-wrapping textures (sky, boards,
        mountains vertically) must be addressed inside [0, size] (their padding repeats the
        edge texels, so the filter never reads a neighbour in the atlas).
        """
        if self.atlas is None:
            self.build()
        n = tex.shape[0]
        if n == 0:
            return np.zeros(0, np.float32)
        f32 = np.float32
        nl = self.off_x.shape[1]
        maxlev = np.take(self._maxlev_f, tex)
        lod = np.minimum(np.maximum(lod.astype(f32, copy=False), f32(0)), maxlev)
        l0 = np.minimum(np.floor(lod), np.maximum(maxlev - 1, 0)).astype(np.int32)
        frac = np.minimum(lod - l0, f32(1))
        scale = np.ldexp(f32(1), -l0).astype(f32, copy=False)
        base = tex * nl + l0
        cols = 1024
        rows = -(-2 * n // cols)
        fx = np.zeros(rows * cols, f32)
        fy = np.zeros(rows * cols, f32)
        for k in (0, 1):
            ti = base + k
            w = np.take(self._w_flat, ti)
            h = np.take(self._h_flat, ti)
            x = u * scale
            y = v * scale
            if k:
                x *= f32(0.5)
                y *= f32(0.5)
            x -= np.floor(x * np.take(self._iw_flat, ti)) * w
            y -= np.floor(y * np.take(self._ih_flat, ti)) * h
            x += np.take(self._ox_flat, ti)
            y += np.take(self._oy_flat, ti)
            fx[k * n:(k + 1) * n] = x
            fy[k * n:(k + 1) * n] = y
        out = cv2.remap(self.atlas, fx.reshape(rows, cols), fy.reshape(rows, cols),
                        interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        out = out.reshape(-1)
        a = out[:n].astype(f32)
        b = out[n:2 * n].astype(f32)
        b -= a
        b *= frac
        b += a
        return b
