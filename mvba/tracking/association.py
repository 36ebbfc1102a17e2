"""Cross-camera association along the epipolar *curve* of a fisheye stereo pair.

For a feature with ray `r_a` in camera A, the scene point lies on `X_a = r_a / rho` for an inverse
depth `rho` in [0, 1/min_depth] (rho = 0: the point at infinity). In camera B it is seen along
`R_ba r_a + rho t_ba` (homogeneous, `b_from_a = cam_from_rig[b] o rig_from_cam[a]`), and its pixel
is the projection of that ray through B's model: a curve, not a line, for a fisheye. The search

1. samples rho coarsely, projects, measures the curve's pixel length and resamples it at a fixed
   pixel step (ragged, vectorised over all features: no Python loop per feature);
2. compares a small patch of A with B by normalised cross-correlation (NCC) at every sample. The
   patch is *warped* by the local affine map A -> B at that inverse depth (the Jacobian of
   pixel_a -> ray -> point at the same inverse depth -> B pixel, by finite differences), which
   removes the rotation and scale difference between the two fisheye views;
3. keeps the best sample if its NCC passes a threshold and is distinctive (uniqueness ratio
   against the best sample away from the peak);
4. refines it to sub-pixel by an affine inverse-compositional Lucas-Kanade of A's patch in B,
   started from the local warp (2-D, so the refined point is *not* forced onto the curve and
   calibration errors stay visible).

`associate_pair` adds the left-right check (the match searched back from B must land on the
feature in A). All geometry is ray-based; rays past 90 degrees are handled like the others.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mvba.tracking.klt import in_mask as _in_mask
from mvba.tracking.klt import (blurred_levels, level_buffers, make_templates, match_sigmas,
                               phase_variance, quantised_sigma, raw_patches,
                               refine_affine_levels, template_offsets, templates_from_raw)

_REMAP_ROWS = 30000   # cv2.remap handles maps with fewer than 32767 rows


@dataclass
class PairGeometry:
    """Relative pose of camera B w.r.t. camera A (x_b = R_ba x_a + t_ba)."""
    R_ba: np.ndarray
    t_ba: np.ndarray

    @classmethod
    def from_rig(cls, R_a: np.ndarray, t_a: np.ndarray, R_b: np.ndarray, t_b: np.ndarray):
        """From cam_from_rig of A and B."""
        R_ba = R_b @ R_a.T
        return cls(R_ba, t_b - R_ba @ t_a)

    def inverse(self) -> "PairGeometry":
        return PairGeometry(self.R_ba.T, -self.R_ba.T @ self.t_ba)

    def essential(self) -> np.ndarray:
        """E with r_b^T E r_a = 0 for rays of one point."""
        t = self.t_ba
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0.0]])
        return tx @ self.R_ba


class RayLookup:
    """A camera whose `unproject` interpolates rays tabulated every `step` px (bilinear, then
    normalised): ~4x cheaper than the model's iterative inverse for ~100 pixels, and within
    0.015 px (angle / angle per pixel) of it inside the field of view at step 4 (measured on
    the uav4 cameras: median 0.006 px). For the curve search only, where a ray fixes a curve that is
    sampled every pixel and the match is then aligned in the image; the tracks' rays come from
    the model itself. Everything else (`project`, sizes, ...) is the camera's.
    """

    def __init__(self, camera, step: int = 4):
        self.camera = camera
        self.step = step
        W, H = camera.width, camera.height
        xs = np.arange(0, W + step, step, dtype=np.float64)
        ys = np.arange(0, H + step, step, dtype=np.float64)
        uu, vv = np.meshgrid(xs, ys)
        self.table = np.asarray(camera.unproject(np.stack([uu, vv], -1)), np.float64)

    def __getattr__(self, name):
        return getattr(self.camera, name)

    def unproject(self, pixels) -> np.ndarray:
        """Unit rays (..., 3) of pixels (..., 2), bilinear in the table."""
        pix = np.asarray(pixels, np.float64)
        g = pix / self.step
        Hg, Wg = self.table.shape[:2]
        x0 = np.clip(np.floor(g[..., 0]), 0, Wg - 2)
        y0 = np.clip(np.floor(g[..., 1]), 0, Hg - 2)
        fx = np.clip(g[..., 0] - x0, 0.0, 1.0)[..., None]
        fy = np.clip(g[..., 1] - y0, 0.0, 1.0)[..., None]
        xi, yi = x0.astype(np.int64), y0.astype(np.int64)
        t = self.table
        r = ((t[yi, xi] * (1 - fx) + t[yi, xi + 1] * fx) * (1 - fy)
             + (t[yi + 1, xi] * (1 - fx) + t[yi + 1, xi + 1] * fx) * fy)
        return r / np.linalg.norm(r, axis=-1, keepdims=True)


@dataclass
class SearchResult:
    """Per query feature: best position in the other camera."""
    ok: np.ndarray          # (M,) bool: a distinctive match above the threshold was found
    pixel: np.ndarray       # (M, 2) float64 best (refined) pixel in the other camera
    ncc: np.ndarray         # (M,) best NCC (-1 where nothing was searched)
    second: np.ndarray      # (M,) best NCC away from the peak
    samples: int            # total curve samples scored
    warp: np.ndarray | None = None   # (M, 2, 2) local affine map pixel_a -> pixel_b at the match


def sample_bilinear(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples (float32) of a float32 image at points xy (..., 2), mvba convention.

    Points outside the image take the nearest border value (callers mask them anyway)."""
    shape = xy.shape[:-1]
    if len(shape) == 2 and 0 < shape[0] < _REMAP_ROWS and 0 < shape[1] < _REMAP_ROWS:
        # (rows, cols, 2): one remap call; contiguous maps (strided ones cost 10x in cv2)
        mx = np.ascontiguousarray(xy[..., 0], dtype=np.float32)
        my = np.ascontiguousarray(xy[..., 1], dtype=np.float32)
        return cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    flat = np.ascontiguousarray(xy.reshape(-1, 2), dtype=np.float32)
    n = flat.shape[0]
    if n == 0:
        return np.zeros(shape, np.float32)
    width = 1024
    rows = -(-n // width)
    pad = np.zeros((rows * width, 2), np.float32)
    pad[:n] = flat
    mx = pad[:, 0].reshape(rows, width)
    my = pad[:, 1].reshape(rows, width)
    out = np.empty((rows, width), np.float32)
    for r0 in range(0, rows, _REMAP_ROWS):
        r1 = min(r0 + _REMAP_ROWS, rows)
        out[r0:r1] = cv2.remap(image, mx[r0:r1], my[r0:r1], cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
    return out.ravel()[:n].reshape(shape)


def _sample_maps(image: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """Bilinear samples (float32) of a float32 image at float32 maps mx, my (m, K)."""
    if 0 < mx.shape[0] < _REMAP_ROWS and 0 < mx.shape[1] < _REMAP_ROWS:
        return cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return sample_bilinear(image, np.stack([mx, my], -1))


def patch_offsets(patch_px: int) -> np.ndarray:
    """(P*P, 2) integer offsets (du, dv) of a square patch centred on 0 (read-only, cached)."""
    return template_offsets(patch_px)


def _normalise(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Zero-mean, unit-norm rows of patches (..., K); returns (normalised, std)."""
    p = p - p.mean(axis=-1, keepdims=True)
    norm = np.sqrt((p * p).sum(axis=-1, keepdims=True))
    std = norm[..., 0] / np.sqrt(p.shape[-1])
    return p / np.maximum(norm, 1e-6), std


_NEIGHBOURS = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])   # +-h in x, y


def _warp_from_projections(pb: np.ndarray, h: float = 1.0) -> np.ndarray:
    """(M, S, 2, 2) Jacobians d pixel_b / d pixel_a from the projections pb (M, 4, S, 2) of
    A's neighbouring pixels `pixel_a + h * _NEIGHBOURS` at the same inverse depths (a surface
    facing camera A); central finite differences."""
    J = np.empty(pb.shape[:1] + pb.shape[2:3] + (2, 2))
    J[..., 0] = (pb[:, 0] - pb[:, 1]) / (2 * h)
    J[..., 1] = (pb[:, 2] - pb[:, 3]) / (2 * h)
    return J


@dataclass
class _CurveSamples:
    """The dense samples of every feature's epipolar curve in B (T samples in all, ragged:
    feature `feat` (T,), `n` (M,) per feature starting at `start` (M,))."""
    feat: np.ndarray
    n: np.ndarray
    start: np.ndarray
    pix: np.ndarray         # (T, 2) pixel in B
    valid: np.ndarray       # (T,) bool
    J: np.ndarray           # (T, 2, 2) local affine map A -> B at the sample's inverse depth


def search_curve(img_a: np.ndarray, img_b: np.ndarray, cam_a, cam_b, geo: PairGeometry,
                 pix_a: np.ndarray, mask_b: np.ndarray, cfg, refine: bool = True,
                 coarse: int = 32, warp_every: int = 4,
                 image_blur_px: float | None = None) -> SearchResult:
    """Best match in B of features `pix_a` (M, 2) of A along their epipolar curves.

    `img_a`, `img_b` are float32 grey images; `mask_b` (H, W) bool is where B's patches may be
    centred (valid field of view, eroded by at least the patch radius). With `image_blur_px`
    (the images' own blur, px) the sub-pixel step matches the blur of A's patch and B's samples
    (`mvba.tracking.klt.match_sigmas`, as the tracker's `klt.blur_match`).
    """
    M = len(pix_a)
    res = SearchResult(np.zeros(M, bool), np.full((M, 2), np.nan), np.full(M, -1.0),
                       np.full(M, -1.0), 0, np.broadcast_to(np.eye(2), (M, 2, 2)).copy())
    if M == 0:
        return res
    offs = patch_offsets(cfg.patch_px)
    ref, ref_std = _normalise(sample_bilinear(img_a, pix_a[:, None, :] + offs[None]))
    cs = _curve_samples(cam_a, cam_b, geo, pix_a, mask_b, ref_std >= cfg.min_texture, cfg,
                        coarse, warp_every)
    res.samples = len(cs.feat)
    if res.samples == 0:
        return res
    ncc = _score_samples(img_b, cs, ref, offs, cfg)
    best_idx, ok = _best_per_feature(ncc, cs, cfg, res)
    if refine and ok.any():
        _refine_matches(img_a, img_b, pix_a, mask_b, cs, best_idx, ok, cfg, res,
                        image_blur_px)
    res.ok = ok
    return res


def _curve_samples(cam_a, cam_b, geo: PairGeometry, pix_a: np.ndarray, mask_b: np.ndarray,
                   textured: np.ndarray, cfg, coarse: int, warp_every: int) -> _CurveSamples:
    """Steps 1-2 of the search: the curves sampled coarsely in inverse depth, their pixel
    lengths, and the dense resampling every `sample_step_px` with the local warps."""
    M = len(pix_a)
    # the features' rays and those of their 4 neighbours (local warps) in one call
    allpix = np.concatenate([pix_a, (pix_a[:, None, :] + _NEIGHBOURS).reshape(-1, 2)])
    allrays = cam_a.unproject(allpix)
    rays_a, rays_nb = allrays[:M], allrays[M:].reshape(M, 4, 3)

    # 1. coarse samples in inverse depth, pixel length of each curve; and the neighbours at
    #    every warp_every-th coarse sample (one projection call for both)
    rho_c = np.linspace(0.0, 1.0 / cfg.min_depth_m, coarse)
    kw = np.arange(0, coarse, warp_every)
    if kw[-1] != coarse - 1:
        kw = np.append(kw, coarse - 1)
    Rr = rays_a @ geo.R_ba.T
    Xc = Rr[:, None, :] + rho_c[None, :, None] * geo.t_ba                  # (M, S0, 3)
    Xw = (rays_nb @ geo.R_ba.T)[:, :, None, :] + rho_c[kw][:, None] * geo.t_ba  # (M,4,S,3)
    p_all, v_all = cam_b.project(np.concatenate([Xc.reshape(-1, 3), Xw.reshape(-1, 3)]))
    pc, vc = p_all[:M * coarse].reshape(M, coarse, 2), v_all[:M * coarse].reshape(M, coarse)
    Jw = _warp_from_projections(p_all[M * coarse:].reshape(M, 4, len(kw), 2))
    vc &= _in_mask(mask_b, pc)
    vc &= textured[:, None]
    seg = np.linalg.norm(np.diff(pc, axis=1), axis=2)
    seg = np.where(vc[:, 1:] & vc[:, :-1] & np.isfinite(seg), seg, 0.0)
    has = vc.any(axis=1)
    first = np.argmax(vc, axis=1)
    last = coarse - 1 - np.argmax(vc[:, ::-1], axis=1)
    cum = np.concatenate([np.zeros((M, 1)), np.cumsum(seg, axis=1)], axis=1)  # (M, S0)
    lo = cum[np.arange(M), first]
    hi = cum[np.arange(M), last]
    length = np.where(has, hi - lo, 0.0)
    n = np.where(has, np.clip(np.ceil(length / cfg.sample_step_px).astype(int) + 1, 1,
                              cfg.max_samples), 0)
    T = int(n.sum())
    feat = np.repeat(np.arange(M), n)
    start = np.concatenate([[0], np.cumsum(n)[:-1]])
    if T == 0:
        return _CurveSamples(feat, n, start, np.zeros((0, 2)), np.zeros(0, bool),
                             np.zeros((0, 2, 2)))

    # 2. dense, ragged resampling by arc length: inverse depth of every sample
    k = np.arange(T) - start[feat]
    denom = np.maximum(n[feat] - 1, 1)
    s_t = lo[feat] + (hi - lo)[feat] * (k / denom)
    big = float(cum.max()) + 1.0
    keys = (cum + np.arange(M)[:, None] * big).ravel()
    j = np.searchsorted(keys, s_t + feat * big, side="right") - 1
    j = np.clip(j, feat * coarse, feat * coarse + coarse - 2)
    jl = j - feat * coarse
    c0, c1 = cum[feat, jl], cum[feat, jl + 1]
    w = np.where(c1 > c0, (s_t - c0) / np.where(c1 > c0, c1 - c0, 1.0), 0.0)
    w = np.clip(w, 0.0, 1.0)
    rho = rho_c[jl] * (1 - w) + rho_c[jl + 1] * w
    pix, valid = cam_b.project(Rr[feat] + rho[:, None] * geo.t_ba)
    valid &= _in_mask(mask_b, pix)

    # local warps at every warp_every-th coarse sample, interpolated linearly in rho (the
    # warp changes slowly along the curve)
    seg = np.clip(np.searchsorted(rho_c[kw], rho, side="right") - 1, 0, len(kw) - 2)
    r0, r1 = rho_c[kw][seg], rho_c[kw][seg + 1]
    u = np.clip((rho - r0) / np.where(r1 > r0, r1 - r0, 1.0), 0.0, 1.0)
    J = Jw[feat, seg] * (1 - u)[:, None, None] + Jw[feat, seg + 1] * u[:, None, None]
    J = np.where(np.isfinite(J), J, 0.0)
    return _CurveSamples(feat, n, start, pix, valid, J)


def _score_samples(img_b: np.ndarray, cs: _CurveSamples, ref: np.ndarray, offs: np.ndarray,
                   cfg) -> np.ndarray:
    """Step 3: NCC (T,) of A's normalised patches `ref` (M, K) with B's patches warped by the
    local maps at every sample (-2 where invalid or textureless)."""
    K = len(offs)
    # sampling maps (T, K) = [J | pix] [offset; 1] (one GEMM per coordinate, float32)
    B = np.concatenate([offs.T, np.ones((1, K))]).astype(np.float32)        # (3, K)
    pfin = np.where(np.isfinite(cs.pix), cs.pix, -1e4)
    mx = np.concatenate([cs.J[:, 0], pfin[:, :1]], axis=1).astype(np.float32) @ B
    my = np.concatenate([cs.J[:, 1], pfin[:, 1:]], axis=1).astype(np.float32) @ B
    cand, cand_std = _normalise(_sample_maps(img_b, mx, my))
    ncc = (cand * ref[cs.feat]).sum(axis=1)
    return np.where(cs.valid & (cand_std >= 0.5 * cfg.min_texture), ncc, -2.0)


def _best_per_feature(ncc: np.ndarray, cs: _CurveSamples, cfg, res: SearchResult
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Step 4: best and second best sample per feature (ragged); fills `res` (ncc, second,
    pixel, warp) and returns (index of the best sample (M,), match found (M,) bool)."""
    n, start, feat, pix = cs.n, cs.start, cs.feat, cs.pix
    T = len(feat)
    order = np.lexsort((-ncc, feat))
    safe_start = np.minimum(start, T - 1)
    best_idx = np.where(n > 0, order[safe_start], 0)
    best = np.where(n > 0, ncc[best_idx], -2.0)
    dist = np.linalg.norm(pix - pix[best_idx[feat]], axis=1)
    far = np.where(dist > cfg.peak_exclusion_px, ncc, -2.0)
    second = np.where(n > 0, np.maximum.reduceat(far, safe_start), -2.0)
    unique = (1.0 - best) <= cfg.uniqueness * (1.0 - np.maximum(second, -1.0))
    ok = (n > 0) & (best >= cfg.ncc_threshold) & unique
    res.ncc[:] = best
    res.second[:] = second
    res.pixel[:] = np.where(ok[:, None], pix[best_idx], np.nan)
    res.warp[:] = np.where((n > 0)[:, None, None], cs.J[best_idx], np.eye(2))
    return best_idx, ok


def _refine_matches(img_a: np.ndarray, img_b: np.ndarray, pix_a: np.ndarray,
                    mask_b: np.ndarray, cs: _CurveSamples, best_idx: np.ndarray,
                    ok: np.ndarray, cfg, res: SearchResult,
                    image_blur_px: float | None = None) -> None:
    """Sub-pixel step: affine inverse-compositional alignment of A's `refine_px` patch in B
    from the best sample and its warp (blur-matched with `image_blur_px`); updates `res` and
    `ok` (in place) of the matches."""
    idx = np.flatnonzero(ok)
    offs_r = template_offsets(cfg.refine_px)
    start_px = cs.pix[best_idx[idx]]
    J = cs.J[best_idx[idx]]
    if image_blur_px is None:
        tm, _, hi, _ = make_templates(img_a, pix_a[idx], offs_r)
        images, level = [img_b], np.zeros(len(idx), np.int64)
    else:
        pa = pix_a[idx].astype(np.float32)
        sig_t, sig_c = match_sigmas(np.abs(np.linalg.det(J)), phase_variance(pa),
                                    image_blur_px)
        tm, _, hi = templates_from_raw(raw_patches(img_a, pa, cfg.refine_px),
                                       quantised_sigma(sig_t), offs_r)
        images, level = blurred_levels(img_b, sig_c, level_buffers())
    # all levels in one alignment: the results of one `refine_affine` call per level
    p_ref, A_ref, ncc_ref, _ = refine_affine_levels(images, level, start_px, J, tm, hi, offs_r,
                                                    iterations=10)
    ncc_ref = ncc_ref.astype(np.float64)
    good = ((np.linalg.norm(p_ref - start_px, axis=1) <= 2.0) & _in_mask(mask_b, p_ref)
            & (ncc_ref >= cfg.ncc_threshold) & np.all(np.isfinite(p_ref), axis=1))
    res.pixel[idx] = np.where(good[:, None], p_ref, np.nan)
    res.ncc[idx] = np.where(good, ncc_ref, res.ncc[idx])
    res.warp[idx] = np.where(good[:, None, None], A_ref, res.warp[idx])
    ok[idx] &= good


@dataclass
class PairMatches:
    """Result of `associate_pair` for the queried features of A."""
    ok: np.ndarray           # (M,) bool: match found, unique, left-right consistent
    pixel_b: np.ndarray      # (M, 2) refined pixel in B
    ncc: np.ndarray          # (M,) NCC of the refined match
    warp: np.ndarray         # (M, 2, 2) local affine map pixel_a -> pixel_b at the match
    searched: int            # features searched
    candidates: int          # passed threshold + uniqueness before the left-right check
    samples: int             # curve samples scored (both directions)


def associate_pair(img_a, img_b, cam_a, cam_b, geo: PairGeometry, pix_a, mask_a, mask_b,
                   cfg, image_blur_px: float | None = None) -> PairMatches:
    """Search features of A in B, then check left-right consistency by searching back
    (`image_blur_px`: `search_curve`)."""
    fwd = search_curve(img_a, img_b, cam_a, cam_b, geo, pix_a, mask_b, cfg, refine=True,
                       image_blur_px=image_blur_px)
    ok = fwd.ok.copy()
    samples = fwd.samples
    if ok.any():
        idx = np.flatnonzero(ok)
        back = search_curve(img_b, img_a, cam_b, cam_a, geo.inverse(), fwd.pixel[idx], mask_a,
                            cfg, refine=False)
        samples += back.samples
        d = np.linalg.norm(back.pixel - pix_a[idx], axis=1)
        ok[idx] = back.ok & (d <= cfg.lr_threshold_px)
    return PairMatches(ok, fwd.pixel, fwd.ncc, fwd.warp, len(pix_a), int(fwd.ok.sum()), samples)
