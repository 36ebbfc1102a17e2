"""Per-camera primitives: field-of-view masks, bucketed Shi-Tomasi detection, KLT with FB check."""
from __future__ import annotations

import functools
import math
import threading
from dataclasses import dataclass

import cv2
import numpy as np


def fov_mask(camera, erosion_px: int) -> np.ndarray:
    """(H, W) uint8 mask (255 = usable): the model's valid field of view, eroded by `erosion_px`
    (and kept `erosion_px` away from the image border) so that KLT windows and NCC patches stay
    inside the image circle."""
    valid = np.asarray(camera.valid_mask(), bool).astype(np.uint8) * 255
    if erosion_px > 0:
        k = 2 * erosion_px + 1
        valid = cv2.erode(valid, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)),
                          borderType=cv2.BORDER_CONSTANT, borderValue=0)
        valid[:erosion_px] = 0
        valid[-erosion_px:] = 0
        valid[:, :erosion_px] = 0
        valid[:, -erosion_px:] = 0
    return valid


@dataclass
class Grid:
    """Bucketing grid over the image: `cols` x `rows` cells."""
    width: int
    height: int
    cols: int
    rows: int

    @property
    def n(self) -> int:
        return self.cols * self.rows

    def cell_of(self, pts: np.ndarray) -> np.ndarray:
        """Cell index (row-major) of pixels (N, 2)."""
        cx = np.clip((pts[:, 0] + 0.5) * self.cols / self.width, 0, self.cols - 1).astype(np.int64)
        cy = np.clip((pts[:, 1] + 0.5) * self.rows / self.height, 0, self.rows - 1).astype(np.int64)
        return cy * self.cols + cx

    def cell_box(self, i: int) -> tuple[int, int, int, int]:
        """(x0, y0, x1, y1) pixel bounds of cell i (x1, y1 exclusive)."""
        cy, cx = divmod(i, self.cols)
        x0 = int(round(cx * self.width / self.cols))
        x1 = int(round((cx + 1) * self.width / self.cols))
        y0 = int(round(cy * self.height / self.rows))
        y1 = int(round((cy + 1) * self.height / self.rows))
        return x0, y0, x1, y1

    def usable_cells(self, mask: np.ndarray, min_fraction: float = 0.25) -> np.ndarray:
        """(n,) bool: cells of which at least `min_fraction` is inside `mask`."""
        out = np.zeros(self.n, bool)
        m = mask > 0
        for i in range(self.n):
            x0, y0, x1, y1 = self.cell_box(i)
            out[i] = m[y0:y1, x0:x1].mean() >= min_fraction if (x1 > x0 and y1 > y0) else False
        return out


