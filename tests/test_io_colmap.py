"""Hand-over SparseModel <-> pycolmap: files pycolmap reads back identically, the +0.5 pixel
convention, quaternion order, far points and the per-camera count of what was left out."""
from __future__ import annotations

import os
from dataclasses import replace

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from mvba.errors import InputError, OutputError  # noqa: E402
from mvba.evaluation.synthetic_model import make_sparse_model  # noqa: E402
from mvba.geometry import Rigid3  # noqa: E402
from mvba.io.colmap import (LEFT_OUT_REASONS, HandoverOptions, from_colmap_rigid,  # noqa: E402
                            native_output_captured, read_back, read_colmap, to_colmap,
                            to_colmap_rigid, write_colmap)


@pytest.fixture(scope="module")
def model():
    est, _ = make_sparse_model(seed=3, num_frames=6, num_points=300, frac_at_infinity=0.15,
                               keyframe_every=2)
    return est


def test_quaternion_order_and_pose_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        pose = Rigid3.exp(np.r_[rng.normal(0, 1.0, 3), rng.normal(0, 5, 3)])
        pc_pose = to_colmap_rigid(pose)
        # pycolmap stores [x, y, z, w]; the rotation matrix must be the same
        np.testing.assert_allclose(pc_pose.rotation.matrix(), pose.rotation_matrix, atol=1e-12)
        w, x, y, z = pose.rotation_wxyz
        np.testing.assert_allclose(pc_pose.rotation.quat, [x, y, z, w], atol=1e-12)
        np.testing.assert_allclose(pc_pose.translation, pose.translation, atol=1e-12)
        back = from_colmap_rigid(pc_pose)
        np.testing.assert_allclose(back.matrix(), pose.matrix(), atol=1e-12)
        p = rng.normal(size=(5, 3))
        np.testing.assert_allclose(pc_pose * p, pose.apply(p), atol=1e-9)


def test_written_model_reads_back_identically(model, tmp_path):
    out = tmp_path / "colmap"
    report = write_colmap(model, out)
    assert {"cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin"} <= \
        set(os.listdir(out))
    rec = read_colmap(out)
    rig = model.rig
    C = len(rig)
    # cameras: model, size, params with +0.5 on the principal point only
    assert rec.num_cameras() == C
    for c, rc in enumerate(rig.cameras):
        cam = rec.cameras[c + 1]
        assert cam.model_name == rc.camera.model_name
        assert (cam.width, cam.height) == (rc.camera.width, rc.camera.height)
        expect = np.array(rc.camera.params, float)
        expect[2:4] += 0.5
        np.testing.assert_allclose(cam.params, expect, rtol=0, atol=1e-12)
    # one rig, reference sensor = camera 0, sensor_from_rig = cam_c_from_cam0
    assert rec.num_rigs() == 1
    prig = rec.rigs[1]
    assert prig.ref_sensor_id.id == 1
    cam0_from_rig = rig.cameras[0].cam_from_rig
    for c in range(1, C):
        s = from_colmap_rigid(prig.sensor_from_rig(pycolmap.sensor_t(
            type=pycolmap.SensorType.CAMERA, id=c + 1)))
        expect = rig.cameras[c].cam_from_rig @ cam0_from_rig.inverse()
        np.testing.assert_allclose(s.matrix(), expect.matrix(), atol=1e-12)
    # frames: every registered frame set (export default), poses in COLMAP's rig frame
    reg = np.flatnonzero(model.registered)
    assert rec.num_frames() == len(reg) == report["frames_handed_over"]
    assert rec.num_images() == len(reg) * C
    for f in reg:
        fr = rec.frames[int(f) + 1]
        got = cam0_from_rig.inverse() @ from_colmap_rigid(fr.rig_from_world)
        np.testing.assert_allclose(got.matrix(), model.rig_from_world(f).matrix(), atol=1e-9)
        # image poses = cam_from_rig @ rig_from_world
        for c in range(C):
            im = rec.images[int(f) * C + c + 1]
            assert im.name == f"{rig.names[c]}/{model.frame_names[f]}.png"
            want = rig.cameras[c].cam_from_rig @ model.rig_from_world(f)
            np.testing.assert_allclose(from_colmap_rigid(im.cam_from_world()).matrix(),
                                       want.matrix(), atol=1e-9)
    # points and observations
    assert rec.num_points3D() == report["points_handed_over"]
    assert rec.compute_num_observations() == report["observations_used_total"]
    # text format holds the same
    out_txt = tmp_path / "colmap_txt"
    write_colmap(model, out_txt, text=True)
    assert (out_txt / "rigs.txt").is_file() and (out_txt / "frames.txt").is_file()
    rec_t = read_colmap(out_txt)
    assert (rec_t.num_frames(), rec_t.num_images(), rec_t.num_points3D(),
            rec_t.compute_num_observations()) == (rec.num_frames(), rec.num_images(),
                                                   rec.num_points3D(),
                                                   rec.compute_num_observations())
    np.testing.assert_allclose(rec_t.cameras[2].params, rec.cameras[2].params, atol=1e-9)


