"""Ray-casting renderer: every valid pixel of every camera, through mvba's own camera models.

Per camera, the pixels inside the field of view (`camera.valid_mask()`) are unprojected once and
cached (rays in the camera frame, the angular pixel size, 16x16-pixel tiles with bounding cones
for culling). Per frame set the rays are rotated to the world, cast (`World.trace`) and shaded
with footprint-filtered (trilinear mip-map) textures. Pixels where the surface changes
(silhouettes, face edges) are re-rendered with 2x2 sub-pixel rays and averaged (anti-aliasing).
With `supersample` N > 1 every pixel is the mean of N x N rays, each filtered with 1/N of the
pixel's footprint: the pixel's area integrated as a sensor does (the mip-map's isotropic level
then only filters a sub-pixel, so its anisotropic error at grazing incidence shrinks N-fold).
Pixels outside the field of view are black. Optional sensor noise, vignetting and a Gaussian
lens PSF (`psf_sigma_px`: the radiance blurred in the image before the noise, normalised over
the field of view so that its black border does not bleed in).

Image formation is split in two steps: `render_radiance` (scene grey levels of every valid pixel
and what it sees) and `finish` (vignetting, sensor noise, rounding); the faults of
`mvba.synthetic.faults` (motion blur, fog, a dark camera) act on the radiance in between, so that
the sensor noise is added after them, as in a camera.
"""
from __future__ import annotations

import copy
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from mvba.rig import Rig
from mvba.synthetic.world import Hit, World, rotate_rows

_TILE = 16
_SUB = ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25))


def _as_rt(pose) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of a Rigid3, a (3,4)/(4,4) matrix or an (R, t) pair."""
    if hasattr(pose, "rotation_matrix"):
        return np.asarray(pose.rotation_matrix, float), np.asarray(pose.translation, float)
    if isinstance(pose, (tuple, list)) and len(pose) == 2:
        return np.asarray(pose[0], float), np.asarray(pose[1], float)
    M = np.asarray(pose, float)
    return M[:3, :3], M[:3, 3]


def _ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenation of arange(s, s + l) for all (s, l)."""
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    offs = np.cumsum(lengths) - lengths
    return np.repeat(starts - offs, lengths) + np.arange(total)


class CameraRays:
    """Cached per-camera ray data (camera frame, float32)."""

    def __init__(self, camera):
        self.camera = camera
        h, w = camera.height, camera.width
        self.shape = (h, w)
        vg, ug = np.mgrid[0:h, 0:w]
        grid = np.stack([ug, vg], axis=-1).astype(np.float64)
        rays_all, valid = camera.unproject_with_validity(grid)     # (H,W,3), (H,W)
        vv, uu = np.nonzero(valid)
        tile = (vv // _TILE) * (-(-w // _TILE)) + (uu // _TILE)
        order = np.lexsort((uu, vv, tile))
        vv, uu, tile = vv[order], uu[order], tile[order]
        self.pix = (vv * w + uu).astype(np.int64)           # flat pixel index of each ray
        self.lookup = np.full(h * w, -1, np.int64)          # flat pixel -> ray index
        self.lookup[self.pix] = np.arange(self.pix.size)
        self.uv = np.stack([uu, vv], axis=1).astype(np.float64)
        rays = rays_all[vv, uu]
        self.rays = rays.astype(np.float32)
        # angular pixel size: geometric mean of the angles to the neighbours in u and v
        # (one-sided at the border of the field of view, where the other neighbour is missing)
        pad = np.pad(rays_all, ((1, 1), (1, 1), (0, 0)), mode="edge")
        vpad = np.pad(valid, 1)

        def step(dv, du):
            nb = pad[vv + 1 + dv, uu + 1 + du]
            ok = vpad[vv + 1 + dv, uu + 1 + du]
            a = np.arccos(np.clip((nb * rays).sum(axis=1), -1.0, 1.0))
            return np.where(ok, a, np.nan)

        def both(a, b):
            m = np.nanmean(np.stack([a, b]), axis=0)
            return np.where(np.isfinite(m), m, 1.0 / camera.params[0])

        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)         # nanmean of all-NaN
            du = both(step(0, 1), step(0, -1))
            dv = both(step(1, 0), step(-1, 0))
        self.pixel_angle = np.sqrt(du * dv).astype(np.float32)
        self.theta = np.arccos(np.clip(rays[:, 2], -1, 1)).astype(np.float32)
        # tiles: contiguous ranges of rays with a bounding cone
        ut, starts, counts = np.unique(tile, return_index=True, return_counts=True)
        self.tile_start = starts.astype(np.int64)
        self.tile_count = counts.astype(np.int64)
        sums = np.add.reduceat(rays, starts, axis=0)
        axes = sums / np.linalg.norm(sums, axis=1, keepdims=True)
        cosang = np.clip((rays * np.repeat(axes, counts, axis=0)).sum(axis=1), -1, 1)
        half = np.maximum.reduceat(np.arccos(cosang), starts)
        self.tile_axis = axes
        self.tile_half = half + 2 * self.pixel_angle.max()   # margin for sub-pixel rays
        self._sub: np.ndarray | None = None

    @property
    def n(self) -> int:
        return self.pix.size

    def grid_rays(self, n: int) -> list[np.ndarray]:
        """n x n lists of (N, 3) float32 rays through the sub-pixel grid of every ray's pixel
        (offsets (i + 0.5) / n - 0.5), cached per n."""
        cache = self.__dict__.setdefault("_grid", {})
        if n not in cache:
            offs = (np.arange(n) + 0.5) / n - 0.5
            cache[n] = [self.camera.unproject(self.uv + [dx, dy]).astype(np.float32)
                        for dy in offs for dx in offs]
        return cache[n]

    def sub_rays(self, idx: np.ndarray) -> np.ndarray:
        """(4, len(idx), 3) float32 rays through the 2x2 sub-pixel positions of rays `idx`."""
        uv = self.uv[idx]
        return np.stack([self.camera.unproject(uv + off) for off in _SUB]).astype(np.float32)


