"""Unit tests of mvba.tracking: ray two-view models, detection, KLT refinement, association,
tracker state, config, tracks file writer. Fast (a few seconds in total)."""
from __future__ import annotations

import numpy as np
import pytest

from mvba.config import load_config, to_dict
from mvba.errors import ConfigError
from mvba.geometry import so3_exp
from mvba.tracking import Tracks, load_tracks, write_tracks_streaming
from mvba.tracking.config import OutlierConfig, TrackConfig
from mvba.tracking.klt import (Grid, detect_bucketed, fov_mask, make_templates, quadrant_masks,
                               quadrant_shifts, refine_affine, template_offsets)
from mvba.tracking.twoview import (check_three_view, check_two_view, essential_8pt,
                                   rotation_kabsch, sampson_sphere)
from test_tracking_helpers import MiniWorld, fisheye, trajectory, yaw_rig


# ------------------------------------------------------------------------------- two-view
def _scene(rng, n=300, behind=0.4):
    """Unit rays of points all around a camera, a fraction `behind` beyond 90 deg."""
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2])
    d[: int(behind * n), 2] *= -0.3           # rays past 90 degrees off the optical axis
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * rng.uniform(2.0, 30.0, (n, 1))


def _view(X, R, t):
    x = X @ R.T + t
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_essential_8pt_exact_on_rays_beyond_90_degrees():
    rng = np.random.default_rng(0)
    X = _scene(rng)
    R, t = so3_exp(np.array([0.03, -0.2, 0.05])), np.array([0.4, -0.1, 0.2])
    f1, f2 = _view(X, np.eye(3), np.zeros(3)), _view(X, R, t)
    assert (f1[:, 2] < 0).sum() > 80                                 # really past 90 deg
    E = essential_8pt(f1[None], f2[None])[0]
    err = sampson_sphere(E, f1, f2)
    assert err.max() < 1e-9
    sv = np.linalg.svd(E, compute_uv=False)
    assert np.allclose(sv, [1, 1, 0], atol=1e-9)
    # the same residual as the estimation module's independent implementation
    from mvba.estimation.relative_pose import sampson_errors

    f2n = f2 + rng.normal(scale=1e-3, size=f2.shape)
    f2n /= np.linalg.norm(f2n, axis=1, keepdims=True)
    tu = t / np.linalg.norm(t)
    tx = np.array([[0, -tu[2], tu[1]], [tu[2], 0, -tu[0]], [-tu[1], tu[0], 0]])
    ref, _ = sampson_errors(R, tu, f1, f2n)
    assert np.allclose(sampson_sphere(tx @ R, f1, f2n), np.abs(ref), rtol=1e-6, atol=1e-12)
    assert 1e-5 < np.median(np.abs(ref)) < 1e-2                     # noise really entered


def test_rotation_kabsch_recovers_rotation():
    rng = np.random.default_rng(1)
    f1 = rng.normal(size=(20, 3))
    f1 /= np.linalg.norm(f1, axis=1, keepdims=True)
    R = so3_exp(np.array([0.5, -1.0, 2.0]))
    Rk = rotation_kabsch(f1[None], (f1 @ R.T)[None])[0]
    assert np.allclose(Rk, R, atol=1e-12)


@pytest.mark.parametrize("motion", ["general", "rotation"])
def test_check_two_view_rejects_outliers_keeps_inliers(motion):
    rng = np.random.default_rng(2)
    X = _scene(rng)
    R = so3_exp(np.array([0.02, 0.05, -0.01]))
    t = np.array([0.3, 0.05, 0.1]) if motion == "general" else np.zeros(3)
    f1 = _view(X, np.eye(3), np.zeros(3))
    sigma = 1 / 300                                               # rad per pixel
    f2 = _view(X, R, t) + rng.normal(size=X.shape) * 0.3 * sigma
    f2 /= np.linalg.norm(f2, axis=1, keepdims=True)
    bad = rng.choice(len(X), 30, replace=False)
    f2[bad] += rng.normal(size=(30, 3)) * 0.05                  # gross errors, ~15 px
    f2 /= np.linalg.norm(f2, axis=1, keepdims=True)
    res = check_two_view(f1, f2, np.full(len(X), sigma), OutlierConfig(),
                         np.random.default_rng(0))
    assert res.model == ("E" if motion == "general" else "R")
    is_bad = np.zeros(len(X), bool)
    is_bad[bad] = True
    # an error along the epipolar line is invisible to two views: every outlier that leaves
    # its true epipolar curve by > 2 thresholds (general motion, E) or its rotated ray by more
    # than the rotation model's threshold + 1 px (rotation) must go
    cfg = OutlierConfig()
    if motion == "general":
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        off = sampson_sphere(tx @ R, f1, f2) / sigma / (2 * cfg.threshold_px)
    else:
        off = np.arccos(np.clip((f1 @ R.T * f2).sum(1), -1, 1)) / sigma / \
            (cfg.rotation_threshold_px + 1)
    visible = is_bad & (off > 1)
    assert visible.sum() >= 20
    assert not res.inliers[visible].any()                         # outliers ended
    assert (~res.inliers[~is_bad]).sum() <= 1                     # good tracks kept
    assert 0 < res.hypotheses <= OutlierConfig().max_hypotheses


