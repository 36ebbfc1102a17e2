"""Fault scenarios: image-formation faults of `mvba simulate` and fault injection into inputs.

Config section `faults:` of a simulate config (all optional; docs/faults.md has the scenarios,
their configs in configs/simulate/fault_*.yaml and the measured outcomes)::

    faults:
      dark: [{camera: cam2, start: 10, count: 50, level: 0.0}]   # a covered / failed camera
      drop: [{start: 20, count: 8}]                  # frame sets never recorded (gap in numbering)
      drop: [{start: 20, count: 8, cameras: [cam1]}] # ... or images of some cameras missing
      fog:  [{start: 30, count: 12, visibility_m: 0.0, ramp: 2}]   # textureless segment
      blur: {exposure: 1.0, samples: 8, method: reproject}         # motion blur

Frame numbers count the frame sets of the simulated clock (0 .. frames-1, timestamp f / rate_hz),
dropped ones included, so that file names keep the clock's numbering (`000027.png` follows
`000019.png` after a drop of 20..26). Every fault acts on the scene radiance before vignetting
and sensor noise (`Renderer.render_radiance` -> faults -> `Renderer.finish`), so that a dark or
fogged image still carries the sensor's noise, as a real one does:

- **dark**: radiance x `level` in one camera (0: lens covered, only noise remains; mean grey < 1).
- **drop**: the images are not written. When all cameras drop a frame set, it is missing from
  `timestamps.txt` and `groundtruth.txt` too (a recorder that lost the frame set); for a subset
  of cameras the frame set stays and only those image files are absent (`mvba track` then needs
  `allow_missing_frames: true`).
- **fog**: Koschmieder's law, `L = tau L0 + (1 - tau) A` with `tau = exp(-3 d / V)` (d the
  distance of the surface seen, V the meteorological visibility: 5 % contrast left at V) and
  airlight A; the sky (d = inf) is pure airlight. V = 0 is a white-out (a flat grey image, which
  vignetting then darkens towards the edge). Over `ramp` frame sets before and after, V changes
  geometrically between 20 km and max(V, 1 m) (ramp 2: 737 m, 27 m, fog, 27 m, 737 m).
- **blur**: motion blur of an exposure of `exposure` frame intervals centred on the frame
  timestamp (the ground-truth pose is the pose at mid-exposure). `render`: the mean of `samples`
  renders at sub-exposure poses (exact, `samples` times the cost). `reproject`: one render; every
  pixel's true 3D point (from the ray cast) is projected with the poses at the start and the end
  of the exposure, which gives its image path (piecewise linear through the mid-exposure pixel),
  and the image is averaged along it (normalised convolution, pixels outside the field of view
  excluded). The two agree except at occlusion edges (measured in tests/test_faults.py); blur
  lengths are written to truth/faults.json.

Input faults for the tracks and the rig (no rendering; tests/test_faults.py):
`corrupt_tracks(tracks, rig, fraction, seed)` replaces the observations of a fraction of the
tracks by random pixels in the field of view (gross outliers), `perturb_rig(rig, camera,
angle_deg, axis)` rotates one camera's `cam_from_rig` about its centre (a wrong calibration).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from mvba.errors import ConfigError

CLEAR_VISIBILITY_M = 20000.0     # visibility outside fog (m); tau ~ 1 for every finite surface


@dataclass
class DarkFault:
    """One camera dark (covered lens, failed exposure) for some frame sets."""
    camera: str = "cam0"                 # camera name (rig.yaml)
    start: int = 0                       # first dark frame set
    count: int = 1                       # number of dark frame sets
    level: float = 0.0                   # fraction of the scene light that remains (0: covered)

    def validate(self) -> None:
        if self.start < 0 or self.count < 1:
            raise ConfigError(f"faults.dark: start must be >= 0 and count >= 1, found start "
                              f"{self.start}, count {self.count}")
        if not 0 <= self.level <= 1:
            raise ConfigError(f"faults.dark.level must be in [0, 1], found {self.level}")


@dataclass
class DropFault:
    """Frame sets (or single cameras' images) that were never recorded."""
    start: int = 0                       # first dropped frame set
    count: int = 1                       # number of dropped frame sets
    cameras: list[str] | None = None     # cameras whose images are missing (None: all cameras,
    #                                      the frame sets are missing from the sequence)

    def validate(self) -> None:
        if self.start < 0 or self.count < 1:
            raise ConfigError(f"faults.drop: start must be >= 0 and count >= 1, found start "
                              f"{self.start}, count {self.count}")
        if self.cameras is not None and not self.cameras:
            raise ConfigError("faults.drop.cameras must name at least one camera (omit it for "
                              "all cameras)")


@dataclass
class FogFault:
    """A fog bank (low contrast; textureless at visibility 0) for some frame sets."""
    start: int = 0                       # first frame set at full density
    count: int = 1                       # frame sets at full density
    visibility_m: float = 0.0            # meteorological visibility inside (m; 0: white-out)
    ramp: int = 0                        # frame sets of thickening before / clearing after
    airlight: float = 180.0              # grey level of the fog (radiance units, 0..255)

    def validate(self) -> None:
        if self.start < 0 or self.count < 1 or self.ramp < 0:
            raise ConfigError(f"faults.fog: start and ramp must be >= 0 and count >= 1, found "
                              f"start {self.start}, count {self.count}, ramp {self.ramp}")
        if self.visibility_m < 0:
            raise ConfigError(f"faults.fog.visibility_m must be >= 0, found {self.visibility_m}")
        if not 0 <= self.airlight <= 255:
            raise ConfigError(f"faults.fog.airlight must be in [0, 255], found {self.airlight}")


@dataclass
class BlurFault:
    """Motion blur: integration over an exposure centred on each frame timestamp."""
    exposure: float = 0.0                # exposure time in frame intervals (0: off; at most 1)
    samples: int = 8                     # sub-exposure samples along the motion
    method: Literal["reproject", "render"] = "reproject"   # image-path averaging or re-renders
    start: int = 0                       # first blurred frame set
    count: int | None = None             # blurred frame sets (None: all from start)

    def validate(self) -> None:
        if not 0 <= self.exposure <= 1:
            raise ConfigError(f"faults.blur.exposure must be in [0, 1] frame intervals, found "
                              f"{self.exposure}")
        if self.samples < 2:
            raise ConfigError(f"faults.blur.samples must be >= 2, found {self.samples}")
        if self.start < 0 or (self.count is not None and self.count < 1):
            raise ConfigError("faults.blur: start must be >= 0 and count >= 1")


@dataclass
class FaultSpec:
    """Image-formation faults of a simulated sequence (docs/faults.md)."""
    dark: list[DarkFault] = field(default_factory=list)    # dark cameras
    drop: list[DropFault] = field(default_factory=list)    # missing frame sets / images
    fog: list[FogFault] = field(default_factory=list)      # fog banks (textureless segments)
    blur: BlurFault = field(default_factory=BlurFault)     # motion blur

    def validate(self) -> None:
        for part in (*self.dark, *self.drop, *self.fog, self.blur):
            part.validate()

    @property
    def active(self) -> bool:
        return bool(self.dark or self.drop or self.fog or self.blur.exposure > 0)


# ============================================================================ the plan
class FaultPlan:
    """The faults of a config resolved per frame set and camera."""

    def __init__(self, spec: FaultSpec, n_frames: int, camera_names: list[str], rate_hz: float):
        spec.validate()
        F, C = n_frames, len(camera_names)
        self.spec = spec
        self.rate_hz = float(rate_hz)

        def cam_index(name: str, what: str) -> int:
            if name not in camera_names:
                raise ConfigError(f"faults.{what}: the rig has no camera {name!r} (cameras: "
                                  f"{', '.join(camera_names)})")
            return camera_names.index(name)

        def frames(start: int, count: int, what: str) -> slice:
            if start >= F:
                raise ConfigError(f"faults.{what}: start {start} is beyond the last frame set "
                                  f"({F - 1})")
            return slice(start, min(F, start + count))

        self.dark_level = np.ones((F, C), np.float32)
        for d in spec.dark:
            self.dark_level[frames(d.start, d.count, "dark"), cam_index(d.camera, "dark")] = \
                d.level
        self.missing = np.zeros((F, C), bool)
        for d in spec.drop:
            cams = (range(C) if d.cameras is None
                    else [cam_index(n, "drop.cameras") for n in d.cameras])
            for c in cams:
                self.missing[frames(d.start, d.count, "drop"), c] = True
        self.visibility = np.full(F, np.inf)
        for fg in spec.fog:
            sl = frames(fg.start, fg.count, "fog")
            v_in = max(fg.visibility_m, 1.0)          # ramps: from 20 km down to >= 1 m
            for i in range(1, fg.ramp + 1):
                a = 1.0 - i / (fg.ramp + 1)            # 1 next to the fog, -> 0 far from it
                v = math.exp(math.log(CLEAR_VISIBILITY_M) * (1 - a) + math.log(v_in) * a)
                for f in (sl.start - i, sl.stop - 1 + i):
                    if 0 <= f < F:
                        self.visibility[f] = min(self.visibility[f], v)
            self.visibility[sl] = fg.visibility_m
        self.airlight = np.full(F, 180.0)
        for fg in spec.fog:
            lo, hi = max(0, fg.start - fg.ramp), min(F, fg.start + fg.count + fg.ramp)
            self.airlight[lo:hi] = fg.airlight
        b = spec.blur
        self.blurred = np.zeros(F, bool)
        if b.exposure > 0:
            stop = F if b.count is None else min(F, b.start + b.count)
            self.blurred[b.start:stop] = True
        #: frame sets written at all (not dropped by every camera)
        self.kept = np.flatnonzero(~self.missing.all(axis=1))
        if len(self.kept) == 0:
            raise ConfigError("faults.drop removes every frame set")

    def fogged(self, f: int) -> bool:
        return bool(np.isfinite(self.visibility[f]))

    def sub_times(self, f: int) -> np.ndarray:
        """Sample times (s) of the exposure of frame set f, centred on its timestamp."""
        b = self.spec.blur
        e = b.exposure / self.rate_hz
        k = np.arange(b.samples)
        return f / self.rate_hz + e * ((k + 0.5) / b.samples - 0.5)

    def truth(self, camera_names: list[str], frame_names: list[str]) -> dict:
        """Plain-data summary for truth/faults.json (blur lengths are added by the stage)."""
        F, C = self.missing.shape
        out: dict = {"config": None, "clock_frames": F, "frame_sets_written": len(self.kept),
                     "frame_names": list(frame_names)}
        out["dropped_frame_sets"] = [int(f) for f in np.flatnonzero(self.missing.all(axis=1))]
        part = self.missing & ~self.missing.all(axis=1, keepdims=True)
        out["missing_images"] = {camera_names[c]: [int(f) for f in np.flatnonzero(part[:, c])]
                                 for c in range(C) if part[:, c].any()}
        out["dark"] = {camera_names[c]: [int(f) for f in np.flatnonzero(self.dark_level[:, c] < 1)]
                       for c in range(C) if (self.dark_level[:, c] < 1).any()}
        out["fog_visibility_m"] = {int(f): float(self.visibility[f])
                                   for f in np.flatnonzero(np.isfinite(self.visibility))}
        out["blurred_frame_sets"] = [int(f) for f in np.flatnonzero(self.blurred)]
        return out


# ============================================================================ image faults
def apply_fog(values: np.ndarray, hits, visibility: float, airlight: float) -> np.ndarray:
    """Koschmieder fog on one camera's radiance (rows of `hits`): tau L + (1 - tau) A."""
    if visibility <= 0:
        return np.full_like(values, np.float32(airlight))
    d = hits.hit.t.astype(np.float64)                       # inf for the sky
    tau = np.exp(-3.0 * d / visibility).astype(np.float32)
    return tau * values + (1 - tau) * np.float32(airlight)


def _scene_points(hits) -> tuple[np.ndarray, np.ndarray]:
    """World points (N,3) of the pixels and a mask of those at infinity (sky: directions)."""
    d = hits.dirs.astype(np.float64)
    t = hits.hit.t.astype(np.float64)
    inf = ~np.isfinite(t)
    P = hits.origin[None, :] + np.where(inf, 0.0, t)[:, None] * d
    P[inf] = d[inf]
    return P, inf


def pixel_paths(camera, hits, uv: np.ndarray, cam_from_world: list[tuple[np.ndarray, np.ndarray]]
                ) -> tuple[np.ndarray, np.ndarray]:
    """Image positions (K,N,2) of every pixel's true scene point under poses cam_from_world[k]
    and validity (K,N) (in the field of view); one projection call for all poses."""
    P, inf = _scene_points(hits)
    fin = np.where(inf, 0.0, 1.0)[:, None]
    K, N = len(cam_from_world), len(uv)
    # rows R P (einsum, not BLAS: BLAS threads contend with the renderer's and OpenCV's)
    Xc = np.concatenate([np.einsum("ij,nj->ni", R, P) + fin * np.asarray(t)[None, :]
                         for R, t in cam_from_world])
    pix, valid = camera.project(Xc)
    pix, valid = pix.reshape(K, N, 2), valid.reshape(K, N)
    valid &= np.isfinite(pix).all(axis=2)
    out = np.where(valid[..., None], pix, uv[None])
    return out, valid


def blur_reproject(values: np.ndarray, cr, camera, hits, pose_start, pose_end, samples: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Motion-blurred radiance of one camera (rows of `cr`) and each pixel's blur length (px).

    `pose_start`, `pose_end`: cam_from_world (R, t) at the start and end of the exposure; the
    render (`values`, `hits`) is at mid-exposure. Every pixel is averaged along the image path of
    its scene point (piecewise linear start -> mid -> end, `samples` points at the mid-points of
    equal sub-intervals), gathered from the sharp image (normalised by the field-of-view mask).
    """
    h, w = cr.shape
    uv = cr.uv
    ends, ok = pixel_paths(camera, hits, uv, [pose_start, pose_end])
    both = (ok[0] & ok[1])[:, None]
    w_start = np.where(both, ends[0] - uv, 0.0).astype(np.float32)   # flow mid -> start
    w_end = np.where(both, ends[1] - uv, 0.0).astype(np.float32)
    length = np.hypot(w_start[:, 0], w_start[:, 1]) + np.hypot(w_end[:, 0], w_end[:, 1])
    # image and mask in two channels: one remap per sample gathers both
    src = np.zeros((h * w, 2), np.float32)
    src[cr.pix, 0] = values
    src[cr.pix, 1] = 1.0
    src = src.reshape(h, w, 2)
    uv32 = uv.astype(np.float32)
    mx = np.zeros(h * w, np.float32)
    my = np.zeros(h * w, np.float32)
    acc = np.zeros((len(uv), 2), np.float32)
    for k in range(samples):
        s = np.float32(-1.0 + (2 * k + 1) / samples)        # in (-1, 1): start .. end
        at = uv32 - ((-s) * w_start if s < 0 else s * w_end)
        mx[cr.pix] = at[:, 0]
        my[cr.pix] = at[:, 1]
        acc += cv2.remap(src, mx.reshape(h, w), my.reshape(h, w), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0).reshape(h * w, 2)[cr.pix]
    wsum = acc[:, 1]
    out = np.where(wsum > 1e-3, acc[:, 0] / np.maximum(wsum, 1e-3), values).astype(np.float32)
    return out, length


def blur_lengths_render(cr, camera, hits, pose_start, pose_end) -> np.ndarray:
    """Blur length (px) of every pixel between the exposure's start and end poses."""
    uv = cr.uv
    ends, ok = pixel_paths(camera, hits, uv, [pose_start, pose_end])
    both = ok[0] & ok[1]
    L = np.linalg.norm(ends[0] - uv, axis=1) + np.linalg.norm(ends[1] - uv, axis=1)
    return np.where(both, L, 0.0).astype(np.float32)


# ============================================================================ input faults
def corrupt_tracks(tracks, rig, fraction: float = 0.1, seed: int = 0,
                   mode: Literal["random", "offset"] = "random"):
    """A copy of `tracks` in which `fraction` of the track ids carry wrong observations.

    `random`: every observation of a chosen track becomes a uniformly random pixel inside its
    camera's field of view (independent per observation: gross outliers); `offset`: all
    observations of a chosen track in one camera are shifted by one random vector of 5-20 px
    (a consistently wrong track). Rays are recomputed from the pixels with the rig's models.
    Returns (tracks, corrupted track ids (sorted)). `stats["faults"]` records what was done.
    """
    if not 0 <= fraction <= 1:
        raise ConfigError(f"fraction must be in [0, 1], found {fraction}")
    rng = np.random.default_rng([int(seed), 7])
    ids = np.unique(tracks.track_id)
    n_bad = int(round(fraction * len(ids)))
    bad = np.sort(rng.choice(ids, n_bad, replace=False)) if n_bad else ids[:0]
    out = tracks.select(np.arange(len(tracks)))
    pixel = out.pixel.astype(np.float64).copy()
    ray = out.ray.astype(np.float64).copy()
    rows = np.isin(out.track_id, bad)
    for c, rc in enumerate(rig.cameras):
        sel = np.flatnonzero(rows & (out.camera == c))
        if sel.size == 0:
            continue
        cam = rc.camera
        if mode == "random":
            vv, uu = np.nonzero(cam.valid_mask())
            pick = rng.integers(len(uu), size=sel.size)
            px = np.column_stack([uu[pick], vv[pick]]) + rng.uniform(-0.5, 0.5, (sel.size, 2))
        elif mode == "offset":
            tid = out.track_id[sel]
            u_ids, inv = np.unique(tid, return_inverse=True)
            ang = rng.uniform(0, 2 * math.pi, len(u_ids))
            mag = rng.uniform(5.0, 20.0, len(u_ids))
            off = np.column_stack([np.cos(ang), np.sin(ang)]) * mag[:, None]
            px = pixel[sel] + off[inv]
            inside = cam.valid_mask()
            iu = np.clip(np.rint(px[:, 0]).astype(int), 0, cam.width - 1)
            iv = np.clip(np.rint(px[:, 1]).astype(int), 0, cam.height - 1)
            keep = inside[iv, iu]
            px = np.where(keep[:, None], px, pixel[sel] - off[inv])
        else:
            raise ConfigError(f"mode must be 'random' or 'offset', found {mode!r}")
        pixel[sel] = px
        ray[sel] = cam.unproject(px)
    out.pixel = pixel.astype(np.float32)
    out.ray = ray.astype(np.float32)
    out.stats = dict(out.stats)
    out.stats["faults"] = {"corrupted_tracks": int(n_bad), "of_tracks": int(len(ids)),
                           "corrupted_observations": int(rows.sum()),
                           "fraction": float(fraction), "mode": mode, "seed": int(seed)}
    return out, bad


def perturb_rig(rig, camera: str | int, angle_deg: float = 1.0,
                axis=(1.0, 1.0, 0.0)):
    """A copy of `rig` whose camera `camera` is rotated by `angle_deg` about `axis` (camera
    frame, normalised) through its projection centre: cam_from_rig' = R(axis, angle) cam_from_rig
    (the centre stays, the orientation is off by exactly `angle_deg`)."""
    from mvba.geometry import Rigid3, matrix_to_quat, so3_exp

    k = rig.index(camera) if isinstance(camera, str) else int(camera)
    a = np.asarray(axis, float)
    if a.shape != (3,) or not np.linalg.norm(a) > 0:
        raise ConfigError(f"axis must be a non-zero 3-vector, found {axis!r}")
    dR = so3_exp(a / np.linalg.norm(a) * math.radians(angle_deg))
    old = rig.cameras[k].cam_from_rig
    R = dR @ old.rotation_matrix
    t = dR @ np.asarray(old.translation, float)
    return rig.replace_camera(k, cam_from_rig=Rigid3(matrix_to_quat(R), t))


def misaligned_rig(rig, names, angle_deg: float, shift_m: float, axis=(0.3, 1.0, 0.2),
                   direction=(1.0, -0.5, 0.4)):
    """`rig` with the cameras `names` rotated by `angle_deg` about `axis` through their
    centres (`perturb_rig`) and shifted by `shift_m` along `direction` (camera frame), with a
    sigma block that admits it: rotation sigma = the angle, translation sigma = the shift (per
    component), the intrinsics' sigma as before (issue 12's perturbed backward pair)."""
    from mvba.geometry import Rigid3
    from mvba.rig import CalibrationSigma

    d = np.asarray(direction, float) / np.linalg.norm(direction) * shift_m
    for name in names:
        rig = perturb_rig(rig, name, angle_deg, axis)
        c = rig.index(name)
        T = rig.cameras[c].cam_from_rig
        rig = rig.replace_camera(c, cam_from_rig=Rigid3(T.rotation_wxyz,
                                                       np.asarray(T.translation) + d))
        sig = rig.cameras[c].sigma
        rig = rig.replace_camera(c, sigma=CalibrationSigma(
            sig.params, np.full(3, np.radians(angle_deg)), np.full(3, shift_m)))
    return rig


__all__ = ["DarkFault", "DropFault", "FogFault", "BlurFault", "FaultSpec", "FaultPlan",
           "apply_fog", "blur_reproject", "pixel_paths", "corrupt_tracks", "perturb_rig",
           "misaligned_rig", "CLEAR_VISIBILITY_M"]