@dataclass
class CameraHits:
    """What the valid pixels of one camera see in one frame set (float32 cast)."""
    pix: np.ndarray          # (N,) flat pixel indices (row * width + col)
    origin: np.ndarray       # (3,) camera centre in the world (float64)
    dirs: np.ndarray         # (N,3) unit ray directions in the world (float32)
    hit: Hit                 # distance, surface id, face code


class Renderer:
    """Renders frame sets of `rig` in `world`; rays are cached per camera.

    `render(rig_from_world, frame=k)` -> list of (H,W) uint8 images, one per camera.
    """

    def __init__(self, world: World, rig: Rig, *, noise_sigma: float = 0.0,
                 vignetting: float = 0.0, supersample_edges: bool = True,
                 anisotropy: float = 0.5, supersample: int = 1, threads: int = 2,
                 seed: int = 0, psf_sigma_px: float = 0.0):
        self.world = world
        self.rig = rig
        self.noise_sigma = float(noise_sigma)
        self.vignetting = float(vignetting)
        self.supersample_edges = bool(supersample_edges)
        self.anisotropy = float(anisotropy)
        self.supersample = max(1, int(supersample))
        self.psf_sigma_px = float(psf_sigma_px)
        self.threads = max(1, int(threads))
        self.seed = int(seed)
        self.cams = [_cached_rays(c.camera) for c in rig.cameras]
        self._gain = []
        for cr, c in zip(self.cams, rig.cameras):
            tmax = max(float(c.camera.max_ray_angle), 1e-6)
            self._gain.append((1.0 - self.vignetting * (cr.theta / tmax) ** 2).astype(np.float32))
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None

    def map(self, fn, items):
        """`fn` over `items` on the renderer's threads (in order; serial with threads=1)."""
        if self._pool is not None:
            return self._pool.map(fn, items)
        return map(fn, items)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __del__(self):  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass

    def camera_poses(self, rig_from_world) -> list[tuple[np.ndarray, np.ndarray]]:
        """cam_from_world (R, t) of every camera for a rig pose."""
        R_rw, t_rw = _as_rt(rig_from_world)
        out = []
        for c in self.rig.cameras:
            R_cr = c.cam_from_rig.rotation_matrix
            t_cr = c.cam_from_rig.translation
            out.append((R_cr @ R_rw, R_cr @ t_rw + t_cr))
        return out

    def render(self, rig_from_world, frame: int = 0, world: World | None = None,
               return_hits: bool = False):
        """Images (list of (H,W) uint8) of all cameras; with `return_hits` also CameraHits."""
        vals, hits = self.render_radiance(rig_from_world, world)
        images = self.finish(vals, frame)
        if return_hits:
            return images, hits
        return images

    def render_radiance(self, rig_from_world, world: World | None = None
                        ) -> tuple[list[np.ndarray], list[CameraHits]]:
        """Scene radiance of every valid pixel of every camera (float32 grey levels, before
        vignetting and noise; rows in `CameraRays.pix` order) and what each pixel sees.

        `finish(values, frame)` turns them into images; image-formation faults (motion blur,
        fog, a dark camera: mvba.synthetic.faults) act on the radiance in between.
        """
        world = world or self.world
        poses = self.camera_poses(rig_from_world)
        jobs = [(k, poses[k], world) for k in range(len(self.cams))]
        if self._pool is not None:
            res = list(self._pool.map(lambda a: self._radiance_camera(*a), jobs))
        else:
            res = [self._radiance_camera(*a) for a in jobs]
        return [r[0] for r in res], [r[1] for r in res]

    def finish(self, values: list[np.ndarray], frame: int = 0) -> list[np.ndarray]:
        """Images (H,W) uint8 from per-camera radiance: vignetting, sensor noise (seeded by
        (seed, frame, camera)), rounding and clipping; black outside the field of view."""
        return [self.finish_camera(k, v, frame) for k, v in enumerate(values)]

    def finish_camera(self, k: int, values: np.ndarray, frame: int = 0) -> np.ndarray:
        cr = self.cams[k]
        vals = values * self._gain[k]
        if self.psf_sigma_px > 0:
            vals = self._psf(cr, vals)
        if self.noise_sigma > 0:
            rng = np.random.default_rng([self.seed, int(frame), k])
            vals += self.noise_sigma * rng.standard_normal(vals.shape[0], dtype=np.float32)
        img = np.zeros(cr.shape, np.uint8)
        img.reshape(-1)[cr.pix] = np.clip(np.rint(vals), 0, 255).astype(np.uint8)
        return img

    def _psf(self, cr: CameraRays, vals: np.ndarray) -> np.ndarray:
        """The valid pixels' values blurred by the Gaussian lens PSF (normalised convolution
        over the field of view)."""
        img = np.zeros(cr.shape, np.float32)
        mask = np.zeros(cr.shape, np.float32)
        img.reshape(-1)[cr.pix] = vals
        mask.reshape(-1)[cr.pix] = 1.0
        s = self.psf_sigma_px
        num = cv2.GaussianBlur(img, (0, 0), s, borderType=cv2.BORDER_CONSTANT)
        den = cv2.GaussianBlur(mask, (0, 0), s, borderType=cv2.BORDER_CONSTANT)
        return num.reshape(-1)[cr.pix] / np.maximum(den.reshape(-1)[cr.pix], 1e-6)

    # ------------------------------------------------------------------ internals
    def _candidates(self, cr: CameraRays, axes_w: np.ndarray, origin: np.ndarray):
        def fn(centres: np.ndarray, radii: np.ndarray) -> list[np.ndarray]:
            w = centres - origin                               # (K,3)
            dist = np.linalg.norm(w, axis=1)
            inside = dist <= radii * 1.001 + 1e-3
            wu = w / np.maximum(dist, 1e-9)[:, None]
            cosang = np.clip(np.einsum('tj,kj->tk', axes_w, wu), -1, 1)   # (T,K)
            reach = np.arcsin(np.clip(radii / np.maximum(dist, 1e-9), 0, 1))
            ok = np.arccos(cosang) <= cr.tile_half[:, None] + reach[None, :] + 1e-3
            ok |= inside[None, :]
            return [_ranges(cr.tile_start[ok[:, k]], cr.tile_count[ok[:, k]])
                    for k in range(len(radii))]
        return fn

    def _radiance_camera(self, k: int, pose, world: World):
        cr = self.cams[k]
        R_cw, t_cw = pose
        origin = -R_cw.T @ t_cw
        o32 = origin.astype(np.float32)
        d = rotate_rows(cr.rays, R_cw)                         # (N,3) world directions
        axes_w = rotate_rows(cr.tile_axis, R_cw)
        cand = self._candidates(cr, axes_w, origin)
        hit = world.trace(o32, d, cand)
        if self.supersample > 1:
            vals = self._supersampled(cr, R_cw, o32, world, cand)
        else:
            vals = world.shade(o32, d, hit, cr.pixel_angle, self.anisotropy)
            if self.supersample_edges:
                self._antialias(cr, R_cw, o32, world, hit, vals, cand)
        return vals, CameraHits(cr.pix, origin, d, hit)

    def _supersampled(self, cr: CameraRays, R_cw, o32, world, cand) -> np.ndarray:
        """Mean radiance of the `supersample`^2 sub-pixel rays of every pixel (the sub-rays
        lie within the tiles' cones, whose margin is two pixels: the same candidates)."""
        n = self.supersample
        pa = cr.pixel_angle / np.float32(n)
        vals = np.zeros(cr.n, np.float32)
        for rays in cr.grid_rays(n):
            d = rotate_rows(rays, R_cw)
            vals += world.shade(o32, d, world.trace(o32, d, cand), pa, self.anisotropy)
        return vals / np.float32(n * n)

    def _antialias(self, cr: CameraRays, R_cw, o32, world, hit, vals, cand) -> None:
        h, w = cr.shape
        code = np.full(h * w, -1, np.int64)
        code[cr.pix] = hit.face_code()
        code = code.reshape(h, w)
        edge = np.zeros((h, w), bool)
        dh = (code[:, 1:] != code[:, :-1]) & (code[:, 1:] >= 0) & (code[:, :-1] >= 0)
        dv = (code[1:, :] != code[:-1, :]) & (code[1:, :] >= 0) & (code[:-1, :] >= 0)
        edge[:, 1:] |= dh
        edge[:, :-1] |= dh
        edge[1:, :] |= dv
        edge[:-1, :] |= dv
        idx = cr.lookup[np.flatnonzero(edge.reshape(-1))]
        idx = idx[idx >= 0]
        if idx.size == 0:
            return
        sub = cr.sub_rays(idx)                                  # (4,M,3)
        m = idx.size
        d = rotate_rows(sub.reshape(-1, 3), R_cw)
        pa = np.tile(cr.pixel_angle[idx] * np.float32(0.5), 4)
        shit = world.trace(o32, d, None if m * 4 < 20000 else _subset_candidates(cand, idx, m))
        sv = world.shade(o32, d, shit, pa, self.anisotropy)
        vals[idx] = sv.reshape(4, m).mean(axis=0)