def test_pixel_convention_plus_half_pinned(model):
    """COLMAP's projection of a handed-over point equals mvba's pixel + 0.5, and the written
    keypoint equals the measured pixel + 0.5: without the shift the residual would be 0.5 px."""
    ho = to_colmap(model)
    rec = ho.reconstruction
    used = np.flatnonzero(ho.obs_used)[:200]
    rig = model.rig
    diffs, kp_diffs = [], []
    for o in used:
        f, c, p = model.obs_frame[o], model.obs_camera[o], model.obs_point[o]
        im = rec.images[int(ho.obs_image_id[o])]
        kp = im.points2D[int(ho.obs_point2D_idx[o])]
        kp_diffs.append(np.asarray(kp.xy) - model.obs_pixel[o])
        assert kp.point3D_id == p + 1
        xyz = rec.points3D[int(p) + 1].xyz
        pix_colmap = im.project_point(xyz)
        X = model.points[p]
        Xc = (rig.cameras[c].cam_from_rig @ model.rig_from_world(f)).apply(xyz)
        pix_mvba, ok = rig.cameras[c].camera.project(Xc)
        if X[3] > 1e-9 and pix_colmap is not None:
            diffs.append(np.asarray(pix_colmap) - pix_mvba)
    np.testing.assert_allclose(kp_diffs, 0.5, atol=1e-9)
    assert len(diffs) > 100
    np.testing.assert_allclose(diffs, 0.5, atol=1e-6)


def test_identity_round_trip_keeps_model(model):
    ho = to_colmap(model)
    back = read_back(model, ho)
    np.testing.assert_allclose(back.rig_from_world_R[ho.frames], model.rig_from_world_R[ho.frames],
                               atol=1e-12)
    np.testing.assert_allclose(back.rig_from_world_t[ho.frames], model.rig_from_world_t[ho.frames],
                               atol=1e-9)
    for a, b in zip(back.rig.cameras, model.rig.cameras):
        np.testing.assert_allclose(a.camera.params, b.camera.params, atol=1e-12)
        np.testing.assert_allclose(a.cam_from_rig.matrix(), b.cam_from_rig.matrix(), atol=1e-12)
    # points at infinity stay at infinity with the same direction, finite points unchanged
    inf = model.at_infinity()
    assert inf.sum() > 10
    np.testing.assert_array_equal(back.at_infinity(), inf)
    np.testing.assert_allclose(back.points[ho.points], model.points[ho.points], atol=1e-9)


def test_far_points_on_the_stated_sphere(model):
    """Points at infinity go onto the sphere; finite points beyond far_point_distance are flagged
    far (held by the batch) but stay where they are (on the sphere they would be held at the
    wrong distance: a bias of the hand-over)."""
    ho = to_colmap(model, HandoverOptions(far_point_radius=5e4, far_point_distance=20.0))
    rec = ho.reconstruction
    X = model.points
    fin = ~model.at_infinity()
    dist = np.full(len(X), np.inf)
    dist[fin] = np.linalg.norm(X[fin, :3] / X[fin, 3:] - ho.centre, axis=1)
    expect_far = (~fin) | (dist > 20.0)
    np.testing.assert_array_equal(ho.far, expect_far)
    assert 0 < (fin & expect_far).sum() < fin.sum()   # some finite points beyond 20 m
    for p in ho.points:
        xyz = rec.points3D[int(p) + 1].xyz
        r = np.linalg.norm(xyz - ho.centre)
        if not fin[p]:
            assert r == pytest.approx(5e4, rel=1e-9)
            np.testing.assert_allclose((xyz - ho.centre) / r, X[p, :3] / np.linalg.norm(X[p, :3]),
                                       atol=1e-9)
        else:
            np.testing.assert_allclose(xyz, X[p, :3] / X[p, 3], atol=1e-9)
    assert ho.report()["far_points_held"] == int(expect_far[ho.points].sum())
    assert ho.report()["points_at_infinity_handed_over_finite"] == 0   # off for exports
    back = read_back(model, ho)
    np.testing.assert_allclose(back.points[ho.points], model.points[ho.points], atol=1e-9)


