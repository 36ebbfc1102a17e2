"""Geometric synthetic sequences without rendering: a rig flying past landmarks -> `Tracks` + truth.

Used by the reconstruct tests and the paper-scale benchmark (bench/bench_reconstruct.py), where
rendering 1,800 frame sets would cost more than the reconstruction itself. What is simulated:

- **Rig**: a preset of `mvba.synthetic.rigs` (default ``uav4``: four 190 deg OPENCV_FISHEYE
  cameras, stereo pairs forward/backward with 20 cm baselines).
- **Trajectory**: `mvba.synthetic.trajectories.make_trajectory` (smooth UAV flight, metres).
- **Landmarks**: points on vertical facades on both sides of the path (6-20 m off it, 0-15 m
  high, facing the path), on the ground (z = 0) and a fraction at infinity (directions above the
  horizon, Xh = 0). Landmarks are homogeneous, spherically normalised.
- **Visibility** (no occlusion model): a finite landmark is visible from a camera when it is
  within `max_range`, its facade faces the camera and its ray is inside the camera's field of
  view and image; a point at infinity when its direction is.
- **Tracks** (like KLT with cross-camera association): each camera keeps up to
  `features_per_camera` tracks; a track survives a frame with probability `track_survival` while
  its landmark stays visible; lost tracks are replaced by new detections among visible landmarks
  the camera does not track. A new detection is associated to the stereo partner camera (same
  track id) with probability `stereo_association` when the partner sees the landmark.
- **Noise**: Gaussian pixel noise `pixel_noise` (px, per coordinate) on every observation; rays
  are unprojected from the noisy pixels with the rig's camera models.
- **Gross outliers** (`outlier_fraction` of the tracks): from a random frame on, a constant jump
  of 4-25 px ("jump"), a drift growing 0.3-1.5 px per frame ("drift"), or, for stereo tracks,
  one camera's observations offset by 5-20 px (wrong association, "stereo").

`simulate_observations(config) -> SyntheticSequence`; `SyntheticSequence.write(folder)` writes
`tracks.npz`, `rig.yaml`, `groundtruth.txt` (TUM, world_from_rig) and `truth/landmarks.npz`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from mvba.errors import ConfigError
from mvba.geometry import (GON_PER_RAD, from_direction, from_euclidean, matrix_to_quat,
                           null_space, rotation_angle)
from mvba.rig import Rig
from mvba.synthetic.rigs import rig_preset
from mvba.synthetic.trajectories import Trajectory, TrajectorySpec, make_trajectory
from mvba.tracking.store import Tracks, rig_fingerprint

__all__ = ["ObservationConfig", "SyntheticSequence", "simulate_observations",
           "evaluate_against_truth", "KeyframeSequenceConfig", "KeyframeSequence",
           "simulate_keyframe_observations"]


@dataclass
class ObservationConfig:
    """Parameters of a geometric synthetic sequence (all lengths in metres)."""
    rig: str = "uav4"                      # rig preset of mvba.synthetic.rigs
    frames: int = 300                      # number of frame sets
    rate_hz: float = 14.0                  # frame-set rate
    trajectory: TrajectorySpec = field(default_factory=TrajectorySpec)  # flight path
    facade_density: float = 0.35           # facade landmarks per square metre
    facade_offset: tuple[float, float] = (6.0, 20.0)   # facade distance range from the path
    facade_height: float = 15.0            # facade height
    facade_segment: float = 12.0           # length of one facade segment (one offset each)
    ground_density: float = 0.06           # ground landmarks per square metre
    ground_width: float = 25.0             # ground landmarks up to this distance from the path
    infinity_fraction: float = 0.10        # fraction of landmarks at infinity (keyframe-level
    #                                        sequences: of those one view can reach)
    infinity_min_elevation_deg: float = 2.0  # directions at infinity above this elevation
    max_range: float = 35.0                # finite landmarks farther than this are not tracked
    features_per_camera: int = 150         # tracks kept per camera (detections refill to this)
    track_survival: float = 0.995          # per-frame survival probability of a visible track
    stereo_association: float = 0.8        # probability a detection is associated in the partner
    pixel_noise: float = 0.3               # std of the pixel noise (px, per coordinate)
    outlier_fraction: float = 0.0          # fraction of tracks with gross errors
    no_stereo_frames: int = 0              # first frames without any stereo association
    seed: int = 0                          # random seed (everything is deterministic)

    def validate(self) -> None:
        if self.frames < 2:
            raise ConfigError(f"frames must be >= 2, found {self.frames}")
        if not 0.0 <= self.infinity_fraction < 1.0:
            raise ConfigError("infinity_fraction must be in [0, 1), found "
                              f"{self.infinity_fraction}")
        if not 0.0 <= self.outlier_fraction < 1.0:
            raise ConfigError(f"outlier_fraction must be in [0, 1), found {self.outlier_fraction}")
        if not 0.0 < self.track_survival <= 1.0:
            raise ConfigError(f"track_survival must be in (0, 1], found {self.track_survival}")
        if self.features_per_camera < 1:
            raise ConfigError("features_per_camera must be >= 1")


@dataclass
class SyntheticSequence:
    """A simulated sequence: rig, tracks and the ground truth they were made from."""
    rig: Rig
    tracks: Tracks
    trajectory: Trajectory                 # world_from_rig per frame set (truth)
    landmarks: np.ndarray                  # (L, 4) homogeneous world points (truth)
    landmark_kind: np.ndarray              # (L,) 0 facade, 1 ground, 2 at infinity
    track_landmark: np.ndarray             # (T,) landmark of track id t (ids are 0..T-1)
    outlier_tracks: np.ndarray             # (n,) ids of tracks with gross errors
    outlier_type: dict = field(default_factory=dict)   # track id -> "jump" | "drift" | "stereo"
    gross_offset_px: np.ndarray | None = None  # (N,) injected pixel offset per row of tracks

    @property
    def path_length(self) -> float:
        p = self.trajectory.t
        return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))

    def rig_from_world(self) -> tuple[np.ndarray, np.ndarray]:
        """(F, 3, 3), (F, 3) true rig_from_world."""
        R = np.swapaxes(self.trajectory.R, 1, 2)
        t = -(R @ self.trajectory.t[:, :, None])[:, :, 0]
        return R, t

    def track_points(self, track_ids: np.ndarray) -> np.ndarray:
        """(n, 4) true homogeneous points of tracks `track_ids`."""
        return self.landmarks[self.track_landmark[np.asarray(track_ids, np.int64)]]

    def groundtruth_text(self) -> str:
        return self.trajectory.tum_text()

    def write(self, folder) -> dict:
        """Write tracks.npz, rig.yaml, groundtruth.txt, truth/landmarks.npz into `folder`."""
        from pathlib import Path

        from mvba.io.atomic import atomic_write_bytes, atomic_write_text

        folder = Path(folder)
        out = {"tracks": self.tracks.save(folder / "tracks.npz"),
               "rig": self.rig.save(folder / "rig.yaml"),
               "groundtruth": atomic_write_text(folder / "groundtruth.txt",
                                                self.groundtruth_text())}
        import io

        buf = io.BytesIO()
        np.savez_compressed(buf, X=self.landmarks, kind=self.landmark_kind,
                            track_id=np.arange(len(self.track_landmark)),
                            track_landmark=self.track_landmark,
                            outlier_tracks=self.outlier_tracks)
        out["landmarks"] = atomic_write_bytes(folder / "truth" / "landmarks.npz", buf.getvalue())
        return out


# ----------------------------------------------------------------------------- landmarks
def _finite_within_reach(xy: np.ndarray, path: np.ndarray, s: np.ndarray, max_range: float,
                         samples: int = 65) -> float:
    """Median number of the landmarks `xy` (n, 2) within `max_range` (horizontally) of a point
    of the path (`path` (m, 2) with arc lengths `s` (m,)), over `samples` points evenly spaced
    along it: the finite landmarks one view can reach."""
    u = np.linspace(0.0, s[-1], samples)
    q = np.column_stack([np.interp(u, s, path[:, 0]), np.interp(u, s, path[:, 1])])
    tree = cKDTree(xy)
    return float(np.median([len(i) for i in tree.query_ball_point(q, max_range)]))


def _landmarks(cfg: ObservationConfig, traj: Trajectory, rng: np.random.Generator,
               per_view: bool = False):
    path = np.asarray(traj.path_xy, float)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    total = s[-1]
    pts, kinds = [], []
    # facades: segments of fixed length; per side an offset; points uniform on the wall
    n_seg = max(1, int(math.ceil(total / cfg.facade_segment)))
    for i in range(n_seg):
        s0, s1 = i * cfg.facade_segment, min(total, (i + 1) * cfg.facade_segment)
        if s1 <= s0:
            continue
        for side in (-1.0, 1.0):
            off = rng.uniform(*cfg.facade_offset)
            n = rng.poisson(cfg.facade_density * (s1 - s0) * cfg.facade_height)
            u = rng.uniform(s0, s1, n)
            xy = np.column_stack([np.interp(u, s, path[:, 0]), np.interp(u, s, path[:, 1])])
            k = np.clip(np.searchsorted(s, u) - 1, 0, len(seg) - 1)
            tang = (path[k + 1] - path[k]) / np.maximum(seg[k], 1e-9)[:, None]
            normal = side * np.column_stack([-tang[:, 1], tang[:, 0]])   # away from the path
            P = np.column_stack([xy + off * normal, rng.uniform(0.3, cfg.facade_height, n)])
            nrm = np.column_stack([-normal, np.zeros(n)])                  # facing the path
            pts.append(np.column_stack([P, nrm]))
            kinds.append(np.zeros(n, np.int64))
    # ground
    n = rng.poisson(cfg.ground_density * total * 2 * cfg.ground_width)
    u = rng.uniform(0, total, n)
    xy = np.column_stack([np.interp(u, s, path[:, 0]), np.interp(u, s, path[:, 1])])
    xy += rng.uniform(-cfg.ground_width, cfg.ground_width, (n, 2))
    pts.append(np.column_stack([xy, np.zeros(n), np.tile([0.0, 0.0, 1.0], (n, 1))]))
    kinds.append(np.ones(n, np.int64))
    finite = np.vstack(pts)
    kind = np.concatenate(kinds)
    # at infinity: uniform over the sphere cap above the minimum elevation. Every view sees
    # them all, but only the finite landmarks within max_range. `per_view`: their number is
    # set by the finite landmarks one view can reach, so that the fraction of rays at infinity
    # stays `infinity_fraction` however long the flight (counted over all finite landmarks of
    # the path it grew from 32 % at 200 m to 81 % at 2 km of a keyframe-level line); else
    # over all of them (the frame-level loops, whose views reach 77 % of the landmarks: 12.7 %
    # of the rays at infinity for 10 %; the scenes the tests' windows were measured on)
    n_ref = _finite_within_reach(finite[:, :2], path, s, cfg.max_range) if per_view \
        else len(finite)
    n_inf = int(round(cfg.infinity_fraction / (1 - cfg.infinity_fraction) * n_ref))
    zmin = math.sin(math.radians(cfg.infinity_min_elevation_deg))
    z = rng.uniform(zmin, 1.0, n_inf)
    a = rng.uniform(0, 2 * math.pi, n_inf)
    r = np.sqrt(1 - z * z)
    dirs = np.column_stack([r * np.cos(a), r * np.sin(a), z])
    X = np.vstack([from_euclidean(finite[:, :3]), from_direction(dirs)])
    normals = np.vstack([finite[:, 3:], np.zeros((n_inf, 3))])
    kind = np.concatenate([kind, np.full(n_inf, 2, np.int64)])
    return X, normals, kind


# ----------------------------------------------------------------------------- simulation
def simulate_observations(cfg: ObservationConfig | None = None) -> SyntheticSequence:
    """Simulate a sequence (see the module docstring); deterministic for a given config."""
    cfg = cfg or ObservationConfig()
    cfg.validate()
    rng = np.random.default_rng(cfg.seed)
    rig = rig_preset(cfg.rig, pixel_sigma=max(cfg.pixel_noise, 0.05))
    traj = make_trajectory(cfg.trajectory, cfg.frames, cfg.rate_hz)
    X, normals, kind = _landmarks(cfg, traj, rng)
    frame, camera, tid, px_true, track_landmark = _simulate_tracks(cfg, rig, traj, X, normals,
                                                                   kind, rng)
    px = px_true + rng.normal(0.0, cfg.pixel_noise, px_true.shape)
    px_noisy = px.copy()
    out_ids, outlier_type = _add_gross_outliers(cfg, px, frame, camera, tid,
                                                len(track_landmark), rng)
    rays, keep = _unproject_noisy(rig, camera, px, px_true)
    offset = np.linalg.norm(px - px_noisy, axis=1)
    frame, camera, tid, px, rays = frame[keep], camera[keep], tid[keep], px[keep], rays[keep]
    offset = offset[keep]
    order = np.lexsort((tid, camera, frame))
    tracks = Tracks(frame=frame, camera=camera, track_id=tid, pixel=px, ray=rays,
                    quality=np.ones(len(frame)), camera_names=rig.names,
                    frame_names=[f"{i:06d}" for i in range(cfg.frames)],
                    timestamps=traj.timestamps, rig_fingerprint=rig_fingerprint(rig),
                    stats={"image_sizes": [[c.camera.width, c.camera.height]
                                           for c in rig.cameras],
                           "source": "mvba.synthetic.observations",
                           "seed": cfg.seed}).select(order)
    return SyntheticSequence(rig=rig, tracks=tracks, trajectory=traj, landmarks=X,
                             landmark_kind=kind, track_landmark=track_landmark,
                             outlier_tracks=out_ids.astype(np.int64), outlier_type=outlier_type,
                             gross_offset_px=offset[order])


def _stereo_partner(rig: Rig) -> dict[int, int]:
    partner = {}
    for a, b in rig.stereo_pairs:
        partner[a], partner[b] = b, a
    return partner


def _visible(rig: Rig, Rc, tc, c: int, X, normals, kind, Pf, Rw, pw, max_range: float):
    """Camera c (cam_from_rig Rc[c], tc[c]) at rig pose world_from_rig (Rw, pw): (visible (L,)
    bool, pixels (L, 2), camera-frame directions (L, 3)) of landmarks X (L, 4): in the image,
    and for finite ones within `max_range` and on a facade facing the camera (ground points:
    any direction)."""
    finite = kind != 2
    R_rw = Rw.T
    t_rw = -R_rw @ pw
    cam = rig.cameras[c].camera
    d = (X[:, :3] @ R_rw.T + X[:, 3:] * t_rw) @ Rc[c].T + X[:, 3:] * tc[c]
    px, valid = cam.project(d)
    valid &= cam.in_image(px)
    centre = Rw @ (-Rc[c].T @ tc[c]) + pw   # camera centre in the world
    dist = np.linalg.norm(Pf - centre, axis=1)
    facing = np.einsum("ij,ij->i", normals, centre - Pf) > 0.15 * dist
    ok = np.where(finite, (dist <= max_range) & (facing | (kind == 1)), True)
    return valid & ok, px, d


def _simulate_tracks(cfg: ObservationConfig, rig: Rig, traj: Trajectory, X, normals, kind, rng):
    """The tracker model per frame set: tracks survive or are lost, new detections fill the
    budget, stereo partners are associated. Returns per observation (frame, camera, track id,
    true pixel (N, 2)) and the landmark of each track id."""
    L, C = len(X), len(rig)
    Rc, tc = rig.cam_from_rig_arrays()
    partner = _stereo_partner(rig)
    finite = kind != 2
    Pf = X[:, :3] / np.where(finite, X[:, 3], 1.0)[:, None]
    # per camera: landmark -> track id currently tracked (-1 none)
    active = np.full((C, L), -1, np.int64)
    next_id = 0
    track_lm: list[int] = []
    rows_f, rows_c, rows_t, rows_px = [], [], [], []
    for f in range(cfg.frames):
        vis = np.zeros((C, L), bool)
        pix = np.zeros((C, L, 2))
        for c in range(C):
            vis[c], pix[c], _ = _visible(rig, Rc, tc, c, X, normals, kind, Pf, traj.R[f],
                                         traj.t[f], cfg.max_range)
        # continue tracks
        for c in range(C):
            tr = active[c] >= 0
            lost = tr & (~vis[c] | (rng.random(L) > cfg.track_survival))
            active[c, lost] = -1
        # detect new tracks
        stereo_ok = f >= cfg.no_stereo_frames
        for c in range(C):
            need = cfg.features_per_camera - int(np.count_nonzero(active[c] >= 0))
            if need <= 0:
                continue
            cand = np.flatnonzero(vis[c] & (active[c] < 0))
            if len(cand) == 0:
                continue
            new = rng.choice(cand, size=min(need, len(cand)), replace=False)
            ids = np.arange(next_id, next_id + len(new))
            next_id += len(new)
            track_lm.extend(new.tolist())
            active[c, new] = ids
            if c in partner and stereo_ok:
                b = partner[c]
                assoc = vis[b, new] & (active[b, new] < 0) & \
                    (rng.random(len(new)) < cfg.stereo_association)
                active[b, new[assoc]] = ids[assoc]
        for c in range(C):
            lm = np.flatnonzero(active[c] >= 0)
            rows_f.append(np.full(len(lm), f))
            rows_c.append(np.full(len(lm), c))
            rows_t.append(active[c, lm])
            rows_px.append(pix[c, lm])
    return (np.concatenate(rows_f), np.concatenate(rows_c), np.concatenate(rows_t),
            np.concatenate(rows_px), np.asarray(track_lm, np.int64))


def _add_gross_outliers(cfg: ObservationConfig, px, frame, camera, tid, T: int, rng):
    """Offset the pixels `px` (in place) of `outlier_fraction` of the T tracks: jump, drift or
    (stereo tracks) one camera's observations. Returns (outlier track ids, id -> kind)."""
    outlier_type: dict[int, str] = {}
    n_out = int(round(cfg.outlier_fraction * T))
    out_ids = np.sort(rng.choice(T, size=n_out, replace=False)) if n_out else np.zeros(0, int)
    if not n_out:
        return out_ids, outlier_type
    order = np.argsort(tid, kind="stable")
    starts = np.searchsorted(tid[order], out_ids, side="left")
    ends = np.searchsorted(tid[order], out_ids, side="right")
    for t_id, a, b in zip(out_ids, starts, ends):
        rows = order[a:b]
        cams = np.unique(camera[rows])
        kind_o = rng.choice(["jump", "drift", "stereo"] if len(cams) > 1 else ["jump", "drift"])
        ang = rng.uniform(0, 2 * math.pi)
        u = np.array([math.cos(ang), math.sin(ang)])
        fr = frame[rows]
        if kind_o == "stereo":
            sel = rows[camera[rows] == rng.choice(cams)]
            px[sel] += rng.uniform(5, 20) * u
        else:
            f0 = rng.integers(fr.min(), fr.max() + 1)
            sel = rows[fr >= f0]
            if kind_o == "jump":
                px[sel] += rng.uniform(4, 25) * u
            else:
                px[sel] += (rng.uniform(0.3, 1.5) * (frame[sel] - f0 + 1))[:, None] * u
        outlier_type[int(t_id)] = str(kind_o)
    return out_ids, outlier_type


