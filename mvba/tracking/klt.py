"""Per-camera primitives: field-of-view masks, bucketed Shi-Tomasi detection, KLT with FB check."""
from __future__ import annotations

import functools
import math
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
    SD = _steepest_descent(grad, offs)
    SDw = SD if weights is None else SD * weights[None, :, None]
    H = np.swapaxes(SDw, 1, 2) @ SD
    H += damping * np.eye(6) * np.trace(H, axis1=1, axis2=2)[:, None, None] / 6 + 1e-9 * np.eye(6)
    G = np.linalg.inv(H) @ np.swapaxes(SDw, 1, 2)
    return (Tn.astype(np.float32), grad.astype(np.float32), G.astype(np.float32),
            std[:, 0].astype(np.float32))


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
    c = c.astype(np.float64).copy()
    A = A.astype(np.float64).copy()
    M = len(c)
    if M == 0:
        z = np.zeros(0)
        return (c, A, z, np.zeros((0, len(offs)))) if return_residual else (c, A, z)
    Tn = tmpl
    B = np.concatenate([offs.T, np.ones((1, len(offs)))]).astype(np.float32)   # (3, K)
    active = np.ones(M, bool)

    def warped(idx):
        # sampling maps (m, K) = [A | c] [x; 1]: one small GEMM per coordinate, contiguous
        # float32 as cv2.remap wants them
        ci, Ai = c[idx], A[idx]
        mx = np.concatenate([Ai[:, 0], ci[:, :1]], axis=1).astype(np.float32) @ B
        my = np.concatenate([Ai[:, 1], ci[:, 1:]], axis=1).astype(np.float32) @ B
        I = _sample_maps(image, mx, my)
        I -= I.mean(axis=1, keepdims=True)
        I /= np.maximum(np.sqrt((I * I).mean(axis=1, keepdims=True)), 1e-6)
        return I

    for _ in range(iterations):
        idx = np.flatnonzero(active)
        if not len(idx):
            break
        e = warped(idx) - Tn[idx]
        Gi = G if len(idx) == M else G[idx]
        dp = (Gi @ e[:, :, None])[:, :, 0].astype(np.float64)                # (m, 6)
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
    ncc = (I * Tn).mean(axis=1)
    if return_residual:
        return c, A, ncc, I - Tn
    return c, A, ncc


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