def test_points_at_infinity_with_parallax_handed_over_finite(model):
    """triangulate_at_infinity: a point at infinity whose rays meet in front of the cameras is
    handed over as a free point at the triangulation; true points at infinity stay far."""
    fin = np.flatnonzero(~model.at_infinity())
    Y = model.points[fin, :3] / model.points[fin, 3:]
    centre = model.world_from_rig_positions()[model.keyframes].mean(axis=0)
    near = fin[np.linalg.norm(Y - centre, axis=1) < 30][:25]
    X = model.points.copy()
    u = X[near, :3] / X[near, 3:] - centre
    X[near] = np.c_[u / np.linalg.norm(u, axis=1, keepdims=True), np.zeros(len(near))]
    m = replace(model, points=X)
    ho = to_colmap(m, HandoverOptions(triangulate_at_infinity=True))
    got = np.flatnonzero(ho.triangulated)
    assert set(got.tolist()) >= set(near[np.isin(near, ho.points)].tolist())
    assert len(got) <= len(near) + 0.5 * model.at_infinity().sum()   # noisy true ones: some
    assert not ho.far[near].any()
    for p in near[np.isin(near, ho.points)]:
        xyz = ho.reconstruction.points3D[int(p) + 1].xyz
        true = model.points[p, :3] / model.points[p, 3]
        assert np.linalg.norm(xyz - true) < 0.1 * np.linalg.norm(true - centre)
    back = read_back(m, ho)
    assert np.all(back.points[got, 3] > 0)            # read back as finite points


def _angle_pixel(cam, deg, azimuth=0.4):
    a = np.radians(deg)
    ray = np.array([np.sin(a) * np.cos(azimuth), np.sin(a) * np.sin(azimuth), np.cos(a)])
    pix, ok = cam.project(ray)
    assert ok
    return pix


def test_left_out_observations_counted_per_camera_and_reason(model):
    m = replace(model, obs_pixel=model.obs_pixel.copy(), obs_frame=model.obs_frame.copy())
    ho0 = to_colmap(m)
    base = {r: list(v) for r, v in ho0.left_out.items()}
    used0 = np.flatnonzero(ho0.obs_used)
    # pick used observations of camera 1 and camera 2 and break them in known ways
    cam1 = used0[m.obs_camera[used0] == 1]
    cam2 = used0[m.obs_camera[used0] == 2]
    m.obs_pixel[cam1[0]] = np.nan                                          # pixel_not_finite
    m.obs_pixel[cam1[1]] = _angle_pixel(m.rig.cameras[1].camera, 91.0)     # beyond 88 deg
    m.obs_pixel[cam2[2]] = _angle_pixel(m.rig.cameras[2].camera, 89.0)     # beyond 88 deg
    nonkf = np.setdiff1d(np.arange(m.num_frames), m.keyframes)[0]
    m.obs_frame[cam2[3]] = nonkf                                           # not handed over
    # a duplicate: append a copy of a used observation of camera 1
    d = cam1[5]
    m = replace(m, obs_frame=np.r_[m.obs_frame, m.obs_frame[d]],
                obs_camera=np.r_[m.obs_camera, m.obs_camera[d]],
                obs_point=np.r_[m.obs_point, m.obs_point[d]],
                obs_pixel=np.r_[m.obs_pixel, m.obs_pixel[d:d + 1]])
    ho = to_colmap(m)
    got = ho.left_out
    exp = {r: list(v) for r, v in base.items()}
    exp["pixel_not_finite"][1] += 1
    exp["ray_beyond_colmap_limit"][1] += 1
    exp["ray_beyond_colmap_limit"][2] += 1
    exp["frame_not_handed_over"][2] += 1
    exp["duplicate_in_image"][1] += 1
    # the broken observations may shorten a track below 2: account for those exactly
    for r in LEFT_OUT_REASONS:
        if r != "track_too_short":
            assert got[r] == exp[r], r
    total = len(m.obs_frame)
    assert int(ho.obs_used.sum()) + sum(sum(v) for v in got.values()) == total
    assert sum(ho.used_per_camera) == int(ho.obs_used.sum())
    assert ho.reconstruction.compute_num_observations() == int(ho.obs_used.sum())
    # the real model of a 185 deg lens loses its > 88 deg ring: counted, not zero
    assert sum(base["ray_beyond_colmap_limit"]) > 0
    rep = ho.report()
    assert rep["observations_left_out"]["ray_beyond_colmap_limit"]["cam1"] == \
        exp["ray_beyond_colmap_limit"][1]