def test_check_two_view_tiny_baseline_kills_no_good_track():
    """Translation so small that E is noise: the rotation model decides, nothing good dies."""
    rng = np.random.default_rng(3)
    X = _scene(rng)
    sigma = 1 / 300
    f1 = _view(X, np.eye(3), np.zeros(3))
    f2 = _view(X, so3_exp(np.array([0.0, 0.01, 0.0])), np.array([0.002, 0, 0]))
    f2 += rng.normal(size=X.shape) * 0.3 * sigma
    f2 /= np.linalg.norm(f2, axis=1, keepdims=True)
    res = check_two_view(f1, f2, np.full(len(X), sigma), OutlierConfig(),
                         np.random.default_rng(0))
    assert res.model == "R"
    assert res.inliers.all()
    assert res.parallax_px < OutlierConfig().min_parallax_px


def test_check_three_view_catches_a_point_sliding_along_its_epipolar_line():
    """A track whose depth drifts keeps every two-view constraint of (1,3) but is no static
    point."""
    rng = np.random.default_rng(4)
    X = _scene(rng, behind=0.2)
    sigma = 1 / 300
    poses = [(np.eye(3), np.zeros(3)),
             (so3_exp(np.array([0, 0.02, 0])), np.array([0.5, 0, 0.1])),
             (so3_exp(np.array([0, 0.04, 0])), np.array([1.0, 0, 0.2]))]
    f = [_view(X, R, t) + rng.normal(size=X.shape) * 0.2 * sigma for R, t in poses]
    f = [v / np.linalg.norm(v, axis=1, keepdims=True) for v in f]
    slid = np.arange(10)
    X3 = X.copy()
    X3[slid] *= 0.6                     # same ray in view 1, other depth in view 3 only
    moved_px = np.linalg.norm(_view(X3[slid], *poses[2]) - f[2][slid], axis=1) / sigma
    f[2][slid] = _view(X3[slid], *poses[2])
    cfg = OutlierConfig()
    two = check_two_view(f[0], f[2], np.full(len(X), sigma), cfg, np.random.default_rng(0))
    assert two.inliers[slid].all()                                   # invisible to two views
    keep, info = check_three_view(f[0], f[1], f[2], np.full(len(X), sigma), cfg,
                                  np.random.default_rng(0))
    assert info["model"] == "3v" and 1.8 < info["ratio"] < 2.2       # baselines 1 : 2
    # the three-ray fit spreads an inconsistency of m px over the views (largest residual
    # about m / 2.5 here): sliders by more than 4 thresholds must end
    big = moved_px > 4 * cfg.three_view_threshold_px
    assert big.sum() >= 5
    assert not keep[slid][big].any()                               # the sliders end
    assert (~keep[10:]).sum() <= 2                                  # static points stay


# ------------------------------------------------------------------------------- detection
def test_detection_respects_mask_cap_and_spreads_over_the_circle():
    world = MiniWorld(5)
    cam = fisheye(376, 240)
    img = world.render(cam, trajectory(1)[0])
    mask = fov_mask(cam, 6)
    cfg = TrackConfig().detect
    grid = Grid(376, 240, 12, 8)
    pts = detect_bucketed(img, mask, np.zeros((0, 2), np.float32), grid, cfg)
    assert len(pts) > 150
    assert np.all(mask[np.rint(pts[:, 1]).astype(int), np.rint(pts[:, 0]).astype(int)] > 0)
    counts = np.bincount(grid.cell_of(pts), minlength=grid.n)
    assert counts.max() <= cfg.max_per_cell
    usable = grid.usable_cells(mask)
    assert (counts[usable] > 0).mean() > 0.9                          # the whole circle
    # existing features block their neighbourhood and count toward the cap
    more = detect_bucketed(img, mask, pts, grid, cfg)
    assert len(more) < 0.2 * len(pts)
    if len(more):
        d = np.linalg.norm(more[:, None] - pts[None], axis=2).min(axis=1)
        assert d.min() >= cfg.min_distance_px - 1


