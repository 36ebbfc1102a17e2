"""Tests of the rendered-data generator (mvba.synthetic, `mvba simulate`).

Fast: tiny images (188x120) and small textures; the full-resolution calibration check renders a
few 752x480 views.
"""
from __future__ import annotations

import hashlib
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from mvba.config import load_config
from mvba.errors import ConfigError, MvbaError, OutputError
from mvba.rig import Rig
from mvba.synthetic import (GROUND, MOUNTAINS, SKY, Renderer, SimulateConfig, TrajectorySpec,
                            build_scene, load_landmarks, load_world, make_trajectory, read_tum,
                            rig_preset, simulate)
from mvba.synthetic.landmarks import observations
from mvba.synthetic.textures import MipAtlas

REPO = Path(__file__).resolve().parents[1]

SMALL_WORLD = {"ground_size": 512, "sky_size": 512, "facade_size": 256,
               "mountain_texture_width": 1024}
TINY = {"frames": 4, "seed": 11, "rig": {"width": 188, "height": 120}, "world": SMALL_WORLD,
        "trajectory": {"speed": 2.0},
        "landmarks": {"count": 200, "sample_frames": 2}, "render": {"threads": 1}}
TINY_CALIB = {"kind": "calibration", "frames": 5, "seed": 3, "world": dict(SMALL_WORLD,
                                                                          clearance=10.0),
              "trajectory": {"type": "static", "position": [0.0, 0.0, 1.8]},
              "calibration": {"shared_every": 0, "max_off_axis_deg": 55.0,
                              "distance": [0.5, 0.9]},
              "landmarks": {"count": 50, "sample_frames": 1}}