def test_track_too_short_and_keyframes_only(model):
    ho = to_colmap(model, HandoverOptions(min_track_length=5))
    assert sum(ho.left_out["track_too_short"]) > 0
    cnt = np.bincount(model.obs_point[ho.obs_used], minlength=len(model.points))
    assert cnt[ho.points].min() >= 5
    # keyframes only: observations are on keyframes in this model, so none is lost here
    assert sum(ho.left_out["frame_not_handed_over"]) == 0
    np.testing.assert_array_equal(ho.frames, model.keyframes)


def test_bad_input_messages(model, tmp_path):
    empty = replace(model, rig_from_world_t=np.full_like(model.rig_from_world_t, np.nan))
    with pytest.raises(InputError, match="no registered frame set"):
        to_colmap(empty)
    with pytest.raises(InputError, match="not a folder"):
        read_colmap(tmp_path / "nope")
    (tmp_path / "junk").mkdir()
    with pytest.raises(InputError, match="no cameras/images"):
        read_colmap(tmp_path / "junk")
    write_colmap(model, tmp_path / "c")
    with pytest.raises(OutputError, match="already exists"):
        write_colmap(model, tmp_path / "c")
    write_colmap(model, tmp_path / "c", overwrite=True)


def test_native_output_is_captured(capfd):
    with native_output_captured() as captured:
        os.write(1, b"native stdout line\n")
        os.write(2, b"native stderr line\n")
    out, err = capfd.readouterr()
    assert "native" not in out and "native" not in err
    assert "native stdout line" in captured[0] and "native stderr line" in captured[0]


def test_batch_handover_wide_rays_and_shifted_world_round_trip(model):
    """The batch's hand-over (`wide_rays: separate`, `world_origin: centre`): every observation
    is used -- tracked, or wide (beyond 88 deg, for mvba's camera model) -- or counted; no
    point keeps a single track element; the reconstruction's world is shifted by the centre of
    the rig positions, and reading back restores mvba's world exactly."""
    opt = HandoverOptions(wide_rays="separate", world_origin="centre", far_point_radius=1e12)
    ho = to_colmap(model, opt)
    rec = ho.reconstruction
    left = sum(sum(v) for v in ho.left_out.values())
    assert int(ho.obs_used.sum()) + left == len(model.obs_frame)
    assert ho.obs_wide.sum() > 0 and not np.any(ho.obs_wide & ~ho.obs_used)
    assert ho.report()["observations_used_beyond_90deg"] > 0
    tracked = sum(im.num_points3D for im in rec.images.values())
    assert tracked == int((ho.obs_used & ~ho.obs_wide).sum())
    assert all(p.track.length() != 1 for p in rec.points3D.values())
    # the old export hand-over leaves the same observations out instead (counted)
    old = to_colmap(model)
    assert old.left_out["ray_beyond_colmap_limit"] != [0] * len(model.rig)
    assert np.linalg.norm(ho.origin) > 0.1
    np.testing.assert_allclose(ho.origin, ho.centre)
    f = int(ho.frames[1])
    Rc = np.asarray(rec.frames[f + 1].rig_from_world.rotation.matrix())
    t_old = np.asarray(old.reconstruction.frames[f + 1].rig_from_world.translation)
    np.testing.assert_allclose(np.asarray(rec.frames[f + 1].rig_from_world.translation),
                               t_old + Rc @ ho.origin, atol=1e-9)
    back = read_back(model, ho)
    np.testing.assert_allclose(back.rig_from_world_t[ho.frames],
                               model.rig_from_world_t[ho.frames], atol=1e-9)
    inf = model.at_infinity()
    np.testing.assert_array_equal(back.at_infinity(), inf)
    np.testing.assert_allclose(back.points[ho.points], model.points[ho.points], atol=1e-9)
    # points at infinity on the 1e12 m sphere about the origin
    rows = ho.points[inf[ho.points]]
    r = np.linalg.norm([rec.points3D[int(p) + 1].xyz for p in rows], axis=1)
    np.testing.assert_allclose(r, 1e12, rtol=1e-12)


