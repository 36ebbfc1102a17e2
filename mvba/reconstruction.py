"""`mvba reconstruct`: keyframes and incremental bundle adjustment with points at infinity.

The pipeline of Schneider, Läbe & Förstner (2013) on a tracks file (docs/incremental_ba.md):

1. **Map initialisation** by forward intersection of the stereo-associated rays (a track id seen
   by both cameras of a stereo pair) in the first usable frame set; the rig is metric, so is the
   map. A rig without stereo pairs starts from a two-view relative pose on rays (scale arbitrary,
   stated in report.json and the log).
2. **Spatial resection** of every frame set from all cameras' rays to mapped points: robust IRLS
   from the previous pose (`mvba.estimation.resection`), gP3P RANSAC when that fails (tracking
   loss, first frame set after a gap).
3. **Keyframes** (`mvba.keyframes`): moved >= d, turned >= a, or too few mapped tracks.
4. **Forward intersection** of new tracks at keyframes from all their keyframe rays
   (`mvba.estimation.intersection`, homogeneous: far points stay points at infinity); a point
   needs two rays from distinct centres (two keyframes, or a stereo pair).
5. **Incremental bundle adjustment** after each keyframe (`mvba.ba.RayBundleAdjuster`).
6. **Map segments**: when the map is lost for good (a frame set not registered and no track with
   a map point seen from it on), a new map is initialised from the stereo pairs of the next
   frame set that has enough of them: a new segment with its own solver and gauge. The model
   holds the segment with most registered frame sets; report.json lists every segment.
7. At the end: every non-keyframe is resected again against the final map, the batch mode of the
   same solver is run on the same factors (incremental vs batch), covariances are computed and
   the outputs of docs/formats.md §5 are written atomically.

`run_reconstruction(tracks, rig, config)` is the in-memory core (tests and the benchmark feed it
synthetic tracks directly); `reconstruct(config, tracks_path, rig_path, out_dir, ...)` is the
stage function that reads the files, runs it and writes the workspace.
"""
from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

import numpy as np

from mvba.ba.solver import RayBundleAdjuster, SolverOptions
from mvba.config import load_config, to_dict
from mvba.errors import ConfigError, EstimationError, InputError
from mvba.geo.incremental import GnssPriorConfig, GnssPriors
from mvba.geometry import GON_PER_RAD, orthonormalize, rotation_angle
from mvba.keyframes import KeyframeConfig, keyframe_decision
from mvba.model import SparseModel
from mvba.results import BatchComparison, ReconstructionCounts, ReconstructionTiming
from mvba.rig import Rig
from mvba.tracking.store import Tracks

logger = logging.getLogger(__name__)

__all__ = ["ReconstructConfig", "InitConfig", "ResectionConfig", "IntersectionConfig",
           "ReconstructionResult", "run_reconstruction", "reconstruct",
           "evaluate_against_groundtruth", "orientation_alignment", "write_outputs"]


# ============================================================================ configuration
@dataclass
class InitConfig:
    """Map initialisation."""
    search_frames: int = 30               # look for the first usable frame set among the first N
    min_points: int = 30                  # stereo points (accepted intersections) needed
    min_finite_points: int = 15           # of which finite (not at infinity)
    relative_pose_min_parallax_deg: float = 2.0  # rig without stereo pairs: median parallax needed
    relative_pose_min_tracks: int = 40    # rig without stereo pairs: tracks common to both frames
    max_iterations: int = 30              # LM iterations that converge the initial map
    new_segments: bool = True             # map lost for good (no mapped track seen again): start
    #                                       a new map (segment) from stereo pairs; the model holds
    #                                       the largest segment, report.json every segment
    segment_min_frames: int = 5           # a new segment with fewer registered frame sets: dropped

    def validate(self) -> None:
        if self.search_frames < 1:
            raise ConfigError(f"init.search_frames must be >= 1, found {self.search_frames}")
        if self.segment_min_frames < 1:
            raise ConfigError(f"init.segment_min_frames must be >= 1, found "
                              f"{self.segment_min_frames}")
        for name in ("min_points", "min_finite_points"):
            if getattr(self, name) < 3:
                raise ConfigError(f"init.{name} must be >= 3, found {getattr(self, name)}")


@dataclass
class ResectionConfig:
    """Spatial resection of each frame set (mvba.estimation.resection)."""
    kernel: Literal["huber", "cauchy", "tukey", "none"] = "huber"  # robust IRLS kernel
    outlier_k: float = 3.5                # rays off by more than this many sigma are eliminated
    max_iterations: int = 10              # IRLS iteration limit
    min_inliers: int = 12                 # fewer inlier rays: the frame set is not registered
    min_inlier_ratio: float = 0.3         # fewer inliers than this fraction of mapped rays: failure
    max_sigma0: float = 3.0               # a posteriori sigma0 above this: failure (wrong pose)
    ransac_threshold_k: float = 3.5       # gP3P RANSAC inlier threshold (sigma)
    ransac_max_iterations: int = 2000     # gP3P RANSAC sample limit


@dataclass
class IntersectionConfig:
    """Forward intersection of new points at keyframes (mvba.estimation.intersection)."""
    max_normalized_error: float = 4.0     # a ray off by more than this many sigma is an outlier
    infinity_k: float = 3.0               # a point is finite only if Xh > infinity_k * sigma(Xh)
    retries: int = 1                      # re-intersect without the outlier rays this many times


@dataclass
class ReconstructConfig:
    """Configuration of `mvba reconstruct` (configs/reconstruct.yaml)."""
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)   # keyframe selection
    init: InitConfig = field(default_factory=InitConfig)                # map initialisation
    resection: ResectionConfig = field(default_factory=ResectionConfig)  # per frame set
    intersection: IntersectionConfig = field(default_factory=IntersectionConfig)  # new points
    ba: SolverOptions = field(default_factory=SolverOptions)            # incremental/batch BA
    # rays farther from their prediction (Mahalanobis) skip the BA
    ba_gate_sigma: float = 12.0
    final_updates: int = 3                # extra incremental updates (no new factors) at the end
    final_relin_threshold: float = 0.2    # ... with this re-linearisation threshold (sigma)
    batch: bool = True                    # also run the batch mode of the solver (inc vs batch)
    refine_frames: bool = True            # re-resect non-keyframes against the final map
    constant_velocity: bool = True        # resection prior: previous pose + last motion
    point_uncertainty: bool = True        # resection: ray sigma includes the point's uncertainty
    min_registered_fraction: float = 0.5  # fewer registered frame sets: fail, write nothing
    infinity_k: float = 3.0               # output: point at infinity if |Xh| <= k sigma(Xh)
    far_sphere_radius: float | None = None  # points.ply: far points on this sphere (m; None: auto)
    # GNSS position priors in the incremental BA (the map then in ENU; docs/georeferencing.md)
    gnss: GnssPriorConfig = field(default_factory=GnssPriorConfig)
    images: str | None = None             # points.ply coloured from this sequence's images
    bag_topics: dict | None = None        # ... a ROS bag's {camera: topic}
    plots: bool = True                    # write PNG plots
    seed: int = 0                         # seed of every random choice (RANSAC)
    # weighting of the BA's ray factors: "isotropic" (the scalar ray_sigma) or "exact" (the
    # 2x2 square-root information of the pixel noise, `CameraModel.ray_sqrt_information`)
    ray_weighting: Literal["isotropic", "exact"] = "isotropic"

    def validate(self) -> None:
        if self.ray_weighting not in ("isotropic", "exact"):
            raise ConfigError("ray_weighting must be 'isotropic' or 'exact', found "
                              f"{self.ray_weighting!r}")
        self.keyframes.validate()
        self.init.validate()
        self.gnss.validate()
        if not 0.0 <= self.min_registered_fraction <= 1.0:
            raise ConfigError(f"min_registered_fraction must be in [0, 1], found "
                              f"{self.min_registered_fraction}")
        if self.far_sphere_radius is not None and not self.far_sphere_radius > 0:
            raise ConfigError(f"far_sphere_radius must be > 0 (or null: automatic), found "
                              f"{self.far_sphere_radius}")


# ============================================================================ result
@dataclass
class ReconstructionResult:
    """Everything `run_reconstruction` produced (the stage function writes it to files)."""
    model: SparseModel                    # final (incremental) solution
    keyframe_stats: list[dict]            # per keyframe: frame, timings, counts
    frame_stats: list[dict]               # per frame set: registered, inliers, iterations, ...
    warnings: list[str]
    counts: ReconstructionCounts
    batch: BatchComparison | None         # batch solve and incremental-vs-batch deviations
    batch_poses: tuple[np.ndarray, np.ndarray] | None   # keyframe rig_from_world of the batch
    point_at_infinity: np.ndarray         # (P,) bool, rows of model.points
    point_sigma_dir: np.ndarray           # (P,) angular std of the point direction (rad)
    point_xh_ratio: np.ndarray            # (P,) |Xh| / sigma(Xh) in the anchor frame
    scale_arbitrary: bool
    timing: ReconstructionTiming
    solver: RayBundleAdjuster | None = None
    solver_point_track_ids: np.ndarray | None = None   # (solver points,) track id of each
    solver_factor_rows: np.ndarray | None = None       # (solver factors,) row of tracks (sorted)
    segments: list[dict] = field(default_factory=list)  # map segments (report.json "segments")
    gnss_priors: dict | None = None    # the model segment's GNSS priors (report.json)
    segment_models: list[SparseModel | None] = field(default_factory=list)  # per segment (None:
    #                                                     the model itself)