def _unproject_noisy(rig: Rig, camera, px, px_true):
    """Rays (N, 3) of the noisy pixels, and keep (N,) bool: False where noise pushed a pixel out
    of the image (its ray is then the true pixel's)."""
    rays = np.zeros((len(camera), 3))
    keep = np.ones(len(camera), bool)
    for c in range(len(rig)):
        m = camera == c
        cam = rig.cameras[c].camera
        inside = cam.in_image(px[m])
        r = cam.unproject(np.where(inside[:, None], px[m], px_true[m]))
        rays[m] = r
        keep[np.flatnonzero(m)[~inside]] = False       # noise pushed it out of the image
    return rays, keep


def groundtruth_quaternions(traj: Trajectory) -> np.ndarray:
    """(F, 4) [w, x, y, z] of world_from_rig (helper for evaluation)."""
    return matrix_to_quat(traj.R)


def evaluate_against_truth(model, seq: SyntheticSequence, scale_arbitrary: bool = False) -> dict:
    """Accuracy of a `SparseModel` reconstructed from `seq` against its ground truth.

    Trajectory: ATE of the registered frame sets and of the keyframes after an SE(3) alignment
    (Sim(3) when the scale is arbitrary), in metres and in % of the true path length; rotation
    errors (gon). Points: direction errors (rad) of points at infinity (model Xh = 0 whose
    landmark is at infinity), rotated into the truth frame by the orientation alignment (the
    rotation mapping the estimated rig orientations onto the true ones; `_se3`: by the
    position-fitted SE(3) alignment instead); classification counts; median position error of
    finite points (m, SE(3)-aligned).
    """
    from mvba.evaluation.metrics import ate

    R_gt, t_gt = seq.rig_from_world()
    reg = model.registered
    c_est = model.world_from_rig_positions()
    c_gt = -np.einsum("fji,fj->fi", R_gt, t_gt)
    align = "sim3" if scale_arbitrary else "se3"
    a = ate(c_est[reg], c_gt[reg], align=align)
    Ra = np.asarray(a["alignment"]["R"])
    s = float(a["alignment"]["scale"])
    ta = np.asarray(a["alignment"]["t"])
    path = float(np.sum(np.linalg.norm(np.diff(c_gt, axis=0), axis=1)))
    kf = model.keyframes
    ak = ate(c_est[kf], c_gt[kf], align=align) if len(kf) >= 3 else {"rmse": None, "max": None}
    R_wr = np.swapaxes(model.rig_from_world_R[reg], 1, 2)
    # rotations and directions in the datum of orientations (see `orientation_alignment`)
    M = np.einsum("fij,fkj->ik", np.swapaxes(R_gt[reg], 1, 2), R_wr)
    U, _, Vt = np.linalg.svd(M)
    Ro = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    dR = (Ro @ R_wr) @ R_gt[reg]
    rot = rotation_angle(dR) * GON_PER_RAD
    out = dict(registered_fraction=float(reg.mean()), path_length_m=path, align=align,
               scale=s, ate_rmse_m=a["rmse"], ate_max_m=a["max"],
               ate_rmse_percent=100 * a["rmse"] / path, ate_max_percent=100 * a["max"] / path,
               keyframe_ate_rmse_m=ak["rmse"], keyframe_ate_max_m=ak["max"],
               rotation_rmse_gon=float(np.sqrt(np.mean(rot ** 2))),
               rotation_max_gon=float(rot.max()))
    X = model.points
    Xt = seq.track_points(model.point_ids)
    est_inf = model.at_infinity()
    true_inf = Xt[:, 3] == 0
    both = est_inf & true_inf
    d_true = Xt[both, :3] / np.linalg.norm(Xt[both, :3], axis=1, keepdims=True)

    def dir_err(R):
        d = X[both, :3] @ R.T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.arccos(np.clip(np.sum(d * d_true, axis=1), -1, 1))

    # directions are compared in the datum of orientations (Ro above); the SE(3) alignment's
    # rotation is fitted to positions and carries their (cm over tens of m) error
    ang = dir_err(Ro)
    ang_se3 = dir_err(Ra)
    fin = ~est_inf & ~true_inf
    P_est = s * (X[fin, :3] / X[fin, 3:]) @ Ra.T + ta
    P_true = Xt[fin, :3] / Xt[fin, 3:]
    out.update(points=int(len(X)), inf_true_and_est=int(both.sum()),
               inf_true_est_finite=int((true_inf & ~est_inf).sum()),
               inf_est_true_finite=int((est_inf & ~true_inf).sum()),
               inf_direction_median_rad=float(np.median(ang)) if len(ang) else None,
               inf_direction_p90_rad=float(np.percentile(ang, 90)) if len(ang) else None,
               inf_direction_median_rad_se3=float(np.median(ang_se3)) if len(ang) else None,
               orientation_vs_se3_alignment_mrad=float(1e3 * rotation_angle(Ro @ Ra.T)),
               finite_position_median_m=float(np.median(np.linalg.norm(P_est - P_true, axis=1)))
               if fin.any() else None)
    return out


