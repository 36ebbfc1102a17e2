"""Boards people own: chessboards that look the same turned by 180 degrees (8x6) for rigs, with
corner labels made consistent from geometry (mvba.calibration.symmetric)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mvba.calibration import CalibrationConfig
from mvba.calibration.pipeline import calibrate_detections
from mvba.calibration.symmetric import flipped_ids, half_turn
from mvba.calibration.synthetic import four_camera_rig, simulate_observations, stereo_rig
from mvba.calibration.target import target_from_dict
from mvba.errors import ConfigError, EstimationError

BOARD_8x6 = {"type": "chessboard", "inner_corners": [8, 6], "square_size": 0.1}
BOARD_9x6 = {"type": "chessboard", "inner_corners": [9, 6], "square_size": 0.1}


def _turn_labels(det, target, fraction: float, seed: int):
    """Each view's labels turned by 180 degrees with probability `fraction` (what a detector
    does on a symmetric board); returns the set of turned views."""
    rng = np.random.default_rng(seed)
    cid = det.corner_id.copy()
    turned = set()
    for c, f in sorted(set(zip(det.camera.tolist(), det.frame.tolist()))):
        if rng.random() < fraction:
            m = (det.camera == c) & (det.frame == f)
            cid[m] = flipped_ids(target, cid[m])
            turned.add((c, f))
    det.corner_id = cid
    return turned


def _errors(res, syn) -> list[dict]:
    out = []
    for c, cam in enumerate(syn.cameras):
        dR = res.state.cam_R[c] @ syn.cam_from_rig_R[c].T
        out.append({"focal_pct": float(100 * np.abs(res.state.cameras[c].params[:2]
                                                    / cam.params[:2] - 1).max()),
                    "rot_deg": float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2,
                                                                  -1, 1)))),
                    "t_mm": float(1000 * np.linalg.norm(res.state.cam_t[c]
                                                        - syn.cam_from_rig_t[c]))})
    return out


def test_half_turn_maps_corner_k_to_its_opposite():
    tg = target_from_dict(BOARD_8x6)
    R, t = half_turn(tg)
    obj = tg.object_points()
    np.testing.assert_allclose(obj @ R.T + t, obj[flipped_ids(tg, np.arange(tg.num_corners))],
                               atol=1e-12)
    assert not tg.orientation_unique and target_from_dict(BOARD_9x6).orientation_unique


@pytest.mark.parametrize("rig", ["stereo", "four"])
def test_noise_free_symmetric_board_with_random_labels_is_exact(rig):
    tg = target_from_dict(BOARD_8x6)
    cams, R, t = stereo_rig() if rig == "stereo" else four_camera_rig()
    syn = simulate_observations(tg, cams, R, t, num_frames=30, pixel_sigma=0.0, seed=3)
    turned = _turn_labels(syn.detections, tg, 0.5, seed=1)
    assert len(turned) > 5
    res = calibrate_detections(syn.detections, tg, CalibrationConfig())
    for e in _errors(res, syn):
        assert e["focal_pct"] < 1e-8 and e["rot_deg"] < 1e-7 and e["t_mm"] < 1e-6, e
    assert np.sqrt(np.mean(np.sum(res.pixel_residual ** 2, 1))) < 1e-7
    assert not res.rejected
    info = res.initial["half_turns"]
    assert all(p["consistent_frames"] == p["shared_frames"] for p in info["pairs"])


@pytest.mark.parametrize("rig", ["stereo", pytest.param("four", marks=pytest.mark.slow)])
def test_noisy_symmetric_board_is_as_accurate_as_the_9x6_board(rig):
    """Same rig, views and noise: 8x6 with random labels vs 9x6 (48 vs 54 corners a view)."""
    sigma = 0.3
    errs = {}
    for name, board in (("9x6", BOARD_9x6), ("8x6", BOARD_8x6)):
        tg = target_from_dict(board)
        cams, R, t = stereo_rig() if rig == "stereo" else four_camera_rig()
        syn = simulate_observations(tg, cams, R, t, num_frames=30, pixel_sigma=sigma, seed=3)
        if name == "8x6":
            _turn_labels(syn.detections, tg, 0.5, seed=2)
        res = calibrate_detections(syn.detections, tg, CalibrationConfig(loss="none"))
        rms = np.sqrt(np.mean(np.sum(res.pixel_residual ** 2, 1)))
        assert 0.9 * sigma * math.sqrt(2) < rms < 1.1 * sigma * math.sqrt(2), name
        assert not res.rejected, name
        errs[name] = _errors(res, syn)
    for e8, e9 in zip(errs["8x6"], errs["9x6"]):
        # tied to the truth (two-sided where the 9x6 errors are not ~0) and to the 9x6 board
        assert e8["focal_pct"] < max(2.5 * e9["focal_pct"], 0.1), (e8, e9)
        assert e8["rot_deg"] < max(2.5 * e9["rot_deg"], 0.05), (e8, e9)
        assert e8["t_mm"] < max(2.5 * e9["t_mm"], 1.0), (e8, e9)


def _final_labels_vs_truth(res, det_truth) -> dict:
    """(camera, frame) -> True where a used view's final corner ids are the truth's, False
    where they are turned by 180 degrees (from the unturned detections `det_truth`: the pixels
    are not changed by the calibration, so each observation is found by its pixel)."""
    truth_id = {(int(c), int(f), p.tobytes()): int(k) for c, f, k, p in
                zip(det_truth.camera, det_truth.frame, det_truth.corner_id, det_truth.pixel)}
    verdict: dict = {}
    for c, f, k, p in zip(res.obs.camera, res.obs_frame, res.obs_corner, res.obs.pixel):
        verdict.setdefault((int(c), int(f)), set()).add(truth_id[(int(c), int(f),
                                                                  p.tobytes())] == int(k))
    assert all(len(v) == 1 for v in verdict.values()), "a view is partly turned"
    return {key: v.pop() for key, v in verdict.items()}


@pytest.mark.parametrize("rig", ["stereo", "four"])
def test_symmetric_board_labels_agree_with_the_truth_in_every_frame(rig):
    """Every view's labels turned at random (p = 0.5): after the calibration, in every frame
    all cameras' labels are the truth's or all are turned (the rig_from_board of a frame is
    free, so only agreement matters), checked view by view against the true ids; the views
    relabelled are exactly those whose turn differed from the frame's first camera's."""
    from copy import deepcopy

    tg = target_from_dict(BOARD_8x6)
    cams, R, t = stereo_rig() if rig == "stereo" else four_camera_rig()
    syn = simulate_observations(tg, cams, R, t, num_frames=30, pixel_sigma=0.2, seed=6)
    det_truth = deepcopy(syn.detections)
    turned = _turn_labels(syn.detections, tg, 0.5, seed=4)
    cams_of: dict = {}
    for c, f in set(zip(det_truth.camera.tolist(), det_truth.frame.tolist())):
        cams_of.setdefault(f, []).append(c)
    shared = {f: sorted(cs) for f, cs in cams_of.items() if len(cs) > 1}
    mixed = [f for f, cs in shared.items() if len({(c, f) in turned for c in cs}) > 1]
    assert len(mixed) >= 5, "the turned labels must disagree between cameras in many frames"
    res = calibrate_detections(syn.detections, tg, CalibrationConfig())
    same = _final_labels_vs_truth(res, det_truth)
    assert len(same) == len(set(zip(det_truth.camera.tolist(), det_truth.frame.tolist())))
    for f, cs in shared.items():
        assert len({same[(c, f)] for c in cs}) == 1, (f, {c: same[(c, f)] for c in cs})
    # each shared frame's views are relabelled to agree with the first camera's labels
    expect = sum(((c, f) in turned) != ((cs[0], f) in turned)
                 for f, cs in shared.items() for c in cs[1:])
    assert res.initial["half_turns"]["views_relabelled"] == expect
    # the same rig as from the true labels (the same minimum: labels differ by whole frames)
    ref = calibrate_detections(det_truth, tg, CalibrationConfig())
    for a, b in zip(res.state.cameras, ref.state.cameras):
        np.testing.assert_allclose(a.params, b.params, rtol=1e-7)
    np.testing.assert_allclose(res.state.cam_R, ref.state.cam_R, atol=1e-9)
    np.testing.assert_allclose(res.state.cam_t, ref.state.cam_t, atol=1e-9)
    for cam, true_cam, rc in zip(res.state.cameras, syn.cameras, res.rig.cameras):
        z = np.abs(cam.params[:4] - true_cam.params[:4]) / rc.sigma.params[:4]
        assert np.all(z < 4.5), z                  # f, c within their own sigma of the truth


def test_one_shared_frame_cannot_resolve_the_labels():
    tg = target_from_dict(BOARD_8x6)
    cams, R, t = stereo_rig()
    syn = simulate_observations(tg, cams, R, t, num_frames=12, pixel_sigma=0.1, seed=4)
    det = syn.detections
    both = [f for f in range(12) if det.found[0, f] and det.found[1, f]]
    assert len(both) >= 2
    drop = np.isin(det.frame, both[1:]) & (det.camera == 1)      # keep one shared frame
    det = det.select(~drop)
    with pytest.raises(EstimationError, match="only one frame"):
        calibrate_detections(det, tg, CalibrationConfig())


def test_square_symmetric_board_is_still_refused_for_rigs():
    tg = target_from_dict({"type": "chessboard", "inner_corners": [7, 7], "square_size": 0.1})
    cams, R, t = stereo_rig()
    syn = simulate_observations(tg, cams, R, t, num_frames=8, pixel_sigma=0.1, seed=5)
    with pytest.raises(ConfigError, match="90 degrees"):
        calibrate_detections(syn.detections, tg, CalibrationConfig())


def _render_and_calibrate(tmp_path, target: str, frames: int) -> dict:
    from mvba.calibration.stage import calibrate
    from mvba.config import override
    from mvba.rig import Rig
    from mvba.synthetic.stage import load_simulate_config, simulate

    from tests._cli import REPO

    out = tmp_path / target
    cfg = override(load_simulate_config("calib_chessboard"),
                   {"frames": frames, "rig.preset": "stereo2", "calibration.target": target})
    simulate(cfg, out)
    calibrate(CalibrationConfig(), out, REPO / "configs" / "targets" / f"{target}.yaml",
              tmp_path / f"{target}_cal" / "rig.yaml")
    truth, est = Rig.load(out / "rig.yaml"), Rig.load(tmp_path / f"{target}_cal" / "rig.yaml")
    rep = json.loads((tmp_path / f"{target}_cal" / "calibration_report.json").read_text())
    rel_t = truth.cameras[1].cam_from_rig @ truth.cameras[0].cam_from_rig.inverse()
    rel_e = est.cameras[1].cam_from_rig @ est.cameras[0].cam_from_rig.inverse()
    return {"focal_pct": max(100 * abs(e.camera.params[0] / t.camera.params[0] - 1)
                             for e, t in zip(est.cameras, truth.cameras)),
            "pp_px": max(float(np.abs(e.camera.params[2:4] - t.camera.params[2:4]).max())
                         for e, t in zip(est.cameras, truth.cameras)),
            "rot_deg": math.degrees(rel_t.angle_to(rel_e)),
            "t_mm": 1000 * rel_t.distance_to(rel_e),
            "rms_px": rep["summary"]["rms_px"], "views": rep["summary"]["views_used"],
            "rejected": rep["summary"]["rejected_views"], "detection": rep["detection"]}


@pytest.mark.slow
def test_rendered_8x6_and_aprilgrid_calibrate_the_stereo_rig_like_the_9x6(tmp_path):
    """`mvba simulate` renders 16 stereo views with each board; all three calibrate the rig to
    the same windows around the truth (measured: docs/calibration.md "Boards"). The
    AprilGrid's tags too small to decode (most of them: 2,027 of its 4,608 corners decode) are
    found from geometry (`_predicted_tags`)."""
    r9 = _render_and_calibrate(tmp_path, "chessboard", 16)
    for name in ("chessboard_8x6", "aprilgrid_6x6"):
        r = _render_and_calibrate(tmp_path, name, 16)
        for x in (r9, r):
            assert x["focal_pct"] < 0.15 and x["pp_px"] < 0.3, (name, x)
            assert x["rot_deg"] < 0.05 and x["t_mm"] < 0.5, (name, x)
            assert x["views"] >= 30 and x["rejected"] == 0, (name, x)
        assert r["rms_px"] < 1.5 * r9["rms_px"], (name, r, r9)
    det = r["detection"]
    assert 2000 < det["predicted_tag_corners"] < det["corners"] <= 4608, det
    assert det["corners"] > 0.9 * 4608 and det["views"] == 32, det
    assert r["rot_deg"] < 0.02 and r["focal_pct"] < 0.06, r          # seed 1: 0.0040, 0.025


# ----------------------------------------------------------------------- AprilGrid
KALIBR_APRILGRID = {"target_type": "aprilgrid", "tagCols": 6, "tagRows": 6, "tagSize": 0.088,
                    "tagSpacing": 0.3}


def test_kalibr_aprilgrid_description_and_layout():
    tg = target_from_dict(KALIBR_APRILGRID, "aprilgrid.yaml")
    assert tg.type == "aprilgrid" and tg.num_corners == 144 and tg.num_markers == 36
    assert tg.orientation_unique and tg.dictionary == "DICT_APRILTAG_36h11"
    obj = tg.object_points()
    s, pitch = 0.088, 0.088 * 1.3
    # tag 0 is the bottom-left tag of the print (Kalibr's numbering), y points down
    np.testing.assert_allclose(obj[0:4, :2], [[0, 5 * pitch], [s, 5 * pitch],
                                               [s, 5 * pitch + s], [0, 5 * pitch + s]])
    np.testing.assert_allclose(obj[4 * 7, :2], [pitch, 4 * pitch])    # tag 7: column 1, row 1
    assert obj[:, 0].max() == pytest.approx(5 * pitch + s)
    with pytest.raises(ConfigError, match="tagSpacing"):
        target_from_dict({**KALIBR_APRILGRID, "tagSpacing": 0}, "a.yaml")
    with pytest.raises(ConfigError, match="unknown key 'tagsize'"):
        target_from_dict({**KALIBR_APRILGRID, "tagsize": 1}, "a.yaml")
    with pytest.raises(ConfigError, match="checkerboard"):
        target_from_dict({"target_type": "checkerboard"}, "a.yaml")


def test_rendered_aprilgrid_texture_detects_at_its_object_points():
    """The board texture `mvba simulate` renders, seen frontally: every tag is decoded and its
    corners land on the target's object points (ids 4 k + m, tag 0 at the bottom left)."""
    from mvba.calibration.detect import detect_aprilgrid
    from mvba.synthetic.boards import make_board

    board = make_board(dict(KALIBR_APRILGRID, px_per_square=80))
    tg = target_from_dict(KALIBR_APRILGRID)
    ids, px, _ = detect_aprilgrid(board.image, tg, subpix=5, upscale=1)
    assert len(ids) == 144
    xy = np.c_[board.x0, board.y0] + (px + 0.5) * board.texel      # texel centres at i + 0.5
    err = np.linalg.norm(xy - tg.object_points()[ids, :2], axis=1) / board.texel
    assert np.median(err) < 0.1 and err.max() < 0.6, err.max()