def feature_budget(width: int, height: int, cfg) -> int:
    """Features a camera keeps at most: `cfg.max_features`, or when 0 the larger of one per
    `PIXELS_PER_FEATURE` pixels and 1.25 x the grid's capacity (cells x `max_per_cell`: room
    for the features the stereo association adds); 360 for 752 x 480 and smaller images."""
    if cfg.max_features > 0:
        return int(cfg.max_features)
    cells = int(cfg.grid[0]) * int(cfg.grid[1])
    return max(int(math.ceil(1.25 * cells * cfg.max_per_cell)),
               int(width * height) // PIXELS_PER_FEATURE)


#: image pixels per feature of the default feature budget (`detect.max_features: 0`)
PIXELS_PER_FEATURE = 1000


def block_discs(mask: np.ndarray, pts: np.ndarray, radius: int) -> None:
    """Zero `mask` (H, W) uint8 in place within `radius` px of the points (N, 2) inside the
    image: one dilation of the points' pixels by the disc `cv2.circle` draws (the same pixels
    as one filled circle per point, at a cost independent of N)."""
    H, W = mask.shape
    if not len(pts):
        return
    xy = np.rint(pts).astype(np.int64)
    inside = (xy[:, 0] >= 0) & (xy[:, 0] < W) & (xy[:, 1] >= 0) & (xy[:, 1] < H)
    if not inside.any():
        return
    seeds = np.zeros((H, W), np.uint8)
    seeds[xy[inside, 1], xy[inside, 0]] = 255
    disc = np.zeros((2 * radius + 1,) * 2, np.uint8)     # the disc cv2.circle draws
    cv2.circle(disc, (radius, radius), radius, 1, -1)
    # the dilated seeds are 0 or 255: AND with their complement zeroes exactly the discs
    # (4x cheaper than a boolean-mask assignment over the whole image)
    cv2.bitwise_and(mask, cv2.bitwise_not(cv2.dilate(seeds, disc)), dst=mask)


def detect_bucketed(image: np.ndarray, mask: np.ndarray, existing: np.ndarray, grid: Grid,
                    cfg, budget: int | None = None) -> np.ndarray:
    """New Shi-Tomasi corners (K, 2) float32 filling under-populated grid cells.

    Existing features (N, 2) block a disc of `min_distance_px` and count toward their cell's cap
    of `max_per_cell`; cells already full are masked out before detection. Corners are taken in
    order of corner strength, at most the remaining capacity of each cell and, with `budget`,
    at most `budget - N` in all (the strongest).
    """
    counts = np.bincount(grid.cell_of(existing), minlength=grid.n) if len(existing) else \
        np.zeros(grid.n, np.int64)
    need = np.maximum(cfg.max_per_cell - counts, 0)
    room = int(need.sum()) if budget is None else min(int(need.sum()), budget - len(existing))
    if room <= 0:
        return np.zeros((0, 2), np.float32)
    m = mask.copy()
    for i in np.flatnonzero(need == 0):
        x0, y0, x1, y1 = grid.cell_box(int(i))
        m[y0:y1, x0:x1] = 0
    block_discs(m, existing, max(1, int(round(cfg.min_distance_px))))
    if not m.any():
        return np.zeros((0, 2), np.float32)
    # only the bounding box of the allowed pixels (plus the corner operator's reach) is
    # searched: the same corners as on the whole image, at the cost of the open cells only
    x, y, w, h = cv2.boundingRect(m)
    pad = cfg.block_size // 2 + 2
    x0, y0 = max(x - pad, 0), max(y - pad, 0)
    x1, y1 = min(x + w + pad, m.shape[1]), min(y + h + pad, m.shape[0])
    corners = cv2.goodFeaturesToTrack(np.ascontiguousarray(image[y0:y1, x0:x1]), maxCorners=0,
                                      qualityLevel=cfg.quality_level,
                                      minDistance=cfg.min_distance_px,
                                      mask=np.ascontiguousarray(m[y0:y1, x0:x1]),
                                      blockSize=cfg.block_size)
    if corners is None or len(corners) == 0:
        return np.zeros((0, 2), np.float32)
    corners = corners.reshape(-1, 2).astype(np.float32) + np.float32([x0, y0])
    cell = grid.cell_of(corners)
    order = np.argsort(cell, kind="stable")      # stable: strength order kept inside each cell
    cs = cell[order]
    first = np.searchsorted(cs, cs, side="left")
    rank = np.arange(len(cs)) - first
    keep = np.sort(order[rank < need[cs]])[:room]    # corners come strongest first
    return corners[keep]


#: forward motion (px) below which the backward pass needs only 2 pyramid levels
BACKWARD_SHORT_PX = 8.0


def klt_forward_backward(prev: np.ndarray, cur: np.ndarray, pts: np.ndarray, cfg
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Track pts (N, 2) from `prev` to `cur` and back.

    Returns (new points (N, 2) float32, status (N,) bool from both LK passes, forward-backward
    error (N,) px; inf where a pass failed).
    """
    n = len(pts)
    if n == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool), np.zeros(0)
    p0 = np.ascontiguousarray(pts, np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.max_iterations, cfg.epsilon)
    win = (cfg.window_px, cfg.window_px)
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, winSize=win, maxLevel=cfg.levels,
                                          criteria=crit, minEigThreshold=cfg.min_eigenvalue)
    # backward from p1 itself (no initial guess at p0: that would bias the check to pass).
    # Points that moved less than BACKWARD_SHORT_PX forward go back through a 2-level pyramid
    # (its capture range, ~15 px for an 11 px window, covers the way back); the rest through
    # all levels. Fewer levels can only lose a wrong way back, never invent one.
    pb = np.empty_like(p1)
    st2 = np.zeros((n, 1), np.uint8)
    moved = np.linalg.norm(p1.reshape(-1, 2) - pts, axis=1)
    short = (st1.ravel() == 1) & (moved < BACKWARD_SHORT_PX)
    for sel, levels in ((short, min(1, cfg.levels)), (~short, cfg.levels)):
        if sel.any():
            q, s, _ = cv2.calcOpticalFlowPyrLK(cur, prev, np.ascontiguousarray(p1[sel]), None,
                                               winSize=win, maxLevel=levels, criteria=crit,
                                               minEigThreshold=cfg.min_eigenvalue)
            pb[sel], st2[sel] = q, s
    p1 = p1.reshape(-1, 2)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & np.all(np.isfinite(p1), axis=1)
    fb = np.linalg.norm(pb.reshape(-1, 2) - pts, axis=1)
    fb = np.where(ok & np.isfinite(fb), fb, np.inf)
    return p1, ok, fb


def in_mask(mask: np.ndarray, pix: np.ndarray) -> np.ndarray:
    """mask (H, W) looked up at the nearest pixel of pix (..., 2); False outside or for NaN."""
    H, W = mask.shape
    x = pix[..., 0]
    y = pix[..., 1]
    fin = np.isfinite(x) & np.isfinite(y)
    xi = np.where(fin, np.rint(x), -1).astype(np.int64)
    yi = np.where(fin, np.rint(y), -1).astype(np.int64)
    inside = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
    out = np.zeros(x.shape, bool)
    out[inside] = mask[yi[inside], xi[inside]] > 0
    return out


# ---------------------------------------------------------------------------------------------
# drift-free refinement: inverse-compositional affine Lucas-Kanade against the birth template
@functools.lru_cache(maxsize=16)
def template_offsets(patch_px: int) -> np.ndarray:
    """(K, 2) offsets (x, y) of a square template centred on 0 (float64; one read-only array
    per size, made once)."""
    r = patch_px // 2
    g = np.arange(-r, r + 1, dtype=np.float64)
    xx, yy = np.meshgrid(g, g)
    offs = np.stack([xx.ravel(), yy.ravel()], axis=1)
    offs.setflags(write=False)
    return offs


def _sample_maps(image: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """Bilinear samples (float32, same shape) of a float32 image at float32 maps mx, my (m, K)."""
    from mvba.tracking.association import _sample_maps as sample_maps

    return sample_maps(image, mx, my)


def _normalised_rows(I: np.ndarray) -> np.ndarray:
    """Patches I (M, K) made zero-mean with unit RMS per row, in place (the photometric gain
    and bias the template alignments remove); returns I."""
    I -= I.mean(axis=1, keepdims=True)
    I /= np.maximum(np.sqrt((I * I).mean(axis=1, keepdims=True)), 1e-6)
    return I


def template_weights(offs: np.ndarray, sigma: float) -> np.ndarray | None:
    """(K,) Gaussian weights of the template pixels (None for sigma <= 0: uniform)."""
    if sigma <= 0:
        return None
    return np.exp(-0.5 * (offs ** 2).sum(axis=1) / sigma ** 2)


def make_templates(image: np.ndarray, pts: np.ndarray, offs: np.ndarray, damping: float = 1e-3,
                   weights: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Templates of features pts (M, 2) in float32 `image`, for `refine_affine`.

    Returns (normalised template (M, K), its gradient (M, K, 2), the Gauss-Newton update
    operator G = H^-1 SD^T (M, 6, K) of the affine parameters (constant for a template in the
    inverse-compositional scheme), template standard deviation (M,) in grey levels).
    """
    mx = (pts[:, :1].astype(np.float64) + offs[:, 0]).astype(np.float32)    # (M, K) maps
    my = (pts[:, 1:].astype(np.float64) + offs[:, 1]).astype(np.float32)
    T = _sample_maps(image, mx, my).astype(np.float64)
    h = np.float32(0.5)
    gx = (_sample_maps(image, mx + h, my) - _sample_maps(image, mx - h, my)).astype(np.float64)
    gy = (_sample_maps(image, mx, my + h) - _sample_maps(image, mx, my - h)).astype(np.float64)
    mean = T.mean(axis=1, keepdims=True)
    std = np.maximum(T.std(axis=1, keepdims=True), 1e-3)
    Tn = (T - mean) / std
    grad = np.stack([gx, gy], -1) / std[..., None]
    G = _gn_operator(_steepest_descent(grad, offs), weights, damping)
    return (Tn.astype(np.float32), grad.astype(np.float32), G.astype(np.float32),
            std[:, 0].astype(np.float32))


def _gn_operator(SD: np.ndarray, weights: np.ndarray | None, damping: float) -> np.ndarray:
    """(M, P, K) Gauss-Newton operator H^-1 SD^T W of steepest-descent images SD (M, K, P),
    damped by `damping` times the mean curvature (the affine parameters' scales are alike)."""
    P = SD.shape[2]
    SDw = SD if weights is None else SD * weights[None, :, None]
    H = np.swapaxes(SDw, 1, 2) @ SD
    H += damping * np.eye(P) * np.trace(H, axis1=1, axis2=2)[:, None, None] / P \
        + 1e-9 * np.eye(P)
    return np.linalg.inv(H) @ np.swapaxes(SDw, 1, 2)       # 3x faster than solve with K RHS


# ---------------------------------------------------------------------------------------------
# resolution-matched templates (`klt.blur_match`)
#
# The template is sampled once, the current patch at every refinement through bilinear
# interpolation (which blurs: at a uniform sub-pixel phase by a variance of 1/6 px^2 per axis)
# and at the scale s of the warp (a receding feature is sampled coarser, s < 1). Aligning a
# sharper patch to a blurrier one moves the estimate of an asymmetric texture's corner (a window
# sill, a brick row) by a few hundredths of a pixel, one sign per texture orientation, growing
# with the scale change (docs/tracking.md, "Blur-matched templates"). So each feature keeps its
# raw first patch, and before a refinement the template is blurred, or the current image is,
# until both have the same blur in template pixels:
#     template:  sigma_r^2 + v_T + sigma_t^2
#     current:   (sigma_r^2 + 1/6 + sigma_c^2) / s^2
# (sigma_r the image's own blur, `klt.image_blur_px`; v_T the template's own interpolation
# variance, from its sub-pixel phase); one of sigma_t, sigma_c is 0.

#: raw first patch: the template plus this many pixels on every side for the blur kernel
RAW_MARGIN = 4
#: template blur is rebuilt when its sigma changes by this step (px)
TEMPLATE_SIGMA_STEP = 0.05
#: the current image is blurred at multiples of this sigma (px)
IMAGE_SIGMA_STEP = 0.2
#: bilinear interpolation's mean variance per axis at a uniform sub-pixel phase (px^2)
INTERPOLATION_VARIANCE = 1.0 / 6.0


def raw_patches(image: np.ndarray, pts: np.ndarray, patch_px: int) -> np.ndarray:
    """(M, S, S) float32 samples of `image` on the integer grid around pts (M, 2),
    S = patch_px + 2 RAW_MARGIN (the template's grid and a margin)."""
    r = patch_px // 2 + RAW_MARGIN
    g = np.arange(-r, r + 1, dtype=np.float64)
    mx = (pts[:, :1].astype(np.float64) + np.tile(g, len(g))[None]).astype(np.float32)
    my = (pts[:, 1:].astype(np.float64) + np.repeat(g, len(g))[None]).astype(np.float32)
    S = len(g)
    return _sample_maps(image, mx, my).reshape(len(pts), S, S)


def phase_variance(pts: np.ndarray) -> np.ndarray:
    """(M,) bilinear interpolation variance (px^2, mean of x and y) of samples at pts' sub-pixel
    phase: f (1 - f) per axis (0 at whole pixels, 1/4 half-way)."""
    f = np.asarray(pts, np.float64) - np.floor(pts)
    return np.mean(f * (1 - f), axis=1)


def match_sigmas(scale2: np.ndarray, template_var: np.ndarray, image_blur: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(template sigma, current-image sigma) (M,) px that give both patches the same blur
    (module notes above); scale2 (M,): the warp's area scale s^2 (current px^2 per template
    px^2), template_var (M,) its own interpolation variance."""
    r2 = image_blur ** 2
    s2 = np.maximum(np.asarray(scale2, np.float64), 1e-6)
    need = (r2 + INTERPOLATION_VARIANCE) / s2 - r2 - template_var      # template's missing var
    return np.sqrt(np.maximum(need, 0.0)), np.sqrt(np.maximum(-need * s2, 0.0))


_THREAD = threading.local()


def level_buffers() -> list:
    """This thread's kept images for `blurred_levels` (one list per thread, shared by the
    tracker's refinement and the association's sub-pixel step, which never hold their levels at
    the same time)."""
    b = getattr(_THREAD, "levels", None)
    if b is None:
        b = _THREAD.levels = []
    return b


def blurred_levels(image: np.ndarray, sigma: np.ndarray, buffers: list | None = None
                   ) -> tuple[list, np.ndarray]:
    """`image` blurred at the multiples of IMAGE_SIGMA_STEP nearest to sigma (M,) px: (list of
    images by level, None where no feature needs it; level 0 = `image` itself), level (M,).

    With `buffers` (a list kept by the caller, grown here) level L is written into
    buffers[L - 1] (valid until the next call with the same list): a fresh image-sized array per
    level and call cost more than the blur itself (its pages are faulted in anew every time:
    4 levels of 752 x 480 float32 3.9 ms with new arrays, 0.9 ms into kept ones)."""
    level = np.rint(np.asarray(sigma, np.float64) / IMAGE_SIGMA_STEP).astype(np.int64)
    top = int(level.max()) if len(level) else 0
    images = [image] + [None] * top
    for L in range(1, top + 1):
        if not (level == L).any():
            continue
        if buffers is None:
            images[L] = cv2.GaussianBlur(image, (0, 0), L * IMAGE_SIGMA_STEP)
            continue
        buffers.extend([None] * (L - len(buffers)))
        out = buffers[L - 1]
        if out is None or out.shape != image.shape or out.dtype != image.dtype:
            out = buffers[L - 1] = np.empty_like(image)
        images[L] = cv2.GaussianBlur(image, (0, 0), L * IMAGE_SIGMA_STEP, dst=out)
    return images, level


def quantised_sigma(sigma: np.ndarray) -> np.ndarray:
    """Template blur sigma (M,) rounded to TEMPLATE_SIGMA_STEP (float32), so that templates are
    rebuilt only when their blur changes by a step."""
    return (np.round(np.asarray(sigma) / TEMPLATE_SIGMA_STEP) * TEMPLATE_SIGMA_STEP
            ).astype(np.float32)


def _blur_matrices(sigma: np.ndarray, n_in: int, n_out: int) -> np.ndarray:
    """(M, n_out, n_in) 1-D Gaussian blur of sigma (M,) from n_in samples to the centred
    n_out (normalised rows; sigma ~ 0 picks the sample). The sigmas are quantised
    (`quantised_sigma`): each distinct value's matrix is made once (`_blur_matrix`)."""
    u, inv = np.unique(np.asarray(sigma, np.float64), return_inverse=True)
    return np.stack([_blur_matrix(float(v), n_in, n_out) for v in u])[inv.reshape(-1)]


@functools.lru_cache(maxsize=256)
def _blur_matrix(sigma: float, n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) matrix of `_blur_matrices` for one sigma (read-only, cached)."""
    i = np.arange(n_out)[:, None] - n_out // 2
    j = np.arange(n_in)[None, :] - n_in // 2
    s = max(sigma, 1e-3)
    k = np.exp(-0.5 * ((i - j) / s) ** 2)
    k = k / k.sum(axis=1, keepdims=True)
    k.setflags(write=False)
    return k


def templates_from_raw(raw: np.ndarray, sigma: np.ndarray, offs: np.ndarray,
                       weights: np.ndarray | None = None, damping: float = 1e-3,
                       tg: np.ndarray | None = None, J: np.ndarray | None = None,
                       projective: bool = True):
    """Templates (as `make_templates`, or `make_tangent_templates` given its tangent
    coordinates tg (M, K, 2) and d pixel / d g J (M, K, 2, 2)) from raw patches (M, S, S)
    blurred by sigma (M,) px. Returns (normalised template (M, K), pixel gradient (M, K, 2),
    G (M, P, K)); `projective` as in `make_tangent_templates`."""
    S = raw.shape[1]
    r = int(offs[:, 0].max())
    n = 2 * r + 3                                   # the template and one pixel around it
    Kb = _blur_matrices(sigma, S, n)
    b = Kb @ raw.astype(np.float64) @ np.swapaxes(Kb, 1, 2)            # (M, n, n) [y, x]
    xi = (offs[:, 0] + r + 1).astype(np.int64)
    yi = (offs[:, 1] + r + 1).astype(np.int64)
    T = b[:, yi, xi]
    gx = 0.5 * (b[:, yi, xi + 1] - b[:, yi, xi - 1])    # = the +-0.5 px bilinear difference
    gy = 0.5 * (b[:, yi + 1, xi] - b[:, yi - 1, xi])
    mean = T.mean(axis=1, keepdims=True)
    std = np.maximum(T.std(axis=1, keepdims=True), 1e-3)
    grad = np.stack([gx, gy], -1) / std[..., None]
    if tg is None:
        G = _gn_operator(_steepest_descent(grad, offs), weights, damping)
    else:
        G = _tangent_operator(grad, tg, J, weights, damping, projective)
    return ((T - mean) / std).astype(np.float32), grad.astype(np.float32), G.astype(np.float32)


def _steepest_descent(grad: np.ndarray, offs: np.ndarray) -> np.ndarray:
    """(M, K, 6) d I / d p of the affine parameters [a11-1, a21, a12, a22-1, tx, ty]."""
    out = np.empty(grad.shape[:-1] + (6,), grad.dtype)
    x, y = offs[:, 0], offs[:, 1]
    out[..., 0] = grad[..., 0] * x
    out[..., 1] = grad[..., 1] * x
    out[..., 2] = grad[..., 0] * y
    out[..., 3] = grad[..., 1] * y
    out[..., 4:6] = grad
    return out


def refine_affine(image: np.ndarray, c: np.ndarray, A: np.ndarray, tmpl: np.ndarray,
                  G: np.ndarray, offs: np.ndarray, iterations: int = 4,
                  return_residual: bool = False):
    """Align templates to `image`: warp x -> c + A x (template offsets x), inverse compositional.

    c (M, 2) start centres (e.g. the frame-to-frame KLT result), A (M, 2, 2) start affine part,
    tmpl / G from `make_templates`.
    Returns refined (c, A, NCC between the warped image patch and the template) and with
    `return_residual` also the final residual (M, K) of the normalised patches.
    Photometric gain and bias are removed by normalising each warped patch.
    """
    c, A, ncc, residual = refine_affine_levels([image], np.zeros(len(c), np.int64), c, A,
                                               tmpl, G, offs, iterations)
    return (c, A, ncc, residual) if return_residual else (c, A, ncc)


def singular_values_2x2(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(largest, smallest) singular values of matrices a (N, 2, 2), in closed form."""
    ss = (a * a).sum(axis=(1, 2))                                # s1^2 + s2^2
    det = a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0]      # +- s1 s2
    root = np.sqrt(np.maximum(ss * ss - 4.0 * det * det, 0.0))
    return np.sqrt(0.5 * (ss + root)), np.sqrt(np.maximum(0.5 * (ss - root), 0.0))


