"""A tiny ray-cast world for the tracking tests (independent of mvba.synthetic).

Sky texture at infinity (equirectangular, points with Xh = 0) and a textured ground plane
z = ground_z (world z up), rendered through any mvba camera model with 2x2 supersampling. Its
`cast(origins, dirs)` is the exact ground truth of what a pixel sees, like `World.cast` of the
project's renderer. A sequence writer produces the docs/formats.md §2 layout.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mvba.cameras import camera_from_colmap
from mvba.geometry import Rigid3
from mvba.rig import Rig, RigCamera

# rig frame (x right, y down, z forward) -> world (x forward, y left, z up)
WORLD_FROM_RIG_R0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Periodic multi-scale noise (Gaussian-filtered in the Fourier domain), grey levels."""
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.fftfreq(w)[None, :]
    f2 = fx * fx + fy * fy
    img = np.zeros((h, w))
    for sigma, amp in ((1.2, 0.6), (3.0, 1.0), (8.0, 1.2), (24.0, 1.0)):
        n = np.fft.fft2(rng.standard_normal((h, w)))
        b = np.real(np.fft.ifft2(n * np.exp(-2 * (np.pi * sigma) ** 2 * f2)))
        img += amp * b / (b.std() + 1e-12)
    img = (img - img.mean()) / img.std()
    return np.clip(128 + 42 * img, 5, 250).astype(np.float32)