def test_aprilgrid_observations_calibrate_a_rig():
    """Partial AprilGrid views (corners identified one by one) through the rig calibration."""
    tg = target_from_dict(KALIBR_APRILGRID)
    cams, R, t = stereo_rig()
    syn = simulate_observations(tg, cams, R, t, num_frames=20, pixel_sigma=0.0, seed=6,
                                distance=(1.2, 2.5))
    assert (np.bincount(syn.detections.frame) < 2 * 144).any()          # partial views
    res = calibrate_detections(syn.detections, tg, CalibrationConfig())
    for e in _errors(res, syn):
        assert e["focal_pct"] < 1e-8 and e["rot_deg"] < 1e-7 and e["t_mm"] < 1e-6, e


def _warped_aprilgrid(seed: int):
    """The rendered AprilGrid texture seen through a homography at ~20 px per tag, area
    sampled, blurred, grey noise 1.0: (image, true corner pixels (144, 2) by corner id)."""
    import cv2

    from mvba.synthetic.boards import make_board

    board = make_board(dict(KALIBR_APRILGRID, px_per_square=80))
    tg = target_from_dict(KALIBR_APRILGRID)
    tex = (tg.object_points()[:, :2] - [board.x0, board.y0]) / board.texel - 0.5   # texel px
    rng = np.random.default_rng(seed)
    h, w = board.image.shape
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    dst = np.float32([[40, 30], [250, 50], [240, 260], [30, 240]]) + rng.uniform(-8, 8, (4, 2))
    H = cv2.getPerspectiveTransform(src, dst.astype(np.float32))
    big = cv2.warpPerspective(board.image, np.diag([4.0, 4.0, 1.0]) @ H, (1200, 1200),
                              flags=cv2.INTER_AREA, borderValue=255)
    img = cv2.resize(big, (300, 300), interpolation=cv2.INTER_AREA).astype(np.float64)
    img = cv2.GaussianBlur(img, (0, 0), 0.6) + rng.normal(0, 1.0, img.shape)
    p = np.c_[tex, np.ones(len(tex))] @ H.T
    # pixel centres: warped x_big = 4 H(x); resized x = (x_big + 0.5) / 4 - 0.5
    return np.clip(img, 0, 255).astype(np.uint8), p[:, :2] / p[:, 2:] + 0.125 - 0.5


