"""The multi-camera tracker: per-camera KLT + ray checks, stereo association, observation window.

`RigTracker.process(t, images)` advances every camera by one frame set:

1. per camera (threads): dark/missing check; pyramidal LK forward and backward (tracks failing
   LK, leaving the eroded field-of-view mask or with a forward-backward error above the
   threshold end); affine inverse-compositional alignment of every track with its *first* patch
   (drift-free positions), which also ends tracks whose patch no longer matches (NCC), whose
   template quadrants disagree (a patch across an occluding edge) or whose NCC falls below its
   best while a quadrant disagrees (a patch sliding along such an edge); rays of the survivors;
   ray checks: on most frames a two-view MSAC (`twoview.check_two_view`) against frame t - K
   (K = outliers.frame_gap), every `long_every` frames the three-view test against t - L and
   t - L/2 (L = outliers.long_gap) for tracks sliding along their epipolar lines. Rejected
   tracks end and their observations after the reference frame are dropped;
2. associated pairs that left the calibrated epipolar curve are split (the younger feature ends);
3. per camera: bucketed re-detection in under-populated cells;
4. per stereo pair (A, B) and direction: unassociated features (new ones, and older ones every
   `association.retry_every` frames) are searched along their epipolar curves; a left-right
   consistent match joins a new feature of the partner within `merge_radius_px` or starts a new
   feature there, sharing one track id;
5. observations of this frame enter a window of L + 1 frames; frames older than t - L are
   *committed* (final) and handed out by `pop_committed()`.

The tracker's whole state (features, last images, window) round-trips through `state_dict()` /
`load_state_dict()`, which is what makes `mvba track` resumable. `timing` holds the CPU seconds
of each step.
"""
from __future__ import annotations

import logging
import time
from collections import deque
from contextlib import contextmanager, nullcontext
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from mvba.errors import ConfigError
from mvba.tracking.association import PairGeometry, RayLookup, associate_pair, search_curve
from mvba.tracking.klt import (RAW_MARGIN, Grid, blurred_levels, detect_bucketed,
                               feature_budget, fov_mask, in_mask, klt_forward_backward,
                               level_buffers, make_tangent_templates, make_templates, match_sigmas,
                               phase_variance, quadrant_masks, quadrant_shifts, quantised_sigma,
                               raw_patches, refine_affine_levels, refine_homography,
                               singular_values_2x2, tangent_geometry, template_offsets,
                               template_weights, templates_from_raw, warp_scales)
from mvba.tracking.store import FRAME_DARK, FRAME_MISSING, FRAME_OK
from mvba.tracking.twoview import check_three_view, check_two_view, sampson_sphere

logger = logging.getLogger(__name__)

_FEATURE_KEYS = ("pts", "ids", "born", "assoc", "tried", "quality", "A", "H", "tg", "J", "tmpl",
                 "tgrad", "G", "peak", "raw", "tvar", "tsig")
_DTYPES = {"pts": np.float32, "ids": np.int64, "born": np.int32, "assoc": np.int32,
           "tried": np.int32, "quality": np.float32, "A": np.float32, "H": np.float64,
           "tg": np.float32, "J": np.float32, "tmpl": np.float32, "tgrad": np.float32,
           "G": np.float32, "peak": np.float32, "raw": np.float32, "tvar": np.float32,
           "tsig": np.float32}


def feature_shapes(K: int, homography: bool, raw_px: int) -> dict[str, tuple]:
    """Per-feature array shapes of `CamState` (after the feature axis): K template pixels, the
    tangent-plane homography's state when `homography`, raw first patches of raw_px when > 0
    (`klt.blur_match`); unused keys get empty shapes."""
    h = homography
    return {"pts": (2,), "ids": (), "born": (), "assoc": (), "tried": (), "quality": (),
            "A": (2, 2), "H": (3, 3) if h else (0, 0), "tg": (K if h else 0, 2),
            "J": (K if h else 0, 2, 2), "tmpl": (K,), "tgrad": (K, 2), "G": (8 if h else 6, K),
            "peak": (), "raw": (raw_px, raw_px), "tvar": (), "tsig": ()}

#: per-frame, per-camera statistics recorded by the tracker (names of `stats["per_frame"]`)
_NO_CLOCK = nullcontext()

STAT_KEYS = ("features", "tracked", "klt_lost", "fb_rejected", "drift_rejected", "split_rejected",
             "ncc_drop_rejected", "msac_rejected", "slide_rejected", "new", "associated",
             "new_associations", "epipolar_split", "occupied_cells", "reanchored",
             "verify_cut", "unverified_dropped", "partner_dropped")


PEND_COLS = 4      # CamState.pend: track id, frame, pair, no earlier image (1/0)


def pend_from_state(a) -> np.ndarray:
    """`CamState.pend` from a checkpoint (one written before the fourth column: 0 there)."""
    a = np.asarray(a, np.int64)
    a = a.reshape(-1, a.shape[-1] if a.ndim == 2 else PEND_COLS)
    if a.shape[1] == PEND_COLS - 1:
        a = np.concatenate([a, np.zeros((len(a), 1), np.int64)], 1)
    return a


class CamState:
    """Live features of one camera (parallel arrays) and what is needed to track them.

    Per feature: pixel `pts`, track id `ids`, frame `born`, `assoc` (bit p: associated in stereo
    pair p), `tried` (frame of the last association search), `quality`, and for the drift-free
    refinement the template warp (`klt.template_warp`): its affine part `A` ("affine"), or the
    tangent-plane homography `H` (3 x 3: template tangent coordinates -> rays of the camera),
    the template pixels' tangent coordinates `tg` (K x 2) and d pixel / d tangent `J` (K x 2 x 2)
    ("homography" and "tangent_affine"; empty for "affine"), the normalised template `tmpl`, its
    gradient `tgrad`, the Gauss-Newton update operator `G` (P x K; P = 6 affine, 8 homography
    parameters, "tangent_affine" 8 with the projective rows 0), `peak`,
    the highest template NCC since the template was taken (-1 before its first refinement), and
    for `klt.blur_match` the raw first patch `raw`, its interpolation variance `tvar` and the
    blur `tsig` the template was built with (px).
    """

    def __init__(self, shapes: dict[str, tuple]):
        for k in _FEATURE_KEYS:
            setattr(self, k, np.zeros((0,) + tuple(shapes[k]), _DTYPES[k]))
        self.prev: np.ndarray | None = None   # last good image (uint8)
        self.gap = 0                          # consecutive missing/dark frames
        self.last_detect = -(10 ** 9)         # frame of the last detection
        self.count_after_detect = 0           # features right after it
        # associations this camera's feature joined as the younger partner, not yet verified:
        # rows (track id, frame of the association, rig index of the stereo pair, 1 if a
        # camera of the pair had no earlier image then: such a pair is kept unverified)
        self.pend = np.zeros((0, PEND_COLS), np.int64)

    def __len__(self) -> int:
        return len(self.ids)

    def keep(self, mask: np.ndarray) -> None:
        for k in _FEATURE_KEYS:
            setattr(self, k, getattr(self, k)[mask])

    def append(self, **cols) -> None:
        """Add features: one array per `_FEATURE_KEYS` entry (left out: 0, `peak` -1)."""
        n = len(cols["pts"])
        for k in _FEATURE_KEYS:
            old = getattr(self, k)
            v = cols[k] if k in cols else np.full((n,) + old.shape[1:], -1.0 if k == "peak"
                                                  else 0.0)
            v = np.asarray(v, _DTYPES[k])
            v = v.reshape((n,) + old.shape[1:]) if v.size else np.zeros((n,) + old.shape[1:],
                                                                         _DTYPES[k])
            setattr(self, k, np.concatenate([old, v]))

    def clear(self) -> None:
        self.keep(np.zeros(len(self), bool))
        self.prev = None

    def add_pending(self, ids: np.ndarray, frame: int, pair: int, first: bool = False) -> None:
        if len(ids):
            rows = np.stack([np.asarray(ids, np.int64), np.full(len(ids), frame, np.int64),
                             np.full(len(ids), pair, np.int64),
                             np.full(len(ids), int(first), np.int64)], 1)
            self.pend = np.concatenate([self.pend, rows])