# ---------------------------------------------------------------------------- mvba export
def _export_workspace(model, tmp_path):
    """A workspace like the sample's with one finite point moved 5 km out (a far finite one)."""
    X = model.points.copy()
    fin = np.flatnonzero(~model.at_infinity())
    centre = model.world_from_rig_positions()[model.registered].mean(axis=0)
    r = int(fin[0])
    Y = X[r, :3] / X[r, 3]
    Xn = np.r_[centre + 5.0e3 * (Y - centre) / np.linalg.norm(Y - centre), 1.0]
    X[r] = Xn / np.linalg.norm(Xn)
    m = replace(model, points=X)
    ws = tmp_path / "ws"
    m.save(ws)
    return m, ws, r, centre


def _mvba_mean_error(model, rec) -> tuple[float, dict]:
    """COLMAP's mean reprojection error (mean over points of each point's mean pixel error),
    recomputed with mvba's camera models and model poses from the written keypoints."""
    C = len(model.rig)
    per_point = {}
    for pid in rec.point3D_ids():
        pt = rec.points3D[pid]
        errs = []
        for el in pt.track.elements:
            f, c = divmod(el.image_id - 1, C)
            kp = np.asarray(rec.images[el.image_id].points2D[el.point2D_idx].xy) - 0.5
            X_cam = (model.rig.cameras[c].cam_from_rig @ model.rig_from_world(f)).apply(
                np.asarray(pt.xyz)[None])
            px, _ = model.rig.cameras[c].camera.project(X_cam)
            errs.append(np.linalg.norm(px[0] - kp))
        per_point[int(pid)] = float(np.mean(errs))
    return float(np.mean(list(per_point.values()))), per_point


@pytest.mark.parametrize("fmt", ["colmap", "colmap-text"])
def test_export_is_truthful_in_pycolmap(model, tmp_path, fmt):
    """Issue 16 item 6: errors filled (pycolmap's mean = mvba's), no unflagged far point,
    points.ply's colours, far points and points at infinity in the sidecar, counts stated."""
    import json

    from mvba.compare import ExportConfig, export
    from mvba.io.colmap import FAR_POINTS_SIDECAR
    from mvba.io.ply import point_cloud_arrays, read_ply, write_ply

    m, ws, r_far, centre = _export_workspace(model, tmp_path)
    ply = tmp_path / "points.ply"
    write_ply(m, ply)
    _, ply_col, _ = read_ply(ply)
    rows = point_cloud_arrays(m)[3]
    ply_colour = {int(p) + 1: np.asarray(ply_col[k]) for k, p in enumerate(rows)}
    n_inf = int(m.at_infinity().sum())
    bound = 1.0e3
    for mode in ("leave_out", "sphere"):
        out = tmp_path / f"{fmt}_{mode}"
        _, info = export(ExportConfig(far_points=mode, far_point_radius=2.0e4,
                                      far_point_distance=bound), ws, fmt, out)
        rec = read_colmap(out)
        side = json.loads((out / FAR_POINTS_SIDECAR).read_text())
        flagged = {p["point3D_id"] for p in side["points"]}
        kinds = {p["point3D_id"]: p["kind"] for p in side["points"]}
        assert kinds[r_far + 1] == "far_finite" and abs(
            next(p for p in side["points"] if p["point3D_id"] == r_far + 1)["distance_m"]
            - 5.0e3) < 1e-6
        assert sum(k == "at_infinity" for k in kinds.values()) == n_inf > 0
        assert info["far_points_at_infinity"] == n_inf and info["far_points_finite"] == 1
        # errors: every point has one; pycolmap's mean = mvba's own within 1e-6 px
        errors = {int(p): rec.points3D[p].error for p in rec.point3D_ids()}
        assert min(errors.values()) >= 0.0
        mean_mvba, per_point = _mvba_mean_error(m, rec)
        assert 0.1 < mean_mvba < 100.0
        assert abs(rec.compute_mean_reprojection_error() - mean_mvba) < 1e-6
        assert abs(info["mean_reprojection_error_px"] - mean_mvba) < 1e-6
        assert max(abs(errors[p] - e) for p, e in per_point.items()) < 1e-6
        # no point beyond the bound unless flagged; flagged ones on the chosen sphere
        dist = {int(p): np.linalg.norm(rec.points3D[p].xyz - centre) for p in rec.point3D_ids()}
        beyond = {p for p, d in dist.items() if d > bound}
        if mode == "leave_out":
            assert not beyond and not (flagged & set(dist)) and side["in_colmap_model"] is False
            assert info["far_points_left_out"] == len(flagged) == n_inf + 1
            assert rec.num_points3D() == info["points_written"] == \
                info["points_handed_over"] - len(flagged)
        else:
            assert beyond == flagged and len(flagged) == n_inf + 1
            np.testing.assert_allclose([dist[p] for p in flagged], 2.0e4, rtol=1e-9)
            assert info["far_points_on_sphere"] == len(flagged)
        # colours: non-zero and those of points.ply
        for p in rec.point3D_ids():
            col = np.asarray(rec.points3D[p].color)
            assert col.min() > 0
            np.testing.assert_array_equal(col, ply_colour[int(p)])
        # keyframe-only observations said plainly, counted
        assert info["observations_written"] == rec.compute_num_observations()
        no_kp = sum(im.num_points2D() == 0 for im in rec.images.values())
        non_kf = len(set(np.flatnonzero(m.registered)) - set(m.keyframes.tolist()))
        assert info["images_without_keypoints"] == no_kp == non_kf * len(m.rig) > 0
        assert info["frames_without_observations"] == non_kf
        assert "keyframes only" in info["observations_note"]


