"""Small synthetic `SparseModel`s with known truth, for tests and benchmarks of the batch step.

No images: a rig of fisheye cameras (185 deg, OPENCV_FISHEYE by default) moves through a cloud of
points (and points at infinity on the upper half sphere); every point is projected through the
camera models, noise of `pixel_sigma` is added, and the "estimate" handed to the batch step is
the truth perturbed the way an incremental solution is off (poses, points, intrinsics, the rig)
-- except the first keyframe (the datum) and the cam_from_rig of `scale_camera` (the metric
baseline), which stay exact, as the incremental solver's datum and the calibration define them.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from mvba.cameras import camera_from_colmap
from mvba.geometry import Rigid3, normalize_homogeneous, so3_exp
from mvba.model import SparseModel
from mvba.rig import Rig, RigCamera

__all__ = ["SyntheticTruth", "make_rig", "make_sparse_model", "colmap_holdable"]


@dataclass
class SyntheticTruth:
    rig: Rig
    rig_from_world_R: np.ndarray   # (F,3,3)
    rig_from_world_t: np.ndarray   # (F,3)
    points: np.ndarray             # (P,4) homogeneous, normalised


def make_rig(num_cameras: int = 4, model: str = "OPENCV_FISHEYE", width: int = 640,
             height: int = 480, pixel_sigma: float = 0.5, fov_deg: float = 185.0,
             radius: float = 0.25) -> Rig:
    """Cameras looking horizontally at yaw c * 360/C deg, `radius` m from the rig centre, rig frame
    x forward, z up; camera z = viewing direction, camera y down. Stereo pairs (0,1), (2,3)."""
    f = 0.5 * min(width, height) / np.radians(fov_deg / 2) * 1.02
    cams = []
    for c in range(num_cameras):
        yaw = 2 * np.pi * c / num_cameras
        view = np.array([np.cos(yaw), np.sin(yaw), 0.0])      # in rig frame
        down = np.array([0.0, 0.0, -1.0])
        right = np.cross(down, view)
        R_rig_from_cam = np.stack([right, down, view], axis=1)
        pos = radius * view + np.array([0.0, 0.0, 0.02 * c])
        rig_from_cam = Rigid3.from_matrix(np.hstack([R_rig_from_cam, pos[:, None]]))
        if model == "OPENCV_FISHEYE":
            params = [f, f * 1.001, (width - 1) / 2 + 1.5, (height - 1) / 2 - 1.0,
                      0.02, -0.004, 0.0008, -0.0001]
        elif model == "EUCM":
            # EUCM: r = f * tan-like; choose alpha, beta for ~185 deg within the image
            params = [f * 0.6, f * 0.6, (width - 1) / 2 + 1.5, (height - 1) / 2 - 1.0, 0.6, 1.1]
        elif model == "DOUBLE_SPHERE":
            # Basalt's default model; xi, alpha of a 195-degree lens, 185 deg within the image
            params = [1.33 * f, 1.33 * f * 1.001, (width - 1) / 2 + 1.5, (height - 1) / 2 - 1.0,
                      0.45, 0.58]
        elif model in ("PINHOLE",):
            params = [300.0, 300.0, (width - 1) / 2, (height - 1) / 2]
        else:
            raise ValueError(f"make_rig: unsupported model {model}")
        max_angle = np.radians(fov_deg / 2) if model != "PINHOLE" else np.radians(60)
        cam = camera_from_colmap(model, width, height, params, max_ray_angle=max_angle)
        cams.append(RigCamera(name=f"cam{c}", camera=cam, cam_from_rig=rig_from_cam.inverse(),
                              pixel_sigma=pixel_sigma))
    pairs = [(a, a + 1) for a in range(0, num_cameras - 1, 2)]
    return Rig(cams, pairs)


def _perturb_pose(pose: Rigid3, rng, rot_sigma: float, trans_sigma: float) -> Rigid3:
    xi = np.r_[rng.normal(0, rot_sigma, 3), rng.normal(0, trans_sigma, 3)]
    return pose.retract(xi)


def make_sparse_model(seed: int = 0, num_cameras: int = 4, num_frames: int = 20,
                      num_points: int = 1500, frac_at_infinity: float = 0.1,
                      pixel_sigma: float = 0.5, model: str = "OPENCV_FISHEYE",
                      step: float = 1.0, keyframe_every: int = 1, outlier_frac: float = 0.0,
                      pose_noise: tuple[float, float] = (2e-4, 0.01),
                      point_noise: float = 0.02, intrinsics_noise: float = 0.5,
                      rig_noise: tuple[float, float] = (5e-4, 0.002),
                      scale_camera: int | None = None,
                      perturb: bool = True, rig_radius: float = 0.25
                      ) -> tuple[SparseModel, SyntheticTruth]:
    """A noisy SparseModel and its truth. Observations exist for keyframes only.

    `pose_noise` = (rad, m) std of the pose perturbations, `point_noise` m (finite points; the
    direction of points at infinity is perturbed by point_noise / 20 rad), `intrinsics_noise`
    pixels on fx, fy, cx, cy, `rig_noise` (rad, m) on cam_from_rig of cameras other than 0 and
    `scale_camera` (None: the one the batch step holds, `scale_camera_index`). `outlier_frac` of
    the observations get a gross error of 20-50 px.
    """
    rng = np.random.default_rng(seed)
    rig = make_rig(num_cameras, model=model, pixel_sigma=pixel_sigma, radius=rig_radius)
    F = num_frames
    R, t = _s_curve_flight(F, step)
    X_true = _points_around_path(rng, num_points, frac_at_infinity, step * (F - 1))
    keyframes = np.arange(0, F, keyframe_every)
    obs_f, obs_c, obs_p, obs_px = _observe(rig, R, t, X_true, keyframes, rng, pixel_sigma)
    if outlier_frac > 0:
        k = rng.random(len(obs_f)) < outlier_frac
        e = rng.uniform(20, 50, (k.sum(), 1)) * _unit2(rng.normal(size=(k.sum(), 2)))
        obs_px[k] += e
    # keep points with >= 2 observations
    P = len(X_true)
    cnt = np.bincount(obs_p, minlength=P)
    keep_pt = np.flatnonzero(cnt >= 2)
    remap = np.full(P, -1); remap[keep_pt] = np.arange(keep_pt.size)
    m = cnt[obs_p] >= 2
    obs_f, obs_c, obs_p, obs_px = obs_f[m], obs_c[m], remap[obs_p[m]], obs_px[m]
    X_true = X_true[keep_pt]
    truth = SyntheticTruth(rig=rig, rig_from_world_R=R.copy(), rig_from_world_t=t.copy(),
                           points=X_true.copy())

    # ---- the estimate: truth perturbed like an incremental solution
    est_rig = rig
    R_est, t_est, X_est = R.copy(), t.copy(), X_true.copy()
    if scale_camera is None:
        from mvba.ba.colmap_batch import scale_camera_index

        scale_camera = scale_camera_index(rig)
    if perturb:
        est_rig = _perturbed_rig(rig, rng, intrinsics_noise, rig_noise, scale_camera)
        _perturb_estimate(R_est, t_est, X_est, rng, pose_noise, point_noise)
    est = SparseModel(
        rig=est_rig, frame_names=[f"{f:06d}" for f in range(F)],
        timestamps=np.arange(F) * 0.1, rig_from_world_R=R_est, rig_from_world_t=t_est,
        keyframes=keyframes, point_ids=np.arange(len(X_est)), points=X_est,
        obs_frame=obs_f, obs_camera=obs_c, obs_point=obs_p, obs_pixel=obs_px,
        meta={"synthetic": {"seed": seed, "pixel_sigma": pixel_sigma}})
    return est, truth


def _s_curve_flight(F: int, step: float) -> tuple[np.ndarray, np.ndarray]:
    """rig_from_world (F,3,3), (F,3): forward along x with a gentle S-curve, slight height
    changes, `step` m per frame set."""
    R = np.empty((F, 3, 3)); t = np.empty((F, 3))
    for f in range(F):
        yaw = 0.25 * np.sin(f / max(F - 1, 1) * np.pi)
        c = np.array([step * f, 2.0 * np.sin(f / max(F - 1, 1) * np.pi), 0.1 * np.sin(f)])
        R_wr = so3_exp(np.array([0.01 * np.sin(f), 0.01 * np.cos(f), yaw]))
        R[f] = R_wr.T
        t[f] = -R_wr.T @ c
    return R, t


def _points_around_path(rng, num_points: int, frac_at_infinity: float, length: float
                        ) -> np.ndarray:
    """(P, 4) homogeneous points: finite ones in a band 4..30 m around the path at heights
    -2..8 m, then points at infinity above the horizon."""
    n_inf = int(round(frac_at_infinity * num_points))
    n_fin = num_points - n_inf
    along = rng.uniform(-10, length + 10, n_fin)
    ang = rng.uniform(0, 2 * np.pi, n_fin)
    dist = rng.uniform(4, 30, n_fin)
    P_fin = np.stack([along + dist * np.cos(ang) * 0.3, dist * np.sin(ang),
                      rng.uniform(-2, 8, n_fin)], axis=1)
    d = rng.normal(size=(n_inf, 3)); d[:, 2] = np.abs(d[:, 2]) + 0.05
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.concatenate([normalize_homogeneous(np.c_[P_fin, np.ones(n_fin)]),
                           np.c_[d, np.zeros(n_inf)]], axis=0)


def _observe(rig: Rig, R, t, X_true, keyframes, rng, pixel_sigma: float):
    """(frame, camera, point, noisy pixel (N, 2)) of every point in an image at a keyframe,
    finite points more than 1 m away."""
    cam_R, cam_t = rig.cam_from_rig_arrays()
    obs_f, obs_c, obs_p, obs_px = [], [], [], []
    for f in keyframes:
        Xr = X_true[:, :3] @ R[f].T + X_true[:, 3:] * t[f]
        for c in range(len(rig)):
            Xc = Xr @ cam_R[c].T + X_true[:, 3:] * cam_t[c]
            cam = rig.cameras[c].camera
            pix, valid = cam.project(Xc)
            fin = X_true[:, 3] > 0
            depth = np.where(fin, np.linalg.norm(Xc, axis=1) / np.where(fin, X_true[:, 3], 1), 1e9)
            valid &= cam.in_image(pix) & (depth > 1.0)
            idx = np.flatnonzero(valid)
            obs_f.append(np.full(idx.size, f)); obs_c.append(np.full(idx.size, c))
            obs_p.append(idx); obs_px.append(pix[idx] + rng.normal(0, pixel_sigma, (idx.size, 2)))
    return (np.concatenate(obs_f), np.concatenate(obs_c), np.concatenate(obs_p),
            np.concatenate(obs_px))


def _perturbed_rig(rig: Rig, rng, intrinsics_noise: float, rig_noise: tuple[float, float],
                   scale_camera: int) -> Rig:
    """The rig with fx, fy, cx, cy perturbed (px) and cam_from_rig of the cameras other than 0
    and `scale_camera` perturbed (rad, m)."""
    cams = []
    for c, rc in enumerate(rig.cameras):
        p = np.array(rc.camera.params)
        p[:4] += rng.normal(0, intrinsics_noise, 4)
        cam = rc.camera.with_params(p)
        pose = rc.cam_from_rig
        if c not in (0, scale_camera):
            pose = _perturb_pose(pose, rng, *rig_noise)
        cams.append(RigCamera(rc.name, cam, pose, rc.pixel_sigma))
    return Rig(cams, list(rig.stereo_pairs))


def _perturb_estimate(R_est, t_est, X_est, rng, pose_noise: tuple[float, float],
                      point_noise: float) -> None:
    """Perturb (in place) every pose but the first and the points (finite: position; at
    infinity: direction, by point_noise / 20 rad)."""
    for f in range(1, len(R_est)):
        pose = _perturb_pose(Rigid3.from_matrix(np.hstack([R_est[f], t_est[f][:, None]])), rng,
                             *pose_noise)
        R_est[f], t_est[f] = pose.rotation_matrix, pose.translation
    fin = X_est[:, 3] > 1e-12
    E = X_est[fin, :3] / X_est[fin, 3:]
    E += rng.normal(0, point_noise, E.shape)
    X_est[fin] = normalize_homogeneous(np.c_[E, np.ones(len(E))])
    dd = X_est[~fin, :3] + rng.normal(0, point_noise / 20, ((~fin).sum(), 3))
    X_est[~fin] = np.c_[dd / np.linalg.norm(dd, axis=1, keepdims=True), np.zeros(len(dd))]


def _unit2(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def colmap_holdable(model: SparseModel, max_angle_deg: float = 88.0
                    ) -> tuple[SparseModel, dict]:
    """The model without points at infinity and without observations whose observed or
    predicted ray is beyond `max_angle_deg` from the optical axis: the part a bare pycolmap BA
    holds (its x/z camera models). Returns (model, counts of what was removed)."""
    keep_pt = ~model.at_infinity()
    of, oc, op = model.obs_frame, model.obs_camera, model.obs_point
    ok = keep_pt[op].copy()
    cam_R, cam_t = model.rig.cam_from_rig_arrays()
    X = model.points[op]
    Xr = np.einsum("nab,nb->na", model.rig_from_world_R[of], X[:, :3]) + \
        X[:, 3:] * model.rig_from_world_t[of]

    def angle_deg(v):
        return np.degrees(np.arccos(np.clip(v[:, 2] / np.linalg.norm(v, axis=1), -1, 1)))

    for c, rc in enumerate(model.rig.cameras):
        m = oc == c
        rays = rc.camera.unproject(model.obs_pixel[m])
        Xc = Xr[m] @ cam_R[c].T + X[m, 3:] * cam_t[c]
        ok[m] &= (angle_deg(rays) <= max_angle_deg) & (angle_deg(Xc) <= max_angle_deg)
    counts = {"observations_removed": int((~ok).sum()),
              "points_at_infinity_removed": int((~keep_pt).sum())}
    return replace(model, obs_frame=of[ok], obs_camera=oc[ok], obs_point=op[ok],
                   obs_pixel=model.obs_pixel[ok]), counts