def test_textureless_check_sees_through_vignetting_and_noise_level():
    """A white-out (smooth vignetting, std ~8 grey levels, plus sensor noise of any level) is
    textureless; a textured image at a sixth of its contrast (plus noise) is not."""
    from mvba.tracking.store import FRAME_DARK, FRAME_OK
    from mvba.tracking.tracker import TEXTURE_MIN_RATIO, RigTracker, texture_to_noise

    rig = yaw_rig(376, 240)
    R, t = rig.cam_from_rig_arrays()
    tr = RigTracker([c.camera for c in rig.cameras], R, t, rig.stereo_pairs, TrackConfig())
    cam = rig.cameras[0].camera
    H, W = cam.height, cam.width
    vv, uu = np.mgrid[0:H, 0:W]
    r2 = ((uu - W / 2) ** 2 + (vv - H / 2) ** 2) / (W / 2) ** 2
    glow = 190.0 - 30.0 * r2                                          # vignetting of a white-out
    textured = MiniWorld(5).render(cam, trajectory(1)[0]).astype(float)
    rng = np.random.default_rng(0)
    mask = cam.valid_mask()
    ratios = {}
    for sigma in (1.0, 3.0):
        img = np.clip(np.rint(glow + rng.normal(0, sigma, glow.shape)), 0, 255).astype(np.uint8)
        assert img[mask].std() > 2 * TrackConfig().dark_std       # the grey-level std is fooled
        status, reason = tr._image_status(0, img)
        ratios[("whiteout", sigma)] = texture_to_noise(img.astype(np.float32),
                                                       *tr._texture_mask(0))
        assert status == FRAME_DARK and "textureless" in reason, (sigma, reason)
        low = textured.mean() + (textured - textured.mean()) / 6 + rng.normal(0, sigma, glow.shape)
        low = np.clip(np.rint(low), 0, 255).astype(np.uint8)
        ratios[("low contrast", sigma)] = texture_to_noise(low.astype(np.float32),
                                                           *tr._texture_mask(0))
        assert tr._image_status(0, low) == (FRAME_OK, "ok"), (sigma, ratios)
    tr.close()
    # measured: white-outs 1.15 at either noise level; the low-contrast image 7.0 (noise 1)
    # and 3.0 (noise 3)
    assert max(ratios[("whiteout", s)] for s in (1.0, 3.0)) < 1.3
    assert min(ratios[("low contrast", s)] for s in (1.0, 3.0)) > 1.5 * TEXTURE_MIN_RATIO


def test_ray_lookup_of_the_curve_search_is_within_0_02_px_of_the_model():
    from mvba.tracking.association import RayLookup

    cam = fisheye(376, 240)                                   # 190 degrees: rays past 90 too
    lut = RayLookup(cam)
    ys, xs = np.nonzero(fov_mask(cam, 8) > 0)
    rng = np.random.default_rng(3)
    k = rng.integers(0, len(xs), 5000)
    pix = np.stack([xs[k] + rng.uniform(-0.5, 0.5, 5000), ys[k] + rng.uniform(-0.5, 0.5, 5000)], 1)
    a, b = cam.unproject(pix), lut.unproject(pix)
    err_px = np.arccos(np.clip((a * b).sum(1), -1, 1)) / cam.ray_sigma(pix, 1.0)
    assert err_px.max() < 0.02 and np.median(err_px) < 0.01    # measured 0.014 / 0.0068
    assert np.allclose(np.linalg.norm(b, axis=1), 1)
    assert lut.width == cam.width and np.array_equal(lut.project(a)[0], cam.project(a)[0])


def test_fov_mask_is_the_eroded_valid_field_of_view():
    cam = fisheye(200, 140, fov_deg=190)
    m0 = fov_mask(cam, 0) > 0
    m5 = fov_mask(cam, 5) > 0
    assert np.array_equal(m0, cam.valid_mask())
    assert m5.sum() < m0.sum() and not (m5 & ~m0).any()
    assert not m5[:5].any() and not m5[:, -5:].any()


# ------------------------------------------------------------------------------- refinement
def _textured(seed=0, h=120, w=160):
    return MiniWorld(seed).ground[:h, :w].astype(np.float32)


def test_affine_refinement_recovers_subpixel_shift_and_affine():
    import cv2

    img = _textured()
    offs = template_offsets(11)
    pts = np.array([[60.0, 50.0], [90.3, 70.7], [110.0, 40.0]])
    tm, gr, hi, _ = make_templates(img, pts, offs)
    # the image warped by x' = c + A (x - c) + d around each point: use one global affine
    A = np.array([[1.03, 0.02], [-0.015, 0.98]])
    d = np.array([0.6, -0.4])
    M = np.hstack([A, (d + np.array([80, 55]) - A @ np.array([80, 55]))[:, None]])
    warped = cv2.warpAffine(img, M, (160, 120), flags=cv2.INTER_LINEAR)
    true = pts @ A.T + M[:, 2]
    c, Ar, ncc = refine_affine(warped, pts + 0.0, np.broadcast_to(np.eye(2), (3, 2, 2)),
                               tm, hi, offs, iterations=10)
    assert np.abs(c - true).max() < 0.1          # bilinear resampling of the warp itself blurs
    assert np.abs(Ar - A).max() < 0.02
    assert np.all(ncc > 0.98)