def test_export_colours_points_from_the_images(model, tmp_path):
    """Issue 16 item 6: with the sequence's images, each point3D's colour is the median of the
    image pixels under its observations (a per-point loop as reference); points no image
    colours keep points.ply's."""
    import cv2

    from mvba.compare import ExportConfig, export

    m, ws, _, _ = _export_workspace(model, tmp_path)
    rng = np.random.default_rng(5)
    seq = tmp_path / "seq"
    imgs = {}
    for c, rc in enumerate(m.rig.cameras):
        (seq / rc.name).mkdir(parents=True)
        for f, name in enumerate(m.frame_names):
            img = rng.integers(1, 256, (rc.camera.height, rc.camera.width, 3), dtype=np.uint8)
            cv2.imwrite(str(seq / rc.name / f"{name}.png"), img[:, :, ::-1])     # RGB on disk
            imgs[f, c] = img
    out = tmp_path / "colmap"
    _, info = export(ExportConfig(images=str(seq)), ws, "colmap", out)
    assert info["colours"].startswith(f"from the images in {seq}")
    rec = read_colmap(out)
    checked, colour = 0, {}
    for pid in rec.point3D_ids():
        sel = np.flatnonzero(m.obs_point == int(pid) - 1)
        vals = []
        for o in sel:
            x, y = np.rint(m.obs_pixel[o]).astype(int)
            img = imgs[int(m.obs_frame[o]), int(m.obs_camera[o])]
            if 0 <= x < img.shape[1] and 0 <= y < img.shape[0]:
                vals.append(img[y, x])
        if vals:
            want = np.rint(np.median(np.array(vals, float), axis=0)).astype(np.uint8)
            np.testing.assert_array_equal(np.asarray(rec.points3D[pid].color), want)
            colour[int(pid) - 1] = want
            checked += 1
    assert checked == rec.num_points3D() > 100
    # `mvba export --format ply` with the images: the same colours off the far sphere
    from mvba.io.ply import FAR_COLOUR, point_cloud_arrays, read_ply

    _, info = export(ExportConfig(images=str(seq)), ws, "ply", tmp_path / "p.ply")
    _, col, far = read_ply(tmp_path / "p.ply")
    rows = point_cloud_arrays(m)[3]
    assert info["coloured_from_images"] == int((far == 0).sum()) > 100
    for k, r in enumerate(rows.tolist()):
        if far[k]:
            np.testing.assert_array_equal(col[k], FAR_COLOUR)
        elif r in colour:
            np.testing.assert_array_equal(col[k], colour[r])


def test_export_colours_fall_back_when_the_images_cannot_be_read(model, tmp_path):
    """A sequence that cannot be opened (here: no camera folders) does not fail the export:
    the points keep points.ply's colours and the summary says why not from the images."""
    from mvba.compare import ExportConfig, export
    from mvba.io.ply import point_cloud_arrays

    m, ws, _, _ = _export_workspace(model, tmp_path)
    (tmp_path / "empty").mkdir()
    _, info = export(ExportConfig(images=str(tmp_path / "empty")), ws, "colmap",
                     tmp_path / "colmap")
    assert "not from the images" in info["colours"] and "cam0" in info["colours"]
    rec = read_colmap(tmp_path / "colmap")
    _, col, _, rows = point_cloud_arrays(m)
    by_row = dict(zip(rows.tolist(), col))
    for pid in rec.point3D_ids():
        np.testing.assert_array_equal(np.asarray(rec.points3D[pid].color), by_row[int(pid) - 1])