def quadrant_masks(offs: np.ndarray) -> np.ndarray:
    """(4, K) bool: the template's quadrants (each includes its half of the centre lines)."""
    x, y = offs[:, 0], offs[:, 1]
    return np.stack([(x <= 0) & (y <= 0), (x >= 0) & (y <= 0), (x <= 0) & (y >= 0),
                     (x >= 0) & (y >= 0)])


def quadrant_shifts(grad: np.ndarray, resid: np.ndarray, quads: np.ndarray,
                    damping: float = 0.1) -> np.ndarray:
    """(M, 4) length (px) of the translation that one Gauss-Newton step would give each quadrant
    of the template on its own, from the whole template's solution (residual `resid` (M, K)).

    A patch on one surface has all four near zero; a patch across a depth discontinuity (an
    occluding contour) does not, because its parts move differently. The 2x2 systems are damped
    by `damping` times their mean eigenvalue, so that a textureless quadrant stays quiet.
    """
    g = grad.astype(np.float32)
    e = resid.astype(np.float32)
    gx, gy = g[..., 0], g[..., 1]                                          # (M, K)
    QT = quads.T.astype(np.float32)                                        # (K, 4)
    # per quadrant sums as (M, K) @ (K, 4) GEMMs: H = [[hxx, hxy], [hxy, hyy]], b = [bx, by]
    hxx = ((gx * gx) @ QT).astype(np.float64)
    hxy = ((gx * gy) @ QT).astype(np.float64)
    hyy = ((gy * gy) @ QT).astype(np.float64)
    bx = ((gx * e) @ QT).astype(np.float64)
    by = ((gy * e) @ QT).astype(np.float64)
    lam = damping * (hxx + hyy) / 2 + 1e-9
    hxx += lam
    hyy += lam
    det = hxx * hyy - hxy * hxy
    dx = (hyy * bx - hxy * by) / det
    dy = (-hxy * bx + hxx * by) / det
    return np.hypot(dx, dy)


