"""Synthetic board-corner observations with ground truth (no images): corners of a planar board
projected through the camera models of a rig, with Gaussian pixel noise.

Used by the fast unit tests of the calibrating bundle adjustment and by the benchmark; the
rendered image sets of `mvba.synthetic` test the whole stage including detection.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mvba.calibration.detect import Detections
from mvba.calibration.target import Target
from mvba.cameras import CameraModel, camera_from_colmap
from mvba.geometry import so3_exp


@dataclass
class SyntheticSet:
    """Detections plus the truth they were generated from."""
    detections: Detections
    cameras: list[CameraModel]
    cam_from_rig_R: np.ndarray        # (C, 3, 3)
    cam_from_rig_t: np.ndarray        # (C, 3)
    rig_from_board_R: np.ndarray      # (F, 3, 3)
    rig_from_board_t: np.ndarray      # (F, 3)


def fisheye_185(width: int = 752, height: int = 480, model: str = "OPENCV_FISHEYE"
                ) -> CameraModel:
    """A 185-degree fisheye whose image circle touches the image's short side."""
    if model == "EUCM":
        f = 0.5 * height / 1.95
        return camera_from_colmap("EUCM", width, height,
                                  [f, f * 1.001, (width - 1) / 2 + 3.2, (height - 1) / 2 - 2.1,
                                   0.62, 1.05], max_ray_angle=math.radians(97.5))
    f = 0.5 * height / math.radians(92.5) * 0.97
    return camera_from_colmap("OPENCV_FISHEYE", width, height,
                              [f, f * 1.002, (width - 1) / 2 + 3.2, (height - 1) / 2 - 2.1,
                               0.021, -0.0062, 0.0011, -0.0002],
                              max_ray_angle=math.radians(97.5))


def four_camera_rig(model: str = "OPENCV_FISHEYE") -> tuple[list[CameraModel], np.ndarray,
                                                             np.ndarray]:
    """Four 185-degree fisheyes looking front, left, back, right on a 0.3 m x 0.2 m frame."""
    cams = [fisheye_185(model=model) for _ in range(4)]
    yaw = np.radians([0.0, 90.0, 180.0, 270.0]) + np.radians([0, 1.3, -0.7, 2.1])
    # rig frame: x right, y down, z forward (camera 0 = rig frame up to a small offset)
    Rs, ts = [], []
    centres = np.array([[0.0, 0.0, 0.0], [-0.15, 0.01, -0.1], [0.0, 0.0, -0.2],
                        [0.15, -0.01, -0.1]])
    for k, (a, c) in enumerate(zip(yaw, centres)):
        rig_from_cam = so3_exp(np.array([0.02 * k, -a, 0.01 * k]))   # yaw about the y axis
        R = rig_from_cam.T
        Rs.append(R)
        ts.append(-R @ c)
    Rs, ts = np.stack(Rs), np.stack(ts)
    # rig frame = camera 0
    R0, t0 = Rs[0], ts[0]
    Rs = Rs @ R0.T
    ts = ts - np.einsum("cij,j->ci", Rs, t0)
    return cams, Rs, ts


def stereo_rig(model: str = "OPENCV_FISHEYE") -> tuple[list[CameraModel], np.ndarray, np.ndarray]:
    """Two forward fisheyes, 0.25 m baseline, slightly toed-in."""
    cams = [fisheye_185(model=model), fisheye_185(model=model)]
    R1 = so3_exp(np.array([0.004, 0.03, -0.002]))
    t1 = -R1 @ np.array([0.25, 0.002, -0.001])
    return cams, np.stack([np.eye(3), R1]), np.stack([np.zeros(3), t1])


def _random_board_pose(rng, rig_from_cam_R: np.ndarray, rig_centres: np.ndarray,
                       centre: np.ndarray, distance: tuple[float, float], wide_angles: bool
                       ) -> tuple[np.ndarray, np.ndarray]:
    """rig_from_board (R (3, 3), t (3,)) of a board in a random direction of a random camera
    (up to 100 degrees off its axis, 70 without `wide_angles`), at a random distance, its
    printed side facing that camera and tilted at random."""
    c0 = rng.integers(len(rig_centres))
    lim = math.radians(100.0 if wide_angles else 70.0)
    th = math.acos(1 - rng.random() * (1 - math.cos(lim)))
    ph = rng.random() * 2 * math.pi
    dir_c = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
    dist = rng.uniform(*distance)
    pos_rig = rig_from_cam_R[c0] @ (dir_c * dist) + rig_centres[c0]
    # board z axis points away from the viewer (the printed side faces the rig), tilted
    view_dir = pos_rig - rig_centres[c0]
    z = view_dir / np.linalg.norm(view_dir)
    tilt = so3_exp(rng.normal(scale=0.45, size=3))
    z = tilt @ z
    x = np.cross(rng.normal(size=3), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)                     # rig_from_board rotation
    return R, pos_rig - R @ centre