def _remap_wrap(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear lookup with wrap-around at any number of points (remap maps < 32767 a side)."""
    shape = x.shape
    n = x.size
    width = 1024
    rows = -(-n // width)
    mx = np.zeros(rows * width, np.float32)
    my = np.zeros(rows * width, np.float32)
    mx[:n] = x.ravel()
    my[:n] = y.ravel()
    out = cv2.remap(img, mx.reshape(rows, width), my.reshape(rows, width), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_WRAP)
    return out.ravel()[:n].reshape(shape)


class MiniWorld:
    """Sky at infinity + ground plane; `cast` gives homogeneous hit points (N, 4)."""

    def __init__(self, seed: int = 0, ground_z: float = -1.2, texel: float = 0.04,
                 fog_start: float = 12.0, fog_end: float = 25.0):
        rng = np.random.default_rng(seed)
        self.sky = _texture(rng, 512, 1024)
        self.ground = _texture(rng, 1024, 1024)
        self.ground_z = ground_z
        self.texel = texel
        self.fog = (fog_start, fog_end)

    def cast(self, origins: np.ndarray, dirs: np.ndarray):
        o = np.broadcast_to(np.asarray(origins, float), np.shape(dirs))
        d = np.asarray(dirs, float)
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.ground_z - o[..., 2]) / d[..., 2]
        ground = (d[..., 2] < -1e-9) & (t > 0) & (t < self.fog[1] * 4)
        X = np.zeros(d.shape[:-1] + (4,))
        P = o + np.where(ground, t, 0.0)[..., None] * d
        X[..., :3] = np.where(ground[..., None], P, d)
        X[..., 3] = ground.astype(float)
        X /= np.linalg.norm(X, axis=-1, keepdims=True)
        return X, ground.astype(np.int32)

    def shade(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        o = np.broadcast_to(origins, dirs.shape)
        X, ground = self.cast(o, dirs)
        d = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
        lon = np.arctan2(d[..., 1], d[..., 0])
        lat = np.arcsin(np.clip(d[..., 2], -1, 1))
        sx = ((lon + np.pi) / (2 * np.pi) * self.sky.shape[1]).astype(np.float32)
        sy = ((np.pi / 2 - lat) / np.pi * self.sky.shape[0]).astype(np.float32)
        sky = _remap_wrap(self.sky, sx, sy)
        with np.errstate(invalid="ignore", divide="ignore"):
            P = X[..., :3] / np.where(X[..., 3:] > 0, X[..., 3:], 1.0)
        gx = (P[..., 0] / self.texel).astype(np.float32)
        gy = (P[..., 1] / self.texel).astype(np.float32)
        gx = np.where(ground > 0, gx, 0).astype(np.float32)
        gy = np.where(ground > 0, gy, 0).astype(np.float32)
        g = _remap_wrap(self.ground, gx % self.ground.shape[1], gy % self.ground.shape[0])
        dist = np.linalg.norm(P - o, axis=-1)
        f = np.clip((dist - self.fog[0]) / (self.fog[1] - self.fog[0]), 0, 1)
        g = (1 - f) * g + f * 128.0
        return np.where(ground > 0, g, sky)

    def render(self, camera, world_from_cam: Rigid3, supersample: int = 2) -> np.ndarray:
        H, W = camera.height, camera.width
        acc = np.zeros((H, W))
        offs = (np.arange(supersample) + 0.5) / supersample - 0.5
        uu, vv = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
        R = world_from_cam.rotation_matrix
        o = world_from_cam.translation
        for du in offs:
            for dv in offs:
                rays = camera.unproject(np.stack([uu + du, vv + dv], -1))
                acc += self.shade(o, rays @ R.T)
        img = acc / supersample ** 2
        img[~camera.valid_mask()] = 0
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def fisheye(width: int = 376, height: int = 240, f: float | None = None, fov_deg: float = 190):
    """An equidistant OPENCV_FISHEYE whose image circle spans the image width."""
    f = f if f is not None else 0.98 * (width / 2) / np.radians(fov_deg / 2)
    return camera_from_colmap("OPENCV_FISHEYE", width, height,
                              [f, f, (width - 1) / 2, (height - 1) / 2, 0, 0, 0, 0],
                              max_ray_angle=np.radians(fov_deg / 2))


def yaw_rig(width: int = 376, height: int = 240, yaw_deg: float = 70.0, baseline: float = 0.2,
            n_pairs: int = 1) -> Rig:
    """n_pairs stereo pairs: cam(2k) and cam(2k+1) rotated by yaw_deg about the rig's y axis,
    each pair turned by 180/n_pairs degrees from the previous one."""
    cams = []
    for k in range(n_pairs):
        base = np.radians(180.0 * k)
        for j, yaw in enumerate((0.0, np.radians(yaw_deg))):
            a = base + yaw
            # rig_from_cam: rotation about y by a, centre on a small circle
            R_rc = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
            Rb = np.array([[np.cos(base), 0, np.sin(base)], [0, 1, 0],
                           [-np.sin(base), 0, np.cos(base)]])
            centre = Rb @ np.array([(baseline / 2) * (1 if j else -1), 0.0, 0.0])
            rig_from_cam = Rigid3.from_matrix(np.hstack([R_rc, centre[:, None]]))
            cams.append(RigCamera(f"cam{2 * k + j}", fisheye(width, height),
                                  rig_from_cam.inverse(), 0.5))
    return Rig(cams, [(2 * k, 2 * k + 1) for k in range(n_pairs)])


def trajectory(n: int, speed: float = 0.05, yaw_rate: float = 0.01, wobble: float = 0.0):
    """world_from_rig per frame: forward motion along world x with a gentle turn."""
    poses = []
    pos = np.zeros(3)
    heading = 0.0
    for i in range(n):
        c, s = np.cos(heading), np.sin(heading)
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        w = wobble * np.sin(0.3 * i)
        Rx = np.array([[1, 0, 0], [0, np.cos(w), -np.sin(w)], [0, np.sin(w), np.cos(w)]])
        R = Rz @ Rx @ WORLD_FROM_RIG_R0
        poses.append(Rigid3.from_matrix(np.hstack([R, pos[:, None]])))
        pos = pos + speed * np.array([c, s, 0.0])
        heading += yaw_rate
    return poses


def write_sequence(root: Path, world: MiniWorld, rig: Rig, poses: list[Rigid3],
                   ext: str = ".png") -> Path:
    """Render `poses` into `root/camK/000000.png ...`, write rig.yaml and groundtruth.txt."""
    from mvba.geometry import matrix_to_quat

    root = Path(root)
    for cam in rig.cameras:
        (root / cam.name).mkdir(parents=True, exist_ok=True)
    lines = []
    for i, world_from_rig in enumerate(poses):
        for cam in rig.cameras:
            world_from_cam = world_from_rig @ cam.cam_from_rig.inverse()
            img = world.render(cam.camera, world_from_cam)
            cv2.imwrite(str(root / cam.name / f"{i:06d}{ext}"), img)
        q = matrix_to_quat(world_from_rig.rotation_matrix)
        t = world_from_rig.translation
        lines.append(f"{i * 0.05:.6f} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} "
                     f"{q[1]:.9f} {q[2]:.9f} {q[3]:.9f} {q[0]:.9f}")
    (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    rig.save(root / "rig.yaml")
    return root


def true_pixels(world: MiniWorld, rig: Rig, poses: list[Rigid3], tracks):
    """Ground-truth pixel of every observation: the point seen by the track's first observation
    (world.cast), projected with the true poses. Returns (pixels (N, 2), visible (N,))."""
    order = np.lexsort((tracks.frame, tracks.track_id))
    tid = tracks.track_id[order]
    first_rows = order[np.r_[True, tid[1:] != tid[:-1]]]
    uid = tracks.track_id[first_rows]
    origins, dirs = [], []
    for r in first_rows:
        cam = rig.cameras[tracks.camera[r]]
        world_from_cam = poses[tracks.frame[r]] @ cam.cam_from_rig.inverse()
        origins.append(world_from_cam.translation)
        dirs.append(world_from_cam.rotation_matrix @ cam.camera.unproject(
            tracks.pixel[r].astype(float)))
    X, _ = world.cast(np.array(origins), np.array(dirs))
    Xof = X[np.searchsorted(uid, tracks.track_id)]
    pix = np.full((len(tracks), 2), np.nan)
    vis = np.zeros(len(tracks), bool)
    for f in np.unique(tracks.frame):
        for c in range(len(rig)):
            rows = np.flatnonzero((tracks.frame == f) & (tracks.camera == c))
            if not len(rows):
                continue
            cam = rig.cameras[c]
            cam_from_world = cam.cam_from_rig @ poses[f].inverse()
            Xc = cam_from_world.apply_homogeneous(Xof[rows])[:, :3]
            p, v = cam.camera.project(Xc)
            pix[rows] = p
            vis[rows] = v
    return pix, vis


def test_world_cast_and_render_agree():
    """The renderer shows the sky where cast says sky (Xh = 0) and ground below the horizon."""
    world = MiniWorld(1)
    X, surf = world.cast(np.zeros((2, 3)), np.array([[1.0, 0, 0.5], [1.0, 0, -0.5]]))
    assert surf.tolist() == [0, 1]
    assert X[0, 3] == 0 and X[1, 3] > 0
    P = X[1, :3] / X[1, 3]
    assert abs(P[2] - world.ground_z) < 1e-9
    rig = yaw_rig(128, 96)
    world_from_cam0 = trajectory(1)[0] @ rig.cameras[0].cam_from_rig.inverse()
    img = world.render(rig.cameras[0].camera, world_from_cam0)
    assert img.shape == (96, 128) and 60 < img[rig.cameras[0].camera.valid_mask()].mean() < 200


def interrupting_progress(k: int):
    """A `progress=` wrapper for `mvba.tracking.track` that raises KeyboardInterrupt (as a
    Ctrl-C would) when the k-th item is requested."""
    def progress(iterable, total=None, desc=""):
        for i, item in enumerate(iterable):
            if i == k:
                raise KeyboardInterrupt
            yield item
    return progress