# ---------------------------------------------------------------------------------------------
# drift-free refinement through the camera model: a homography in the ray's tangent plane
#
# The affine pixel warp of `refine_affine` leaves out the second-order terms of the true warp
# (the fisheye's changing radial compression across the patch, the ground's perspective): a
# gradient-weighted fit of the true warp shows they bias old observations by ~0.05 px at track
# age 17+. Here the template lives in the gnomonic (locally perspective) plane of its first ray;
# a homography maps that plane to rays of the current camera, which the camera model projects.
# For a locally planar surface this warp is exact, whatever the lens (on a planar scene it
# removes the bias; on the rendered flights it does not and is noisier, so it is an option,
# `klt.template_warp: homography`: docs/tracking.md, "Blur-matched templates and the
# tangent-plane warp").
#
# Frames: a tangent frame F (3, 3) has columns (s e1, s e2, r0): r0 the unit ray of a pixel,
# e1 / e2 the unit tangent directions of the image's x / y axes there (orthonormalised), s the
# angle of one pixel along x, so that tangent coordinates h (F [h; 1] is a ray) are ~pixels.
# A feature's warp is Hw (3, 3): template tangent coordinates g -> the ray Hw [g; 1] of the
# current camera (Hw = F of the first pixel when the template is taken).

#: the local map tangent coordinates -> pixels is a cubic fitted on a 5 x 5 stencil of this
#: half-width (tangent units ~ px); its error over an 11 px patch is below 4e-4 px up to 96 deg
_STENCIL_HALF = 7.0