def _subset_candidates(cand, idx: np.ndarray, m: int):
    """Candidates of the 4 sub-ray copies of rays `idx`, from the full-frame tile candidates."""
    def fn(centres, radii):
        out = []
        pos = np.full(int(idx.max()) + 1, -1, np.int64)
        pos[idx] = np.arange(m)
        for c in cand(centres, radii):
            c = c[c <= idx.max()]
            p = pos[c]
            p = p[p >= 0]
            out.append(np.concatenate([p + j * m for j in range(4)]) if p.size else p)
        return out
    return fn


_RAY_CACHE: dict = {}


def _cached_rays(camera) -> CameraRays:
    key = (camera.model_name, camera.width, camera.height, camera.params.tobytes(),
           camera.max_ray_angle)
    cr = _RAY_CACHE.get(key)
    if cr is None:
        if len(_RAY_CACHE) > 16:
            _RAY_CACHE.clear()
        cr = _RAY_CACHE[key] = CameraRays(camera)
    return cr


def retextured(world: World, images: dict) -> World:
    """A copy of `world` (same geometry, same truth) whose textures `images` are replaced:
    {"ground": image, "roof": image, "crate": image, "facade": [image, ...]} with uint8 grey
    images (e.g. `textures.photo_texture` or `textures.texture_from_image` of a photograph);
    a facade list may be shorter than the world's four. Sizes may differ from the originals
    (texture coordinates are in metres through the world's texel sizes, so a texture of
    another size is a tile of another period)."""
    tex = world.tex
    known = {"ground", "roof", "crate", "facade"}
    if set(images) - known:
        raise ValueError(f"retextured: unknown textures {sorted(set(images) - known)}; "
                         f"expected some of {sorted(known)}")
    by_index = {}
    for name, img in images.items():
        if name == "facade":
            for k, im in enumerate(list(img)[:len(tex["facade"])]):
                by_index[tex["facade"][k]] = im
        else:
            by_index[tex[name]] = img
    out = copy.copy(world)
    out.atlas = world.atlas.with_replaced(by_index)
    return out


def render_frame_set(world: World, rig: Rig, rig_from_world, **kwargs) -> list[np.ndarray]:
    """Images of all cameras of `rig` at pose `rig_from_world` (see `Renderer` for options)."""
    r = Renderer(world, rig, **kwargs)
    try:
        return r.render(rig_from_world)
    finally:
        r.close()