# ============================================================================ helpers
def _centres_rig(rig: Rig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    Rc, tc = rig.cam_from_rig_arrays()
    c_rig = -np.einsum("cji,cj->ci", Rc, tc)                  # camera centres in the rig frame
    return Rc, tc, c_rig


def _world_rays(R: np.ndarray, t: np.ndarray, Rc: np.ndarray, c_rig: np.ndarray,
                cam: np.ndarray, ray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera centres (N, 3) and ray directions (N, 3) in the world for rig poses R (N,3,3),
    t (N,3) (rig_from_world), cameras cam (N,), camera-frame rays (N, 3)."""
    RT = np.swapaxes(R, 1, 2)
    centres = np.einsum("nij,nj->ni", RT, c_rig[cam] - t)
    dirs = np.einsum("nij,nj->ni", RT, np.einsum("nji,nj->ni", Rc[cam], ray))
    return centres, dirs


def _rig_centre(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return -R.T @ t


def _rot_angle(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle(s) (rad) between rotations Ra and Rb (..., 3, 3)."""
    return rotation_angle(Ra @ np.swapaxes(Rb, -1, -2))


def _observation_sigma(tracks: Tracks, rig: Rig) -> np.ndarray:
    sig = np.empty(len(tracks))
    for c, rc in enumerate(rig.cameras):
        m = tracks.camera == c
        if np.any(m):
            sig[m] = rc.camera.ray_sigma(tracks.pixel[m].astype(float), rc.pixel_sigma)
    return sig


def ray_sqrt_information(rig: Rig, cam: np.ndarray, px: np.ndarray,
                         sigma: np.ndarray) -> np.ndarray:
    """(n, 2, 2) square-root information of the rays of pixels `px` (n, 2) in cameras `cam`
    (n,) (the exact weighting of the pixel noise, `CameraModel.ray_sqrt_information`); where
    it has none (zeros, e.g. the model's singular centre) the isotropic ``I / sigma`` (n,)."""
    px = np.asarray(px, float)
    W = np.zeros((len(cam), 2, 2))
    for c, rc in enumerate(rig.cameras):
        m = cam == c
        if np.any(m):
            W[m] = rc.camera.ray_sqrt_information(px[m], rc.pixel_sigma)
    none = ~np.any(W != 0.0, axis=(1, 2)) & np.isfinite(sigma) & (sigma > 0)
    W[none] = np.eye(2) / sigma[none, None, None]
    return W


def _observation_rays(tracks: Tracks, rig: Rig, recompute: bool) -> np.ndarray:
    if not recompute:
        r = tracks.ray.astype(float)
        return r / np.linalg.norm(r, axis=1, keepdims=True)
    rays = np.empty((len(tracks), 3))
    for c, rc in enumerate(rig.cameras):
        m = tracks.camera == c
        if np.any(m):
            rays[m] = rc.camera.unproject(tracks.pixel[m].astype(float))
    return rays


# ============================================================================ the pipeline
class _Pipeline:
    """State of one incremental reconstruction (see the module docstring)."""

    def __init__(self, tracks: Tracks, rig: Rig, cfg: ReconstructConfig, rays: np.ndarray,
                 sigma: np.ndarray, start: int = 0):
        self.cfg = cfg
        self.start = start          # frame range of this map segment: [start, end)
        self.end = tracks.num_frames
        self.tracks = tracks
        self.rig = rig
        self.F = tracks.num_frames
        self.off = tracks.frame_slices()
        self.cam = tracks.camera.astype(np.int64)
        self.ray = rays
        self.sigma = sigma
        self.uid, self.tix = np.unique(tracks.track_id, return_inverse=True)
        T = len(self.uid)
        self.point_of = np.full(T, -1, np.int64)          # BA point of each track
        self.state = np.zeros(T, np.int8)                  # 0 pending, 1 mapped, 2 bad
        self.fails = np.zeros(T, np.int8)
        self.Rc, self.tc, self.c_rig = _centres_rig(rig)
        self.ba = RayBundleAdjuster(self.Rc, self.tc, cfg.ba)
        # the solver's points as the pipeline uses them (views of growable buffers)
        self._pt_buf = {"Xw": np.zeros((0, 4)), "Xl": np.zeros((0, 4)),
                        "anchor": np.zeros((0, 3)), "Cl": np.zeros((0, 3, 3)),
                        "pt_active": np.zeros(0, bool)}
        for name, buf in self._pt_buf.items():
            setattr(self, name, buf)
        self.factor_rows: list[np.ndarray] = []           # tracks row of every BA factor
        self.kf_frames: list[int] = []
        self.pend_rows = np.zeros(0, np.int64)             # pending keyframe observations
        self.pend_kf = np.zeros(0, np.int64)
        self.R = np.full((self.F, 3, 3), np.nan)
        self.t = np.full((self.F, 3), np.nan)
        self.frame_info: list[dict] = [dict(frame=f, registered=False) for f in range(self.F)]
        self.kf_stats: list[dict] = []
        self.warnings: list[str] = []
        self.held_poses_warned = 0        # keyframe poses without rays reported so far
        self.scale_arbitrary = False
        self.mapped_at_last_kf = 0
        self.entered_at_infinity = np.zeros(0, bool)   # per BA point: intersected at infinity
        self.raw = None          # (frame, R, t) of the last raw resection
        self.motion = None       # (frame, dR, dt): rig_f_from_rig_{f-1} between raw resections
        # last frame set each track is seen in (a map no mapped track reaches again is lost)
        self.last_seen = np.full(T, -1, np.int64)
        np.maximum.at(self.last_seen, self.tix, tracks.frame.astype(np.int64))
        self.gnss = GnssPriors(cfg.gnss, tracks.timestamps) if cfg.gnss.path else None

    # ------------------------------------------------------------------ small utilities
    def rows(self, f: int) -> np.ndarray:
        return np.arange(self.off[f], self.off[f + 1])

    def mapped_rows(self, f: int) -> tuple[np.ndarray, np.ndarray]:
        """(rows, points) of frame set `f`'s observations of active map points (the points
        of the current update, not yet copied from the solver, left out)."""
        rows = self.rows(f)
        pts = self.point_of[self.tix[rows]]
        m = (pts >= 0) & (pts < len(self.pt_active))
        m[m] &= self.pt_active[pts[m]]
        return rows[m], pts[m]

    def transform_world(self, R: np.ndarray, t: np.ndarray) -> None:
        """The pipeline's poses and points into a new world ``x_new = R x + t`` (after the
        solver's `transform_world`): registered frame poses, the last raw resection, and
        every point from the solver."""
        reg = np.isfinite(self.t[:, 0])
        self.R[reg] = self.R[reg] @ R.T
        self.t[reg] = self.t[reg] - np.einsum("fab,b->fa", self.R[reg], t)
        if self.raw is not None:
            f, Rr, tr = self.raw
            Rr = Rr @ R.T
            self.raw = (f, Rr, tr - Rr @ t)
        self._refresh_points()
        self.anchor[:] = self.ba.points.A[:len(self.anchor)]

    def warn(self, msg: str) -> None:
        logger.warning(msg)
        self.warnings.append(msg)

    def stereo_tracks(self, f: int) -> int:
        """Number of tracks seen by both cameras of a stereo pair in frame set f."""
        rows = self.rows(f)
        return sum(len(np.intersect1d(self.tix[rows[self.cam[rows] == a]],
                                      self.tix[rows[self.cam[rows] == b]]))
                   for a, b in self.rig.stereo_pairs)

    def map_lost_for_good(self, f: int) -> bool:
        """True when no track with a map point is seen at frame set f or later: the map cannot
        be reached again (new points need a registered keyframe, which needs mapped tracks)."""
        mapped = self.point_of >= 0
        return not np.any(self.last_seen[mapped] >= f)

    def _refresh_points(self) -> None:
        """Copy the solver's point estimates, anchors, conditional covariances and activity
        into the pipeline's arrays: only the points the solver changed since the last call
        (all of them after a batch solve)."""
        ba = self.ba
        ids = ba.take_changed_points()
        n = ba.num_points
        if ids is None or len(self.Xw) == 0:
            ids = np.arange(n)
        old = len(self.Xw)
        if n > old:
            for name, buf in self._pt_buf.items():
                if len(buf) < n:       # capacity doubling: O(1) amortised per new point
                    new = np.zeros((max(n, 2 * len(buf)),) + buf.shape[1:], buf.dtype)
                    new[:old] = buf[:old]
                    self._pt_buf[name] = buf = new
                setattr(self, name, buf[:n])
            self.anchor[old:n] = ba.points.A[old:n]
        # the solver's estimate may lie slightly "beyond infinity" (Xh < 0 within its noise);
        # other modules take DESIGN's Xh >= 0 convention (and flip X -> -X, the antipodal
        # direction): hand them the constrained estimate at infinity, [X0 / |X0|, 0]
        Xw = ba.point_estimates(ids=ids)
        Xl = ba.point_estimates(local=True, ids=ids)
        neg = Xw[:, 3] < 0
        # at infinity the direction is the one from the anchor (X0 of the local point), not
        # X0 + A Xh of the world point, which is off by |A| |Xh|
        Xw[neg] = np.concatenate([Xl[neg, :3] / np.linalg.norm(Xl[neg, :3], axis=1,
                                                                keepdims=True),
                                  np.zeros((int(neg.sum()), 1))], axis=1)
        self.Xw[ids] = Xw
        self.Xl[ids] = Xl
        self.Cl[ids] = ba.point_conditional_covariances(ids)
        self.pt_active[ids] = ba.points.active[ids]

    def _point_sigma(self, pts: np.ndarray, rows: np.ndarray, R: np.ndarray,
                     t: np.ndarray) -> np.ndarray:
        """Angular std (N,) of the predicted rays of points `pts` seen in `rows` at pose (R, t)
        ((3, 3), (3,) or one per row (N, 3, 3), (N, 3)) due to the points' own uncertainty
        (isotropic part of J C J^T)."""
        from mvba.estimation.residuals import linearize_rays

        Rn = np.broadcast_to(R, (len(pts), 3, 3))
        tl = t + (Rn @ self.anchor[pts][:, :, None])[:, :, 0]    # rig_from_anchor
        L = linearize_rays(self.Xl[pts], Rn, tl, self.Rc[self.cam[rows]],
                           self.tc[self.cam[rows]], self.ray[rows], 1.0)
        D = L.d_point
        var = np.einsum("nai,nij,naj->n", D, self.Cl[pts], D) / 2.0
        return np.sqrt(np.maximum(var, 0.0))

    # ------------------------------------------------------------------ initialisation
    def initialise(self, frames: range | None = None) -> int:
        """Create the map at the first usable frame set of `frames` (default: the first
        `init.search_frames`); returns the frame of the first keyframe."""
        from mvba.estimation.intersection import REJECTED, intersect_rays

        cfg = self.cfg.init
        if not self.rig.stereo_pairs:
            return self._initialise_relative_pose()
        if frames is None:
            frames = range(min(self.F, cfg.search_frames))
        best = (-1, -1, -1, -1)    # (intersecting, finite, stereo tracks, first frame set)
        for f in frames:
            rows = self.rows(f)
            sel = []
            for a, b in self.rig.stereo_pairs:
                ra, rb = rows[self.cam[rows] == a], rows[self.cam[rows] == b]
                common = np.intersect1d(self.tix[ra], self.tix[rb])
                sel.append(np.concatenate([ra[np.isin(self.tix[ra], common)],
                                           rb[np.isin(self.tix[rb], common)]]))
            sel = np.concatenate(sel) if sel else np.zeros(0, np.int64)
            ut, local = np.unique(self.tix[sel], return_inverse=True)
            if len(ut) < cfg.min_points:
                best = max(best, (0, 0, len(ut), f), key=lambda b: b[:3])
                continue
            I = np.eye(3)[None].repeat(len(sel), 0)
            centres, dirs = _world_rays(I, np.zeros((len(sel), 3)), self.Rc, self.c_rig,
                                        self.cam[sel], self.ray[sel])
            res = intersect_rays(local, centres, dirs, self.sigma[sel], n_points=len(ut),
                                 max_normalized_error=self.cfg.intersection.max_normalized_error,
                                 infinity_k=self.cfg.intersection.infinity_k)
            ok = res.status != REJECTED
            n_fin = int(np.count_nonzero(res.finite))
            best = max(best, (int(ok.sum()), n_fin, len(ut), f), key=lambda b: b[:3])
            if ok.sum() < cfg.min_points or n_fin < cfg.min_finite_points:
                continue
            k = self.ba.add_pose(np.eye(3), np.zeros(3))
            self.kf_frames.append(f)
            self.R[f], self.t[f] = np.eye(3), np.zeros(3)
            self.frame_info[f].update(registered=True, keyframe=0, method="init",
                                      inliers=int(ok.sum()), iterations=0)
            keep = ok[local]
            self._add_new_points(ut[ok], res.X[ok], np.zeros(3), sel[keep],
                                 np.full(int(keep.sum()), k),
                                 np.searchsorted(ut[ok], self.tix[sel[keep]]))
            # the frame's other rows become pending observations of keyframe 0
            rest = rows[self.state[self.tix[rows]] == 0]
            self._add_pending(rest, k)
            self._converge_initial_map()
            st = self.ba.update()
            self._refresh_points()
            self._record_keyframe(f, k, st, reason="init")
            self.mapped_at_last_kf = int(np.count_nonzero(self.state[self.tix[rows]] == 1))
            logger.info("map initialised at frame set %d from %d stereo points (%d finite)",
                        f, int(ok.sum()), n_fin)
            return f
        n_ok, n_fin, n_stereo, f_best = best
        found = (f"best: frame set {f_best} with {n_stereo} stereo-associated tracks, {n_ok} of "
                 f"them intersecting, {n_fin} finite" if f_best >= 0 else "no frame set")
        raise EstimationError(
            f"no stereo overlap at the start of the sequence: none of the first "
            f"{min(self.F, cfg.search_frames)} frame sets has {cfg.min_points} stereo-associated "
            f"tracks that intersect, {cfg.min_finite_points} of them finite ({found}); the map "
            "cannot be initialised metrically. Check stereo_pairs in rig.yaml and the tracker's "
            "cross-camera association, or raise init.search_frames")

    def _initialise_relative_pose(self) -> int:
        from mvba.estimation.intersection import REJECTED
        from mvba.estimation.relative_pose import relative_pose

        cfg = self.cfg.init
        first = next((f for f in range(self.F) if self.off[f + 1] > self.off[f]), None)
        if first is None:
            raise InputError("tracks file has no observations")
        r0 = self.rows(first)
        tried = 0
        window = range(first + 1, min(self.F, first + 1 + 4 * cfg.search_frames))
        for f1 in window:
            r1 = self.rows(f1)
            c, n_common = self._best_shared_camera(r0, r1)
            if n_common < cfg.relative_pose_min_tracks:
                continue
            a, b = r0[self.cam[r0] == c], r1[self.cam[r1] == c]
            common, ia, ib = np.intersect1d(self.tix[a], self.tix[b], return_indices=True)
            # median parallax of the rotation-compensated rays is unknown before the pose; test
            # after estimating it
            tried += 1
            res = relative_pose(self.ray[a[ia]], self.ray[b[ib]],
                                np.hypot(self.sigma[a[ia]], self.sigma[b[ib]]) / math.sqrt(2),
                                seed=self.cfg.seed,
                                min_parallax=math.radians(cfg.relative_pose_min_parallax_deg),
                                min_inliers=cfg.relative_pose_min_tracks)
            if not res.success:
                continue
            # cam2_from_cam1 -> rig poses (world = rig frame of `first`)
            Rcc, tcc = res.cam2_from_cam1_R, res.cam2_from_cam1_t
            Rc, tc = self.Rc[c], self.tc[c]
            R1 = Rc.T @ Rcc @ Rc
            t1 = Rc.T @ (Rcc @ tc + tcc - tc)
            rows, ut, local, ir = self._intersect_two_frame_sets(r0, r1, f1, R1, t1)
            ok = ir.status != REJECTED
            if ok.sum() < cfg.min_points or np.count_nonzero(ir.finite) < cfg.min_finite_points:
                continue
            self._start_map_from_two_frame_sets(first, f1, r0, r1, R1, t1, c, rows, ut, local,
                                                ir, res.iterations)
            return f1
        raise EstimationError(
            f"rig has no stereo pairs and no two-view relative pose could be estimated from "
            f"frame set {first} and the next {len(window)} frame sets ({tried} tried; "
            f"need {cfg.relative_pose_min_tracks} common tracks and "
            f"{cfg.relative_pose_min_parallax_deg} deg parallax)")

    def _best_shared_camera(self, r0: np.ndarray, r1: np.ndarray) -> tuple[int, int]:
        """The camera with most tracks seen in both row sets, and that number (-1, 0: none)."""
        best_c, best_n = -1, 0
        for c in range(len(self.rig)):
            n = len(np.intersect1d(self.tix[r0[self.cam[r0] == c]],
                                   self.tix[r1[self.cam[r1] == c]]))
            if n > best_n:
                best_c, best_n = c, n
        return best_c, best_n

    def _intersect_two_frame_sets(self, r0: np.ndarray, r1: np.ndarray, f1: int,
                                  R1: np.ndarray, t1: np.ndarray):
        """Intersect every track common to rows r0 (pose identity) and r1 (frame set f1, pose
        R1, t1), all cameras: (rows used, their track indices ut, row -> ut index, result)."""
        from mvba.estimation.intersection import intersect_rays

        rows = np.concatenate([r0, r1])
        both = np.intersect1d(self.tix[r0], self.tix[r1])
        rows = rows[np.isin(self.tix[rows], both)]
        ut, local = np.unique(self.tix[rows], return_inverse=True)
        isf1 = rows >= self.off[f1]
        Rr = np.where(isf1[:, None, None], R1[None], np.eye(3)[None])
        tr = np.where(isf1[:, None], t1[None], 0.0)
        centres, dirs = _world_rays(Rr, tr, self.Rc, self.c_rig, self.cam[rows],
                                    self.ray[rows])
        ir = intersect_rays(local, centres, dirs, self.sigma[rows], n_points=len(ut),
                            max_normalized_error=self.cfg.intersection.max_normalized_error,
                            infinity_k=self.cfg.intersection.infinity_k)
        return rows, ut, local, ir

    def _start_map_from_two_frame_sets(self, first: int, f1: int, r0: np.ndarray,
                                       r1: np.ndarray, R1: np.ndarray, t1: np.ndarray, c: int,
                                       rows: np.ndarray, ut: np.ndarray, local: np.ndarray, ir,
                                       iterations: int) -> None:
        """The map of a rig without stereo pairs: keyframes `first` (identity) and f1 (R1, t1),
        the accepted intersections as points, a scale prior on the baseline, converged."""
        from mvba.estimation.intersection import REJECTED

        ok = ir.status != REJECTED
        k0 = self.ba.add_pose(np.eye(3), np.zeros(3))
        k1 = self.ba.add_pose(R1, t1)
        self.kf_frames += [first, f1]
        for f, (R, t) in ((first, (np.eye(3), np.zeros(3))), (f1, (R1, t1))):
            self.R[f], self.t[f] = R, t
            self.frame_info[f].update(registered=True, keyframe=len(self.kf_frames) - 1,
                                      method="relative_pose", inliers=int(ok.sum()),
                                      iterations=iterations)
        keep = ok[local]
        kr = rows[keep]
        self._add_new_points(ut[ok], ir.X[ok], np.zeros(3), kr,
                             np.where(kr >= self.off[f1], k1, k0),
                             np.searchsorted(ut[ok], self.tix[kr]))
        self._add_pending(r0[self.state[self.tix[r0]] == 0], k0)
        self._add_pending(r1[self.state[self.tix[r1]] == 0], k1)
        # the scale gauge: a prior on the first baseline (central rigs have no scale
        # information at all; for rigs without overlap the camera offsets make it
        # observable only through rotation x offset, far too weakly to solve for:
        # measured, the LM then drifts to 4x the true baseline)
        self.ba.set_scale_prior(k1, float(np.linalg.norm(R1.T @ t1)), 1e-4)
        self.scale_arbitrary = True
        self.warn(f"rig has no stereo pairs: map initialised from a two-view relative pose "
                  f"(frame sets {first}, {f1}, camera {self.rig.names[c]}); the scale is "
                  "arbitrary (first baseline = 1 unit)")
        self._converge_initial_map()
        st = self.ba.update()
        self._refresh_points()
        self._record_keyframe(first, k0, st, reason="init")
        self._record_keyframe(f1, k1, st, reason="init")
        self.mapped_at_last_kf = int(np.count_nonzero(self.state[self.tix[r1]] == 1))

    def _converge_initial_map(self) -> None:
        """Solve the initial map to convergence (batch LM of the same solver: a few hundred
        points, milliseconds). One Gauss-Newton step is not enough from a stereo-only or
        relative-pose start (measured: 3 cm off the optimum at the first keyframe, and a
        diverging scale without stereo pairs), and every later step builds on this map."""
        st = self.ba.solve_batch(max_iterations=self.cfg.init.max_iterations)
        logger.info("initial map: %d LM iterations, cost %.1f -> %.1f", st.iterations,
                    st.initial_cost, st.final_cost)

    # ------------------------------------------------------------------ map maintenance
    def _add_pending(self, rows: np.ndarray, k: int) -> None:
        self.pend_rows = np.concatenate([self.pend_rows, rows])
        self.pend_kf = np.concatenate([self.pend_kf, np.full(len(rows), k, np.int64)])

    def _add_new_points(self, track_ix: np.ndarray, X: np.ndarray, anchor: np.ndarray,
                        rows: np.ndarray, kfs: np.ndarray, local: np.ndarray) -> None:
        """Add points (tracks `track_ix`, world X, anchor) and factors of their rays
        (`rows`, at keyframes `kfs`, point = `local` index into track_ix)."""
        idx = self.ba.add_points(X, anchor)
        self.entered_at_infinity = np.concatenate([self.entered_at_infinity,
                                                   np.asarray(X)[:, 3] == 0.0])
        self.point_of[track_ix] = idx
        self.state[track_ix] = 1
        self._add_factors(kfs, rows, idx[local])

    def _add_factors(self, kfs: np.ndarray, rows: np.ndarray, pts: np.ndarray) -> None:
        if len(rows) == 0:
            return
        if self.cfg.ray_weighting == "exact":
            self.ba.add_factors(kfs, self.cam[rows], pts, self.ray[rows],
                                sqrt_information=ray_sqrt_information(
                                    self.rig, self.tracks.camera[rows],
                                    self.tracks.pixel[rows], self.sigma[rows]))
        else:
            self.ba.add_factors(kfs, self.cam[rows], pts, self.ray[rows], self.sigma[rows])
        self.factor_rows.append(rows)

    def _new_points_at(self, k: int, f: int) -> int:
        """Forward-intersect pending tracks seen at keyframe k (frame f) from all their rays."""
        from mvba.estimation.intersection import REJECTED, _BEHIND, _RESIDUAL, intersect_rays

        cfg = self.cfg.intersection
        rows_f = self.rows(f)
        cand = np.unique(self.tix[rows_f][self.state[self.tix[rows_f]] == 0])
        if len(cand) == 0:
            return 0
        cmask = np.zeros(len(self.uid), bool)
        cmask[cand] = True
        sel = np.flatnonzero(cmask[self.tix[self.pend_rows]])
        rows = self.pend_rows[sel]
        kfs = self.pend_kf[sel]
        ut, local, counts = np.unique(self.tix[rows], return_inverse=True, return_counts=True)
        good = counts[local] >= 2
        sel, rows, kfs = sel[good], rows[good], kfs[good]
        if len(rows) == 0:
            return 0
        ut, local = np.unique(self.tix[rows], return_inverse=True)
        Rk, tk = self.ba.pose_estimates()
        centres, dirs = _world_rays(Rk[kfs], tk[kfs], self.Rc, self.c_rig, self.cam[rows],
                                    self.ray[rows])
        use = np.ones(len(rows), bool)
        accepted = np.zeros(len(ut), bool)
        X = np.zeros((len(ut), 4))
        for attempt in range(cfg.retries + 1):
            i = np.flatnonzero(use)
            res = intersect_rays(local[i], centres[i], dirs[i], self.sigma[rows[i]],
                                 n_points=len(ut), max_normalized_error=cfg.max_normalized_error,
                                 infinity_k=cfg.infinity_k)
            ok = (res.status != REJECTED) & ~accepted
            X[ok] = res.X[ok]
            accepted |= ok
            retry = (res.reject_reason == _RESIDUAL) & ~accepted
            if attempt == cfg.retries or not retry.any():
                break
            bad = np.zeros(len(rows), bool)
            bad[i] = retry[local[i]] & (res.ray_error > cfg.max_normalized_error)
            use &= ~bad
        hopeless = ~accepted & np.isin(res.reject_reason, (_RESIDUAL, _BEHIND))
        self.fails[ut[hopeless]] += 1
        self.state[ut[hopeless & (self.fails[ut] >= 2)]] = 2
        if accepted.any():
            keep = use & accepted[local]
            kr = rows[keep]
            lp = np.searchsorted(ut[accepted], self.tix[kr])
            self._add_new_points(ut[accepted], X[accepted], _rig_centre(Rk[k], tk[k]), kr,
                                 kfs[keep], lp)
        # drop pending rows of tracks that left the pending state
        alive = self.state[self.tix[self.pend_rows]] == 0
        self.pend_rows, self.pend_kf = self.pend_rows[alive], self.pend_kf[alive]
        return int(accepted.sum())

    # ------------------------------------------------------------------ per frame set
    def resect(self, f: int, prior) -> tuple[object | None, np.ndarray, np.ndarray]:
        """Resect frame set f from mapped points; returns (result, rows used, their points)."""
        from mvba.estimation.resection import ransac_rig_pose, refine_rig_pose

        c = self.cfg.resection
        rows, pts = self.mapped_rows(f)
        if len(rows) < max(c.min_inliers, 3):
            return None, rows, pts
        X, ray, cam, sig = self.Xw[pts], self.ray[rows], self.cam[rows], self.sigma[rows]
        if self.cfg.point_uncertainty:
            # the points are known only as well as the map knows them: add their projected
            # uncertainty (else uncertain points look like outliers to the resection)
            if prior is not None:
                Rp, tp = prior
            else:
                Rk, tk = self.ba.pose_estimates(ids=[self.ba.num_poses - 1])
                Rp, tp = Rk[0], tk[0]
            sig = np.sqrt(sig ** 2 + self._point_sigma(pts, rows, Rp, tp) ** 2)
        kw = dict(kernel=c.kernel, outlier_k=c.outlier_k, max_iterations=c.max_iterations,
                  min_inliers=c.min_inliers, min_inlier_ratio=c.min_inlier_ratio,
                  max_sigma0=c.max_sigma0)
        res = None
        if prior is not None:
            res = refine_rig_pose(X, ray, cam, (self.Rc, self.tc), prior, sig, **kw)
            if res.success:
                return res, rows, pts
            logger.debug("frame set %d: resection from the previous pose failed (%s); gP3P "
                         "RANSAC", f, res.reason)
        # (resect_rig would pass max_iterations to both RANSAC and the refinement: chain here)
        hyp = ransac_rig_pose(X, ray, cam, (self.Rc, self.tc), sig,
                              threshold_k=c.ransac_threshold_k,
                              max_iterations=c.ransac_max_iterations, seed=self.cfg.seed + f,
                              refine=False)
        if not hyp.success:
            return (res if res is not None else hyp), rows, pts
        ref = refine_rig_pose(X, ray, cam, (self.Rc, self.tc),
                              (hyp.rig_from_world_R, hyp.rig_from_world_t), sig, **kw)
        from mvba.estimation.resection import ResectionResult
        ref = ResectionResult(ref.rig_from_world_R, ref.rig_from_world_t, ref.inliers,
                              ref.iterations, ref.sigma0, ref.success, ref.reason, ref.cov,
                              "ransac+irls", hyp.ransac_iterations)
        return ref, rows, pts

    def _gate(self, f: int, rows: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """Rays of mapped points whose innovation at frame f's pose is plausible: the
        Mahalanobis distance of the ray residual r (2,) with covariance ``sigma^2 I + J C J^T``
        (J = dr/dpoint, C the point's covariance given the poses) below `ba_gate_sigma`. A point
        whose depth is undetermined (e.g. a stereo pair looking along its baseline) may be far
        off along that direction, and exactly its new rays fix it; an isotropic inflation would
        also let through rays that are off across it (measured: 10% outlier tracks then cost
        4x the clean ATE)."""
        from mvba.estimation.residuals import linearize_rays

        R, t = self.R[f], self.t[f]
        Rn = np.broadcast_to(R, (len(pts), 3, 3))
        L = linearize_rays(self.Xl[pts], Rn, t + self.anchor[pts] @ R.T, self.Rc[self.cam[rows]],
                           self.tc[self.cam[rows]], self.ray[rows], 1.0)
        D = L.d_point
        S = np.einsum("nai,nij,nbj->nab", D, self.Cl[pts], D) + \
            (self.sigma[rows] ** 2)[:, None, None] * np.eye(2)
        r = L.residual
        m2 = np.einsum("na,nab,nb->n", r, np.linalg.inv(S), r)
        return (L.cos_angle > 0) & (m2 <= self.cfg.ba_gate_sigma ** 2)

    def _predict(self, f: int):
        """Prior pose of frame f: the previous pose moved by the last inter-frame motion
        (constant velocity) when both previous frame sets are registered; None after a gap."""
        if not (f >= 1 and self.frame_info[f - 1]["registered"]):
            return None
        R1, t1 = self.R[f - 1], self.t[f - 1]
        if not self.cfg.constant_velocity or self.motion is None or self.motion[0] != f - 1:
            return R1, t1
        # the motion comes from the raw resections of f-2 and f-1 (same map); the pose of f-1
        # may since have been corrected by the BA (keyframe), so apply the motion to it
        _, dR, dt = self.motion
        return orthonormalize(dR @ R1), dR @ t1 + dt

    def process_frame(self, f: int) -> None:
        prior = self._predict(f)
        res, rows, pts = self.resect(f, prior)
        info = self.frame_info[f]
        info["observations"] = int(self.off[f + 1] - self.off[f])
        info["mapped"] = int(len(rows))
        if res is None or not res.success:
            info.update(registered=False,
                        reason="too few mapped tracks" if res is None else res.reason)
            return
        self.R[f], self.t[f] = orthonormalize(res.rig_from_world_R), res.rig_from_world_t
        if self.raw is not None and self.raw[0] == f - 1:
            dR = orthonormalize(self.R[f] @ self.raw[1].T)   # rig_f_from_rig_{f-1}
            self.motion = (f, dR, self.t[f] - dR @ self.raw[2])
        else:
            self.motion = None
        self.raw = (f, self.R[f].copy(), self.t[f].copy())
        n_inl = res.n_inliers
        info.update(registered=True, inliers=n_inl, iterations=int(res.iterations),
                    method=res.method, sigma0=float(res.sigma0))
        kR, kt = self.ba.pose_estimates(ids=[self.ba.num_poses - 1])   # the last keyframe
        dec = keyframe_decision(self.cfg.keyframes, kR[0], kt[0], self.R[f], self.t[f],
                                n_inl, self.mapped_at_last_kf, f - self.kf_frames[-1])
        if not dec.is_keyframe:
            return
        k = self.ba.add_pose(self.R[f], self.t[f])
        self.kf_frames.append(f)
        info["keyframe"] = k
        # every ray of a mapped point enters the BA (its robust kernel judges): keeping only the
        # resection's inliers would drop exactly the rays that could correct a badly placed
        # point (the resection holds points fixed) and biases the solution (measured: 2% scale)
        use = self._gate(f, rows, pts)
        self._add_factors(np.full(int(use.sum()), k), rows[use], pts[use])
        all_rows = self.rows(f)
        self._add_pending(all_rows[self.state[self.tix[all_rows]] == 0], k)
        n_new = self._new_points_at(k, f)
        if self.gnss is not None:
            self.gnss.at_keyframe(self, k, f)
        st = self.ba.update()
        self._warn_held_poses(f, st.held_poses)
        self._refresh_points()
        R, t = self.ba.pose_estimates()
        self.R[f], self.t[f] = R[k], t[k]
        self.raw = (f, self.R[f].copy(), self.t[f].copy())   # next motion: in the new map
        if self.gnss is not None and self.gnss.after_update(self):
            logger.info("frame set %d: map moved into the ENU frame of the GNSS fixes", f)
        self._record_keyframe(f, k, st, reason=dec.reason, new_points=n_new)
        self.mapped_at_last_kf = int(np.count_nonzero(self.state[self.tix[all_rows]] == 1))

    def _warn_held_poses(self, f: int, held: int) -> None:
        """Warn when more keyframe poses than before have lost every ray (all rejected): the
        solver holds them at their estimates (`UpdateStats.held_poses`), a sign that the
        solution diverged there."""
        if held > self.held_poses_warned:
            self.warn(f"frame set {f}: {held} keyframe pose(s) without an active ray (all "
                      "rejected as outliers), held at their estimates: check the trajectory")
            self.held_poses_warned = held

    def _record_keyframe(self, f: int, k: int, st, reason: str, new_points: int | None = None
                         ) -> None:
        self.kf_stats.append(dict(
            keyframe=k, frame=int(f), reason=reason, update_time_s=st.time_s,
            relinearized_variables=st.relinearized_variables,
            relinearized_poses=st.relinearized_poses, relinearized_points=st.relinearized_points,
            relinearized_factors=st.relinearized_factors, new_factors=st.new_factors,
            new_points=st.new_points if new_points is None else new_points,
            affected_points=st.affected_points, affected_poses=st.affected_poses,
            affected_blocks=st.affected_points + st.affected_poses,
            backsubstituted_points=st.backsubstituted_points,
            poses=self.ba.num_poses, points=self.ba.num_points, factors=self.ba.num_factors,
            rejected_factors=st.rejected_factors, held_poses=st.held_poses,
            shifted_chunks=st.shifted_chunks,
            phase_times_ms={kk: round(v * 1e3, 3) for kk, v in st.times.items()}))

    # ------------------------------------------------------------------ the end
    def refine_frames(self, batch: int = 256) -> int:
        """Resect every registered non-keyframe (and retry failed ones) against the final map:
        the registered ones from their own pose, `batch` frame sets per vectorised IRLS
        (`refine_rig_poses`; RANSAC for those it fails), then the unregistered ones one by one
        from the previous frame set's pose."""
        kR, kt = self.ba.pose_estimates()
        kf_of = {f: k for k, f in enumerate(self.kf_frames)}
        for f, k in kf_of.items():
            self.R[f], self.t[f] = kR[k], kt[k]
        todo = [f for f in range(self.start, self.end) if f not in kf_of]
        registered = [f for f in todo if self.frame_info[f]["registered"]]
        n = 0
        for i in range(0, len(registered), batch):
            for f, res in self._refine_batch(registered[i:i + batch]):
                n += self._apply_final_resection(f, res)
        for f in todo:
            if self.frame_info[f]["registered"]:
                continue
            prior = None
            if f > 0 and self.frame_info[f - 1]["registered"]:
                prior = (self.R[f - 1], self.t[f - 1])
            n += self._apply_final_resection(f, self.resect(f, prior)[0])
        return n

    def _refine_batch(self, frames: list[int]):
        """(frame, result) of the final resection of registered frame sets from their poses."""
        from mvba.estimation.resection import refine_rig_poses

        c = self.cfg.resection
        rows_l, pts_l, fr_l, use = [], [], [], []
        for f in frames:
            rows, pts = self.mapped_rows(f)
            if len(rows) < max(c.min_inliers, 3):
                continue                      # as `resect`: too few mapped tracks
            rows_l.append(rows)
            pts_l.append(pts)
            fr_l.append(np.full(len(rows), len(use)))
            use.append(f)
        out = [(f, None) for f in frames if f not in set(use)]
        if not use:
            return out
        rows, pts, fr = np.concatenate(rows_l), np.concatenate(pts_l), np.concatenate(fr_l)
        fa = np.asarray(use)
        sig = self.sigma[rows]
        if self.cfg.point_uncertainty:
            sig = np.sqrt(sig ** 2 + self._point_sigma(pts, rows, self.R[fa][fr],
                                                       self.t[fa][fr]) ** 2)
        results = refine_rig_poses(self.Xw[pts], self.ray[rows], self.cam[rows],
                                   (self.Rc, self.tc), fr, self.R[fa], self.t[fa], sig,
                                   kernel=c.kernel, outlier_k=c.outlier_k,
                                   max_iterations=c.max_iterations, min_inliers=c.min_inliers,
                                   min_inlier_ratio=c.min_inlier_ratio, max_sigma0=c.max_sigma0)
        for f, res in zip(use, results):
            if not res.success:               # as `resect`: gP3P RANSAC after a failure
                res = self.resect(f, (self.R[f], self.t[f]))[0]
            out.append((f, res))
        return out

    def _apply_final_resection(self, f: int, res) -> int:
        info = self.frame_info[f]
        if res is not None and res.success:
            if not info["registered"]:
                info["recovered_at_end"] = True
            self.R[f], self.t[f] = res.rig_from_world_R, res.rig_from_world_t
            info.update(registered=True, final_inliers=res.n_inliers,
                        final_iterations=int(res.iterations))
            return 1
        if info["registered"]:
            # keep the online pose, moved with its keyframe's correction
            info["final_resection_failed"] = res.reason if res is not None else "too few"
        return 0


def run_reconstruction(tracks: Tracks, rig: Rig, config: ReconstructConfig | None = None,
                       progress: Callable | None = None, rays: np.ndarray | None = None
                       ) -> ReconstructionResult:
    """Reconstruct from tracks in memory (no files). `rays` (N, 3) override tracks.ray."""
    cfg = config or ReconstructConfig()
    cfg.validate()
    t_start = time.perf_counter()
    if len(tracks) == 0:
        raise InputError("tracks file has no observations")
    tracks = tracks.sorted()
    if rays is None:
        rays = _observation_rays(tracks, rig, recompute=False)
    sigma = _observation_sigma(tracks, rig)
    P0 = _Pipeline(tracks, rig, cfg, rays, sigma)
    f0 = P0.initialise()
    frames = range(f0 + 1, P0.F)
    it = progress(frames, total=len(frames), desc="reconstruct") if progress else frames
    t_loop = time.perf_counter()
    segs = _incremental_segments(P0, it, tracks, rig, cfg, rays, sigma)
    t_inc = time.perf_counter() - t_loop
    R_online, t_online = P0.ba.pose_estimates()
    flushes = [_flush(S, cfg) for S in segs]
    kept = [k for k, S in enumerate(segs)
            if k == 0 or _n_registered(S) >= cfg.init.segment_min_frames]
    main = max(kept, key=lambda k: (_n_registered(segs[k]), -k))
    P = segs[main]
    solver = P.ba
    if main != 0:
        R_online, t_online = solver.pose_estimates()
    batch, batch_poses = (_batch_comparison(solver, R_online, t_online) if cfg.batch
                          else (None, None))
    t0 = time.perf_counter()
    for k in kept:
        _final_poses(segs[k], cfg)
    t_refine = time.perf_counter() - t0
    segments, segment_models, frame_stats = _merge_segments(segs, kept, main, cfg)
    registered = _registered_or_raise(P, cfg)
    t0 = time.perf_counter()
    model, extra = _build_model(P, cfg)
    timing = ReconstructionTiming(
        incremental_loop_s=t_inc,
        ba_updates_s=float(sum(s["update_time_s"] for s in P.kf_stats)),
        final_updates=flushes[main], batch_s=batch.time_s if batch is not None else None,
        refine_frames_s=t_refine, model_s=time.perf_counter() - t0,
        total_s=time.perf_counter() - t_start)
    counts = _result_counts(P, model, extra, registered, kept, segments)
    for fi in frame_stats:
        fi.setdefault("keyframe", -1)
    warnings = _result_warnings(segs, P, registered, counts)
    return ReconstructionResult(
        model=model, keyframe_stats=P.kf_stats, frame_stats=frame_stats, warnings=warnings,
        counts=counts, batch=batch, batch_poses=batch_poses, point_at_infinity=extra["at_inf"],
        point_sigma_dir=extra["sigma_dir"], point_xh_ratio=extra["xh_ratio"],
        scale_arbitrary=P.scale_arbitrary, timing=timing, solver=solver,
        solver_point_track_ids=extra["track_of_point"], solver_factor_rows=extra["factor_rows"],
        segments=segments, segment_models=segment_models,
        gnss_priors=P.gnss.report() if P.gnss is not None else None)


def _batch_comparison(solver: RayBundleAdjuster, R_online: np.ndarray, t_online: np.ndarray
                      ) -> tuple[BatchComparison, tuple[np.ndarray, np.ndarray]]:
    """Batch mode of the same solver on the same factors (a copy; `solver` is unchanged): the
    batch solve with the incremental (and online) vs batch deviations per keyframe, and the
    batch's keyframe poses."""
    R_inc, t_inc = solver.pose_estimates()
    b = solver.copy()
    bst = b.solve_batch()
    Rb, tb = b.pose_estimates()
    dpos = np.linalg.norm(-np.einsum("kji,kj->ki", R_inc, t_inc)
                          + np.einsum("kji,kj->ki", Rb, tb), axis=1)
    dang = _rot_angle(R_inc, Rb) * GON_PER_RAD
    dpos_on = np.linalg.norm(-np.einsum("kji,kj->ki", R_online, t_online)
                             + np.einsum("kji,kj->ki", Rb, tb), axis=1)
    dang_on = _rot_angle(R_online, Rb) * GON_PER_RAD
    batch = BatchComparison(
        time_s=bst.time_s, iterations=bst.iterations, converged=bst.converged,
        online_max_position_deviation_m=float(dpos_on.max()),
        online_max_rotation_deviation_gon=float(dang_on.max()),
        initial_cost=bst.initial_cost, final_cost=bst.final_cost,
        incremental_cost=solver.cost(), rejected_factors=bst.rejected_factors,
        max_position_deviation_m=float(dpos.max()),
        rms_position_deviation_m=float(np.sqrt(np.mean(dpos ** 2))),
        max_rotation_deviation_gon=float(dang.max()),
        rms_rotation_deviation_gon=float(np.sqrt(np.mean(dang ** 2))),
        per_keyframe_position_m=dpos.tolist(),
        per_keyframe_rotation_gon=dang.tolist())
    return batch, (Rb, tb)


def _registered_or_raise(P: _Pipeline, cfg: ReconstructConfig) -> np.ndarray:
    """(F,) bool: frame sets registered in the model's segment; EstimationError below
    `min_registered_fraction` (no model is written)."""
    registered = np.array([fi["registered"] for fi in P.frame_info])
    frac = registered.mean()
    if frac < cfg.min_registered_fraction:
        raise EstimationError(
            f"only {registered.sum()} of {P.F} frame sets ({100 * frac:.0f}%) could be "
            f"registered (min_registered_fraction {cfg.min_registered_fraction}); tracking was "
            "lost — no model written")
    return registered


def _result_counts(P: _Pipeline, model: SparseModel, extra: dict, registered: np.ndarray,
                   kept: list[int], segments: list[dict]) -> ReconstructionCounts:
    """Frame sets, keyframes, points, factors, update times, segments."""
    solver = P.ba
    times = np.array([s["update_time_s"] for s in P.kf_stats])
    return ReconstructionCounts(
        frames=P.F, registered=int(registered.sum()), keyframes=len(P.kf_frames),
        points=int(len(model.points)), points_at_infinity=int(extra["at_inf"].sum()),
        observations=int(len(model.obs_frame)), ba_factors=int(solver.num_factors),
        rejected_factors=int(np.count_nonzero(~solver.factor_active())),
        dropped_points=int(extra["dropped"]),
        points_entered_at_infinity=extra["entered_at_infinity"],
        points_promoted_to_finite=extra["promoted_to_finite"],
        points_finite_to_infinity=extra["finite_to_infinity"],
        tracks=int(len(P.uid)), bad_tracks=int(np.count_nonzero(P.state == 2)),
        update_time_median_s=float(np.median(times)) if len(times) else None,
        update_time_max_s=float(np.max(times)) if len(times) else None,
        segments=len(kept), registered_in_other_segments=int(sum(
            s["registered"] for s in segments if s["kept"] and not s["in_model"])))


def _result_warnings(segs: list[_Pipeline], P: _Pipeline, registered: np.ndarray,
                     counts: ReconstructionCounts) -> list[str]:
    """Every segment's warnings, plus one (also logged) when frame sets are not registered."""
    warnings = [w for S in segs for w in S.warnings]
    if registered.sum() < P.F:
        msg = f"{P.F - int(registered.sum())} of {P.F} frame sets not registered"
        if counts.registered_in_other_segments:
            msg += (f" in the model ({counts.registered_in_other_segments} of them in other "
                    "map segments, report.json 'segments')")
        logger.warning(msg)
        warnings.append(msg)
    return warnings


# ============================================================================ map segments
def _n_registered(P: _Pipeline) -> int:
    return sum(P.frame_info[f]["registered"] for f in range(P.start, P.end))


def _incremental_segments(P0: _Pipeline, frames, tracks: Tracks, rig: Rig,
                          cfg: ReconstructConfig, rays: np.ndarray, sigma: np.ndarray
                          ) -> list[_Pipeline]:
    """Process `frames` incrementally. When the current map is lost for good (a frame set not
    registered and no track with a map point seen from it on) and `init.new_segments`, a new
    map is initialised from the stereo pairs of each following frame set until one succeeds:
    a new segment (own pipeline and gauge) that owns the frame sets from there on."""
    segs = [P0]
    lost_at = None
    for f in frames:
        cur = segs[-1]
        cur.process_frame(f)
        if cur.frame_info[f]["registered"] or not cfg.init.new_segments \
                or not rig.stereo_pairs or not cur.map_lost_for_good(f):
            continue
        if lost_at is None:
            lost_at = f
            logger.info("frame set %d: no track of the map is seen again (map lost); trying "
                        "to start a new map", f)
        if cur.stereo_tracks(f) < cfg.init.min_points:      # cheap test before a new pipeline
            cur.frame_info[f]["new_map"] = "too few stereo-associated tracks"
            continue
        nxt = _Pipeline(tracks, rig, cfg, rays, sigma, start=f)
        try:
            nxt.initialise(range(f, f + 1))
        except EstimationError:
            cur.frame_info[f]["new_map"] = "no stereo map here"
            continue
        cur.end = f
        segs.append(nxt)
        lost_at = None
        logger.info("new map segment %d started at frame set %d", len(segs) - 1, f)
    return segs


def _flush(P: _Pipeline, cfg: ReconstructConfig) -> list[dict]:
    """The estimate after the last keyframe lags one step (its re-linearisations are pending):
    updates without new factors until nothing is re-linearised (as one calls iSAM2's update()
    again at the end)."""
    solver = P.ba
    if P.gnss is not None:                      # the fixes after the last keyframe
        P.gnss.before_flush(P, P.end)
    flush = []
    online_threshold = solver.opt.relin_threshold
    solver.opt.relin_threshold = min(online_threshold, cfg.final_relin_threshold)
    try:
        for _ in range(cfg.final_updates):
            st = solver.update(robust_recheck=True)
            flush.append(dict(time_s=st.time_s, relinearized_variables=st.relinearized_variables,
                              affected_points=st.affected_points))
            if st.relinearized_variables == 0:
                break
    finally:
        solver.opt.relin_threshold = online_threshold
    if flush:
        P._refresh_points()
    return flush


def _final_poses(P: _Pipeline, cfg: ReconstructConfig) -> None:
    """Keyframe poses from the solver; non-keyframes re-resected against the final map."""
    if cfg.refine_frames:
        P.refine_frames()
    else:
        kR, kt = P.ba.pose_estimates()
        for k, f in enumerate(P.kf_frames):
            P.R[f], P.t[f] = kR[k], kt[k]


def _merge_segments(segs: list[_Pipeline], kept: list[int], main: int, cfg: ReconstructConfig
                    ) -> tuple[list[dict], list, list[dict]]:
    """Per-segment summaries, per-segment models (None for the model's own segment and for
    dropped ones) and the frame stats of every frame set from the segment owning it. Frame
    sets registered in another segment than the model's are `registered: false` with a reason
    (their poses are in another datum) and `segment_registered: true`."""
    from mvba.geometry import matrix_to_quat

    frame_stats: list[dict] = []
    segments, models = [], []
    for k, S in enumerate(segs):
        reg = [f for f in range(S.start, S.end) if S.frame_info[f]["registered"]]
        entry = dict(segment=k, first_frame=S.start, last_frame=S.end - 1,
                     init_frame=int(S.kf_frames[0]), registered=len(reg),
                     keyframes=len(S.kf_frames), points=int(S.ba.num_points),
                     kept=k in kept, in_model=k == main,
                     world_frame=f"rig frame of frame set {int(S.kf_frames[0])}")
        if S.gnss is not None:
            entry["gnss_priors"] = S.gnss.report()
            if S.gnss.georeferenced_at is not None:
                entry["world_frame"] = entry["gnss_priors"]["world_frame"]
        model = None
        if k in kept and k != main:
            model, _ = _build_model(S, cfg)
            q = matrix_to_quat(np.swapaxes(S.R[reg], 1, 2))             # world_from_rig
            c = -np.einsum("fji,fj->fi", S.R[reg], S.t[reg])
            entry["world_from_rig"] = [[int(f), *map(float, c[i]), *map(float, q[i])]
                                       for i, f in enumerate(reg)]
            entry["world_from_rig_columns"] = "frame, tx, ty, tz, qw, qx, qy, qz"
        segments.append(entry)
        models.append(model)
        for f in range(S.start, S.end):
            info = S.frame_info[f]
            info["segment"] = k
            if info["registered"] and k != main:
                why = (f"registered in map segment {k}, which the model (segment {main}) does "
                       "not connect to" if k in kept else
                       f"map segment {k} dropped ({len(reg)} registered frame sets < "
                       f"init.segment_min_frames {cfg.init.segment_min_frames})")
                info.update(registered=False, segment_registered=True, reason=why)
                if "keyframe" in info:      # a keyframe of that segment, not of the model
                    info["segment_keyframe"] = info.pop("keyframe")
            frame_stats.append(info)
    if len(segs) > 1:
        for e in segments[1:]:
            segs[0].warn(f"map lost before frame set {e['first_frame']}; new map segment "
                         f"{e['segment']} from frame set {e['init_frame']} ({e['registered']} "
                         f"frame sets registered" + ("" if e["kept"] else ", dropped") + ")")
        seg = segments[main]
        segs[0].warn(f"the model holds map segment {main} (frame sets {seg['first_frame']}"
                     f"..{seg['last_frame']}); report.json 'segments' has the others")
    return segments, models, frame_stats


def _model_meta(P: _Pipeline, cfg: ReconstructConfig, points_at_infinity: int) -> dict:
    """model.npz's meta: the config, the gauge and world frame (the ENU frame of the GNSS
    fixes once the priors moved the map there), the point convention."""
    enu = P.gnss is not None and P.gnss.georeferenced_at is not None
    meta = dict(config=to_dict(cfg), scale_arbitrary=P.scale_arbitrary,
                gauge="GNSS priors (no pose held)" if enu else "first keyframe fixed",
                world_frame=(P.gnss.track.frame.world_frame_name() if enu
                             else "rig frame of the first keyframe"),
                point_representation="homogeneous, |X| = 1; Xh = 0 exactly for points "
                                     "at infinity (|Xh| <= infinity_k sigma)",
                points_at_infinity=points_at_infinity)
    if enu:
        meta["enu_origin"] = P.gnss.track.frame.to_dict()
    return meta


def _build_model(P: _Pipeline, cfg: ReconstructConfig) -> tuple[SparseModel, dict]:
    """SparseModel of the final incremental solution (+ per-point classification)."""
    from mvba.geometry import null_space

    ba = P.ba
    pose_cov_k, point_cov_l = ba.covariances()
    Xl = ba.point_estimates(local=True)
    A = ba.point_anchors()
    active = ba.point_active()
    Jl = null_space(Xl)                                         # (P, 4, 3)
    var_h = np.einsum("pi,pij,pj->p", Jl[:, 3, :], point_cov_l, Jl[:, 3, :])
    sig_h = np.sqrt(np.maximum(var_h, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.abs(Xl[:, 3]) / sig_h
    at_inf = active & (np.abs(Xl[:, 3]) <= cfg.infinity_k * sig_h)
    behind = active & ~at_inf & (Xl[:, 3] < 0)
    keep = active & ~behind & np.all(np.isfinite(point_cov_l), axis=(1, 2))
    # world points; points at infinity: the direction from the anchor, Xh = 0 exactly
    Xw = np.concatenate([Xl[:, :3] + A * Xl[:, 3:], Xl[:, 3:]], axis=1)
    Xw /= np.linalg.norm(Xw, axis=1, keepdims=True)
    d = Xl[:, :3] / np.linalg.norm(Xl[:, :3], axis=1, keepdims=True)
    Xw[at_inf] = np.concatenate([d[at_inf], np.zeros((int(at_inf.sum()), 1))], axis=1)
    # covariance in the reduced coordinates of the world point: G = Jw^T dN(T_A X)/dX Jl
    TA = np.zeros((len(Xl), 4, 4))
    TA[:, :4, :4] = np.eye(4)
    TA[:, :3, 3] = A
    Y = np.einsum("pij,pj->pi", TA, Xl)
    ny = np.linalg.norm(Y, axis=1)
    Yn = Y / ny[:, None]
    Jw = null_space(Xw)
    G = np.swapaxes(Jw, 1, 2) @ ((np.eye(4) - Yn[:, :, None] * Yn[:, None, :]) / ny[:, None, None]
                                 ) @ TA @ Jl
    cov_w = G @ point_cov_l @ np.swapaxes(G, 1, 2)
    # angular std of the direction (of X0) from the 2x2 direction part
    Jd = null_space(d)                                          # (P, 3, 2)
    Jd4 = np.concatenate([Jd, np.zeros((len(d), 1, 2))], axis=1)
    Cd = np.swapaxes(Jd4, 1, 2) @ (Jl @ point_cov_l @ np.swapaxes(Jl, 1, 2)) @ Jd4
    with np.errstate(invalid="ignore"):
        sigma_dir = np.sqrt(np.maximum(np.trace(Cd, axis1=1, axis2=2), 0.0) / 2.0) / \
            np.linalg.norm(Xl[:, :3], axis=1)
    rows_out = np.flatnonzero(keep)
    new_index = np.full(len(Xl), -1, np.int64)
    new_index[rows_out] = np.arange(len(rows_out))
    # observations: active factors of kept points
    f = ba.factors
    factor_rows = np.concatenate(P.factor_rows) if P.factor_rows else np.zeros(0, np.int64)
    fa = ba.factor_active() & keep[f.pt[:f.n]]
    kf_frames = np.asarray(P.kf_frames, np.int64)
    track_of_point = np.full(ba.num_points, -1, np.int64)
    mapped = np.flatnonzero(P.point_of >= 0)
    track_of_point[P.point_of[mapped]] = P.uid[mapped]
    F = P.F
    pose_cov = np.full((F, 6, 6), np.nan)
    pose_cov[kf_frames] = pose_cov_k
    meta = _model_meta(P, cfg, int(at_inf[keep].sum()))
    registered = np.array([fi["registered"] for fi in P.frame_info])
    model = SparseModel(
        rig=P.rig, frame_names=list(P.tracks.frame_names), timestamps=P.tracks.timestamps,
        rig_from_world_R=np.where(registered[:, None, None], P.R, np.nan),
        rig_from_world_t=np.where(registered[:, None], P.t, np.nan),
        keyframes=kf_frames, point_ids=track_of_point[rows_out], points=Xw[rows_out],
        obs_frame=kf_frames[f.kf[:f.n][fa]], obs_camera=f.cam[:f.n][fa],
        obs_point=new_index[f.pt[:f.n][fa]], obs_pixel=P.tracks.pixel[factor_rows[fa]],
        point_cov=cov_w[rows_out], pose_cov=pose_cov, meta=meta)
    entered = P.entered_at_infinity[:len(Xl)]
    extra = dict(at_inf=at_inf[rows_out], sigma_dir=sigma_dir[rows_out],
                 entered_at_infinity=int(entered[keep].sum()),
                 promoted_to_finite=int((entered & ~at_inf & keep).sum()),
                 finite_to_infinity=int((~entered & at_inf & keep).sum()),
                 xh_ratio=ratio[rows_out], dropped=int(np.count_nonzero(active & ~keep)),
                 factor_rows=factor_rows, track_of_point=track_of_point)
    return model, extra


# ============================================================================ the stage
def _load_groundtruth(path: Path, tracks: Tracks):
    """(F, 3, 3), (F, 3) rig_from_world of the ground truth per frame set (NaN where missing)."""
    from mvba.io.tum import match_groundtruth, read_tum

    gt = read_tum(path)
    F = tracks.num_frames
    # issue 14 hook (safety): by timestamp only (never by count); coverage logged
    idx, cov = match_groundtruth(gt, tracks.timestamps, str(path))
    if cov["matched"] < F:
        logger.warning("%s: ground truth covers %d of %d frame sets (by timestamp within %.1f "
                       "ms); the others are not evaluated", path, cov["matched"], F,
                       1e3 * cov["tolerance_s"])
    R, t = gt.rig_from_world()
    Rg = np.full((F, 3, 3), np.nan)
    tg = np.full((F, 3), np.nan)
    m = idx >= 0
    Rg[m], tg[m] = R[idx[m]], t[idx[m]]
    return Rg, tg


def orientation_alignment(R_est_wr: np.ndarray, R_ref_wr: np.ndarray) -> np.ndarray:
    """The rotation R minimising sum |R R_est_i - R_ref_i|_F^2 (chordal L2 mean) over
    world_from_rig rotations (N, 3, 3): maps the estimate's world axes onto the reference's."""
    M = np.einsum("fij,fkj->ik", R_ref_wr, R_est_wr)
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt


def evaluate_against_groundtruth(model: SparseModel, R_gt: np.ndarray, t_gt: np.ndarray,
                                 scale_arbitrary: bool = False, frame=None) -> dict:
    """ATE (SE(3) alignment; Sim(3) when the scale is arbitrary) of all registered frame sets
    and of the keyframes, relative to the path length; rotation errors after aligning the
    orientations (`orientation_alignment`). `frame` (`mvba.evaluation.frames.EvaluationFrame`,
    None: the rig frames are the same) maps both trajectories into the frame they share."""
    from mvba.evaluation.metrics import ate, centres

    R_est, t_est = model.rig_from_world_R, model.rig_from_world_t
    if frame is not None:
        R_est, t_est = frame.map_estimate(R_est, t_est)
        R_gt, t_gt = frame.map_truth(R_gt, t_gt)
    ok = model.registered & np.all(np.isfinite(t_gt), axis=1)
    c_est = centres(R_est, t_est)
    c_gt = -np.einsum("fji,fj->fi", R_gt, t_gt)
    align = "sim3" if scale_arbitrary else "se3"
    out = {"align": align, "frames": int(ok.sum())}
    if frame is not None:
        out["frame"] = frame.to_dict()
    if ok.sum() < 3:
        return out
    a = ate(c_est[ok], c_gt[ok], align=align)
    sim = a["alignment"]
    Ra = np.asarray(sim["R"])
    path = float(np.sum(np.linalg.norm(np.diff(c_gt[ok], axis=0), axis=1)))
    # rotation errors in the datum of orientations: the rotation mapping the estimated rig
    # orientations best onto the true ones (the SE(3) alignment's rotation is fitted to positions;
    # on a short, straight path its roll about the path is undetermined)
    R_wr = np.swapaxes(R_est[ok], 1, 2)
    R_wr_gt = np.swapaxes(R_gt[ok], 1, 2)
    Ro = orientation_alignment(R_wr, R_wr_gt)
    rot = _rot_angle(Ro @ R_wr, R_wr_gt) * GON_PER_RAD
    kf = np.zeros(model.num_frames, bool)
    kf[model.keyframes] = True
    okk = ok & kf
    out.update(ate_rmse_m=a["rmse"], ate_max_m=a["max"], ate_median_m=a["median"],
               path_length_m=path,
               ate_rmse_percent_of_path=100 * a["rmse"] / path if path > 0 else None,
               ate_max_percent_of_path=100 * a["max"] / path if path > 0 else None,
               rotation_rmse_gon=float(np.sqrt(np.mean(rot ** 2))),
               rotation_max_gon=float(rot.max()), alignment=sim, scale=a["scale"],
               orientation_alignment=Ro.tolist(),
               se3_vs_orientation_alignment_gon=float(_rot_angle(Ra, Ro) * GON_PER_RAD))
    if okk.sum() >= 3:
        ak = ate(c_est[okk], c_gt[okk], align=align)
        out.update(keyframe_ate_rmse_m=ak["rmse"], keyframe_ate_max_m=ak["max"])
    return out


def reconstruct(config: ReconstructConfig | dict | str | Path | None, tracks_path: str | Path,
                rig_path: str | Path,
                out_dir: str | Path, groundtruth: str | Path | None = None,
                overwrite: bool = False, progress: Callable | None = None) -> Path:
    """Stage function of `mvba reconstruct`: tracks + rig -> workspace `out_dir` (returned);
    `config` a `ReconstructConfig`, mapping, YAML path or None. Writes (atomically, all or
    nothing) the files of docs/formats.md §5: model.npz + rig.yaml (SparseModel), trajectory.txt,
    points.ply, points_at_infinity.json, report.json and PNG plots; an existing complete
    workspace is kept unless `overwrite`."""
    from mvba.evaluation.metrics import evo_of_model
    from mvba.io.atomic import atomic_dir, check_not_over_inputs, check_writable
    from mvba.tracking.store import check_tracks_match_rig, load_tracks

    cfg = config if isinstance(config, ReconstructConfig) else load_config(ReconstructConfig,
                                                                            config)
    cfg.validate()
    out_dir = Path(out_dir)
    inputs = {"tracks": Path(tracks_path), "rig": Path(rig_path)}
    if groundtruth is not None:
        inputs["groundtruth"] = Path(groundtruth)
    check_not_over_inputs(out_dir, inputs)
    # the inputs are read (cheap) before a finished workspace is reused, so that a wrong path
    # or a damaged file is reported instead of silently "skipped"
    tracks = load_tracks(tracks_path)
    rig = Rig.load(rig_path)
    if len(tracks) == 0:
        raise InputError(f"{tracks_path}: tracks file has no observations (0 rows over "
                         f"{tracks.num_frames} frame sets); re-run `mvba track` on a sequence "
                         "whose images show texture")
    same = check_tracks_match_rig(tracks, rig, source=str(tracks_path))
    gt = _load_groundtruth(Path(groundtruth), tracks) if groundtruth is not None else None
    if gt is not None:              # the frame estimate and truth share (camera 0 if need be)
        from mvba.evaluation.frames import groundtruth_frame
        gt_frame = groundtruth_frame(groundtruth, rig)
    # --- issue 14 hook (safety): reuse only a workspace of these inputs and this config
    from mvba.io.manifest import fingerprint, reuse_existing
    tracks_file = Path(tracks_path) / "tracks.npz" if Path(tracks_path).is_dir() else tracks_path
    fp_inputs = {"tracks": tracks_file, "rig": rig_path}
    if groundtruth is not None:         # (a re-run without it may reuse a result made with it)
        fp_inputs["groundtruth"] = groundtruth
    fp = fingerprint(fp_inputs, cfg)
    if reuse_existing(out_dir, "workspace", fp, overwrite):
        logger.info("%s: reconstruction of these inputs exists; skipped (pass --overwrite to "
                    "redo)", out_dir)
        return out_dir
    check_writable(out_dir, overwrite, kind="workspace")    # fail before the computation
    # --- end of hook
    rays = None
    warnings = []
    if not same:
        msg = (f"{rig_path}: calibration differs from the one the tracks were made with; rays "
               "recomputed from the pixels with this rig")
        logger.warning(msg)
        warnings.append(msg)
        rays = _observation_rays(tracks.sorted(), rig, recompute=True)
    try:
        result = run_reconstruction(tracks, rig, cfg, progress=progress, rays=rays)
    except EstimationError as e:        # name the input the failure is about
        raise EstimationError(f"{tracks_path}: {e}") from None
    result.warnings[:0] = warnings
    evaluation = None
    if gt is not None:
        evaluation = evaluate_against_groundtruth(result.model, *gt, result.scale_arbitrary,
                                                  frame=gt_frame)
        matched = np.isfinite(gt[1]).all(axis=1)        # matched by timestamp (NaN: no truth)
        evaluation["groundtruth_coverage"] = {"matched_frame_sets": int(matched.sum()),
                                              "frame_sets": int(len(matched))}
        evaluation["evo"] = evo_of_model(result.model, groundtruth, result.scale_arbitrary)
        for seg, seg_model in zip(result.segments, result.segment_models):
            if seg_model is not None:       # another map segment: its own alignment
                seg["evaluation"] = evaluate_against_groundtruth(seg_model, *gt,
                                                                 result.scale_arbitrary,
                                                                 frame=gt_frame)
    with atomic_dir(out_dir, overwrite=overwrite, kind="workspace", fingerprint=fp) as tmp:
        write_outputs(result, tmp, cfg, evaluation=evaluation, groundtruth=gt,
                      gt_frame=gt_frame if gt is not None else None,
                      inputs=dict(tracks=str(tracks_path), rig=str(rig_path),
                                  groundtruth=None if groundtruth is None else str(groundtruth)))
    return out_dir


# ============================================================================ outputs
def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


def write_outputs(result: ReconstructionResult, folder: Path, cfg: ReconstructConfig,
                  evaluation: dict | None = None, groundtruth=None, inputs: dict | None = None,
                  gt_frame=None) -> dict[str, Path]:
    """Write the workspace files of docs/formats.md §5 into `folder` (an atomic_dir temp folder)."""
    from mvba.io.atomic import atomic_write_text
    from mvba.io.tum import Trajectory, write_tum

    folder = Path(folder)
    model = result.model
    out = {"model": model.save(folder) / "model.npz", "rig": folder / "rig.yaml"}
    reg = model.registered
    traj = Trajectory.from_rig_from_world(model.timestamps[reg], model.rig_from_world_R[reg],
                                          model.rig_from_world_t[reg])
    world = model.meta.get("world_frame", "rig frame of the first keyframe")
    out["trajectory"] = write_tum(folder / "trajectory.txt", traj,
                                  header="mvba reconstruct: world_from_rig of every registered "
                                         f"frame set (world = {world})"
                                  + ("; SCALE ARBITRARY" if result.scale_arbitrary else ""))
    # points: finite ones in place, points at infinity on a sphere (mvba.io.ply, open3d)
    from mvba.io.ply import write_ply

    X = model.points
    inf = result.point_at_infinity
    ply = write_ply(model, folder / "points.ply", far_radius=cfg.far_sphere_radius,
                    images=cfg.images, bag_topics=cfg.bag_topics)     # issue 16: colours
    out["points"] = folder / "points.ply"
    cnt = np.bincount(model.obs_point, minlength=len(X))
    pinf = []
    for i in np.flatnonzero(inf):
        pinf.append(dict(track_id=int(model.point_ids[i]),
                         direction=[float(v) for v in X[i, :3]],
                         sigma_direction_mrad=float(result.point_sigma_dir[i] * 1e3),
                         xh_over_sigma=float(result.point_xh_ratio[i]),
                         observations=int(cnt[i]),
                         cov_reduced=np.asarray(model.point_cov[i]).tolist()))
    out["points_at_infinity"] = atomic_write_text(
        folder / "points_at_infinity.json",
        json.dumps(dict(frame=f"world ({world})",
                        description="directions (unit, world) of points with |Xh| <= "
                                    f"{cfg.infinity_k} sigma(Xh); sigma_direction_mrad: angular "
                                    "std of the direction; cov_reduced: 3x3 covariance in the "
                                    "S^3 reduced coordinates of [direction, 0]",
                        count=len(pinf), points=pinf), indent=1, default=_json_default))
    # report
    report = dict(
        stage="reconstruct", inputs=inputs or {}, counts=result.counts.to_dict(),
        scale_arbitrary=result.scale_arbitrary, warnings=result.warnings,
        timing=result.timing.to_dict(),
        batch=result.batch.to_dict() if result.batch is not None else None,
        evaluation=evaluation, points_ply=ply,
        segments=result.segments, gnss_priors=result.gnss_priors,
        keyframes=result.keyframe_stats, frames=result.frame_stats, config=to_dict(cfg))
    out["report"] = atomic_write_text(folder / "report.json",
                                      json.dumps(report, indent=1, default=_json_default))
    if cfg.plots:
        out.update(write_plots(result, folder, evaluation, groundtruth, gt_frame))
    return out


def write_plots(result: ReconstructionResult, folder: Path, evaluation: dict | None,
                groundtruth, gt_frame=None) -> dict[str, Path]:
    """trajectory.png (vs ground truth when given, in `gt_frame`: see
    `evaluate_against_groundtruth`), timing.png (Fig. 18 of the paper), deviations.png
    (incremental vs batch per keyframe)."""
    import io

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mvba.io.atomic import atomic_write_bytes

    def save(fig, name):
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110)
        plt.close(fig)
        return atomic_write_bytes(folder / name, buf.getvalue())

    out = {"trajectory_png": save(_plot_trajectory(plt, result.model, evaluation, groundtruth,
                                                   gt_frame), "trajectory.png")}
    if result.keyframe_stats:
        out["timing_png"] = save(_plot_timing(plt, result.keyframe_stats), "timing.png")
    if result.batch is not None:
        out["deviations_png"] = save(_plot_deviations(plt, result.batch), "deviations.png")
    return out


def _plot_trajectory(plt, model: SparseModel, evaluation: dict | None, groundtruth, gt_frame):
    """Top view of the rig centres (aligned to the ground truth when given) and, beside it, the
    position error (or the height) per frame set."""
    reg = model.registered
    c = model.world_from_rig_positions()
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    ax = axes[0]
    if groundtruth is not None and evaluation and "alignment" in evaluation:
        al = evaluation["alignment"]
        ca = al["scale"] * c @ np.asarray(al["R"]).T + np.asarray(al["t"])
        Rg, tg = groundtruth
        if gt_frame is not None:
            from mvba.evaluation.metrics import centres
            c = centres(*gt_frame.map_estimate(model.rig_from_world_R, model.rig_from_world_t))
            ca = al["scale"] * c @ np.asarray(al["R"]).T + np.asarray(al["t"])
            Rg, tg = gt_frame.map_truth(Rg, tg)
        cg = -np.einsum("fji,fj->fi", Rg, tg)
        ax.plot(cg[:, 0], cg[:, 1], "k-", lw=2, alpha=0.4, label="ground truth")
        ax.plot(ca[reg, 0], ca[reg, 1], "b-", lw=1, label="mvba (aligned)")
        kf = model.keyframes
        ax.plot(ca[kf, 0], ca[kf, 1], "r.", ms=4, label="keyframes")
        err = np.linalg.norm(ca - cg, axis=1)
        axes[1].plot(np.flatnonzero(reg), 100 * err[reg], "b-")
        axes[1].set_ylabel("position error after alignment (cm)")
        axes[1].set_title("position error per frame set; ATE rmse "
                          f"{100 * evaluation['ate_rmse_m']:.2f} cm = "
                          f"{evaluation['ate_rmse_percent_of_path']:.3f}% of "
                          f"{evaluation['path_length_m']:.0f} m")
    else:
        ax.plot(c[reg, 0], c[reg, 1], "b-", lw=1, label="mvba")
        kf = model.keyframes
        ax.plot(c[kf, 0], c[kf, 1], "r.", ms=4, label="keyframes")
        axes[1].plot(np.flatnonzero(reg), c[reg, 2], "b-")
        axes[1].set_ylabel("z (m)")
        axes[1].set_title("height z per frame set")
    axes[1].set_xlabel("frame set")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.axis("equal")
    ax.legend()
    aligned = groundtruth is not None and evaluation and "alignment" in evaluation
    where = (f"{(evaluation.get('frame') or {}).get('name', 'rig')} centre in groundtruth.txt's "
             "world frame (SE(3)-aligned)" if aligned else "rig centre in the workspace world "
             f"frame ({model.meta.get('world_frame', 'rig frame of the first keyframe')})")
    ax.set_title(f"trajectory, top view\n{where}", fontsize=9)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.text(0.005, 0.005, "source: model.npz, report.json 'evaluation'; positions in m",
             fontsize=7, color="0.35")
    return fig


def _plot_timing(plt, ks: list[dict]):
    """Update time, re-linearised variables and new factors per keyframe (the paper's Fig. 18)."""
    k = np.arange(len(ks))
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    axes[0].plot(k, [1e3 * s["update_time_s"] for s in ks], "b.-", ms=3)
    axes[0].set_ylabel("update time (ms)")
    axes[0].set_title("incremental BA per keyframe (cf. Schneider, Läbe & Förstner 2013, "
                      "ISPRS UAV-g, Fig. 18)", fontsize=9)
    axes[1].plot(k, [s["relinearized_variables"] for s in ks], "g.-", ms=3,
                 label="re-linearised variables")
    axes[1].plot(k, [s["affected_points"] for s in ks], "c.-", ms=2, alpha=0.6,
                 label="affected points")
    axes[1].legend(fontsize=8)
    axes[1].set_ylabel("variables")
    axes[2].plot(k, [s["new_factors"] for s in ks], "r.-", ms=3)
    axes[2].set_ylabel("new factors")
    axes[2].set_xlabel("keyframe")
    for a in axes:
        a.grid(alpha=0.3)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.text(0.005, 0.005, "source: report.json 'keyframes'", fontsize=7, color="0.35")
    return fig


def _plot_deviations(plt, b: BatchComparison):
    """Incremental vs batch position and rotation deviation per keyframe."""
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(1e3 * np.asarray(b.per_keyframe_position_m), "b.-", ms=3, label="position (mm)")
    ax2 = ax.twinx()
    ax2.plot(1e3 * np.asarray(b.per_keyframe_rotation_gon), "r.-", ms=3,
             label="rotation (mgon)")
    ax.set_xlabel("keyframe")
    ax.set_ylabel("position deviation (mm)", color="b")
    ax2.set_ylabel("rotation deviation (mgon; 1 mgon = 0.9 mdeg)", color="r")
    ax.set_title("incremental vs batch solution (same rig), per keyframe; rig centre, "
                 "workspace world frame; source: report.json 'batch'", fontsize=9)
    fig.tight_layout()
    return fig