def tangent_frames(camera, pts: np.ndarray) -> np.ndarray:
    """(N, 3, 3) tangent frames (columns s e1, s e2, r0) at pixels pts (N, 2)."""
    p = np.asarray(pts, np.float64)
    r0 = camera.unproject(p)
    dx = camera.unproject(p + [0.5, 0.0]) - camera.unproject(p - [0.5, 0.0])
    e1 = dx - np.sum(dx * r0, axis=1, keepdims=True) * r0
    s = np.linalg.norm(e1, axis=1)
    e1 /= np.maximum(s, 1e-12)[:, None]
    e2 = np.cross(r0, e1)
    return np.stack([s[:, None] * e1, s[:, None] * e2, r0], axis=2)


def _frame_inverse(F: np.ndarray) -> np.ndarray:
    """Inverse of tangent frames F (N, 3, 3) (orthogonal columns of lengths s, s, 1)."""
    s2 = np.sum(F[:, :, 0] ** 2, axis=1)
    inv = np.swapaxes(F, 1, 2).copy()
    inv[:, :2] /= s2[:, None, None]
    return inv


def _cubic_basis(h: np.ndarray) -> np.ndarray:
    """(..., 10) monomials of tangent coordinates h (..., 2) up to degree 3."""
    x, y = h[..., 0], h[..., 1]
    x2, y2, xy = x * x, y * y, x * y
    return np.stack([np.ones_like(x), x, y, x2, xy, y2, x2 * x, x2 * y, x * y2, y2 * y], -1)