def test_quadrant_split_statistic_separates_one_surface_from_two():
    """A patch on one surface: all quadrants agree; a patch at the corner of a box over a
    background that moves behind it: the background quadrants disagree (occluding edge)."""
    import cv2

    bg, fg = _textured(1), _textured(2) * 0.3 + 170
    offs = template_offsets(11)
    quads = quadrant_masks(offs)

    def scene(bg_shift, box=True):
        M = np.float32([[1, 0, bg_shift], [0, 1, 0]])
        img = cv2.warpAffine(bg, M, (bg.shape[1], bg.shape[0]))
        if box:
            img[:58, :62] = fg[:58, :62]                  # a box with its corner at (62, 58)
        return img

    pts = np.array([[63.0, 59.0]])
    stats = {}
    for name, box in (("one", False), ("two", True)):
        tm, gr, hi, _ = make_templates(scene(0, box), pts, offs)
        c, _, ncc, resid = refine_affine(scene(1.0, box), pts, np.eye(2)[None], tm, hi,
                                         offs, 8, return_residual=True)
        stats[name] = quadrant_shifts(gr, resid, quads).max()
        if not box:
            assert abs(c[0, 0] - 64.0) < 0.05                # the plain patch moved 1 px
    assert stats["one"] < 0.1
    assert stats["two"] > TrackConfig().klt.split_threshold_px


# ------------------------------------------------------------------------------- association
@pytest.fixture(scope="module")
def stereo_frame():
    world = MiniWorld(7)
    rig = yaw_rig(376, 240, yaw_deg=60, baseline=0.25)
    pose = trajectory(1)[0]
    imgs = [world.render(c.camera, pose @ c.cam_from_rig.inverse()) for c in rig.cameras]
    return world, rig, pose, imgs


def _true_pixel_in(world, rig, pose, a, b, pix_a):
    ca, cb = rig.cameras[a], rig.cameras[b]
    w_from_a = pose @ ca.cam_from_rig.inverse()
    rays = ca.camera.unproject(pix_a)
    X, _ = world.cast(np.broadcast_to(w_from_a.translation, rays.shape),
                      rays @ w_from_a.rotation_matrix.T)
    b_from_w = cb.cam_from_rig @ pose.inverse()
    p, v = cb.camera.project(b_from_w.apply_homogeneous(X)[:, :3])
    return p, v, X


def test_association_along_the_epipolar_curve_is_precise(stereo_frame):
    from mvba.tracking.association import PairGeometry, associate_pair

    world, rig, pose, imgs = stereo_frame
    R, t = rig.cam_from_rig_arrays()
    geo = PairGeometry.from_rig(R[0], t[0], R[1], t[1])
    cfg = TrackConfig()
    masks = [fov_mask(c.camera, 8) > 0 for c in rig.cameras]
    pts = detect_bucketed(imgs[0], fov_mask(rig.cameras[0].camera, 8), np.zeros((0, 2)),
                          Grid(376, 240, 12, 8), cfg.detect).astype(float)
    m = associate_pair(imgs[0].astype(np.float32), imgs[1].astype(np.float32),
                       rig.cameras[0].camera, rig.cameras[1].camera, geo, pts, masks[0],
                       masks[1], cfg.association)
    truth, vis, X = _true_pixel_in(world, rig, pose, 0, 1, pts)
    err = np.linalg.norm(m.pixel_b - truth, axis=1)
    assert m.ok.sum() >= 60                                       # many found ...
    assert np.mean(err[m.ok] < 1.0) >= 0.98                       # ... and right
    assert np.median(err[m.ok]) < 0.2
    sky = X[:, 3] == 0
    assert (m.ok & sky).sum() >= 15                               # points at infinity too
    assert np.mean(err[m.ok & sky] < 1.0) >= 0.98
    # a wrong relative pose (pitched by 3 deg: the curves, nearly horizontal here, move off the
    # true matches by several pixels) leaves almost nothing
    wrong = PairGeometry(so3_exp(np.array([0.05, 0, 0])) @ geo.R_ba, geo.t_ba)
    m2 = associate_pair(imgs[0].astype(np.float32), imgs[1].astype(np.float32),
                        rig.cameras[0].camera, rig.cameras[1].camera, wrong, pts, masks[0],
                        masks[1], cfg.association)
    assert m2.ok.sum() <= 0.1 * m.ok.sum()


# ------------------------------------------------------------------------------- tracker state
def _run(tracker, frames, start=0):
    for i, imgs in enumerate(frames, start):
        tracker.process(i, imgs)


