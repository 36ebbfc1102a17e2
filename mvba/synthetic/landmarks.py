"""True landmarks: homogeneous world points on textured static surfaces, and who sees them.

Landmarks are picked on rendered frames where the texture has corners (Shi-Tomasi response),
with quotas for the sky (points at infinity, Xh = 0) and the far mountains (finite but nearly at
infinity), and cast exactly (float64) through the world. Their visibility in every camera of every
frame set is then decided geometrically: inside the field of view, on the image and not occluded
(the ray from the camera centre hits the same point, or the sky for points at infinity).

`truth/landmarks.npz` holds
    X            (M,4) float64  homogeneous world points, |X| = 1, Xh >= 0 (Xh = 0: at infinity)
    surface_id   (M,)  int32    surface of the point (0 sky, 1 ground, 2 mountains, 3+ boxes)
    visible      (M,F,C) bool   landmark m is seen by camera c in frame set f
    first_frame, first_camera (M,) int32, first_pixel (M,2) float64: where it was picked
`observations(...)` turns them into pixel observations (no images needed).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mvba.errors import ConfigError
from mvba.synthetic.world import FIRST_OBJECT, MOUNTAINS, SKY


@dataclass
class LandmarkSpec:
    """True landmarks written to truth/landmarks.npz (part of the `mvba simulate` config)."""
    count: int = 3000                 # total number of landmarks
    sky_fraction: float = 0.10        # share of points at infinity (sky)
    far_fraction: float = 0.05        # share on the far mountains
    sample_frames: int = 24           # frame sets (evenly spread) on which points are picked
    min_distance: int = 8             # minimum pixel distance between picked points

    def validate(self) -> None:
        if self.count < 0:
            raise ConfigError(f"landmarks.count must be >= 0, found {self.count}")
        if not (0 <= self.sky_fraction <= 1 and 0 <= self.far_fraction <= 1
                and self.sky_fraction + self.far_fraction <= 1):
            raise ConfigError("landmarks.sky_fraction and far_fraction must be in [0, 1] "
                              "with a sum <= 1")
        if self.sample_frames < 1:
            raise ConfigError("landmarks.sample_frames must be >= 1")
        if self.min_distance < 1:
            raise ConfigError("landmarks.min_distance must be >= 1")


def sample_frame_indices(n_frames: int, spec: LandmarkSpec) -> np.ndarray:
    k = min(spec.sample_frames, n_frames)
    return np.unique(np.linspace(0, n_frames - 1, k).round().astype(int))


class LandmarkPicker:
    """Collects landmark candidates from rendered frames (call `add` on the sample frames)."""

    def __init__(self, spec: LandmarkSpec, n_sample_frames: int, n_cameras: int,
                 static_surface_max: int):
        self.spec = spec
        per = max(1, n_sample_frames * n_cameras)
        n_sky = int(round(spec.count * spec.sky_fraction))
        n_far = int(round(spec.count * spec.far_fraction))
        self.quota = {"sky": -(-n_sky // per), "far": -(-n_far // per),
                      "near": -(-(spec.count - n_sky - n_far) // per)}
        self.total = {"sky": n_sky, "far": n_far, "near": spec.count - n_sky - n_far}
        self.static_max = static_surface_max       # surfaces >= this are boards (moving)
        self.items: dict[str, list] = {"sky": [], "far": [], "near": []}

    def add(self, frame: int, cam_index: int, camera, image: np.ndarray, hits, R_cw, t_cw,
            world) -> None:
        h, w = image.shape
        surf = np.full(h * w, -1, np.int64)
        surf[hits.pix] = hits.hit.surface
        surf = surf.reshape(h, w)
        valid = surf >= 0
        # keep away from the FOV border and from surface boundaries by a few pixels
        kern = np.ones((5, 5), np.uint8)
        inner = cv2.erode(valid.astype(np.uint8), kern)
        classes = {"sky": surf == SKY, "far": surf == MOUNTAINS,
                   "near": ((surf >= 1) & (surf != MOUNTAINS) & (surf < self.static_max))}
        centre = -R_cw.T @ t_cw
        for name, m in classes.items():
            q = self.quota[name]
            if q == 0 or not np.any(m):
                continue
            mask = cv2.erode(m.astype(np.uint8), kern) & inner
            if not mask.any():
                continue
            pts = cv2.goodFeaturesToTrack(image, maxCorners=q, qualityLevel=0.001,
                                          minDistance=self.spec.min_distance, mask=mask)
            if pts is None:
                continue
            uv = pts.reshape(-1, 2).astype(np.float64)
            rays = camera.unproject(uv)
            d = rays @ R_cw                       # world directions (rows: R_cw^T r)
            X, sid = world.cast(centre, d)
            keep = (sid == SKY) if name == "sky" else (
                (sid == MOUNTAINS) if name == "far" else
                ((sid >= 1) & (sid != MOUNTAINS) & (sid < self.static_max)))
            for x, s, p in zip(X[keep], sid[keep], uv[keep]):
                self.items[name].append((x, int(s), frame, cam_index, p))

    def result(self) -> dict:
        out = []
        for name in ("sky", "far", "near"):
            out += self.items[name][:self.total[name]]
        m = len(out)
        return {
            "X": np.array([o[0] for o in out], np.float64).reshape(m, 4),
            "surface_id": np.array([o[1] for o in out], np.int32),
            "first_frame": np.array([o[2] for o in out], np.int32),
            "first_camera": np.array([o[3] for o in out], np.int32),
            "first_pixel": np.array([o[4] for o in out], np.float64).reshape(m, 2),
        }


def project_landmarks(X: np.ndarray, camera, R_cw: np.ndarray, t_cw: np.ndarray):
    """Pixels (M,2) and in-FOV flags (M,) of homogeneous world points in one camera."""
    Xc = X[:, :3] @ R_cw.T + X[:, 3:4] * t_cw
    pix, ok = camera.project(Xc)
    ok &= np.all(np.isfinite(pix), axis=1)
    ok &= camera.in_image(np.where(np.isfinite(pix), pix, -1e9))
    return pix, ok


def visibility(world, X: np.ndarray, surface_id: np.ndarray, camera, R_cw, t_cw) -> np.ndarray:
    """(M,) bool: landmark in the FOV, on the image and not occluded from this camera."""
    m = len(X)
    vis = np.zeros(m, bool)
    if m == 0:
        return vis
    _, ok = project_landmarks(X, camera, R_cw, t_cw)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return vis
    centre = -R_cw.T @ t_cw
    Xi = X[idx]
    d = Xi[:, :3] - Xi[:, 3:4] * centre                 # direction camera -> point
    dist = np.linalg.norm(d, axis=1)
    inf = Xi[:, 3] <= 1e-12
    t_hit, surf = world.cast_distance(centre, d)
    with np.errstate(invalid="ignore", divide="ignore"):
        dist_e = dist / np.where(inf, 1.0, Xi[:, 3])     # Euclidean distance of finite points
    good = np.where(inf, surf == SKY,
                    (surf == surface_id[idx]) & (np.abs(t_hit - dist_e) <= 1e-4 * dist_e + 1e-4))
    vis[idx[good]] = True
    return vis


def observations(landmarks: dict, rig, world_from_rig_R: np.ndarray,
                 world_from_rig_t: np.ndarray) -> dict:
    """Synthetic observations of the landmarks: arrays landmark, frame, camera, pixel (N,2),
    ray (N,3) (camera frame, unit), for every (m, f, c) with `visible[m, f, c]`."""
    vis = landmarks["visible"]
    X = landmarks["X"]
    m_idx, f_idx, c_idx = np.nonzero(vis)
    pix = np.zeros((len(m_idx), 2))
    rays = np.zeros((len(m_idx), 3))
    for c, rc in enumerate(rig.cameras):
        R_cr = rc.cam_from_rig.rotation_matrix
        t_cr = rc.cam_from_rig.translation
        sel = np.flatnonzero(c_idx == c)
        if sel.size == 0:
            continue
        f = f_idx[sel]
        R_wr = world_from_rig_R[f]
        t_wr = world_from_rig_t[f]
        Xs = X[m_idx[sel]]
        # rig frame: R_wr^T (X0 - Xh t_wr); camera: R_cr x + Xh t_cr
        Xr = np.einsum("nji,nj->ni", R_wr, Xs[:, :3] - Xs[:, 3:4] * t_wr)
        Xc = Xr @ R_cr.T + Xs[:, 3:4] * t_cr
        p, _ = rc.camera.project(Xc)
        pix[sel] = p
        rays[sel] = Xc / np.linalg.norm(Xc, axis=1, keepdims=True)
    return {"landmark": m_idx, "frame": f_idx, "camera": c_idx, "pixel": pix, "ray": rays}


__all__ = ["LandmarkSpec", "LandmarkPicker", "observations", "project_landmarks",
           "visibility", "sample_frame_indices", "FIRST_OBJECT"]