# ----------------------------------------------------------------------------- keyframe level
@dataclass
class KeyframeSequenceConfig:
    """A keyframe-level sequence (no frame sets, no tracker): rays of a rig at keyframes every
    `spacing` metres along a flight, for benchmarks of the bundle adjuster at flight scale."""
    keyframes: int = 1000                  # number of keyframes
    spacing: float = 1.0                   # metres between keyframes
    pattern: str = "line"                  # "line", "lawnmower" (lanes revisit their neighbours'
    #                                        landmarks) or "loop" (the same loop flown again)
    lane_length: float = 150.0             # lawnmower: lane length (m); lanes 25 m apart
    loop_size: tuple[float, float] = (60.0, 40.0)   # loop: extent x, y (m)
    features_per_camera: int = 150         # tracks kept per camera
    track_survival: float = 0.91           # per keyframe (0.995 per frame set, ~18 per keyframe)
    reidentify: bool = True                # a finite landmark seen again gets its old point
    #                                        (long tracks connect distant keyframes on revisits)
    ray_sigma: float = 2e-3                # angular noise per ray (rad)
    scene: ObservationConfig = field(default_factory=ObservationConfig)  # landmarks, rig, range
    seed: int = 0


@dataclass
class KeyframeSequence:
    """Truth and observations of `simulate_keyframe_observations`."""
    rig: Rig
    rig_from_world_R: np.ndarray           # (K, 3, 3) truth
    rig_from_world_t: np.ndarray           # (K, 3)
    landmarks: np.ndarray                  # (L, 4) homogeneous world points (truth)
    kf: np.ndarray                         # (N,) keyframe of each ray
    cam: np.ndarray                        # (N,) camera
    landmark: np.ndarray                   # (N,) landmark (= point id of the track)
    ray: np.ndarray                        # (N, 3) noisy unit rays (camera frame)

    @property
    def path_length(self) -> float:
        c = -np.einsum("kji,kj->ki", self.rig_from_world_R, self.rig_from_world_t)
        return float(np.sum(np.linalg.norm(np.diff(c, axis=0), axis=1)))