@pytest.mark.parametrize("warp, blur_match", [("affine", True), ("affine", False),
                                              ("homography", True), ("tangent_affine", True)])
def test_tracker_state_round_trip_continues_identically(warp, blur_match):
    """A checkpoint (`state_dict`) holds every feature column of each template mode (the
    tangent-plane warp's H, tg, J; blur matching's raw patches and sigmas)."""
    from mvba.tracking.tracker import RigTracker

    world = MiniWorld(9)
    rig = yaw_rig(188, 120)
    poses = trajectory(10, speed=0.05)
    frames = [[world.render(c.camera, p @ c.cam_from_rig.inverse()) for c in rig.cameras]
              for p in poses]
    cfg = TrackConfig()
    cfg.outliers.long_gap = 4
    cfg.klt.template_warp, cfg.klt.blur_match = warp, blur_match
    R, t = rig.cam_from_rig_arrays()

    def make():
        return RigTracker([c.camera for c in rig.cameras], R, t, rig.stereo_pairs, cfg)

    a = make()
    _run(a, frames)
    a.flush()
    full = a.pop_committed()
    b = make()
    _run(b, frames[:5])
    part1 = b.pop_committed()
    state = {k: np.array(v) for k, v in b.state_dict().items()}
    c = make()
    c.load_state_dict(state)
    _run(c, frames[5:], 5)
    c.flush()
    part2 = c.pop_committed()
    for k in full:
        joined = np.concatenate([p[k] for p in (part1, part2) if p is not None])
        assert np.array_equal(full[k], joined), k
    assert len(full["frame"]) > 500


# ------------------------------------------------------------------------------- config, file
def test_config_file_matches_defaults_and_rejects_unknown_keys(repo_root, tmp_path):
    cfg = load_config(TrackConfig, repo_root / "configs" / "track.yaml")
    assert to_dict(cfg) == to_dict(TrackConfig())
    bad = tmp_path / "bad.yaml"
    bad.write_text("klt:\n  windw_px: 11\n")
    with pytest.raises(ConfigError, match="klt.windw_px"):
        load_config(TrackConfig, bad)
    bad.write_text("klt:\n  window_px: 10\n")
    with pytest.raises(ConfigError, match="window_px"):
        load_config(TrackConfig, bad)


def test_streaming_writer_equals_tracks_save(tmp_path):
    rng = np.random.default_rng(0)
    n = 1000
    frame = np.sort(rng.integers(0, 10, n))
    cam, ids, px, ray = (rng.integers(0, 4, n), rng.integers(0, 100, n), rng.random((n, 2)),
                         rng.random((n, 3)))
    ids += 100 * np.arange(n)                        # a valid file: no observation twice,
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)   # unit rays (issue 14: both checked)
    t = Tracks(frame, cam, ids, px, ray, rng.random(n), ["a", "b", "c", "d"],
               [f"{i:06d}" for i in range(10)], np.arange(10.0), "fp", None, {"x": [1, 2]})
    t.save(tmp_path / "a.npz")
    chunks = []
    for i, (lo, hi) in enumerate([(0, 300), (300, 300), (300, 1000)]):
        p = tmp_path / f"c{i}.npz"
        np.savez(p, frame=t.frame[lo:hi], camera=t.camera[lo:hi], track_id=t.track_id[lo:hi],
                 pixel=t.pixel[lo:hi], ray=t.ray[lo:hi], quality=t.quality[lo:hi])
        chunks.append(p)
    write_tracks_streaming(tmp_path / "b.npz", chunks, t.camera_names, t.frame_names,
                           t.timestamps, "fp", None, {"x": [1, 2]})
    A, B = load_tracks(tmp_path / "a.npz"), load_tracks(tmp_path / "b.npz")
    for k in ("frame", "camera", "track_id", "pixel", "ray", "quality", "timestamps",
              "frame_status"):
        assert np.array_equal(getattr(A, k), getattr(B, k)) and \
            getattr(A, k).dtype == getattr(B, k).dtype, k
    assert A.stats == B.stats and A.frame_names == B.frame_names


def test_streaming_writer_on_a_full_disk_raises_disk_full_and_leaves_nothing(tmp_path,
                                                                             monkeypatch):
    import errno

    from mvba.errors import DiskFullError

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np.lib.format, "write_array_header_2_0", full)
    chunk = {"frame": np.zeros(3, np.int32), "camera": np.zeros(3, np.int8),
             "track_id": np.arange(3), "pixel": np.zeros((3, 2)), "ray": np.ones((3, 3)),
             "quality": np.ones(3)}
    out = tmp_path / "tracks.npz"
    with pytest.raises(DiskFullError, match="disk full while writing .*tracks.npz"):
        write_tracks_streaming(out, [chunk], ["a"], ["000000"], np.zeros(1), "fp")
    assert list(tmp_path.iterdir()) == []                      # no tracks.npz, no temp file