def _cubic_basis_jacobian(h: np.ndarray) -> np.ndarray:
    """(..., 10, 2) derivatives of `_cubic_basis` w.r.t. h."""
    x, y = h[..., 0], h[..., 1]
    o, z = np.ones_like(x), np.zeros_like(x)
    dx = np.stack([z, o, z, 2 * x, y, z, 3 * x * x, 2 * x * y, y * y, z], -1)
    dy = np.stack([z, z, o, z, x, 2 * y, z, x * x, 2 * x * y, 3 * y * y], -1)
    return np.stack([dx, dy], -1)


@functools.lru_cache(maxsize=1)
def _stencil() -> tuple[np.ndarray, np.ndarray]:
    """(25, 2) stencil of the local maps and the (10, 25) least-squares operator of its cubic."""
    g = np.linspace(-_STENCIL_HALF, _STENCIL_HALF, 5)
    st = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    op = np.linalg.pinv(_cubic_basis(st))
    st.setflags(write=False)
    op.setflags(write=False)
    return st, op


def local_maps(camera, F: np.ndarray) -> np.ndarray:
    """(N, 10, 2) cubic coefficients of tangent coordinates -> pixels around frames F (N, 3, 3)
    (the camera's projection of F [h; 1], fitted on a stencil; `_STENCIL_HALF`)."""
    st, op = _stencil()
    rays = (F[:, None, :, 2] + st[None, :, :1] * F[:, None, :, 0]
            + st[None, :, 1:] * F[:, None, :, 1])
    pix, _ = camera.project(rays.reshape(-1, 3))      # the formula holds just outside the FOV too
    return np.einsum("bs,nsd->nbd", op, pix.reshape(len(F), len(st), 2))