def _keyframe_trajectory(cfg: KeyframeSequenceConfig) -> Trajectory:
    length = cfg.keyframes * cfg.spacing
    spec = TrajectorySpec(type="line", size=(length + 10.0, 1.0))
    if cfg.pattern == "lawnmower":
        lanes = max(2, int(math.ceil(length / (cfg.lane_length + 40.0))) + 1)
        spec = TrajectorySpec(type="lawnmower", size=(cfg.lane_length, 25.0 * (lanes - 1)),
                              lanes=lanes)
    elif cfg.pattern == "loop":
        spec = TrajectorySpec(type="loop", size=cfg.loop_size)
    elif cfg.pattern != "line":
        raise ConfigError(f"pattern must be line, lawnmower or loop, found {cfg.pattern!r}")
    rate = spec.speed / cfg.spacing                 # one "frame set" per keyframe
    return make_trajectory(spec, cfg.keyframes, rate)


def simulate_keyframe_observations(cfg: KeyframeSequenceConfig | None = None) -> KeyframeSequence:
    """Rays at keyframes: landmarks as `simulate_observations` (facades, ground, at infinity),
    visibility by range, facing and field of view; each camera keeps `features_per_camera`
    tracks that survive a keyframe with `track_survival`; stereo partners share a landmark.
    With `reidentify` a finite landmark detected again keeps its point id (as a tracker with
    place recognition would); points at infinity get a new id whenever re-detected."""

    cfg = cfg or KeyframeSequenceConfig()
    sc = cfg.scene
    rng = np.random.default_rng(cfg.seed)
    rig = rig_preset(sc.rig, pixel_sigma=max(sc.pixel_noise, 0.05))
    traj = _keyframe_trajectory(cfg)
    X, normals, kind = _landmarks(sc, traj, rng, per_view=True)
    finite = kind != 2
    Pf = X[:, :3] / np.where(finite, X[:, 3], 1.0)[:, None]
    fin_ids = np.flatnonzero(finite)
    tree = cKDTree(Pf[fin_ids])
    inf_ids = np.flatnonzero(~finite)
    Rc, tc = rig.cam_from_rig_arrays()
    C = len(rig)
    partner = _stereo_partner(rig)
    L = len(X)
    st = _KeyframeTracks(last_id=np.full(L, -1, np.int64),
                         tracked=[np.zeros(0, np.int64) for _ in range(C)],
                         track_id=[np.zeros(0, np.int64) for _ in range(C)])
    out_kf, out_cam, out_pt, out_ray, out_lm = [], [], [], [], []
    for k in range(cfg.keyframes):
        Rw, pw = traj.R[k], traj.t[k]
        cand = np.r_[fin_ids[tree.query_ball_point(pw, sc.max_range)], inf_ids]
        Xc, Nc, Kc, Pc = X[cand], normals[cand], kind[cand], Pf[cand]
        vis = np.zeros((C, len(cand)), bool)
        dirs = np.zeros((C, len(cand), 3))
        for c in range(C):
            vis[c], _, d = _visible(rig, Rc, tc, c, Xc, Nc, Kc, Pc, Rw, pw, sc.max_range)
            dirs[c] = d / np.linalg.norm(d, axis=1, keepdims=True)
        lut = np.full(L, -1, np.int64)
        lut[cand] = np.arange(len(cand))
        for c in range(C):
            _update_keyframe_tracks(st, cfg, c, partner.get(c), cand, lut, vis, finite, rng)
        for c in range(C):
            tr = st.tracked[c]
            u = dirs[c, lut[tr]]
            noise = (null_space(u) @ rng.normal(0, cfg.ray_sigma, (len(tr), 2, 1)))[:, :, 0]
            m = u + noise
            out_kf.append(np.full(len(tr), k))
            out_cam.append(np.full(len(tr), c))
            out_pt.append(st.track_id[c].copy())
            out_lm.append(tr)
            out_ray.append(m / np.linalg.norm(m, axis=1, keepdims=True))
    pt = np.concatenate(out_pt)
    # point ids -> landmarks (a landmark at infinity may own several point ids)
    uid, inv = np.unique(pt, return_inverse=True)
    lm = np.concatenate(out_lm)
    lm_of = np.zeros(len(uid), np.int64)
    lm_of[inv] = lm
    R_rw = np.swapaxes(traj.R, 1, 2)
    return KeyframeSequence(rig=rig, rig_from_world_R=R_rw,
                            rig_from_world_t=-(R_rw @ traj.t[:, :, None])[:, :, 0],
                            landmarks=X[lm_of], kf=np.concatenate(out_kf),
                            cam=np.concatenate(out_cam), landmark=inv.astype(np.int64),
                            ray=np.concatenate(out_ray))