def test_sliding_patch_loses_ncc_and_quadrant_agreement_over_frames():
    """A corner 2 px right of a box edge, on a background that slides behind the box: its
    patch lags behind the background (it slides relative to the point its centre saw), its
    template NCC falls below its best while a quadrant disagrees, and the NCC-drop test
    (`klt.ncc_drop_max` with `ncc_drop_split_px`) ends it, which the quadrant test alone
    (`split_threshold_px`) does not; one surface under the same motion never fires."""
    import cv2

    bg, fg = _textured(1), _textured(2) * 0.3 + 90
    offs = template_offsets(11)
    quads = quadrant_masks(offs)
    kc = TrackConfig().klt

    def scene(bg_shift, box):
        M = np.float32([[1, 0, bg_shift], [0, 1, 0]])
        img = cv2.warpAffine(bg, M, (bg.shape[1], bg.shape[0]))
        if box:
            img[:, :60] = fg[:, :60]                    # the box, its edge at x = 60
        return img

    pts = np.array([[62.0, 60.0]])
    fired, split_max, error = {}, {}, {}
    for box in (False, True):
        tm, gr, hi, _ = make_templates(scene(0, box), pts, offs)
        c, A, peak, fired[box], split_max[box] = pts.copy(), np.eye(2)[None], -1.0, None, 0.0
        for k in range(1, 11):                          # the background slides 0.25 px/frame
            c, A, ncc, resid = refine_affine(scene(0.25 * k, box), c, A, tm, hi, offs, 4,
                                             return_residual=True)
            qs = quadrant_shifts(gr, resid, quads).max()
            split_max[box] = max(split_max[box], qs)
            if peak - ncc[0] > kc.ncc_drop_max and qs > kc.ncc_drop_split_px:
                fired[box], error[box] = k, abs(c[0, 0] - (62.0 + 0.25 * k))
                break
            peak = max(peak, ncc[0])
    assert fired[False] is None and split_max[False] < 0.1
    assert fired[True] is not None and error[True] > 0.3     # it had slid when it ended
    assert split_max[True] < kc.split_threshold_px           # the quadrant test misses it


@pytest.mark.xfail(strict=True, reason="bilinear sampling in the template alignment has a "
                   "sub-pixel phase bias (0.021 px here; bicubic 0.013 px, but with it the long "
                   "flight's scale test failed: docs/tracking.md)")
def test_template_alignment_has_no_subpixel_phase_bias():
    """Frames shifted by random sub-pixel amounts against a template taken on whole pixels:
    the per-track mean error (the constant offset every later observation of a track
    shares) stays small. Bilinear sampling fails this (its blur depends on the sub-pixel
    phase); bicubic sampling passes it."""
    import cv2

    rng = np.random.default_rng(3)
    scene = _textured(4, 240, 320)
    pts = cv2.goodFeaturesToTrack(scene.astype(np.uint8), 80, 0.01, 8, blockSize=5)
    pts = pts.reshape(-1, 2).astype(np.float64)
    pts = pts[np.all((pts > 20) & (pts < np.array([300, 220])), axis=1)]
    offs = template_offsets(11)
    tm, _, G, _ = make_templates(scene + rng.normal(0, 1, scene.shape).astype(np.float32), pts,
                                 offs)
    err = []
    for _ in range(16):
        d = rng.uniform(-3, 3, 2)
        M = np.float32([[1, 0, d[0]], [0, 1, d[1]]])
        img = cv2.warpAffine(scene, M, scene.shape[::-1], flags=cv2.INTER_LANCZOS4)
        img += rng.normal(0, 1, img.shape).astype(np.float32)
        c, _, _ = refine_affine(img, pts + d, np.broadcast_to(np.eye(2), (len(pts), 2, 2)), tm,
                                G, offs, 6)
        err.append(c - (pts + d))
    offset = np.linalg.norm(np.mean(err, axis=0), axis=1)
    assert len(pts) >= 30
    assert np.median(offset) < 0.017 and np.percentile(offset, 90) < 0.03   # bilinear: 0.021, 0.036