def _apply_maps(Q: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Pixels (N, K, 2) of tangent coordinates h (N, K, 2) through cubic maps Q (N, 10, 2)."""
    return np.einsum("nkb,nbd->nkd", _cubic_basis(h), Q)


def make_tangent_templates(image: np.ndarray, camera, pts: np.ndarray, offs: np.ndarray,
                           damping: float = 1e-3, weights: np.ndarray | None = None,
                           projective: bool = True):
    """Templates of features pts (M, 2) for `refine_homography`.

    The template is the image on the pixel grid pts + offs (as `make_templates`); its pixels'
    tangent coordinates `tg` (M, K, 2) in the frame F (M, 3, 3) of the feature's ray, and the
    Gauss-Newton operator G (M, 8, K) of the homography in that plane (parameters: the affine
    six of `make_templates`, then the two projective ones).
    Returns (normalised template (M, K), its pixel gradient (M, K, 2), G, tg, F, and
    J = d pixel / d g at the template pixels (M, K, 2, 2)). With `projective` False the two
    projective parameters are not estimated (their rows of G are 0): an affine warp in the
    tangent plane ("tangent_affine"), exact for the lens' part of the warp only.
    """
    tmpl, grad, _, std = make_templates(image, pts, offs, damping, weights)
    tg, F, J = tangent_geometry(camera, pts, offs)
    G = _tangent_operator(grad, tg, J, weights, damping, projective)
    return tmpl, grad, G.astype(np.float32), tg.astype(np.float32), F, J.astype(np.float32)


def tangent_geometry(camera, pts: np.ndarray, offs: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The template-independent part of `make_tangent_templates`: the template pixels' tangent
    coordinates tg (M, K, 2), the frames F (M, 3, 3) and J = d pixel / d g (M, K, 2, 2)
    (float64; `make_tangent_templates` returns tg and J as float32)."""
    M, K = len(pts), len(offs)
    F = tangent_frames(camera, pts)
    px = pts[:, None, :].astype(np.float64) + offs[None]
    rays = camera.unproject(px.reshape(-1, 2)).reshape(M, K, 3)
    u = np.einsum("nij,nkj->nki", _frame_inverse(F), rays)
    tg = u[..., :2] / u[..., 2:]
    # d pixel / d g at the template pixels through the local cubic of the first frame
    J = np.einsum("nkbi,nbd->nkdi", _cubic_basis_jacobian(tg), local_maps(camera, F))
    return tg, F, J


def _tangent_operator(grad: np.ndarray, tg: np.ndarray, J: np.ndarray,
                      weights: np.ndarray | None, damping: float,
                      projective: bool = True) -> np.ndarray:
    """(M, 8, K) Gauss-Newton operator of the tangent-plane homography: the template's pixel
    gradient (M, K, 2) mapped to tangent coordinates tg (M, K, 2) by J = d pixel / d g
    (M, K, 2, 2). Without `projective` only the six affine parameters are solved for (the
    last two rows are 0)."""
    gg = np.einsum("nkdi,nkd->nki", J, grad.astype(np.float64))       # d T / d g
    x, y = tg[..., 0].astype(np.float64), tg[..., 1].astype(np.float64)
    gx, gy = gg[..., 0], gg[..., 1]
    proj = gx * x + gy * y
    SD = np.stack([gx * x, gy * x, gx * y, gy * y, gx, gy, -proj * x, -proj * y], -1)
    SDw = SD if weights is None else SD * weights[None, :, None]
    H = np.swapaxes(SDw, 1, 2) @ SD
    # damping relative to each parameter's own curvature (the projective ones' is ~x^4 larger
    # than the translations': a damping by the mean curvature would stall the translations)
    H += damping * H * np.eye(8) + 1e-9 * np.eye(8)
    if not projective:
        G = np.zeros(SD.shape[:1] + (8,) + SD.shape[1:2])
        G[:, :6] = np.linalg.solve(H[:, :6, :6], np.swapaxes(SDw[..., :6], 1, 2))
        return G
    return np.linalg.solve(H, np.swapaxes(SDw, 1, 2))


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 3, 3) smallest rotations taking unit vectors a (N, 3) to b (N, 3)."""
    v = np.cross(a, b)
    c = np.sum(a * b, axis=1)
    K = np.zeros((len(a), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    K -= np.swapaxes(K, 1, 2)
    f = 1.0 / np.maximum(1.0 + c, 1e-12)
    return np.eye(3) + K + (K @ K) * f[:, None, None]


def warp_scales(camera, Hw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(largest, smallest) singular value (N,) of the tangent-plane homography's Jacobian at the
    template centre, between the tangent coordinates of the template (~ pixels where it was
    taken) and those of the current centre (~ pixels now): how much the patch has been
    stretched since the template was taken, the lens' own compression left out."""
    if not len(Hw):
        return np.zeros(0), np.zeros(0)
    pix, _ = camera.project(Hw[:, :, 2])
    Mt = _frame_inverse(tangent_frames(camera, pix)) @ Hw
    h0 = Mt[:, :2, 2] / Mt[:, 2:, 2]
    J = (Mt[:, :2, :2] - h0[:, :, None] * Mt[:, 2:, :2]) / Mt[:, 2:, 2:]
    return singular_values_2x2(J)


def _inverse_compositional_steps(warped, tmpl: np.ndarray, G: np.ndarray, active: np.ndarray,
                                 iterations: int):
    """The Gauss-Newton steps of an inverse-compositional alignment: per iteration, the rows
    still `active` (their indices, (m,)) and their parameter updates dp = G e (m, P) from the
    residual e = warped(rows) - template; the caller composes its warp with dp and updates
    `active` (in place) before the next iteration."""
    M = len(active)
    for _ in range(iterations):
        idx = np.flatnonzero(active)
        if not len(idx):
            return
        e = warped(idx) - tmpl[idx]
        Gi = G if len(idx) == M else G[idx]
        yield idx, (Gi @ e[:, :, None])[:, :, 0].astype(np.float64)