@dataclass
class FrameObs:
    """Observations of one frame set, per camera: ids (sorted), pixels, rays, quality."""
    frame: int
    ids: list
    pix: list
    rays: list
    quality: list

    def drop(self, cam: int, ids: np.ndarray) -> int:
        """Remove the observations of track `ids` (unique) in camera `cam`; returns how many.
        (`self.ids[cam]` is sorted, so membership is a binary search.)"""
        have = self.ids[cam]
        if not (len(have) and len(ids)):
            return 0
        pos = np.searchsorted(have, ids)
        inside = pos < len(have)
        pos = pos[inside]
        pos = pos[have[pos] == ids[inside]]
        if not len(pos):
            return 0
        k = np.ones(len(have), bool)
        k[pos] = False
        self.ids[cam], self.pix[cam] = have[k], self.pix[cam][k]
        self.rays[cam], self.quality[cam] = self.rays[cam][k], self.quality[cam][k]
        return int(len(have) - k.sum())


class RigTracker:
    """Tracks features through a rig's image sequence (see the module docstring)."""

    def __init__(self, cameras: list, cam_from_rig_R: np.ndarray, cam_from_rig_t: np.ndarray,
                 stereo_pairs: list[tuple[int, int]], cfg, seed: int = 0,
                 cam_index: list[int] | None = None, pair_bits: list[int] | None = None):
        """cam_index: the rig index of each of `cameras` (default 0..C-1) and pair_bits: the
        rig's index of each stereo pair (default 0..P-1), for a tracker of part of a rig
        (`mvba.tracking.parallel`): random seeds and association bits then stay those of the
        whole rig's tracker, so that the parts together give its exact result."""
        if isinstance(cfg.klt.image_blur_px, str):
            raise ConfigError("'klt.image_blur_px: rig' is resolved from the rig before the "
                              "tracker is made (mvba.tracking.config.resolve_image_blur)")
        self.cameras = cameras
        self.C = len(cameras)
        self.cfg = cfg
        self.seed = seed
        self.pairs = [tuple(p) for p in stereo_pairs]
        self.cam_index = list(range(self.C)) if cam_index is None else [int(c) for c in cam_index]
        self.pair_bits = list(range(len(self.pairs))) if pair_bits is None else \
            [int(b) for b in pair_bits]
        #: a list: (camera, first id, count) of every id block allocated since
        #: `take_allocations()` is recorded (a worker of `mvba.tracking.parallel`); None: not
        self.allocations: list[tuple[int, int, int]] | None = None
        self.geo = [PairGeometry.from_rig(cam_from_rig_R[a], cam_from_rig_t[a],
                                          cam_from_rig_R[b], cam_from_rig_t[b])
                    for a, b in self.pairs]
        self._pair_rounds: list[list[int]] = []       # pairs in groups without a shared camera
        for p, ab in enumerate(self.pairs):
            for rnd in self._pair_rounds:
                if not any(set(ab) & set(self.pairs[q]) for q in rnd):
                    rnd.append(p)
                    break
            else:
                self._pair_rounds.append([p])
        self.fov_masks = [fov_mask(c, cfg.detect.mask_erosion_px) for c in cameras]
        self._search_cams = [RayLookup(c) for c in cameras] if cfg.association.enabled and \
            stereo_pairs else list(cameras)              # tabulated rays for the curve search
        self.masks = [m.copy() for m in self.fov_masks]   # fov & seen content (see _update_mask)
        self.bool_masks = [m > 0 for m in self.masks]
        self._dark_masks = [(m[::4, ::4] > 0).astype(np.uint8) for m in self.fov_masks]
        self._texture_masks: list = [None] * len(cameras)   # (mask they belong to, small, rows)
        self._seen = [None] * len(cameras)                 # per camera: max of the blurred images
        self.grids = [Grid(c.width, c.height, *cfg.detect.grid) for c in cameras]
        self.budgets = [feature_budget(c.width, c.height, cfg.detect) for c in cameras]
        self.usable = [g.usable_cells(m) for g, m in zip(self.grids, self.fov_masks)]
        self._sigma_maps = [_ray_scale_map(c, m > 0) for c, m in zip(cameras, self.fov_masks)]
        tp = cfg.klt.template_px
        self.offs = template_offsets(tp) if tp else np.zeros((1, 2))
        self.quads = quadrant_masks(self.offs)
        self.tweights = template_weights(self.offs, cfg.klt.template_sigma_px)
        self.homography = bool(tp) and cfg.klt.template_warp in ("homography", "tangent_affine")
        self.projective = cfg.klt.template_warp == "homography"    # else affine in the plane
        self.blur_match = bool(tp) and cfg.klt.blur_match
        self._shapes = feature_shapes(len(self.offs), self.homography,
                                      tp + 2 * RAW_MARGIN if self.blur_match else 0)
        self.state = [CamState(self._shapes) for _ in cameras]
        self.window: deque[FrameObs] = deque()
        self.next_id = 0
        self._committed: list[tuple] = []
        self._results: deque[dict] = deque()     # statistics of submitted frame sets
        self.debug_hook = None   # optional callable(name, t, cam, ids, values) for diagnostics
        self._timing: list[dict[str, float]] = [{} for _ in cameras]
        self._drops: list[list] = [[] for _ in cameras]   # see _drop_recent
        self._slid: list[list] = [[] for _ in cameras]    # see _end_partners_of_slid
        self.profile = False     # True: CPU seconds per step in `timing` (costs a little)
        threads = max(1, int(cfg.threads))
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix="mvba-track") \
            if threads > 1 else None

    # ------------------------------------------------------------------ pipelined use
    #: frame sets a caller may `submit` ahead of `collect` (0: process at once, in this thread)
    lookahead = 0

    def submit(self, t: int, images: list) -> None:
        """`process(t, images)` now, its statistics kept for `collect()` (the interface of
        `mvba.tracking.parallel.ProcessRigTracker`, which works ahead in other processes)."""
        self._results.append(self.process(t, images))

    def collect(self) -> dict:
        """Statistics of the oldest submitted frame set."""
        return self._results.popleft()

    @property
    def pending(self) -> int:
        return len(self._results)

    # ------------------------------------------------------------------ helpers
    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def _map(self, fn, items):
        items = list(items)
        if self._pool is None or len(items) <= 1:
            return [fn(i) for i in items]
        return list(self._pool.map(fn, items))

    def _new_ids(self, n: int, cam: int) -> np.ndarray:
        ids = np.arange(self.next_id, self.next_id + n, dtype=np.int64)
        if self.allocations is not None:
            self.allocations.append((cam, self.next_id, n))
        self.next_id += n
        return ids

    def take_allocations(self) -> list[tuple[int, int, int]]:
        """The id blocks (camera, first id, count) allocated since the last call, in order."""
        out = self.allocations or []
        if self.allocations is not None:
            self.allocations = []
        return out

    def _feature_cols(self, c: int, fimg: np.ndarray, pts: np.ndarray) -> dict:
        """Template columns of new features at pts in camera c's float image: the warp (A, or
        H, tg, J), the template (tmpl, tgrad, G) and with `klt.blur_match` its raw patch, phase
        variance and blur (raw, tvar, tsig), built for the current image's blur at s = 1."""
        n = len(pts)
        cols = {k: np.zeros((n,) + self._shapes[k], _DTYPES[k]) for k in
                ("H", "tg", "J", "tmpl", "tgrad", "G", "raw", "tvar", "tsig")}
        cols.update(A=np.broadcast_to(np.eye(2), (n, 2, 2)), peak=np.full(n, -1.0))
        if not (self.cfg.klt.template_px and n):
            return cols
        if self.homography and self.blur_match:
            # the template comes from the raw patch below: only its tangent-plane geometry here
            tg, cols["H"], J = tangent_geometry(self.cameras[c], pts, self.offs)
            cols["tg"], cols["J"] = tg.astype(np.float32), J.astype(np.float32)
        elif self.homography:
            cols["tmpl"], cols["tgrad"], cols["G"], cols["tg"], cols["H"], cols["J"] = \
                make_tangent_templates(fimg, self.cameras[c], pts, self.offs,
                                       weights=self.tweights, projective=self.projective)
        elif not self.blur_match:
            cols["tmpl"], cols["tgrad"], cols["G"], _ = make_templates(fimg, pts, self.offs,
                                                                      weights=self.tweights)
        if self.blur_match:
            cols["raw"] = raw_patches(fimg, pts, self.cfg.klt.template_px)
            cols["tvar"] = phase_variance(pts)
            sig, _ = match_sigmas(np.ones(n), cols["tvar"], self.cfg.klt.image_blur_px)
            cols["tsig"] = quantised_sigma(sig)
            cols["tmpl"], cols["tgrad"], cols["G"] = self._templates_from_raw(
                cols["raw"], cols["tsig"], cols["tg"], cols["J"])
        return cols

    def _templates_from_raw(self, raw, sig, tg, J):
        """`templates_from_raw` for this tracker's warp (tg, J used for the homography)."""
        if self.homography:
            return templates_from_raw(raw, sig, self.offs, self.tweights, tg=tg, J=J,
                                      projective=self.projective)
        return templates_from_raw(raw, sig, self.offs, self.tweights)

    def _blur_matched(self, c: int, fimg: np.ndarray) -> tuple[list, np.ndarray]:
        """`klt.blur_match` before a refinement of camera c: rebuilds the templates whose
        matching blur changed (in place) and returns the current image blurred at the levels
        needed (list, level 0 = fimg) with each feature's level (N,)."""
        st, kc = self.state[c], self.cfg.klt
        if self.homography:
            hi, lo = warp_scales(self.cameras[c], st.H)
            scale2 = hi * lo
        else:
            A = st.A.astype(np.float64)
            scale2 = np.abs(A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0])
        sig_t, sig_c = match_sigmas(scale2, st.tvar.astype(np.float64), kc.image_blur_px)
        q = quantised_sigma(sig_t)
        redo = np.flatnonzero(np.abs(q - st.tsig) > 1e-6)
        if len(redo):
            st.tmpl[redo], st.tgrad[redo], st.G[redo] = self._templates_from_raw(
                st.raw[redo], q[redo], st.tg[redo], st.J[redo])
            st.tsig[redo] = q[redo]
        return blurred_levels(fimg, sig_c, level_buffers())  # kept images, per thread

    def ray_scale(self, cam: int, pix: np.ndarray) -> np.ndarray:
        """Angle (rad) subtended by one pixel at pix (N, 2) of camera `cam` (from a lookup map)."""
        smap, step = self._sigma_maps[cam]
        ix = np.clip(np.rint(pix[:, 0] / step).astype(int), 0, smap.shape[1] - 1)
        iy = np.clip(np.rint(pix[:, 1] / step).astype(int), 0, smap.shape[0] - 1)
        return smap[iy, ix]

    def _drop_recent(self, cam: int, ids: np.ndarray, after_frame: int) -> None:
        """Remove observations of track ids in camera `cam` made after `after_frame` (when
        `_apply_drops(cam)` runs at the end of the camera's step: the tracks have ended, so
        nothing in between reads them; one pass over the window for all of a frame's ends)."""
        if len(ids):
            self._drops[cam].append((ids, after_frame))

    def _apply_drops(self, cam: int) -> None:
        """Carry out the `_drop_recent` requests of camera `cam`."""
        requests, self._drops[cam] = self._drops[cam], []
        if not requests:
            return
        first = min(after for _, after in requests)
        for obs in self.window:
            if obs.frame > first:
                ids = [i for i, after in requests if obs.frame > after]
                obs.drop(cam, ids[0] if len(ids) == 1 else np.concatenate(ids))

    def _reject(self, cam: int, rows: np.ndarray, after_frame: int) -> int:
        """End features `rows` (bool) of camera `cam`; drop their observations after a frame."""
        st = self.state[cam]
        self._drop_recent(cam, st.ids[rows], after_frame)
        self._slid[cam].append((st.ids[rows], after_frame))
        st.keep(~rows)
        return int(rows.sum())

    # ------------------------------------------------------------------ per-camera steps
    def _clock(self, cam: int, name: str):
        """With `profile` on: accumulate this thread's CPU time of a step in `timing[name]`."""
        return self._timed(cam, name) if self.profile else _NO_CLOCK

    @contextmanager
    def _timed(self, cam: int, name: str):
        t0 = time.thread_time()            # (a system call: ~0.1 ms here, so off by default)
        try:
            yield
        finally:
            self._timing[cam][name] = self._timing[cam].get(name, 0.0) + time.thread_time() - t0

    @property
    def timing(self) -> dict[str, float]:
        """CPU seconds spent per step so far, summed over cameras and threads."""
        out: dict[str, float] = {}
        for d in self._timing:
            for k, v in d.items():
                out[k] = out.get(k, 0.0) + v
        return out

    def _update_mask(self, c: int, img: np.ndarray, small=None) -> None:
        """Keep features off a lens' black border that the model's field of view includes: the
        usable area is the model's (eroded) field of view where some image so far was brighter
        than `detect.border_level` (max of 4x-reduced blurred images), eroded again.
        small: the image reduced 4x (INTER_AREA, float32) when already computed."""
        level = self.cfg.detect.border_level
        if level <= 0:
            return
        if small is None:
            small = cv2.resize(img.astype(np.float32), (img.shape[1] // 4, img.shape[0] // 4),
                               interpolation=cv2.INTER_AREA)
        small = np.rint(small).astype(np.uint8)
        seen = self._seen[c]
        if seen is not None and not (small > seen).any():
            return
        # the mask depends on `seen > level` only: rebuilt when a pixel newly passes the level
        lit_before = None if seen is None else seen > level
        self._seen[c] = small if seen is None else np.maximum(seen, small)
        if lit_before is None or (~lit_before & (small > level)).any():
            self._mask_from_seen(c)

    def _mask_from_seen(self, c: int) -> None:
        level = self.cfg.detect.border_level
        H, W = self.fov_masks[c].shape
        lit = (self._seen[c] > level).astype(np.uint8)
        r = max(1, self.cfg.detect.mask_erosion_px // 4)
        lit = cv2.erode(lit, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2),
                        borderType=cv2.BORDER_CONSTANT, borderValue=1)
        lit = cv2.resize(lit, (W, H), interpolation=cv2.INTER_NEAREST)
        mask = np.where(lit > 0, self.fov_masks[c], 0).astype(np.uint8)
        if not np.array_equal(mask, self.masks[c]):
            self.masks[c] = mask
            self.bool_masks[c] = mask > 0

    def _image_status(self, c: int, img, fimg=None, small=None) -> tuple[int, str]:
        """(status, reason) of camera c's image: missing, dark (mean or std of the grey levels
        below `dark_mean` / `dark_std`), textureless (`texture_to_noise` below
        `TEXTURE_MIN_RATIO`: fog, a white-out, a lens cap with light leaking in) or ok.
        fimg: the image as float32, small: fimg reduced 4x (INTER_AREA) (both made here when
        not given)."""
        if img is None:
            return FRAME_MISSING, "missing"
        dmask = self._dark_masks[c]                               # every 16th pixel suffices
        if not dmask.any():
            return FRAME_DARK, "dark image (no usable pixel)"
        mean, std = (float(v[0, 0]) for v in cv2.meanStdDev(np.ascontiguousarray(img[::4, ::4]),
                                                             mask=dmask))
        if mean < self.cfg.dark_mean or std < self.cfg.dark_std:
            return FRAME_DARK, (f"dark image (mean {mean:.1f}, std {std:.1f} grey levels; "
                                f"dark_mean {self.cfg.dark_mean}, dark_std {self.cfg.dark_std})")
        small_mask, row_mask = self._texture_mask(c)
        ratio = texture_to_noise(img.astype(np.float32) if fimg is None else fimg, small_mask,
                                 row_mask, small)
        if ratio < TEXTURE_MIN_RATIO:
            return FRAME_DARK, (f"textureless image (texture / noise {ratio:.2f} < "
                                f"{TEXTURE_MIN_RATIO}: fog, white-out or covered lens)")
        return FRAME_OK, "ok"

    def _texture_mask(self, c: int) -> tuple[np.ndarray, np.ndarray]:
        """Masks of `texture_to_noise` for camera c's current usable area `masks[c]`."""
        cached = self._texture_masks[c]
        mask = self.masks[c]
        if cached is None or cached[0] is not mask:
            H, W = mask.shape
            small = cv2.resize(mask, (W // 4, H // 4), interpolation=cv2.INTER_NEAREST)
            small = (cv2.erode(small, np.ones((3, 3), np.uint8), borderValue=0) > 0)
            cached = (mask, small.astype(np.uint8), (mask[2::16, 1:-1] > 0).astype(np.uint8))
            self._texture_masks[c] = cached
        return cached[1], cached[2]

    def _klt_step(self, c: int, img: np.ndarray, stats: dict) -> np.ndarray:
        """LK forward and backward; returns which tracks passed (the others fail LK, leave the
        mask or fail the FB test; they are removed by the caller, with one copy of the state)."""
        st, kc = self.state[c], self.cfg.klt
        p1, ok, fb = klt_forward_backward(st.prev, img, st.pts, kc)
        inside = ok & in_mask(self.masks[c], p1)
        good = inside & (fb <= kc.fb_threshold_px)
        stats["klt_lost"][c] = int((~inside).sum())
        stats["fb_rejected"][c] = int((inside & ~good).sum())
        st.pts = np.where(good[:, None], p1, st.pts).astype(np.float32)
        st.quality = np.clip(1.0 - fb / kc.fb_threshold_px, 0.0, 1.0).astype(np.float32)
        return good

    def _refine_step(self, c: int, t: int, fimg: np.ndarray, stats: dict,
                     good: np.ndarray) -> None:
        """Alignment with each feature's first patch (drift-free position; affine in pixels or
        a homography in the ray's tangent plane, `klt.template_warp`), NCC and quadrant
        (occluding-edge) tests on the KLT survivors `good`; removes every failed track;
        re-anchors strongly deformed templates."""
        st, kc = self.state[c], self.cfg.klt
        images, level = self._blur_matched(c, fimg) if self.blur_match else \
            ([fimg], np.zeros(len(st), np.int64))
        n = len(st)
        cr, ncc = np.zeros((n, 2)), np.zeros(n)
        resid = np.zeros((n, len(self.offs)), np.float32)
        Wr = np.zeros((n, 3, 3)) if self.homography else np.zeros((n, 2, 2))
        if self.homography:
            for L in np.unique(level):     # one call per blur level of the current image
                i = np.flatnonzero(level == L)
                cr[i], Wr[i], ncc[i], resid[i] = refine_homography(
                    images[L], self.cameras[c], st.pts[i], st.H[i], st.tmpl[i], st.G[i],
                    st.tg[i], kc.template_iterations, return_residual=True)
        else:
            # all levels in one alignment (the same results as one call per level)
            cr[:], Wr[:], ncc[:], resid[:] = refine_affine_levels(
                images, level, st.pts, st.A, st.tmpl, st.G, self.offs,
                kc.template_iterations)
        shift = np.linalg.norm(cr - st.pts, axis=1)
        fine = ((ncc >= kc.template_min_ncc) & (shift <= kc.template_max_shift_px)
                & np.all(np.isfinite(cr), axis=1) & in_mask(self.masks[c], cr))
        stats["drift_rejected"][c] = int((good & ~fine).sum())
        fine &= good
        if kc.split_threshold_px > 0 or kc.ncc_drop_max > 0:
            qs = quadrant_shifts(st.tgrad, resid, self.quads).max(axis=1)
            if self.debug_hook is not None:
                self.debug_hook("split", t, c, st.ids, qs)
        if kc.split_threshold_px > 0:
            split = fine & (qs > kc.split_threshold_px)
            stats["split_rejected"][c] = int(split.sum())
            fine &= ~split
        if kc.ncc_drop_max > 0:
            # sliding at an occluding edge: the NCC falls from its best AND the quadrants
            # disagree (either alone is common on good tracks: perspective, light, noise)
            st.peak = np.maximum(st.peak, np.where(fine, ncc, -1.0)).astype(np.float32)
            drop = fine & (st.peak - ncc > kc.ncc_drop_max) & (qs > kc.ncc_drop_split_px)
            stats["ncc_drop_rejected"][c] = int(drop.sum())
            fine &= ~drop
        st.pts = np.where(fine[:, None], cr, st.pts).astype(np.float32)
        if self.homography:
            st.H = np.where(fine[:, None, None], Wr, st.H)
        else:
            st.A = np.where(fine[:, None, None], Wr, st.A).astype(np.float32)
        st.quality = np.minimum(st.quality, np.clip(ncc, 0, 1)).astype(np.float32)
        # a patch that fails now was already sliding before: its recent observations go too
        back = min(kc.drop_back_frames, self.cfg.outliers.long_gap)
        if back > 0 and (good & ~fine).any():
            self._drop_recent(c, st.ids[good & ~fine], t - back)
            self._slid[c].append((st.ids[good & ~fine], t - back))
        st.keep(fine)
        # strong deformation: the template is re-taken here (rare; the track goes on)
        s_max, s_min = warp_scales(self.cameras[c], st.H) if self.homography else \
            singular_values_2x2(st.A.astype(np.float64))
        re = (s_max > kc.reanchor_scale) | (s_min < 1.0 / kc.reanchor_scale)
        if re.any():
            for k, v in self._feature_cols(c, fimg, st.pts[re]).items():
                getattr(st, k)[re] = v
            stats["reanchored"][c] = int(re.sum())

    def _check_step(self, c: int, t: int, rays: np.ndarray, checks: list, mid, stats: dict
                    ) -> np.ndarray:
        """Ray two-view checks against earlier frames and the three-view test; returns the rays
        of the surviving features."""
        st, oc = self.state[c], self.cfg.outliers
        if not oc.enabled:
            return rays
        for ref in checks:
            if not (len(ref.ids[c]) and len(st)):
                continue
            common, i_ref, i_cur = np.intersect1d(ref.ids[c], st.ids, assume_unique=True,
                                                  return_indices=True)
            if len(common) < oc.min_tracks:
                continue
            rng = np.random.default_rng([self.seed, t, self.cam_index[c], t - ref.frame])
            scale = 0.5 * (self.ray_scale(c, ref.pix[c][i_ref]) + self.ray_scale(c, st.pts[i_cur]))
            res = check_two_view(ref.rays[c][i_ref].astype(np.float64), rays[i_cur], scale, oc,
                                 rng)
            stats["model"][c] = res.model
            if not res.inliers.all():
                bad = np.zeros(len(st), bool)
                bad[i_cur[~res.inliers]] = True
                stats["msac_rejected"][c] += self._reject(c, bad, ref.frame)
                rays = rays[~bad]
        if mid is not None and len(st):
            r1 = self._entry(t - oc.long_gap)
            common = np.intersect1d(np.intersect1d(r1.ids[c], mid.ids[c]), st.ids)
            if len(common) >= oc.min_tracks:
                i1 = np.searchsorted(r1.ids[c], common)
                i2 = np.searchsorted(mid.ids[c], common)
                order = np.argsort(st.ids)
                i3 = order[np.searchsorted(st.ids[order], common)]
                rng = np.random.default_rng([self.seed, t, self.cam_index[c], 3])
                scale = 0.5 * (self.ray_scale(c, r1.pix[c][i1]) + self.ray_scale(c, st.pts[i3]))
                keep, info = check_three_view(r1.rays[c][i1].astype(np.float64),
                                              mid.rays[c][i2].astype(np.float64), rays[i3],
                                              scale, oc, rng)
                stats["model"][c] = info["model"]
                if keep is not None and not keep.all():
                    bad = np.zeros(len(st), bool)
                    bad[i3[~keep]] = True
                    stats["slide_rejected"][c] += self._reject(c, bad, r1.frame)
                    rays = rays[~bad]
        return rays

    # ------------------------------------------------------------------ one frame set
    def process(self, t: int, images: list) -> dict:
        """Advance to frame set `t`; images[c] is (H, W) uint8 or None (missing).

        Returns this frame's statistics: `status` (C,) and every `STAT_KEYS` entry (C,).
        """
        C = self.C
        stats = {k: [0] * C for k in STAT_KEYS}
        stats["status"] = [FRAME_OK] * C
        stats["image_check"] = ["ok"] * C
        stats["model"] = ["-"] * C
        checks, mid = self._due_checks(t)
        rays_now: list = [None] * C
        fimg: list = [None] * C
        self._map(lambda c: self._track_camera(c, t, images[c], checks, mid, stats, fimg,
                                               rays_now), range(C))
        ok_cam = [stats["status"][c] == FRAME_OK for c in range(C)]
        self._end_partners_of_slid(rays_now, stats)
        self._split_off_curve(ok_cam, rays_now, stats)
        if self.cfg.association.enabled and self.cfg.association.verify_after and self.pairs:
            self._verify_pairs(t, fimg, ok_cam, rays_now, stats)
        self._detect(t, images, fimg, ok_cam, rays_now, stats)
        if self.cfg.association.enabled and self.pairs:
            self._associate_pairs(t, fimg, ok_cam, rays_now, stats)
        self._record(t, images, ok_cam, rays_now, stats)
        return stats

    def _due_checks(self, t: int) -> tuple[list, FrameObs | None]:
        """The window entries the ray checks of frame `t` use: (two-view references, middle
        frame of the three-view test or None)."""
        oc = self.cfg.outliers
        K, L = oc.frame_gap, oc.long_gap
        long_now = t % oc.long_every == 0 and L > K and self._entry(t - L) is not None
        short_now = t % oc.short_every == 0 and not (long_now and oc.three_view)
        checks = [self._entry(t - K)] if short_now else []
        if long_now and not oc.three_view:
            checks.append(self._entry(t - L))
        checks = [r for r in checks if r is not None]
        # with three_view the long check is the three-view test (its two-view parts included)
        mid = self._entry(t - L // 2) if (long_now and oc.three_view and L >= 2) else None
        return checks, mid

    def _track_camera(self, c: int, t: int, img, checks: list, mid, stats: dict, fimg: list,
                      rays_now: list) -> None:
        """Camera c's image check, KLT, refinement, rays and ray checks of frame t (fills
        `fimg[c]`, the float image, and `rays_now[c]`, the rays of its surviving features)."""
        cfg = self.cfg
        small = None
        if img is not None:
            fimg[c] = img.astype(np.float32)
            small = cv2.resize(fimg[c], (img.shape[1] // 4, img.shape[0] // 4),
                               interpolation=cv2.INTER_AREA)
        status, stats["image_check"][c] = self._image_status(c, img, fimg[c], small)
        stats["status"][c] = status
        st = self.state[c]
        if status != FRAME_OK:
            st.gap += 1
            if st.gap > cfg.klt.max_gap_frames and (len(st) or st.prev is not None):
                st.clear()
            return
        st.gap = 0
        self._update_mask(c, img, small)
        if st.prev is None:
            st.clear()
        elif len(st):
            with self._clock(c, "klt"):
                good = self._klt_step(c, img, stats)
            if cfg.klt.template_px and t % cfg.klt.template_every == 0:
                with self._clock(c, "refine"):
                    self._refine_step(c, t, fimg[c], stats, good)
            else:
                st.keep(good)
            stats["tracked"][c] = len(st)
        with self._clock(c, "rays"):
            rays = self.cameras[c].unproject(st.pts.astype(np.float64)) if len(st) else \
                np.zeros((0, 3))
        with self._clock(c, "checks"):
            rays_now[c] = self._check_step(c, t, rays, checks, mid, stats)
        self._apply_drops(c)

    def _end_partners_of_slid(self, rays_now: list, stats: dict) -> None:
        """A track ended by a test that drops its recent observations (refinement: NCC,
        shift, quadrant split, NCC drop; ray checks) was sliding since the frame the drop
        goes back to. A stereo partner associated *after* that frame (the younger feature of
        the pair, born after it) was matched to an observation now dropped: it ends too and
        all its observations go, so the id keeps only the observations the tracker still
        trusts (otherwise the partner would stay associated with the track's older, dropped-
        past observations of another camera)."""
        slid, self._slid = self._slid, [[] for _ in range(self.C)]
        if not (self.cfg.association.enabled and self.cfg.association.drop_slid_partners):
            return
        for a, b in self.pairs:
            for src, dst in ((a, b), (b, a)):
                if not slid[src]:
                    continue
                ids = np.concatenate([i for i, _ in slid[src]])
                after = np.concatenate([np.full(len(i), f) for i, f in slid[src]])
                sd = self.state[dst]
                _, i_dst, i_ids = np.intersect1d(sd.ids, ids, return_indices=True)
                if not len(i_dst):
                    continue
                # the drop went back past the partner's birth = the association (the younger
                # feature of a pair is born at it); a partner older than that keeps its track
                sel = sd.born[i_dst] > after[i_ids]
                if not sel.any():
                    continue
                rows = np.zeros(len(sd), bool)
                rows[i_dst[sel]] = True
                for born in np.unique(sd.born[rows]):
                    self._drop_recent(dst, sd.ids[rows & (sd.born == born)], int(born) - 1)
                if rays_now[dst] is not None:
                    rays_now[dst] = rays_now[dst][~rows]
                sd.keep(~rows)
                self._apply_drops(dst)
                stats["partner_dropped"][dst] += int(rows.sum())

    def _split_off_curve(self, ok_cam: list, rays_now: list, stats: dict) -> None:
        """Associated features drifting off the calibrated epipolar curve are split (the
        younger feature of the pair ends)."""
        cfg = self.cfg
        for p, (a, b) in enumerate(self.pairs):
            if not (ok_cam[a] and ok_cam[b]) or not cfg.association.enabled:
                continue
            sa, sb = self.state[a], self.state[b]
            common, ia, ib = np.intersect1d(sa.ids, sb.ids, assume_unique=True,
                                            return_indices=True)
            if not len(common):
                continue
            err = sampson_sphere(self.geo[p].essential(), rays_now[a][ia], rays_now[b][ib])
            scale = 0.5 * (self.ray_scale(a, sa.pts[ia]) + self.ray_scale(b, sb.pts[ib]))
            bad = err / scale > cfg.association.epipolar_threshold_px
            if bad.any():
                younger_b = sb.born[ib] >= sa.born[ia]
                for cam, st, rows_idx, sel in ((b, sb, ib, bad & younger_b),
                                               (a, sa, ia, bad & ~younger_b)):
                    rows = np.zeros(len(st), bool)
                    rows[rows_idx[sel]] = True
                    if rows.any():
                        stats["epipolar_split"][cam] += int(rows.sum())
                        rays_now[cam] = rays_now[cam][~rows]
                        st.keep(~rows)

    def _verify_pairs(self, t: int, fimg: list, ok_cam: list, rays_now: list,
                      stats: dict) -> None:
        """Associations made `association.verify_after` frames ago are verified: the older
        feature of each pair is searched along its epipolar curve in the other camera again
        (`search_curve`: the same NCC and uniqueness tests on that frame's images, the best
        curve sample without the sub-pixel step or the left-right search, which cost 2/3 of
        the check); a best sample farther than `verify_threshold_px` from the younger partner
        cuts the pair (`verify_cut`): a match on another point, or a partner that sits off
        the calibrated curve. With `drop_unverified` (default) a pair that cannot be verified
        because one of its features has ended since is not kept either
        (`unverified_dropped`), unless it was made on the first image of one of its cameras
        (the sequence's start or after a gap: nothing earlier to check it against, and where
        a map starts; on blurred flights those pairs are the map's first stereo points).
        Either way the younger feature ends and its rows since the association (still in the
        look-back window) are dropped, so the id is left in the older camera only; no match
        at all (occlusion, too little texture) leaves the pair as it is. When a camera of the
        pair has no image, the check waits, at most until the association's frame would leave
        the window. Pairs without a shared camera run in parallel, like the association."""
        oc = self.cfg.outliers
        keep_back = max(oc.frame_gap, oc.long_gap)

        def verify(p: int) -> dict:
            a, b = self.pairs[p]
            with self._clock(a, "verify"):
                return self._verify_pair(t, p, fimg, ok_cam[a] and ok_cam[b], keep_back,
                                         rays_now)

        for rnd in self._pair_rounds:
            for counts in self._map(verify, rnd):
                for cam, (cut, unverified) in counts.items():
                    stats["verify_cut"][cam] += cut
                    stats["unverified_dropped"][cam] += unverified

    def _verify_pair(self, t: int, p: int, fimg: list, both_ok: bool, keep_back: int,
                     rays_now: list) -> dict:
        """`_verify_pairs` for pair p; returns {camera: (cut, unverified)} of the younger
        features ended."""
        cfg = self.cfg.association
        a, b = self.pairs[p]
        bit = self.pair_bits[p]
        out = {}
        for young, old in ((b, a), (a, b)):
            sy, so = self.state[young], self.state[old]
            pend = sy.pend
            mine = pend[:, 2] == bit
            due = mine & (pend[:, 1] <= t - cfg.verify_after) if both_ok else \
                mine & (pend[:, 1] <= t - keep_back)
            if not due.any():
                continue
            ids, at, first = pend[due, 0], pend[due, 1], pend[due, 3] == 1
            sy.pend = pend[~due]
            _, in_y, iy = np.intersect1d(ids, sy.ids, return_indices=True)
            alive = np.zeros(len(ids), bool)
            alive[in_y] = True
            pos_y = np.full(len(ids), -1)
            pos_y[in_y] = iy
            _, in_o, io = np.intersect1d(ids, so.ids, return_indices=True)
            both = np.zeros(len(ids), bool)
            both[in_o] = True
            pos_o = np.full(len(ids), -1)
            pos_o[in_o] = io
            both &= alive
            bad = np.zeros(len(ids), bool)
            if both_ok and both.any():
                k = np.flatnonzero(both)
                geo = self.geo[p] if old == a else self.geo[p].inverse()
                m = search_curve(fimg[old], fimg[young], self._search_cams[old],
                                 self._search_cams[young], geo,
                                 so.pts[pos_o[k]].astype(np.float64), self.bool_masks[young],
                                 cfg, refine=False)
                d = np.linalg.norm(m.pixel - sy.pts[pos_y[k]], axis=1)
                if self.debug_hook is not None:
                    self.debug_hook("verify", t, young, ids[k], np.where(m.ok, d, np.inf))
                bad[k] = m.ok & (d > cfg.verify_threshold_px)
            # not verified: a partner that has ended (or never got the images to be checked),
            # unless the pair was made on a first image (nothing earlier: kept unverified)
            unverified = ~both & ~first if cfg.drop_unverified else np.zeros(len(ids), bool)
            end = bad | unverified
            if not end.any():
                continue
            # the younger feature's rows since the association go; the older one keeps the id
            # (and its pair bit: no second partner with the same id)
            for f in np.unique(at[end]):
                self._drop_recent(young, ids[end & (at == f)], int(f) - 1)
            rows = np.zeros(len(sy), bool)
            rows[pos_y[end & alive]] = True
            if rows.any():
                if rays_now[young] is not None:
                    rays_now[young] = rays_now[young][~rows]
                sy.keep(~rows)
            self._apply_drops(young)
            out[young] = (int(bad.sum()), int(unverified.sum()))
        return out

    def _detect(self, t: int, images: list, fimg: list, ok_cam: list, rays_now: list,
                stats: dict) -> None:
        """Detection in under-populated cells (threads detect; ids are allocated in camera
        order)."""
        def detect_camera(c: int):
            st = self.state[c]
            if not ok_cam[c]:
                return None
            d = self.cfg.detect
            due = (t - st.last_detect >= d.redetect_every or
                   len(st) < d.redetect_below * st.count_after_detect or st.prev is None)
            if not due:
                return None
            with self._clock(c, "detect"):
                return detect_bucketed(images[c], self.masks[c], st.pts, self.grids[c], d,
                                       self.budgets[c])

        for c, new in enumerate(self._map(detect_camera, range(self.C))):
            if new is None:
                continue
            st = self.state[c]
            n = len(new)
            if n:
                st.append(pts=new, ids=self._new_ids(n, c), born=np.full(n, t),
                          assoc=np.zeros(n), tried=np.full(n, -(10 ** 6)), quality=np.ones(n),
                          **self._feature_cols(c, fimg[c], new))
                rays_now[c] = np.concatenate([rays_now[c],
                                              self.cameras[c].unproject(new.astype(float))])
            stats["new"][c] = n
            st.last_detect = t
            st.count_after_detect = len(st)

    def _associate_pairs(self, t: int, fimg: list, ok_cam: list, rays_now: list,
                         stats: dict) -> None:
        """Stereo association; pairs without a common camera run in parallel (rounds)."""
        def associate(p: int) -> list[tuple[int, int, int]]:
            a, b = self.pairs[p]
            if not (ok_cam[a] and ok_cam[b]):
                return []
            with self._clock(a, "associate"):
                return [(src, dst, self._associate(t, p, src, dst, geo, fimg, rays_now))
                        for src, dst, geo in ((a, b, self.geo[p]),
                                              (b, a, self.geo[p].inverse()))]

        for rnd in self._pair_rounds:
            for done in self._map(associate, rnd):
                for src, dst, made in done:
                    stats["new_associations"][src] += made
                    stats["new_associations"][dst] += made

    def _record(self, t: int, images: list, ok_cam: list, rays_now: list,
                stats: dict) -> None:
        """Record frame t's observations in the window; commit what is older than the
        look-back window."""
        oc = self.cfg.outliers
        obs = FrameObs(t, [], [], [], [])
        for c in range(self.C):
            st = self.state[c]
            if ok_cam[c] and len(st):
                order = np.argsort(st.ids, kind="stable")
                obs.ids.append(st.ids[order].copy())
                obs.pix.append(st.pts[order].copy())
                obs.rays.append(rays_now[c][order].astype(np.float32))
                obs.quality.append(st.quality[order].copy())
            else:
                obs.ids.append(np.zeros(0, np.int64))
                obs.pix.append(np.zeros((0, 2), np.float32))
                obs.rays.append(np.zeros((0, 3), np.float32))
                obs.quality.append(np.zeros(0, np.float32))
            if ok_cam[c]:
                self.state[c].prev = images[c]
                stats["features"][c] = len(st)
                stats["associated"][c] = int(np.count_nonzero(st.assoc))
                if len(st):
                    cells = np.unique(self.grids[c].cell_of(st.pts))
                    stats["occupied_cells"][c] = int(len(cells))
        self.window.append(obs)
        K, L = oc.frame_gap, oc.long_gap
        keep_back = max(K, L if oc.long_gap > K else K)
        while self.window and self.window[0].frame <= t - keep_back:
            self._commit(self.window.popleft())

    def _entry(self, frame: int) -> FrameObs | None:
        """The window's observations of `frame` (None if not held)."""
        if not self.window or frame < self.window[0].frame:
            return None
        i = frame - self.window[0].frame
        if i >= len(self.window):
            return None
        obs = self.window[i]
        return obs if obs.frame == frame else None

    def _associate(self, t: int, p: int, src: int, dst: int, geo: PairGeometry, fimg: list,
                   rays_now: list) -> int:
        """Search unassociated features of `src` in `dst` (pair p); returns the matches made.

        `rays_now[dst]` is kept in step with the features of `dst` (moved and added ones)."""
        cfg = self.cfg.association
        bit = np.int32(1 << self.pair_bits[p])
        sa, sb = self.state[src], self.state[dst]
        free = (sa.assoc & bit) == 0
        new = free & (sa.born == t)
        # older features are retried only on frames where this camera detected (every few frames)
        retry = free & ~new & (t - sa.tried >= cfg.retry_every) & (sa.last_detect == t)
        cand = np.concatenate([np.flatnonzero(new), np.flatnonzero(retry)])[:cfg.max_per_pair]
        if not len(cand):
            return 0
        sa.tried[cand] = t
        m = associate_pair(fimg[src], fimg[dst], self._search_cams[src], self._search_cams[dst],
                           geo, sa.pts[cand].astype(np.float64), self.bool_masks[src],
                           self.bool_masks[dst], cfg,
                           self.cfg.klt.image_blur_px if self.blur_match else None)
        hits = np.flatnonzero(m.ok)
        if not len(hits):
            return 0
        plan = plan_matches(sa, sb, (sb.assoc & bit) == 0, cand[hits], m.pixel_b[hits],
                             m.warp[hits], t, cfg.merge_radius_px, self.grids[dst],
                             2 * self.cfg.detect.max_per_cell, self.budgets[dst] - len(sb),
                             self.masks[src])
        ia, q, ncc, j = cand[hits], m.pixel_b[hits], m.ncc[hits], plan.partner
        adopt_b, adopt_a, new = plan.adopt_b, plan.adopt_a, plan.new
        moved, moved_a = j[adopt_b], ia[adopt_a]
        ids_a_old = sa.ids[ia]
        sb.ids[moved] = ids_a_old[adopt_b]                     # new partner adopts the query
        sb.pts[moved] = q[adopt_b]
        sb.quality[moved] = ncc[adopt_b]
        sa.ids[moved_a] = sb.ids[j[adopt_a]]                   # new query adopts the partner
        sa.pts[moved_a] = plan.moved_a_pix
        sb.assoc[j[adopt_a | adopt_b]] |= bit
        sa.assoc[ia[adopt_a | adopt_b | new]] |= bit
        if cfg.verify_after:      # the younger partner of each new pair, to verify later
            pair, first = self.pair_bits[p], sa.prev is None or sb.prev is None
            sb.add_pending(ids_a_old[adopt_b | new], t, pair, first)
            sa.add_pending(sa.ids[moved_a], t, pair, first)
        if len(moved_a):
            rays_now[src][moved_a] = self.cameras[src].unproject(
                sa.pts[moved_a].astype(np.float64))
            for k, v in self._feature_cols(src, fimg[src], sa.pts[moved_a]).items():
                getattr(sa, k)[moved_a] = v
        if len(moved):   # merged partners moved to the refined match: rays and templates follow
            rays_now[dst][moved] = self.cameras[dst].unproject(sb.pts[moved].astype(np.float64))
            for k, v in self._feature_cols(dst, fimg[dst], sb.pts[moved]).items():
                getattr(sb, k)[moved] = v
        n = int(new.sum())
        if n:
            pix = q[new].astype(np.float32)
            sb.append(pts=pix, ids=ids_a_old[new], born=np.full(n, t),
                      assoc=np.full(n, bit), tried=np.full(n, t), quality=ncc[new],
                      **self._feature_cols(dst, fimg[dst], pix))
            rays_now[dst] = np.concatenate([rays_now[dst],
                                            self.cameras[dst].unproject(pix.astype(np.float64))])
        return int((adopt_a | adopt_b | new).sum())

    # ------------------------------------------------------------------ output
    def _commit(self, obs: FrameObs) -> None:
        n = [len(i) for i in obs.ids]
        if sum(n) == 0:
            return
        self._committed.append((
            np.full(sum(n), obs.frame, np.int32),
            np.repeat(np.arange(self.C, dtype=np.int16), n),
            np.concatenate(obs.ids), np.concatenate(obs.pix).astype(np.float32),
            np.concatenate(obs.rays).astype(np.float32),
            np.concatenate(obs.quality).astype(np.float32)))

    def pop_committed(self) -> dict | None:
        """Committed observations since the last call as one dict of arrays (or None)."""
        if not self._committed:
            return None
        cols = list(zip(*self._committed))
        self._committed = []
        keys = ("frame", "camera", "track_id", "pixel", "ray", "quality")
        return {k: np.concatenate(v) for k, v in zip(keys, cols)}

    def flush(self) -> None:
        """End of sequence: commit the look-back window. With `association.drop_unverified`,
        associations not verified yet (made in the last `association.verify_after` frames,
        except those made on a camera's first image) are not kept: the younger partner's
        rows since the association are dropped first."""
        for c, st in enumerate(self.state):
            pend = st.pend[st.pend[:, 3] == 0]        # pairs made on a first image are kept
            st.pend = np.zeros((0, PEND_COLS), np.int64)
            if len(pend) and self.cfg.association.drop_unverified:
                for f in np.unique(pend[:, 1]):
                    self._drop_recent(c, pend[pend[:, 1] == f, 0], int(f) - 1)
                self._apply_drops(c)
        while self.window:
            self._commit(self.window.popleft())

    # ------------------------------------------------------------------ resume
    def state_dict(self) -> dict:
        """Everything needed to continue exactly where the tracker is (arrays + scalars)."""
        d: dict = {"next_id": np.array(self.next_id), "C": np.array(self.C)}
        for c, st in enumerate(self.state):
            for k in _FEATURE_KEYS:
                d[f"cam{c}_{k}"] = getattr(st, k)
            d[f"cam{c}_scalars"] = np.array([st.gap, st.last_detect, st.count_after_detect,
                                             st.prev is not None], np.int64)
            d[f"cam{c}_pend"] = st.pend
            if self._seen[c] is not None:
                d[f"cam{c}_seen"] = self._seen[c]
            if st.prev is not None:
                d[f"cam{c}_prev"] = st.prev
        d["window_frames"] = np.array([o.frame for o in self.window], np.int64)
        for w, o in enumerate(self.window):
            for c in range(self.C):
                d[f"win{w}_{c}_ids"] = o.ids[c]
                d[f"win{w}_{c}_pix"] = o.pix[c]
                d[f"win{w}_{c}_rays"] = o.rays[c]
                d[f"win{w}_{c}_q"] = o.quality[c]
        return d

    def load_state_dict(self, d: dict) -> None:
        if int(d["C"]) != self.C:
            raise ValueError("checkpoint is for another number of cameras")
        self.next_id = int(d["next_id"])
        for c, st in enumerate(self.state):
            for k in _FEATURE_KEYS:
                setattr(st, k, np.asarray(d[f"cam{c}_{k}"], _DTYPES[k]))
            gap, last, cnt, has_prev = (int(v) for v in d[f"cam{c}_scalars"])
            st.gap, st.last_detect, st.count_after_detect = gap, last, cnt
            st.pend = pend_from_state(d.get(f"cam{c}_pend", np.zeros((0, PEND_COLS))))
            st.prev = np.asarray(d[f"cam{c}_prev"]) if has_prev else None
            self._seen[c] = None
            self.masks[c] = self.fov_masks[c].copy()
            self.bool_masks[c] = self.masks[c] > 0
            if f"cam{c}_seen" in d:
                self._seen[c] = np.asarray(d[f"cam{c}_seen"], np.uint8)
                self._mask_from_seen(c)
        self.window.clear()
        for w, f in enumerate(np.asarray(d["window_frames"]).tolist()):
            self.window.append(FrameObs(
                int(f), [np.asarray(d[f"win{w}_{c}_ids"]) for c in range(self.C)],
                [np.asarray(d[f"win{w}_{c}_pix"]) for c in range(self.C)],
                [np.asarray(d[f"win{w}_{c}_rays"]) for c in range(self.C)],
                [np.asarray(d[f"win{w}_{c}_q"]) for c in range(self.C)]))


#: an image is textureless when `texture_to_noise` is below this (pure noise gives 1.1)
TEXTURE_MIN_RATIO = 1.5


def texture_to_noise(fimg: np.ndarray, small_mask: np.ndarray, row_mask: np.ndarray,
                     small: np.ndarray | None = None) -> float:
    """Texture of an image relative to its own pixel noise (dimensionless; cheap: one 4x area
    reduction and every 16th row).

    Numerator: std of the Laplacian of the image averaged over 4 x 4 blocks (`cv2.resize`
    INTER_AREA; `small` when given), inside `small_mask` (H//4, W//4; uint8, nonzero = used):
    structure at a scale of a few pixels, which a smooth brightness ramp (vignetting, a
    white-out's glow) does not have. Averaging divides iid
    pixel noise of std s by 4, so noise alone contributes sqrt(20) s / 4 = 1.12 s.
    Denominator: the noise level, std / sqrt(6) of second differences along every 16th row
    at full resolution (rows 2, 18, ...; `row_mask` (len(rows), W - 2)): s for pure noise, more
    with texture.
    Measured (docs/tracking.md): 1.10-1.15 on fog white-outs whatever the noise level (s = 1, 2,
    3), >= 5 on fog with 27 m visibility, 6.5-15 on textured rendered and real fisheye images,
    2.5 / 1.9 on a real image with its contrast cut to 15 % / 10 % plus noise s = 1.
    """
    H, W = fimg.shape
    if small is None:                                   # (the caller may have it already)
        small = cv2.resize(fimg, (W // 4, H // 4), interpolation=cv2.INTER_AREA)
    lap = cv2.Laplacian(small, cv2.CV_32F)
    rows = fimg[2::16]
    d = rows[:, :-2] + rows[:, 2:] - 2.0 * rows[:, 1:-1]
    if cv2.countNonZero(small_mask) < 16 or cv2.countNonZero(row_mask) < 16:
        return 0.0
    lap_std = float(cv2.meanStdDev(lap, mask=small_mask)[1][0, 0])
    d_std = float(cv2.meanStdDev(d, mask=row_mask)[1][0, 0])
    noise = max(d_std / np.sqrt(6.0), 0.3)              # 0.3: 8-bit rounding of clean images
    return lap_std / noise


def _ray_scale_map(camera, mask: np.ndarray, step: int = 8) -> tuple[np.ndarray, int]:
    """Coarse map of the angle per pixel (rad) over the image, for pixel-unit thresholds."""
    H, W = mask.shape
    ys = np.arange(0, H + step - 1, step, dtype=float)
    xs = np.arange(0, W + step - 1, step, dtype=float)
    uu, vv = np.meshgrid(np.minimum(xs, W - 1), np.minimum(ys, H - 1))
    s = np.asarray(camera.ray_sigma(np.stack([uu, vv], -1), 1.0), float)
    finite = np.isfinite(s) & (s > 0)
    fill = float(np.median(s[finite])) if finite.any() else 1e-3
    return np.where(finite, s, fill), step


@dataclass
class _MatchPlan:
    """What `RigTracker._associate` does with each left-right consistent match (H,)."""
    partner: np.ndarray       # (H,) nearest free feature of B (index; -1: none)
    adopt_b: np.ndarray       # (H,) bool: B's new feature takes the query's id and the match
    adopt_a: np.ndarray       # (H,) bool: A's new feature takes the partner's id and moves
    moved_a_pix: np.ndarray   # (adopt_a.sum(), 2) where those A features move
    new: np.ndarray           # (H,) bool: a new feature of B at the match, with the query's id


def plan_matches(sa: CamState, sb: CamState, free_b: np.ndarray, ia: np.ndarray,
                  q: np.ndarray, warp: np.ndarray, t: int, merge_radius: float, grid_b: Grid,
                  cell_cap: int, room: int, mask_a: np.ndarray) -> _MatchPlan:
    """Decide, for all matches at once, how features `ia` of A matched at pixels q (H, 2) of
    B (local warps pixel_a -> pixel_b (H, 2, 2)) join B's features (no loop over matches).

    A match within `merge_radius` of a feature of B not yet associated in this pair
    (`free_b`) joins it (when two matches want the same feature, `plan_matches_in_order` decides
    them one by one: the first in order that joins takes it). If that
    feature is new (born at t), it takes the query's id and moves to the match; else if the
    query is new, the query takes the partner's id and moves to where the partner maps back
    (local warp inverse; not outside `mask_a`); two tracks with histories stay apart (ids are
    never rewritten). A match far from every free feature of B starts a new feature there,
    unless its id is already in B, its grid cell holds `cell_cap` features, or B's feature
    budget has no `room` left (in the order of the matches).
    """
    H = len(ia)
    none = np.zeros(H, bool)
    partner = np.full(H, -1, np.int64)
    near = none.copy()
    if len(sb) and free_b.any():
        d2 = ((q[:, None, :] - sb.pts[None].astype(np.float64)) ** 2).sum(axis=2)
        d2[:, ~free_b] = np.inf
        partner = np.argmin(d2, axis=1)
        dist = np.sqrt(d2[np.arange(H), partner])
        near = dist <= merge_radius
        if len(np.unique(partner[near])) < int(near.sum()) or \
                np.isin(sb.ids[partner[near]], sa.ids).any():
            # two matches want one partner (rare: features of A 8 px apart mapping within
            # 4 px), or a partner's id is in A too (through a third camera): decided match
            # by match, as they come (a later match takes its next free feature, or a new
            # one; an id given away is free again)
            return plan_matches_in_order(sa, sb, free_b, ia, q, warp, t, merge_radius, grid_b,
                                  cell_cap, room, mask_a)
        claim = near
    else:
        claim = none
    j = np.where(partner >= 0, partner, 0)
    ids_a = sa.ids[ia]
    in_b = np.isin(ids_a, sb.ids)
    adopt_b = claim & (sb.born[j] == t) & ~in_b if len(sb) else none
    adopt_a = claim & ~adopt_b & (sa.born[ia] == t) & ~np.isin(sb.ids[j], sa.ids) \
        if len(sb) else none
    moved_pix = np.zeros((0, 2))
    if adopt_a.any():
        k = np.flatnonzero(adopt_a)
        W = warp[k].astype(np.float64)
        det = W[:, 0, 0] * W[:, 1, 1] - W[:, 0, 1] * W[:, 1, 0]
        r = sb.pts[j[k]].astype(np.float64) - q[k]
        safe = np.where(np.abs(det) > 1e-12, det, 1.0)
        shift = np.stack([W[:, 1, 1] * r[:, 0] - W[:, 0, 1] * r[:, 1],
                          -W[:, 1, 0] * r[:, 0] + W[:, 0, 0] * r[:, 1]], axis=1) / safe[:, None]
        p_new = sa.pts[ia[k]].astype(np.float64) + shift
        ok = (np.abs(det) > 1e-12) & in_mask(mask_a, p_new)
        adopt_a[k[~ok]] = False
        moved_pix = p_new[ok]
    new = ~near & ~in_b
    if new.any():
        cells = grid_b.cell_of(q[new])
        count = np.bincount(grid_b.cell_of(sb.pts), minlength=grid_b.n) if len(sb) else \
            np.zeros(grid_b.n, np.int64)
        order = np.argsort(cells, kind="stable")
        cs = cells[order]
        rank = np.empty(len(cs), np.int64)
        rank[order] = np.arange(len(cs)) - np.searchsorted(cs, cs, side="left")
        fits = rank < cell_cap - count[cells]
        fits &= np.cumsum(fits) <= max(room, 0)
        k = np.flatnonzero(new)
        new[k[~fits]] = False
    return _MatchPlan(partner, adopt_b, adopt_a, moved_pix, new)


def plan_matches_in_order(sa: CamState, sb: CamState, free_b: np.ndarray, ia: np.ndarray,
                   q: np.ndarray, warp: np.ndarray, t: int, merge_radius: float, grid_b: Grid,
                   cell_cap: int, room: int, mask_a: np.ndarray) -> _MatchPlan:
    """`plan_matches`, one match after the other (for the rare calls where two matches want
    one feature of B: a feature taken by an earlier match is no longer free for later ones)."""
    H = len(ia)
    free = free_b.copy()
    ids_b = set(sb.ids.tolist())
    ids_a = set(sa.ids.tolist())
    count = np.bincount(grid_b.cell_of(sb.pts), minlength=grid_b.n) if len(sb) else \
        np.zeros(grid_b.n, np.int64)
    partner = np.full(H, -1, np.int64)
    adopt_b, adopt_a, new = np.zeros(H, bool), np.zeros(H, bool), np.zeros(H, bool)
    moved_pix = []
    pts_b = sb.pts.astype(np.float64)
    for h in range(H):
        i, qh = ia[h], q[h]
        d = np.where(free, np.linalg.norm(pts_b - qh, axis=1), np.inf) if len(sb) else \
            np.zeros(0)
        j = int(np.argmin(d)) if len(d) else -1
        partner[h] = j
        if j >= 0 and d[j] <= merge_radius:
            if sb.born[j] == t and int(sa.ids[i]) not in ids_b:
                ids_b.discard(int(sb.ids[j]))
                ids_b.add(int(sa.ids[i]))
                adopt_b[h] = True
            elif sa.born[i] == t and int(sb.ids[j]) not in ids_a:
                try:
                    p_new = sa.pts[i] + np.linalg.solve(warp[h], pts_b[j] - qh)
                except np.linalg.LinAlgError:
                    continue
                if not in_mask(mask_a, p_new[None])[0]:
                    continue
                ids_a.discard(int(sa.ids[i]))
                ids_a.add(int(sb.ids[j]))
                adopt_a[h] = True
                moved_pix.append(p_new)
            else:
                continue
            free[j] = False
        else:
            cell = int(grid_b.cell_of(qh[None])[0])
            if int(sa.ids[i]) in ids_b or count[cell] >= cell_cap or room <= 0:
                continue
            count[cell] += 1
            room -= 1
            ids_b.add(int(sa.ids[i]))
            new[h] = True
    return _MatchPlan(partner, adopt_b, adopt_a, np.asarray(moved_pix, np.float64).reshape(-1, 2),
                      new)