# ------------------------------------------------------------------------------- association check
def _wrong_partner_run(verify_after: int, n_frames: int = 6, shift_px: float = 1.6):
    """A rendered stereo pair tracked for n_frames; after frame 0 every third stereo partner
    of camera 1 is moved by shift_px along its epipolar curve (a match on a neighbouring point,
    as a wrong NCC peak gives: the calibrated epipolar check cannot see it) and re-anchored
    there, so it tracks the wrong point consistently. Returns (tracker, moved ids, committed
    rows, ids of the untouched pairs)."""
    from mvba.tracking.tracker import RigTracker

    world = MiniWorld(5)
    rig = yaw_rig(376, 240, yaw_deg=60, baseline=0.25)
    poses = trajectory(n_frames, speed=0.04)
    frames = [[world.render(c.camera, p @ c.cam_from_rig.inverse()) for c in rig.cameras]
              for p in poses]
    cfg = TrackConfig()
    cfg.threads = 1
    cfg.association.verify_after = verify_after
    R, t = rig.cam_from_rig_arrays()
    tr = RigTracker([c.camera for c in rig.cameras], R, t, rig.stereo_pairs, cfg)
    tr.process(0, frames[0])
    sa, sb = tr.state
    common, ia, ib = np.intersect1d(sa.ids, sb.ids, return_indices=True)
    assert len(common) >= 30
    pick = np.arange(len(common)) % 3 == 0
    geo = tr.geo[0]
    cam_b = rig.cameras[1].camera
    ray_a = rig.cameras[0].camera.unproject(sa.pts[ia[pick]].astype(float))
    ray_b = cam_b.unproject(sb.pts[ib[pick]].astype(float))
    # the epipolar plane of each pair in B, and the direction along the curve at B's point
    n = np.cross(geo.t_ba, ray_a @ geo.R_ba.T)
    along = np.cross(n, ray_b)
    along /= np.linalg.norm(along, axis=1, keepdims=True)
    p0, _ = cam_b.project(ray_b)
    p1, _ = cam_b.project(ray_b + 1e-3 * along)
    step = (p1 - p0) / np.linalg.norm(p1 - p0, axis=1, keepdims=True)
    moved = sb.pts[ib[pick]] + shift_px * step
    rows = ib[pick]
    sb.pts[rows] = moved
    cols = tr._feature_cols(1, frames[0][1].astype(np.float32), moved.astype(np.float32))
    for k, v in cols.items():
        getattr(sb, k)[rows] = v
    tr.window[-1].pix[1][np.isin(tr.window[-1].ids[1], common[pick])] = \
        moved[np.argsort(common[pick])].astype(np.float32)
    for i in range(1, n_frames):
        tr.process(i, frames[i])
    tr.flush()
    return tr, common[pick], tr.pop_committed(), common[~pick]


def test_association_check_cuts_a_partner_on_a_neighbouring_point():
    """Issue 15's association precision: a partner 1.6 px along the epipolar curve from the
    true match (the kind of wrong association the rendered sequences show: it passes the
    calibrated epipolar check on every frame) is cut `verify_after` frames later, with all its
    observations; the first camera keeps the id; the right associations stay."""
    tr, moved, rows, kept = _wrong_partner_run(verify_after=2)
    in_a = np.unique(rows["track_id"][rows["camera"] == 0])
    in_b = np.unique(rows["track_id"][rows["camera"] == 1])
    still = np.isin(moved, in_a) & np.isin(moved, in_b)
    assert still.mean() <= 0.1, (still.sum(), len(moved))        # (almost) all cut ...
    assert (np.isin(moved, in_a) | np.isin(moved, in_b)).mean() >= 0.8   # ... one camera keeps
    # consistent state: where a cut partner has no rows, it has no live feature either
    assert not np.isin(moved[~np.isin(moved, in_a)], tr.state[0].ids).any()
    assert not np.isin(moved[~np.isin(moved, in_b)], tr.state[1].ids).any()
    assert (np.isin(kept, in_a) & np.isin(kept, in_b)).mean() >= 0.9    # the right ones stay
    for st in tr.state:
        assert st.ids.size == len(np.unique(st.ids))
    # without the check (the code before) the wrong partners stay associated
    _, moved0, rows0, _ = _wrong_partner_run(verify_after=0)
    assert (np.isin(moved0, rows0["track_id"][rows0["camera"] == 0])
            & np.isin(moved0, rows0["track_id"][rows0["camera"] == 1])).mean() >= 0.8


def test_association_check_leaves_a_rendered_sequence_nearly_unchanged():
    """On correct associations the later search lands on the partner: few cuts."""
    from mvba.tracking.tracker import RigTracker

    world = MiniWorld(3)
    rig = yaw_rig(376, 240, yaw_deg=60, baseline=0.25)
    poses = trajectory(8, speed=0.04)
    R, t = rig.cam_from_rig_arrays()
    cfg = TrackConfig()
    cfg.threads = 1
    tr = RigTracker([c.camera for c in rig.cameras], R, t, rig.stereo_pairs, cfg)
    cuts = made = 0
    for i, p in enumerate(poses):
        st = tr.process(i, [world.render(c.camera, p @ c.cam_from_rig.inverse())
                            for c in rig.cameras])
        cuts += sum(st["verify_cut"])
        made += st["new_associations"][0]
    assert made >= 50
    assert cuts <= 0.03 * made, (cuts, made)