def test_tag_saddles_beat_the_square_window_on_tag_corners():
    """~20 px tags, corners started 0.3 px off: the saddle that leaves out the tag's interior
    (mvba.calibration.aprilgrid) lands closer to the truth than cornerSubPix's window that
    must stay inside the tag's border (measured on rendered sets: docs/calibration.md)."""
    from mvba.calibration.aprilgrid import refine_tag_saddles
    from mvba.calibration.detect import refine_tag_corners

    med = {"window": [], "saddle": []}
    for seed in range(4):
        img, truth = _warped_aprilgrid(seed)
        rng = np.random.default_rng(seed)
        quads = truth.reshape(36, 4, 2) + rng.uniform(-0.3, 0.3, (36, 4, 2))
        edge = np.repeat(np.linalg.norm(quads - np.roll(quads, 1, axis=1), axis=2).mean(1), 4)
        px_w, kept_w = refine_tag_corners(img, quads.reshape(-1, 2), edge, 5)
        q, kept_s = refine_tag_saddles(img, quads)
        assert kept_w.mean() > 0.95 and kept_s.mean() > 0.95
        med["window"].append(np.median(np.linalg.norm(px_w - truth, axis=1)[kept_w]))
        med["saddle"].append(np.median(np.linalg.norm(q.reshape(-1, 2) - truth,
                                                      axis=1)[kept_s.ravel()]))
    window, saddle = np.median(med["window"]), np.median(med["saddle"])
    assert saddle < 0.8 * window and saddle < 0.06, med