@dataclass
class _KeyframeTracks:
    """The tracker state of `simulate_keyframe_observations`."""
    last_id: np.ndarray               # (L,) last point id of each landmark (-1: none)
    tracked: list[np.ndarray]         # per camera: landmarks tracked
    track_id: list[np.ndarray]        # per camera: their point ids
    next_id: int = 0


def _update_keyframe_tracks(st: _KeyframeTracks, cfg: KeyframeSequenceConfig, c: int,
                            partner: int | None, cand, lut, vis, finite, rng) -> None:
    """Camera c at one keyframe: its tracks survive while visible (with `track_survival`), new
    detections among the visible candidates fill the budget (re-identified or new point ids),
    the stereo partner shares some of them."""
    tr, ids = st.tracked[c], st.track_id[c]
    keep = (lut[tr] >= 0)
    keep[keep] = vis[c, lut[tr[keep]]]
    keep &= rng.random(len(tr)) < cfg.track_survival
    tr, ids = tr[keep], ids[keep]
    need = cfg.features_per_camera - len(tr)
    free = np.flatnonzero(vis[c])
    free = free[~np.isin(cand[free], tr)]
    if need > 0 and len(free):
        new = cand[rng.choice(free, size=min(need, len(free)), replace=False)]
        # a new track gets a new point, unless its landmark is re-identified
        nid = st.next_id + np.arange(len(new))
        st.next_id += len(new)
        if cfg.reidentify:
            known = finite[new] & (st.last_id[new] >= 0)
            nid[known] = st.last_id[new[known]]
            st.last_id[new[finite[new]]] = nid[finite[new]]
        tr, ids = np.r_[tr, new], np.r_[ids, nid]
        if partner is not None:       # stereo association at detection: the same point
            b = partner
            sel = vis[b, lut[new]] & ~np.isin(new, st.tracked[b]) \
                & (rng.random(len(new)) < cfg.scene.stereo_association)
            st.tracked[b] = np.r_[st.tracked[b], new[sel]]
            st.track_id[b] = np.r_[st.track_id[b], nid[sel]]
    st.tracked[c], st.track_id[c] = tr, ids