def _covered_run(verify_after: int, n_frames: int = 6, late: bool = True, **assoc):
    """A rendered stereo pair; a grey board covers the middle third of camera 0's image, so
    camera 0's tracks there end before their associations are verified. With `late` (pairs
    made on later images) frame 0 shows only the left third of both images (no stereo
    overlap there: no pair), frame 1 the whole images (detection on every frame: the pairs of
    interest are made at frame 1), the board from frame 2 on; otherwise the pairs are those
    of frame 0, the cameras' first images, and the board covers from frame 1 on.
    Returns (committed rows, ids associated at the pairs' frame, ids of camera 0 under the
    board then, ids whose patches the board touches)."""
    from mvba.tracking.tracker import RigTracker

    world = MiniWorld(5)
    rig = yaw_rig(376, 240, yaw_deg=60, baseline=0.25)
    poses = trajectory(n_frames, speed=0.04)
    frames = [[world.render(c.camera, p @ c.cam_from_rig.inverse()) for c in rig.cameras]
              for p in poses]
    at = 1 if late else 0                       # the frame the pairs of interest are made
    if late:
        for c in range(2):
            frames[0][c] = frames[0][c].copy()
            frames[0][c][:, 125:] = 128
    for imgs in frames[at + 1:]:
        imgs[0] = imgs[0].copy()
        imgs[0][:, 125:250] = 128
    cfg = TrackConfig()
    cfg.threads = 1
    cfg.association.verify_after = verify_after
    for k, v in assoc.items():
        setattr(cfg.association, k, v)
    if late:
        cfg.detect.redetect_every = 1
    R, t = rig.cam_from_rig_arrays()
    tr = RigTracker([c.camera for c in rig.cameras], R, t, rig.stereo_pairs, cfg)
    for i in range(at + 1):
        st = tr.process(i, frames[i])
        if i < at:
            assert sum(st["new_associations"]) == 0
    sa, sb = tr.state
    paired = np.intersect1d(sa.ids, sb.ids)
    covered = sa.ids[(sa.pts[:, 0] > 135) & (sa.pts[:, 0] < 240)]
    near = sa.ids[(sa.pts[:, 0] > 110) & (sa.pts[:, 0] < 265)]     # patches the board touches
    for i in range(at + 1, n_frames):
        tr.process(i, frames[i])
    tr.flush()
    return tr.pop_committed(), paired, covered, near


def test_drop_unverified_drops_a_pair_whose_first_camera_track_ends_before_its_check():
    """`association.drop_unverified` (on by default since issue 15's twelfth session): one
    feature of a pair ends (here: a board covers it in camera 0) before the association can
    be verified: the pair is not kept (the younger partner's rows go, the older's stay; with
    `verify_after` 0, or with the option off, the code before, both stay), and pairs outside
    the board stay associated. Fails on the code before (the option was off by default)."""
    rows, paired, covered, near = _covered_run(verify_after=2)
    in_a = np.unique(rows["track_id"][rows["camera"] == 0])
    in_b = np.unique(rows["track_id"][rows["camera"] == 1])
    lost = np.intersect1d(paired, covered)
    assert len(lost) >= 10
    assert not (np.isin(lost, in_a) & np.isin(lost, in_b)).any()  # the younger's rows go ...
    assert (np.isin(lost, in_a) | np.isin(lost, in_b)).all()       # ... the older's stay
    outside = np.setdiff1d(paired, near)
    assert len(outside) >= 30
    assert (np.isin(outside, in_a) & np.isin(outside, in_b)).mean() >= 0.85   # measured 0.92
    for kw in ({"verify_after": 0}, {"verify_after": 2, "drop_unverified": False}):
        rows0, _, _, _ = _covered_run(**kw)
        assert (np.isin(lost, rows0["track_id"][rows0["camera"] == 0])
                & np.isin(lost, rows0["track_id"][rows0["camera"] == 1])).mean() >= 0.8, kw


def test_drop_unverified_keeps_the_pairs_of_a_first_image():
    """Pairs made on a camera's first image (the start of the sequence, or after a gap) have
    nothing earlier to be checked against and are where a map starts (on blurred images the
    map's first stereo points are mostly pairs that end at once: `fault_blur` needs them):
    they are kept when one of their features ends before the check. The same board as above
    over the pairs of frame 0: they stay. Fails on the code before (with the option on it
    dropped them)."""
    rows, paired, covered, near = _covered_run(verify_after=2, late=False, drop_unverified=True)
    in_a = np.unique(rows["track_id"][rows["camera"] == 0])
    in_b = np.unique(rows["track_id"][rows["camera"] == 1])
    lost = np.intersect1d(paired, covered)
    assert len(lost) >= 10
    assert (np.isin(lost, in_a) & np.isin(lost, in_b)).mean() >= 0.9