def _seen_corners(pts_rig: np.ndarray, R: np.ndarray, t: np.ndarray, cameras, cam_R, cam_t,
                  rig_centres: np.ndarray, partial: bool, min_corners: int) -> list:
    """Per camera that sees the board (printed side, field of view, image with a 2 px margin;
    all corners, or >= min_corners when `partial`): (camera, corner ids (k,), pixels (k, 2))."""
    rows = []
    for c, cam in enumerate(cameras):
        pc = pts_rig @ cam_R[c].T + cam_t[c]
        cam_pos_board = R.T @ (rig_centres[c] - t)       # viewer must be on the -z side
        if cam_pos_board[2] >= -0.05:
            continue
        px, valid = cam.project(pc)
        inside = valid & cam.in_image(px)
        # keep a margin of 2 px so that noise does not push corners off the image
        inside &= (px[:, 0] > 1.5) & (px[:, 0] < cam.width - 2.5) & (px[:, 1] > 1.5) \
            & (px[:, 1] < cam.height - 2.5)
        if partial:
            keep = np.flatnonzero(inside)
            if len(keep) < min_corners:
                continue
        else:
            if not inside.all():
                continue
            keep = np.arange(len(pts_rig))
        rows.append((c, keep, px[keep]))
    return rows


def simulate_observations(target: Target, cameras: list[CameraModel], cam_R: np.ndarray,
                          cam_t: np.ndarray, num_frames: int = 60, pixel_sigma: float = 0.3,
                          seed: int = 0, distance: tuple[float, float] = (0.8, 2.0),
                          partial: bool | None = None, min_corners: int = 8,
                          wide_angles: bool = True) -> SyntheticSet:
    """Board poses around the rig and the corners every camera sees, with pixel noise.

    Boards are placed in random directions around the rig (on rays reaching up to ~100 degrees
    off some camera's axis when `wide_angles`) and tilted towards the rig. A camera sees a
    corner when it faces the printed side, lies within its field of view and the image.
    `partial` (default: ChArUco) keeps boards of which only part is seen; chessboards need all
    corners (as OpenCV's detector does).
    """
    rng = np.random.default_rng(seed)
    obj = target.object_points()
    centre = obj.mean(axis=0)
    partial = target.type in ("charuco", "aprilgrid") if partial is None else partial
    C = len(cameras)
    rig_from_cam_R = np.swapaxes(cam_R, 1, 2)
    rig_centres = -np.einsum("cij,cj->ci", rig_from_cam_R, cam_t)
    frames_R, frames_t = [], []
    cam_l, frm_l, id_l, px_l = [], [], [], []
    found = np.zeros((C, num_frames), bool)
    f = 0
    attempts = 0
    while f < num_frames and attempts < 200 * num_frames:
        attempts += 1
        R, t = _random_board_pose(rng, rig_from_cam_R, rig_centres, centre, distance,
                                  wide_angles)
        rows = _seen_corners(obj @ R.T + t, R, t, cameras, cam_R, cam_t, rig_centres, partial,
                             min_corners)
        if not rows:
            continue
        for c, keep, px in rows:
            noisy = px + rng.normal(scale=pixel_sigma, size=px.shape)
            cam_l.append(np.full(len(keep), c))
            frm_l.append(np.full(len(keep), f))
            id_l.append(keep)
            px_l.append(noisy)
            found[c, f] = True
        frames_R.append(R)
        frames_t.append(t)
        f += 1
    if f < num_frames:
        raise RuntimeError("could not place enough boards")
    det = Detections(
        camera_names=[f"cam{c}" for c in range(C)],
        frame_names=[f"{k:06d}" for k in range(num_frames)],
        image_sizes=[(cam.width, cam.height) for cam in cameras],
        camera=np.concatenate(cam_l), frame=np.concatenate(frm_l),
        corner_id=np.concatenate(id_l), pixel=np.concatenate(px_l),
        images=np.ones((C, num_frames), bool), found=found)
    return SyntheticSet(det, list(cameras), cam_R.copy(), cam_t.copy(), np.stack(frames_R),
                        np.stack(frames_t))