def refine_homography(image: np.ndarray, camera, pts: np.ndarray, Hw: np.ndarray,
                      tmpl: np.ndarray, G: np.ndarray, tg: np.ndarray, iterations: int = 4,
                      return_residual: bool = False):
    """Align templates to `image` through the tangent-plane homography, inverse compositional.

    pts (M, 2) start centres (e.g. the frame-to-frame KLT result: the warp Hw (M, 3, 3) is first
    rotated so that its centre ray passes through them), tmpl / G / tg from
    `make_tangent_templates`. Returns refined (centres (M, 2), Hw, NCC) and with
    `return_residual` also the final residual (M, K) of the normalised patches.
    """
    M = len(pts)
    if M == 0:
        z = np.zeros(0)
        out = (np.zeros((0, 2)), np.zeros((0, 3, 3)), z)
        return out + (np.zeros((0, tg.shape[1])),) if return_residual else out
    Hw = Hw.astype(np.float64)
    a = Hw[:, :, 2] / np.linalg.norm(Hw[:, :, 2], axis=1, keepdims=True)
    Hw = _rotation_between(a, camera.unproject(np.asarray(pts, np.float64))) @ Hw
    F = tangent_frames(camera, pts)
    Finv = _frame_inverse(F)
    Q = local_maps(camera, F)
    g1 = np.concatenate([tg.astype(np.float64), np.ones(tg.shape[:2] + (1,))], -1)   # (M, K, 3)
    active = np.ones(M, bool)

    def warped(idx):
        u = np.einsum("nij,nkj->nki", Finv[idx] @ Hw[idx], g1[idx])
        pix = _apply_maps(Q[idx], u[..., :2] / u[..., 2:])
        return _normalised_rows(_sample_maps(image, np.ascontiguousarray(pix[..., 0], np.float32),
                                             np.ascontiguousarray(pix[..., 1], np.float32)))

    for idx, dp in _inverse_compositional_steps(warped, tmpl, G, active, iterations):
        D = np.empty((len(idx), 3, 3))
        D[:, 0, 0], D[:, 1, 0], D[:, 0, 1], D[:, 1, 1] = 1 + dp[:, 0], dp[:, 1], dp[:, 2], \
            1 + dp[:, 3]
        D[:, 0, 2], D[:, 1, 2], D[:, 2, 0], D[:, 2, 1], D[:, 2, 2] = dp[:, 4], dp[:, 5], \
            dp[:, 6], dp[:, 7], 1.0
        Hn = Hw[idx] @ np.linalg.inv(D)
        Hw[idx] = Hn / np.linalg.norm(Hn[:, :, 2], axis=1)[:, None, None]
        active[idx] = np.abs(dp[:, 4:6]).max(axis=1) >= 0.01
    I = warped(np.arange(M))
    ncc = (I * tmpl).mean(axis=1)
    c, _ = camera.project(Hw[:, :, 2])
    if return_residual:
        return c, Hw, ncc, I - tmpl
    return c, Hw, ncc


# ---------------------------------------------------------------------------------------------
# one alignment over all blur levels
#
# `refine_affine_levels` aligns the features of all levels of the current image in one loop
# (was one `refine_affine` call per level: the loop's per-iteration numpy calls once instead of
# once per level), each level's features sampled from its image with the maps one
# `refine_affine` call per level computes: the same rows in the same order go through the
# float32 map product, because its rows depend on the batch (numpy computes a single row
# through gemv, with another rounding than a gemm's rows), so the results are those of the
# per-level calls to the bit. Everything after the sampling is row by row.


def refine_affine_levels(images: list, level: np.ndarray, c: np.ndarray, A: np.ndarray,
                         tmpl: np.ndarray, G: np.ndarray, offs: np.ndarray,
                         iterations: int = 4):
    """The inverse-compositional affine alignment of `refine_affine` (which is this with one
    level) for features at blur levels `level` (M,), each on images[level] (list by level,
    None where no feature is): (c, A, NCC, residual (M, K)), the rows of each level sampled
    together in their order, so the bits are those of one single-level call per level."""
    c = c.astype(np.float64).copy()
    A = A.astype(np.float64).copy()
    M, K = len(c), len(offs)
    if M == 0:
        return c, A, np.zeros(0), np.zeros((0, K))
    B = np.concatenate([offs.T, np.ones((1, K))]).astype(np.float32)   # (3, K)
    levels = [int(L) for L in np.unique(level)]
    active = np.ones(M, bool)

    def warped(idx):
        # per level, its rows in order: sampling maps (m, K) = [A | c] [x; 1], one small
        # GEMM per coordinate, contiguous float32 as cv2.remap wants them
        I = np.empty((len(idx), K), np.float32)
        lv = level[idx] if len(levels) > 1 else None
        for L in levels:
            sel = np.flatnonzero(lv == L) if lv is not None else slice(None)
            sub = idx[sel]
            if not len(sub):
                continue
            ci, Ai = c[sub], A[sub]
            mx = np.concatenate([Ai[:, 0], ci[:, :1]], axis=1).astype(np.float32) @ B
            my = np.concatenate([Ai[:, 1], ci[:, 1:]], axis=1).astype(np.float32) @ B
            I[sel] = _normalised_rows(_sample_maps(images[L], mx, my))
        return I

    for idx, dp in _inverse_compositional_steps(warped, tmpl, G, active, iterations):
        a11, a21, a12, a22 = 1 + dp[:, 0], dp[:, 1], dp[:, 2], 1 + dp[:, 3]
        det = a11 * a22 - a12 * a21
        det = np.where(np.abs(det) > 1e-6, det, 1e-6)
        inv = np.empty((len(idx), 2, 2))
        inv[:, 0, 0] = a22 / det
        inv[:, 0, 1] = -a12 / det
        inv[:, 1, 0] = -a21 / det
        inv[:, 1, 1] = a11 / det
        An = A[idx] @ inv
        A[idx] = An
        c[idx] -= (An @ dp[:, 4:6, None])[:, :, 0]
        active[idx] = np.abs(dp[:, 4:6]).max(axis=1) >= 0.01
    I = warped(np.arange(M))
    return c, A, (I * tmpl).mean(axis=1), I - tmpl