def _cfg(d: dict) -> SimulateConfig:
    return load_config(SimulateConfig, d, source="test")


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def tiny_seq(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "tiny"
    return simulate(_cfg(TINY), out)


# ----------------------------------------------------------------------------- outputs

def test_sequence_layout_and_groundtruth_parses(tiny_seq):
    cfg = _cfg(TINY)
    rig = Rig.load(tiny_seq / "rig.yaml")
    assert rig.names == ["cam0", "cam1", "cam2", "cam3"]
    assert rig.stereo_pairs == [(0, 1), (2, 3)]
    for name in rig.names:
        files = sorted(p.name for p in (tiny_seq / name).glob("*.png"))
        assert files == [f"{k:06d}.png" for k in range(cfg.frames)]
        img = cv2.imread(str(tiny_seq / name / files[0]), cv2.IMREAD_UNCHANGED)
        assert img.dtype == np.uint8 and img.shape == (120, 188)
    ts = np.loadtxt(tiny_seq / "timestamps.txt")
    assert np.allclose(ts, np.arange(cfg.frames) / cfg.rate_hz, atol=1e-6)
    t_gt, R, t = read_tum(tiny_seq / "groundtruth.txt")
    assert np.allclose(t_gt, ts)
    assert np.allclose(np.einsum("fij,fik->fjk", R, R), np.eye(3), atol=1e-9)
    traj = make_trajectory(cfg.trajectory, cfg.frames, cfg.rate_hz)
    assert np.allclose(t, traj.t, atol=1e-8) and np.allclose(R, traj.R, atol=1e-9)
    step = np.linalg.norm(np.diff(t, axis=0), axis=1)
    assert np.allclose(step, 2.0 / 14.0, rtol=0.05)          # speed / rate
    for line in (tiny_seq / "groundtruth.txt").read_text().splitlines()[1:]:
        q = np.array(line.split()[4:], float)
        assert len(line.split()) == 8 and abs(np.linalg.norm(q) - 1) < 1e-9


def test_outside_fov_black_inside_textured(tiny_seq):
    rig = Rig.load(tiny_seq / "rig.yaml")
    for c in rig.cameras:
        img = cv2.imread(str(tiny_seq / c.name / "000000.png"), cv2.IMREAD_UNCHANGED)
        mask = c.camera.valid_mask()
        assert 0.3 < mask.mean() < 0.9
        assert np.all(img[~mask] == 0)
        assert np.mean(img[mask] > 0) > 0.999
        assert img[mask].std() > 20                        # texture with contrast


def test_determinism_same_seed_identical_bytes(tiny_seq, tmp_path):
    again = simulate(_cfg(TINY), tmp_path / "again")
    assert _digest(again) == _digest(tiny_seq)
    other = simulate(_cfg(dict(TINY, seed=12, frames=1)), tmp_path / "other")
    a = (tiny_seq / "cam0" / "000000.png").read_bytes()
    assert (other / "cam0" / "000000.png").read_bytes() != a


def test_rerun_skips_and_refuses_other_config(tiny_seq):
    before = (tiny_seq / "cam0" / "000000.png").stat().st_mtime_ns
    assert simulate(_cfg(TINY), tiny_seq) == tiny_seq          # same config: nothing to do
    assert (tiny_seq / "cam0" / "000000.png").stat().st_mtime_ns == before
    with pytest.raises(OutputError, match="--overwrite"):
        simulate(_cfg(dict(TINY, frames=2)), tiny_seq)


# ----------------------------------------------------------------------------- ground truth

def test_cast_ground_truth_consistent_with_rendered_images(tiny_seq):
    """Cast points project back to their pixels; stereo partners see the same texture there."""
    world = load_world(tiny_seq)
    rig = Rig.load(tiny_seq / "rig.yaml")
    _, R_wr, t_wr = read_tum(tiny_seq / "groundtruth.txt")
    f = 1
    imgs = [cv2.imread(str(tiny_seq / c.name / f"{f:06d}.png"), cv2.IMREAD_UNCHANGED)
            for c in rig.cameras]
    ren = Renderer(world, rig, threads=1)
    poses = ren.camera_poses((R_wr[f].T, -R_wr[f].T @ t_wr[f]))
    rng = np.random.default_rng(0)
    c0 = rig.cameras[0].camera
    mask = c0.valid_mask()
    vv, uu = np.nonzero(mask)
    pick = rng.choice(len(vv), 400, replace=False)
    pix = np.stack([uu[pick], vv[pick]], 1).astype(float)
    R_cw, t_cw = poses[0]
    centre = -R_cw.T @ t_cw
    X, sid = world.cast(centre, c0.unproject(pix) @ R_cw)
    # 1. back-projection of the true point reproduces the pixel
    Xc = X[:, :3] @ R_cw.T + X[:, 3:4] * t_cw
    back, ok = c0.project(Xc)
    assert ok.all() and np.abs(back - pix).max() < 1e-6
    # 2. the renderer saw the same surfaces (float32 casting; differences only at edges)
    _, hits = ren.render((R_wr[f].T, -R_wr[f].T @ t_wr[f]), frame=f, return_hits=True)
    h0 = hits[0]
    surf_img = np.full(mask.size, -1)
    surf_img[h0.pix] = h0.hit.surface
    flat = (pix[:, 1] * c0.width + pix[:, 0]).astype(int)
    assert np.mean(surf_img[flat] == sid) > 0.98
    # 3. stereo partner cam1 sees the same texture at the projection of finite points
    R1, t1 = poses[1]
    c1 = rig.cameras[1].camera
    fin = (sid != SKY) & (X[:, 3] > 0)
    p1, ok1 = c1.project(X[fin, :3] @ R1.T + X[fin, 3:4] * t1)
    p0 = pix[fin]
    good = ok1 & (p1[:, 0] > 6) & (p1[:, 0] < c1.width - 7) & (p1[:, 1] > 6) & \
        (p1[:, 1] < c1.height - 7) & (p0[:, 0] > 6) & (p0[:, 1] > 6) & \
        (p0[:, 0] < c0.width - 7) & (p0[:, 1] < c0.height - 7)
    diffs = np.abs(imgs[0][p0[good, 1].astype(int), p0[good, 0].astype(int)].astype(float)
                   - cv2.remap(imgs[1], p1[good, 0].astype(np.float32)[None],
                               p1[good, 1].astype(np.float32)[None],
                               cv2.INTER_LINEAR)[0].astype(float))
    assert good.sum() > 100
    shuffled = np.abs(imgs[0][p0[good, 1].astype(int), p0[good, 0].astype(int)].astype(float)
                      - np.roll(imgs[1][p1[good, 1].astype(int), p1[good, 0].astype(int)], 7))
    assert np.median(diffs) < 0.5 * np.median(shuffled)
    ren.close()


def test_sky_points_are_at_infinity_ground_and_mountains_finite(tiny_seq):
    world = load_world(tiny_seq)
    origin = np.array([0.5, -0.3, 8.0])
    up = np.array([[0.1, 0.2, 1.0], [0.0, 0.0, 1.0], [-0.5, 0.3, 0.4]])
    X, sid = world.cast(origin, up)
    assert np.all(sid == SKY) and np.all(X[:, 3] == 0.0)
    assert np.allclose(X[:, :3], up / np.linalg.norm(up, axis=1, keepdims=True))
    down = np.array([[0.3, 0.1, -1.0], [0.0, 0.0, -1.0]])
    X, sid = world.cast(origin, down)
    assert np.all(sid == GROUND) and np.all(X[:, 3] > 0)
    assert np.allclose(X[:, 2] / X[:, 3], 0.0, atol=1e-9)
    # rays just above the horizon (from above the roofs) end on the mountain ring km away
    az = np.linspace(0, 2 * math.pi, 36, endpoint=False)
    horiz = np.stack([np.cos(az), np.sin(az), np.full_like(az, 0.01)], 1)
    X, sid = world.cast(np.array([0.0, 0.0, 40.0]), horiz)
    assert np.all(sid == MOUNTAINS)
    P = X[:, :3] / X[:, 3:4]
    assert np.allclose(np.hypot(P[:, 0], P[:, 1]), world.spec["mountain_radius"], rtol=1e-9)
    assert np.all(np.abs(X / np.linalg.norm(X, axis=1, keepdims=True) - X) < 1e-12)


def test_load_world_rebuilds_identical_world(tiny_seq):
    cfg = _cfg(TINY)
    _, _, world, _ = build_scene(cfg)
    again = load_world(tiny_seq)
    rng = np.random.default_rng(1)
    o = np.array([1.0, 2.0, 7.0])
    d = rng.normal(size=(2000, 3))
    Xa, sa = world.cast(o, d)
    Xb, sb = again.cast(o, d)
    assert np.array_equal(sa, sb) and np.array_equal(Xa, Xb)
    assert len(world.boxes) > 5
    assert np.array_equal(world.atlas.atlas, again.atlas.atlas)


def test_landmarks_true_points_and_visibility(tiny_seq):
    lm = load_landmarks(tiny_seq)
    rig = Rig.load(tiny_seq / "rig.yaml")
    _, R_wr, t_wr = read_tum(tiny_seq / "groundtruth.txt")
    X = lm["X"]
    assert len(X) >= 150
    assert np.allclose(np.linalg.norm(X, axis=1), 1.0) and np.all(X[:, 3] >= 0)
    sky = lm["surface_id"] == SKY
    assert sky.sum() >= 10 and np.all(X[sky, 3] == 0) and np.all(X[~sky, 3] > 0)
    assert lm["visible"].shape == (len(X), 4, 4)
    # each landmark is visible where it was picked, and projects to the pixel it was picked at
    m = np.arange(len(X))
    assert lm["visible"][m, lm["first_frame"], lm["first_camera"]].all()
    obs = observations(lm, rig, R_wr, t_wr)
    key = {(a, b, c): i for i, (a, b, c) in enumerate(zip(obs["landmark"], obs["frame"],
                                                           obs["camera"]))}
    idx = [key[(i, lm["first_frame"][i], lm["first_camera"][i])] for i in m]
    assert np.abs(obs["pixel"][idx] - lm["first_pixel"]).max() < 1e-6
    # sky points are seen from several frame sets (points at infinity do not move away)
    assert lm["visible"][sky].sum(axis=(1, 2)).mean() >= 4


# ----------------------------------------------------------------------------- calibration

@pytest.fixture(scope="module")
def tiny_calib(tmp_path_factory) -> Path:
    return simulate(_cfg(TINY_CALIB), tmp_path_factory.mktemp("calib") / "calib")


def test_calibration_truth_files(tiny_calib):
    z = np.load(tiny_calib / "truth" / "corners.npz")
    F, C, K = z["visible"].shape
    assert (F, C, K) == (5, 4, 54) and z["pixels"].shape == (F, C, K, 2)
    assert np.allclose(z["object_points"][1] - z["object_points"][0], [0.05, 0, 0])
    target = yaml.safe_load((tiny_calib / "truth" / "target.yaml").read_text())
    assert target == yaml.safe_load((REPO / "configs/targets/chessboard.yaml").read_text())
    # the aimed camera sees the whole board in every view
    for f in range(F):
        assert z["visible"][f, z["aimed_cameras"][f, 0]].all()
    # board poses: corner pixels are the projections of the posed object points
    ts, R_wb, t_wb = read_tum(tiny_calib / "truth" / "board_poses.txt")
    rig = Rig.load(tiny_calib / "rig.yaml")
    _, R_wr, t_wr = read_tum(tiny_calib / "groundtruth.txt")
    f, c = 2, int(z["aimed_cameras"][2, 0])
    Pw = z["object_points"] @ R_wb[f].T + t_wb[f]
    Pr = (Pw - t_wr[f]) @ R_wr[f]
    cam = rig.cameras[c]
    Pc = Pr @ cam.cam_from_rig.rotation_matrix.T + cam.cam_from_rig.translation
    p, _ = cam.camera.project(Pc)
    assert np.abs(p - z["pixels"][f, c]).max() < 1e-6
    # load_world(seq, frame) places the board: rays to the true corners end on the board
    world = load_world(tiny_calib, frame=f)
    centre = t_wr[f] + R_wr[f] @ (-cam.cam_from_rig.rotation_matrix.T
                                  @ cam.cam_from_rig.translation)
    X, sid = world.cast(centre, Pw - centre)
    assert np.all(sid == world.board_surface_id(0))
    assert np.abs(X[:, :3] / X[:, 3:4] - Pw).max() < 1e-9


def test_rendered_chessboard_corners_match_detector(tiny_calib):
    """True corner pixels agree with cv2.findChessboardCornersSB detections (views < 60 deg
    off-axis): median < 0.1 px, 95 % < 0.3 px; and the image's saddle points (cornerSubPix
    started at the truth) lie within 0.3 px of the true pixels everywhere."""
    z = np.load(tiny_calib / "truth" / "corners.npz")
    rig = Rig.load(tiny_calib / "rig.yaml")
    n_det = 0
    errs, sub = [], []
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
    for f in range(z["visible"].shape[0]):
        for c in range(len(rig)):
            if not z["visible"][f, c].all():
                continue
            img = cv2.imread(str(tiny_calib / rig.names[c] / f"{f:06d}.png"),
                             cv2.IMREAD_UNCHANGED)
            truth = z["pixels"][f, c]
            refined = cv2.cornerSubPix(img, truth.astype(np.float32).reshape(-1, 1, 2).copy(),
                                       (4, 4), (-1, -1), crit).reshape(-1, 2)
            sub.append(np.linalg.norm(refined - truth, axis=1))
            ok, corners = cv2.findChessboardCornersSB(
                img, (9, 6), flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
            if not ok:
                continue
            corners = corners.reshape(-1, 2).astype(float)
            rays = rig.cameras[c].camera.unproject(corners)
            if np.degrees(np.arccos(rays[:, 2])).max() > 60:
                continue
            n_det += 1
            d = np.linalg.norm(corners[:, None] - truth[None], axis=2)
            assert len(set(d.argmin(axis=1))) == 54            # one-to-one
            errs.append(d.min(axis=1))
    assert n_det >= 3
    errs = np.concatenate(errs)
    assert np.median(errs) < 0.1 and np.percentile(errs, 95) < 0.3, errs.max()
    sub = np.concatenate(sub)
    assert sub.max() < 0.3 and np.mean(sub) < 0.1


@pytest.mark.slow
def test_calibration_views_cover_fov_and_shared_views(tmp_path):
    """Every camera sees the whole board in several views, beyond 90 deg off-axis in some,
    and cameras of both stereo pairs see it at the same time."""
    cfg = dict(TINY_CALIB, frames=16, rig={"width": 376, "height": 240},
               calibration={"shared_every": 3})
    out = simulate(_cfg(cfg), tmp_path / "c")
    z = np.load(out / "truth" / "corners.npz")
    full = z["visible"].all(axis=2)                               # (F, C)
    assert np.all(full.sum(axis=0) >= 4)
    assert np.sum(full[:, :2].any(axis=1) & full[:, 2:].any(axis=1)) >= 3
    rig = Rig.load(out / "rig.yaml")
    angles = []
    for c in range(4):
        pts = z["pixels"][:, c][z["visible"][:, c]]
        angles.append(np.degrees(np.arccos(rig.cameras[c].camera.unproject(pts)[:, 2])).max())
    assert max(angles) > 90


def test_charuco_board_texture_matches_opencv_detection():
    """The rendered ChArUco texture's corner ids/positions agree with cv2.aruco detection."""
    from mvba.synthetic.boards import charuco_board, load_target, make_board

    spec = load_target(REPO / "configs/targets/charuco.yaml")
    b = make_board(spec)
    img = b.image
    det = cv2.aruco.CharucoDetector(charuco_board(spec))
    corners, ids, _, _ = det.detectBoard(img)
    assert ids is not None and len(ids) == len(b.corners)
    # texel coordinates of the true corners (texel i spans [i, i+1): centre convention -0.5)
    uv = (b.corners[:, :2] - [b.x0, b.y0]) / b.texel - 0.5
    err = np.linalg.norm(corners.reshape(-1, 2) - uv[ids.ravel()], axis=1)
    assert err.max() < 0.5


@pytest.mark.slow
def test_rendered_charuco_views_detected(tmp_path):
    """ChArUco sets: OpenCV decodes most visible corners in the rendered fisheye views, at the
    true pixels (median < 0.15 px)."""
    from mvba.synthetic.boards import charuco_board, load_target

    cfg = dict(TINY_CALIB, calibration={"target": "charuco", "distance": [0.5, 1.0],
                                        "shared_every": 0, "min_visible_fraction": 0.6,
                                        "max_off_axis_deg": 70.0})
    out = simulate(_cfg(cfg), tmp_path / "ch")
    z = np.load(out / "truth" / "corners.npz")
    det = cv2.aruco.CharucoDetector(charuco_board(load_target(REPO / "configs/targets/"
                                                              "charuco.yaml")))
    n_vis = n_found = 0
    errs = []
    for f in range(z["visible"].shape[0]):
        for c in range(4):
            if z["visible"][f, c].sum() < 4:
                continue
            img = cv2.imread(str(out / f"cam{c}" / f"{f:06d}.png"), cv2.IMREAD_UNCHANGED)
            corners, ids, _, _ = det.detectBoard(img)
            n_vis += int(z["visible"][f, c].sum())
            if ids is None:
                continue
            ids = ids.ravel()
            assert z["visible"][f, c][ids].all()
            n_found += len(ids)
            errs.append(np.linalg.norm(corners.reshape(-1, 2) - z["pixels"][f, c][ids], axis=1))
    assert n_found >= 0.5 * n_vis and n_vis > 30
    assert np.median(np.concatenate(errs)) < 0.15


# ----------------------------------------------------------------------------- pieces

def test_rig_presets():
    rig = rig_preset("uav4")
    assert len(rig) == 4 and rig.stereo_pairs == [(0, 1), (2, 3)]
    centres = [-(c.cam_from_rig.rotation_matrix.T @ c.cam_from_rig.translation)
               for c in rig.cameras]
    assert abs(np.linalg.norm(centres[0] - centres[1]) - 0.2) < 1e-9
    assert abs(np.linalg.norm(centres[2] - centres[3]) - 0.2) < 1e-9
    axes = [c.cam_from_rig.rotation_matrix.T @ [0, 0, 1] for c in rig.cameras]
    assert axes[0][0] > 0.95 and axes[2][0] < -0.95                 # forward / backward
    assert axes[0][2] < -0.1                                         # tilted down
    cam = rig.cameras[0].camera
    assert cam.model_name == "OPENCV_FISHEYE" and (cam.width, cam.height) == (752, 480)
    assert abs(math.degrees(cam.max_ray_angle) - 95) < 1e-9
    ray = cam.unproject(np.array([[cam.params[2] + 239.0, cam.params[3]]]))
    assert math.degrees(math.acos(ray[0, 2])) > 90                  # image holds rays > 90 deg
    assert len(rig_preset("stereo2")) == 2 and len(rig_preset("mono1")) == 1
    eucm = rig_preset("uav4_eucm").cameras[0].camera
    rays = cam.unproject(np.array([[600.0, 300.0], [400.0, 250.0]]))
    p_kb, _ = cam.project(rays)
    p_eu, _ = eucm.project(rays)
    assert np.abs(p_kb - p_eu).max() < 1.5                           # fitted to the same lens
    with pytest.raises(ConfigError):
        rig_preset("uav5")


def test_uav_paper_trajectory_length():
    cfg = load_config(SimulateConfig, REPO / "configs/simulate/uav4_paper.yaml")
    traj = make_trajectory(cfg.trajectory, cfg.frames, cfg.rate_hz)
    path = np.linalg.norm(np.diff(traj.t, axis=0), axis=1).sum()
    assert cfg.frames == 1800 and 95 < path < 110
    assert 5 <= traj.t[:, 2].min() and traj.t[:, 2].max() <= 15
    lawn = make_trajectory(TrajectorySpec(type="lawnmower", size=(30.0, 16.0)), 200, 14.0)
    assert np.all(np.linalg.norm(np.diff(lawn.t, axis=0), axis=1) < 0.06)


def test_all_presets_load_and_keep_obstacles_clear_of_the_path():
    from mvba.synthetic.stage import load_simulate_config
    from mvba.synthetic.world import distance_path_to_box, generate_boxes

    names = sorted(p.stem for p in (REPO / "configs/simulate").glob("*.yaml"))
    assert {"uav4_paper", "sample_uav", "sample_calib"} <= set(names)
    for name in names:
        cfg = load_simulate_config(name)
        traj = make_trajectory(cfg.trajectory, cfg.frames, cfg.rate_hz)
        boxes = generate_boxes(cfg.world, cfg.seed, traj.path_xy)
        assert len(boxes) >= cfg.world.n_buildings // 2, name
        for b in boxes:
            clear = cfg.world.clearance if b.kind == "building" else cfg.world.object_clearance
            d = distance_path_to_box(traj.t[:, :2], b.center, b.half_size,
                                     math.radians(b.yaw_deg))
            assert d >= clear - 1e-9, (name, b)


def test_uav_views_show_buildings_sky_ground_and_horizon():
    """Along the benchmark flight every frame set sees buildings, and every camera sees sky and
    ground (the horizon) -- checked by casting a coarse grid of pixels."""
    data = yaml.safe_load((REPO / "configs/simulate/uav4_paper.yaml").read_text())
    data["world"] = dict(data["world"], **SMALL_WORLD)        # same layout, smaller textures
    cfg = _cfg(data)
    rig, traj, world, _ = build_scene(cfg)
    ren = Renderer(world, rig, threads=1)
    for k in range(0, cfg.frames, 150):
        poses = ren.camera_poses(traj.rig_from_world(k))
        building = 0.0
        for rc, (R_cw, t_cw) in zip(rig.cameras, poses):
            v, u = np.mgrid[0:480:8, 0:752:8]
            pix = np.stack([u.ravel(), v.ravel()], 1).astype(float)
            rays, ok = rc.camera.unproject_with_validity(pix)
            _, sid = world.cast(-R_cw.T @ t_cw, rays[ok] @ R_cw)
            assert np.mean(sid == SKY) > 0.1 and np.mean(sid == GROUND) > 0.1, k
            building = max(building, np.mean(sid >= 3))
        assert building > 0.05, k
    ren.close()


def test_mip_atlas_sampling_exact_at_texel_centres_and_wraps():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (64, 128)).astype(np.uint8)
    atlas = MipAtlas()
    t = atlas.add(img)
    atlas.build()
    v, u = np.mgrid[0:64, 0:128]
    tex = np.full(u.size, t)
    vals = atlas.sample(tex, u.ravel() + 0.5, v.ravel() + 0.5, np.zeros(u.size))
    assert np.array_equal(vals, img.ravel().astype(np.float32))
    # wrap: one period further gives the same values; lod 1 is the 2x2 box average
    vals2 = atlas.sample(tex, u.ravel() + 128.5, v.ravel() - 63.5, np.zeros(u.size))
    assert np.array_equal(vals2, vals)
    half = cv2.resize(img, (64, 32), interpolation=cv2.INTER_AREA)
    vh, uh = np.mgrid[0:32, 0:64]
    vals3 = atlas.sample(np.full(uh.size, t), 2 * uh.ravel() + 1.0, 2 * vh.ravel() + 1.0,
                         np.ones(uh.size))
    assert np.array_equal(vals3, half.ravel().astype(np.float32))


# ----------------------------------------------------------------------------- bad input

def _run_cli(*args, cwd=REPO):
    return subprocess.run([sys.executable, "-m", "cli.main", "simulate", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("content, needle", [
    ("frames: 3\nframez: 4\n", "framez"),
    ("frames: 3\nrig:\n  width: -5\n  height: 120\n", "rig.width"),
    ("frames: 3\nrender:\n  noise: 2\n", "render.noise"),
])
def test_bad_config_one_line_error_no_output(tmp_path, content, needle):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(content)
    out = tmp_path / "out"
    res = _run_cli(str(cfg), str(out))
    assert res.returncode == 1, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("mvba: error:") and needle in lines[0]
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["bad.yaml"]      # no partial folder


def test_missing_config_file_and_negative_frames(tmp_path):
    res = _run_cli(str(tmp_path / "nope.yaml"), str(tmp_path / "out"))
    assert res.returncode == 1 and "not found" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    with pytest.raises(ConfigError, match="frames"):
        _cfg({"frames": -1})
    with pytest.raises(MvbaError, match="width"):
        _cfg({"rig": {"width": 0, "height": 10}})
    assert not (tmp_path / "out").exists()


def test_failure_mid_run_leaves_no_partial_folder(tmp_path, monkeypatch):
    import mvba.synthetic.stage as stage

    def boom(*a, **k):
        raise OutputError("disk full (simulated)")

    monkeypatch.setattr(stage, "visibility", boom)
    with pytest.raises(OutputError):
        simulate(_cfg(dict(TINY, frames=1)), tmp_path / "out")
    assert list(tmp_path.iterdir()) == []


def test_cli_tiny_run_prints_result(tmp_path):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(dict(TINY, frames=3)))
    res = _run_cli(str(cfg), str(tmp_path / "out"), "--frames", "1", "--quiet")
    assert res.returncode == 0, res.stderr
    assert str(tmp_path / "out") in res.stdout
    assert sorted(p.name for p in (tmp_path / "out" / "cam0").iterdir()) == ["000000.png"]


def test_fraction_of_rays_at_infinity_does_not_grow_with_the_flight():
    """The geometric generators keep `infinity_fraction` of what a view can reach at infinity
    however long the flight: counted over all finite landmarks of the path (every view sees
    every direction, but only finite landmarks within max_range), 31.5 % of the rays of a
    200-keyframe sequence and 81 % of a 2,000-keyframe one were at infinity."""
    from mvba.synthetic.observations import (KeyframeSequenceConfig,
                                             simulate_keyframe_observations)

    frac = []
    for keyframes in (200, 800):
        s = simulate_keyframe_observations(KeyframeSequenceConfig(
            keyframes=keyframes, pattern="line", seed=1, reidentify=False))
        frac.append(float(np.mean(s.landmarks[s.landmark, 3] == 0)))
    f0 = KeyframeSequenceConfig().scene.infinity_fraction   # of the landmarks within reach
    assert abs(frac[1] - frac[0]) < 0.03, frac
    assert 0.5 * f0 < frac[1] < 2.0 * f0, frac


def test_supersampled_render_integrates_the_pixel(tiny_seq):
    """`supersample` N: each pixel the mean of N x N sub-pixel rays. N = 2 stays close to the
    footprint-filtered one-ray image (the same scene at about the same blur: mean difference
    2.5 grey levels on this small, detailed image, correlation > 0.98), and its sub-rays go
    through the pixel's 2 x 2 sub-pixel grid (offsets +-0.25 px)."""
    world = load_world(tiny_seq)
    rig = Rig.load(tiny_seq / "rig.yaml")
    _, R_wr, t_wr = read_tum(tiny_seq / "groundtruth.txt")
    pose = (R_wr[1].T, -R_wr[1].T @ t_wr[1])
    one = Renderer(world, rig, threads=1)
    two = Renderer(world, rig, supersample=2, threads=1)
    v1, _ = one.render_radiance(pose)
    v2, _ = two.render_radiance(pose)
    for a, b in zip(v1, v2):
        assert a.shape == b.shape
        assert np.abs(a - b).mean() < 4.0, np.abs(a - b).mean()
        assert np.corrcoef(a, b)[0, 1] > 0.98
    cr = two.cams[0]
    grid = cr.grid_rays(2)
    assert len(grid) == 4
    offs = [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)]
    for rays, off in zip(grid, offs):
        np.testing.assert_allclose(rays, cr.camera.unproject(cr.uv + off).astype(np.float32),
                                   atol=1e-7)


def test_lens_psf_blurs_the_radiance_by_its_sigma(tiny_seq):
    """`render.psf_sigma_px`: a vertical step in the radiance of the first camera's valid
    pixels, finished with a 0.8 px PSF and no noise: across the step the line spread (the
    differences of the grey values, row by row) has the PSF's variance, 0.64 px^2 within 0.03,
    and its mean at the step; the field of view's border is not darkened (normalised
    convolution: a constant radiance stays constant to 1e-3)."""
    world = load_world(tiny_seq)
    rig = Rig.load(tiny_seq / "rig.yaml")
    ren = Renderer(world, rig, threads=1, psf_sigma_px=0.8)
    cr = ren.cams[0]
    x, y = cr.uv[:, 0], cr.uv[:, 1]
    edge = float(np.median(x)) + 0.5              # between two pixel columns
    step = np.where(x > edge, 220.0, 20.0).astype(np.float32)
    img = ren.finish_camera(0, step / ren._gain[0]).astype(float)
    cols = np.arange(int(edge - 5.5), int(edge + 6.5))
    rows = np.arange(int(np.median(y)) - 40, int(np.median(y)) + 40)
    lsf = np.diff(img[np.ix_(rows, cols)], axis=1) / 200.0        # (rows, 12): sums to ~1
    mid = 0.5 * (cols[1:] + cols[:-1])
    mean = (lsf * mid).sum(1) / lsf.sum(1)
    var = (lsf * (mid - mean[:, None]) ** 2).sum(1) / lsf.sum(1)
    assert np.abs(mean - edge).max() < 0.02
    assert np.abs(var - 0.64).max() < 0.03, var
    flat = ren._psf(cr, np.full(len(cr.pix), 100.0, np.float32))
    assert np.abs(flat - 100.0).max() < 1e-3
