"""Fault scenarios end to end (issue 7, docs/faults.md): rendered by `mvba simulate` from
configs/simulate/fault_*.yaml, then track -> reconstruct (-> compare-batch), each with the outcome
a photogrammetrist expects, asserted with the measured values in mind (windows in docs/faults.md).

The scenario tests are slow (rendered images, every stage), but small enough for CI: uav4 rig at
752 x 480 px, 32-70 frame sets per scenario; one process renders every scenario (textures and ray
caches are shared). The unit tests of the fault machinery at the top are fast.
Metrics: the stage's own report (ATE after SE3 alignment) and, where a datum matters, errors in
the reconstruction's own datum (world = rig frame of the first keyframe, mapped onto the truth by
that keyframe's true pose), which needs no alignment and hides nothing.

Tests marked `xfail(strict=True)` state an expected outcome that another module does not deliver
yet (the reason names the module and the measured value); they turn into failures (XPASS) once it
does, so that the marker gets removed.
"""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from mvba.config import load_config
from mvba.errors import EstimationError, InputError
from mvba.rig import Rig
from mvba.synthetic import SimulateConfig, load_simulate_config, simulate
from mvba.synthetic.faults import corrupt_tracks, perturb_rig
from mvba.tracking import TrackConfig, load_tracks, track
from mvba.tracking.store import FRAME_DARK, FRAME_MISSING, FRAME_OK

GON = 200.0 / math.pi
slow = pytest.mark.slow


# ============================================================================ fast unit tests
def _sim_cfg(extra: dict) -> SimulateConfig:
    base = {"frames": 30, "rig": {"width": 188, "height": 120}}
    base.update(extra)
    return load_config(SimulateConfig, base, source="test.yaml")


@pytest.mark.parametrize("extra, needle", [
    ({"faults": {"dark": [{"camera": "cam2", "start": 3, "level": 1.5}]}},
     "faults.dark.level must be in [0, 1]"),
    ({"faults": {"fog": [{"start": 3, "visibilty_m": 1.0}]}}, "faults.fog[0].visibilty_m"),
    ({"faults": {"blur": {"exposure": 1.5}}}, "faults.blur.exposure must be in [0, 1]"),
    ({"faults": {"drop": [{"start": 3, "cameras": []}]}}, "faults.drop.cameras"),
    ({"trajectory": {"rotate_in_place": [{"start": 5, "frames": 10},
                                         {"start": 12, "frames": 4}]}}, "must not overlap"),
    ({"kind": "calibration", "trajectory": {"type": "static"},
      "faults": {"dark": [{"camera": "cam0"}]}}, "faults apply to sequences"),
])
def test_fault_config_errors(extra, needle):
    from mvba.errors import ConfigError

    with pytest.raises(ConfigError) as e:
        _sim_cfg(extra)
    assert needle in str(e.value) and "test.yaml" in str(e.value)


def test_fault_plan_unknown_camera_and_range():
    from mvba.errors import ConfigError
    from mvba.synthetic.faults import FaultPlan

    names = ["cam0", "cam1"]
    cfg = _sim_cfg({"faults": {"dark": [{"camera": "cam7"}]}})
    with pytest.raises(ConfigError, match="no camera 'cam7'"):
        FaultPlan(cfg.faults, 30, names, 14.0)
    cfg = _sim_cfg({"faults": {"drop": [{"start": 40}]}})
    with pytest.raises(ConfigError, match="beyond the last frame set"):
        FaultPlan(cfg.faults, 30, names, 14.0)
    cfg = _sim_cfg({"faults": {"drop": [{"start": 0, "count": 30}]}})
    with pytest.raises(ConfigError, match="every frame set"):
        FaultPlan(cfg.faults, 30, names, 14.0)


def test_fault_plan_masks():
    from mvba.synthetic.faults import CLEAR_VISIBILITY_M, FaultPlan

    cfg = _sim_cfg({"faults": {
        "dark": [{"camera": "cam1", "start": 5, "count": 5, "level": 0.2}],
        "drop": [{"start": 10, "count": 3}, {"start": 20, "cameras": ["cam0"]}],
        "fog": [{"start": 15, "count": 2, "visibility_m": 0.0, "ramp": 2}],
        "blur": {"exposure": 0.5, "samples": 4, "start": 25}}})
    plan = FaultPlan(cfg.faults, 30, ["cam0", "cam1"], 10.0)
    assert np.flatnonzero(plan.dark_level[:, 1] < 1).tolist() == [5, 6, 7, 8, 9]
    assert np.all(plan.dark_level[5:10, 1] == np.float32(0.2))
    assert np.all(plan.dark_level[:, 0] == 1)
    assert plan.kept.tolist() == [f for f in range(30) if f not in (10, 11, 12)]
    assert np.flatnonzero(plan.missing[:, 0]).tolist() == [10, 11, 12, 20]
    assert np.flatnonzero(plan.missing[:, 1]).tolist() == [10, 11, 12]
    vis = plan.visibility
    assert np.flatnonzero(np.isfinite(vis)).tolist() == [13, 14, 15, 16, 17, 18]
    assert vis[15] == vis[16] == 0.0
    assert vis[14] == vis[17] and vis[13] == vis[18]
    assert 1.0 < vis[14] < vis[13] < CLEAR_VISIBILITY_M
    np.testing.assert_allclose([vis[14], vis[13]], [20000 ** (1 / 3), 20000 ** (2 / 3)])
    assert np.flatnonzero(plan.blurred).tolist() == list(range(25, 30))
    st = plan.sub_times(26)
    np.testing.assert_allclose(st, 2.6 + 0.05 * (np.arange(4) + 0.5) / 4 - 0.025)
    info = plan.truth(["cam0", "cam1"], [])
    assert info["dropped_frame_sets"] == [10, 11, 12]
    assert info["missing_images"] == {"cam0": [20]} and info["dark"] == {"cam1": [5, 6, 7, 8, 9]}


def test_config_text_leaves_out_unused_options():
    from mvba.synthetic.stage import config_text

    # folders written before the fault options existed are still up to date
    for name, folder in (("sample_uav", "uav"), ("sample_calib", "calib")):
        marker = Path(__file__).resolve().parents[1] / "sample_data" / folder / "truth" / \
            "simulate.yaml"
        if marker.is_file():
            assert config_text(load_simulate_config(name)) == marker.read_text(encoding="utf-8")
    text = config_text(load_simulate_config("fault_rotation"))
    assert "rotate_in_place" in text and "faults" not in text
    assert "faults" in config_text(load_simulate_config("fault_dark"))


def test_rotate_in_place_trajectory():
    from mvba.synthetic import make_trajectory

    spec = load_config(SimulateConfig, {"trajectory": {
        "speed": 2.0, "rotate_in_place": [{"start": 15, "frames": 20, "yaw_deg": 60.0,
                                           "ramp_frames": 7}]}}, source="t").trajectory
    tr = make_trajectory(spec, 50, 14.0)
    c = tr.t
    assert np.ptp(c[15:36], axis=0).max() == 0.0               # frame sets 15..35: no motion
    speed = np.linalg.norm(np.diff(c, axis=0), axis=1) * 14.0
    assert speed[:7].min() > 1.9 and speed[44:].min() > 1.9     # full speed outside the ramps
    assert np.all(np.abs(np.diff(speed)) < 0.5)                 # smooth (<= 7 m/s^2)
    R_wr = tr.R                                                # world_from_rig
    yaw = np.degrees(np.unwrap(np.arctan2(R_wr[:, 1, 0], R_wr[:, 0, 0])))
    # the path's own heading hardly changes in 1 m; the hold adds 60 degrees
    assert abs((yaw[35] - yaw[15]) - 60.0) < 1.0
    rate = np.diff(yaw[15:36])
    assert rate[0] < 1.0 and rate[-1] < 1.0 and rate.max() < 4.8   # smoothstep: 4.5 deg peak
    R2, t2 = tr.world_from_rig_at(tr.timestamps)
    np.testing.assert_array_equal(R2, tr.R)
    np.testing.assert_array_equal(t2, tr.t)


def test_perturb_rig_rotates_about_the_centre():
    from mvba.synthetic import rig_preset

    rig = rig_preset("uav4", 188, 120)
    bad = perturb_rig(rig, "cam2", 1.0)
    for a, b in zip(rig.cameras, bad.cameras):
        ca = -a.cam_from_rig.rotation_matrix.T @ a.cam_from_rig.translation
        cb = -b.cam_from_rig.rotation_matrix.T @ b.cam_from_rig.translation
        np.testing.assert_allclose(ca, cb, atol=1e-12)
        angle = math.degrees(a.cam_from_rig.angle_to(b.cam_from_rig))
        assert angle == pytest.approx(1.0 if a.name == "cam2" else 0.0, abs=1e-9)


def test_corrupt_tracks():
    from mvba.synthetic import rig_preset
    from mvba.tracking.store import Tracks

    rig = rig_preset("uav4", 188, 120)
    rng = np.random.default_rng(0)
    n_tracks, per = 200, 5
    tid = np.repeat(np.arange(n_tracks), per)
    cam = np.repeat(rng.integers(0, 4, n_tracks), per)
    frame = np.tile(np.arange(per), n_tracks)
    pix = np.column_stack([rng.uniform(60, 120, len(tid)), rng.uniform(40, 80, len(tid))])
    rays = np.zeros((len(tid), 3))
    for c in range(4):
        rays[cam == c] = rig.cameras[c].camera.unproject(pix[cam == c])
    tracks = Tracks(frame, cam, tid, pix, rays, np.ones(len(tid)), rig.names,
                    [f"{f:06d}" for f in range(per)], np.arange(per) / 14.0, "x")
    for mode in ("random", "offset"):
        bad, ids = corrupt_tracks(tracks, rig, 0.1, seed=3, mode=mode)
        assert len(ids) == 20 and bad.stats["faults"]["corrupted_observations"] == 100
        rows = np.isin(tracks.track_id, ids)
        np.testing.assert_array_equal(bad.pixel[~rows], tracks.pixel[~rows])
        moved = np.linalg.norm(bad.pixel[rows] - tracks.pixel[rows], axis=1)
        assert np.all(moved > 0)
        if mode == "offset":
            assert np.all((moved > 4.9) & (moved < 20.1))
        for c in range(4):
            m = bad.camera == c
            np.testing.assert_allclose(bad.ray[m], rig.cameras[c].camera.unproject(
                bad.pixel[m].astype(float)), atol=1e-6)
            inside = rig.cameras[c].camera.valid_mask()
            px = np.rint(bad.pixel[m & rows]).astype(int)
            assert inside[px[:, 1].clip(0, 119), px[:, 0].clip(0, 187)].mean() > 0.95


# ============================================================================ helpers
@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("faults")


_CACHE: dict = {}


def _sequence(work: Path, name: str) -> Path:
    """Render configs/simulate/<name>.yaml once per test module."""
    key = ("seq", name)
    if key not in _CACHE:
        _CACHE[key] = simulate(load_simulate_config(name), work / name / "seq")
    return _CACHE[key]


def _track(seq: Path, out: Path, **settings) -> Path:
    cfg = load_config(TrackConfig, settings, source="test")
    return track(cfg, seq, seq / "rig.yaml", out)


def _reconstruct(tracks_path: Path, rig_path: Path, seq: Path, out: Path, **settings):
    """reconstruct() with the sequence's ground truth; returns (workspace, report)."""
    from mvba.reconstruction import ReconstructConfig, reconstruct

    cfg = load_config(ReconstructConfig, settings, source="test")
    ws = reconstruct(cfg, tracks_path, rig_path, out, groundtruth=seq / "groundtruth.txt")
    return ws, json.loads((ws / "report.json").read_text())


def _truth(seq: Path):
    """True rig_from_world (R (F,3,3), t (F,3)) of the frame sets written."""
    from mvba.io.tum import read_tum

    gt = read_tum(seq / "groundtruth.txt")
    return gt.rig_from_world()


def _centres(R, t):
    return -np.einsum("fji,fj->fi", R, t)


def _datum_error_vectors(model, R_gt, t_gt):
    """Position error vectors (F,3) (m) in the reconstruction's own datum (its world is the rig
    frame of the first keyframe; that keyframe's true pose maps it onto the true world), and
    the mapping rotation A (true_world_from_est_world). NaN for unregistered frame sets."""
    k0 = int(model.keyframes[0])
    Re, te = model.rig_from_world_R, model.rig_from_world_t
    A = R_gt[k0].T @ Re[k0]
    a = R_gt[k0].T @ (te[k0] - t_gt[k0])
    return _centres(Re, te) @ A.T + a - _centres(R_gt, t_gt), A


def _datum_errors(model, R_gt, t_gt):
    """Position (m) and rotation (gon) errors per frame set in the reconstruction's own datum
    (see `_datum_error_vectors`). NaN for unregistered frame sets."""
    e, A = _datum_error_vectors(model, R_gt, t_gt)
    pos = np.linalg.norm(e, axis=1)
    R_wr = A @ np.swapaxes(model.rig_from_world_R, 1, 2)
    dR = R_wr @ R_gt                                          # (A R_e^T) (R_gt^T)^T
    ang = np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)) * GON
    return pos, ang


def _fog_frames(seq: Path) -> dict[int, float]:
    info = json.loads((seq / "truth" / "faults.json").read_text())
    return {int(k): v for k, v in info["fog_visibility_m"].items()}


# ============================================================================ clean reference
@pytest.fixture(scope="module")
def clean(work):
    """fault_clean: 40 frame sets at 6 m/s (16.9 m), the reference of scenarios 2, 4 and 7."""
    seq = _sequence(work, "fault_clean")
    tp = _track(seq, work / "fault_clean" / "tracks")
    ws, rep = _reconstruct(tp, seq / "rig.yaml", seq, work / "fault_clean" / "rec")
    return {"seq": seq, "tracks": tp, "ws": ws, "report": rep}


@slow
def test_clean_reference_run(clean):
    rep = clean["report"]
    assert rep["counts"]["registered"] == rep["counts"]["frames"] == 40
    ev = rep["evaluation"]
    assert 15.0 < ev["path_length_m"] < 18.0
    assert ev["ate_rmse_percent_of_path"] < 0.3               # measured 0.08-0.19 % (1.3-3.2 cm)
    tr = load_tracks(clean["tracks"])
    assert np.all(tr.frame_status == FRAME_OK)


# ============================================================================ 1. dark camera
@pytest.fixture(scope="module")
def dark(work):
    seq = _sequence(work, "fault_dark")
    tp = _track(seq, work / "fault_dark" / "tracks")
    ws, rep = _reconstruct(tp, seq / "rig.yaml", seq, work / "fault_dark" / "rec")
    return {"seq": seq, "tracks": tp, "ws": ws, "report": rep}


@slow
def test_dark_camera_images_are_dark(dark):
    seq = dark["seq"]
    info = json.loads((seq / "truth" / "faults.json").read_text())
    assert info["dark"] == {"cam2": list(range(10, 60))}
    mask = Rig.load(seq / "rig.yaml").cameras[2].camera.valid_mask()
    for f, lo, hi in ((9, 60, 200), (10, 0, 2), (59, 0, 2), (60, 60, 200)):
        img = cv2.imread(str(seq / "cam2" / f"{f:06d}.png"), cv2.IMREAD_GRAYSCALE)
        assert lo <= img[mask].mean() <= hi, f


@slow
def test_dark_camera_tracking_survives_and_reports_the_gap(dark):
    tr = load_tracks(dark["tracks"])
    assert tr.num_frames == 70
    expected = np.full((70, 4), FRAME_OK, np.int8)
    expected[10:60, 2] = FRAME_DARK
    np.testing.assert_array_equal(tr.frame_status, expected)
    assert tr.stats["summary"]["frames_dark"] == [0, 0, 50, 0]
    gaps = [(g["frame"], g["camera"]) for g in tr.stats["gaps"]]
    assert gaps == [(f, "cam2") for f in range(10, 60)]
    per = np.zeros((70, 4), int)
    np.add.at(per, (tr.frame, tr.camera), 1)
    assert per[10:60, 2].sum() == 0                           # nothing tracked in the dark
    assert per[10:60, [0, 1, 3]].min() >= 100                  # the other cameras carry on
    assert per[62:, 2].min() >= 100                            # cam2 is tracked again after it
    # KLT cannot bridge 50 dark frame sets: a cam2 track id seen before and after the dark
    # segment is fine only if another camera carried it through (stereo re-association)
    c2 = tr.camera == 2
    before = np.unique(tr.track_id[c2 & (tr.frame < 10)])
    after = np.unique(tr.track_id[c2 & (tr.frame >= 60)])
    carried = np.unique(tr.track_id[~c2 & (tr.frame >= 10) & (tr.frame < 60)])
    assert np.all(np.isin(np.intersect1d(before, after), carried))


@slow
def test_dark_camera_reconstruction_keeps_registering(dark):
    from mvba.model import SparseModel

    rep = dark["report"]
    assert rep["counts"]["registered"] == 70                  # every frame set, dark ones too
    assert all(fi["registered"] for fi in rep["frames"])
    ev = rep["evaluation"]
    assert ev["ate_rmse_percent_of_path"] < 0.4               # measured 0.10-0.14 % of 10 m
    model = SparseModel.load(dark["ws"])
    kf_dark = [k for k in model.keyframes if 10 <= k < 60]
    assert len(kf_dark) >= 4                                   # keyframes go on in the dark
    in_dark = np.isin(model.obs_frame, kf_dark)
    assert np.count_nonzero(in_dark & (model.obs_camera == 2)) == 0
    for c in (0, 1, 3):                                       # >= 50 rays per keyframe
        assert np.count_nonzero(in_dark & (model.obs_camera == c)) >= 50 * len(kf_dark)
    pos, ang = _datum_errors(model, *_truth(dark["seq"]))
    assert np.nanmax(pos) < 0.01 * ev["path_length_m"]         # measured 2.5-3.3 cm
    assert np.nanmax(ang) < 0.3                                # measured 0.04-0.09 gon


# ============================================================================ 2. motion blur
@pytest.fixture(scope="module")
def blur(work):
    seq = _sequence(work, "fault_blur")
    tp = _track(seq, work / "fault_blur" / "tracks")
    ws, rep = _reconstruct(tp, seq / "rig.yaml", seq, work / "fault_blur" / "rec")
    return {"seq": seq, "tracks": tp, "ws": ws, "report": rep}


@slow
def test_blur_reproject_agrees_with_subframe_renders():
    """The cheap blur (one render, image paths of the true 3D points) against the exact one
    (mean of renders at 24 sub-exposure poses), on small images of a fast flight."""
    from mvba.synthetic import Renderer, build_scene
    from mvba.synthetic.faults import FaultPlan
    from mvba.synthetic.stage import apply_faults

    cfg = load_config(SimulateConfig, {
        "frames": 6, "seed": 5, "rig": {"width": 282, "height": 180},
        "world": {"ground_size": 512, "sky_size": 512, "facade_size": 256,
                  "mountain_texture_width": 1024},
        "trajectory": {"speed": 8.0},
        "faults": {"blur": {"exposure": 1.0, "samples": 8}}}, source="test")
    rig, traj, world, _ = build_scene(cfg)
    r = Renderer(world, rig, noise_sigma=0.0, threads=2)
    plan = FaultPlan(cfg.faults, cfg.frames, rig.names, cfg.rate_hz)
    f = 3
    R, t = traj.R[f], traj.t[f]
    sharp, hits = r.render_radiance((R.T, -R.T @ t))
    stats = {}
    fast = apply_faults(plan, f, [v.copy() for v in sharp], hits, r, traj, world, stats)
    plan.spec.blur.method, plan.spec.blur.samples = "render", 24
    exact = apply_faults(plan, f, [v.copy() for v in sharp], hits, r, traj, world, {})
    r.close()
    assert 3.0 < np.mean([s[0] for s in stats[f]]) < 9.0       # median blur (px), measured 5.6
    for c in range(len(rig)):
        effect = np.sqrt(np.mean((sharp[c] - exact[c]) ** 2))
        error = np.sqrt(np.mean((fast[c] - exact[c]) ** 2))
        assert error < 0.35 * effect, (c, error, effect)       # measured 0.24


@slow
def test_blur_lengths_recorded(blur):
    info = json.loads((blur["seq"] / "truth" / "faults.json").read_text())
    assert info["blurred_frame_sets"] == list(range(40))
    b = np.array(list(info["blur_px"]["frames"].values()))    # (F, C, [median, p95, max])
    assert b.shape == (40, 4, 3)
    assert 5.0 < b[:, :, 0].mean() < 11.0                      # measured 7.9 px median
    assert 9.0 < b[:, :, 1].mean() < 17.0                      # measured 13.0 px p95
    assert b[:, :, 2].max() < 24.0                             # measured 18.9 px max


@slow
def test_blur_tracking_degrades_gracefully(blur, clean):
    from mvba.tracking.evaluate import evaluate_tracks

    tb, tc = load_tracks(blur["tracks"]), load_tracks(clean["tracks"])
    assert np.all(tb.frame_status == FRAME_OK)                # blurred is not dark
    eb = evaluate_tracks(tb, blur["seq"])
    ec = evaluate_tracks(tc, clean["seq"])
    # still tracking everywhere, with fewer and shorter tracks and larger errors
    # measured 0.34 (0.88 before the tracker dropped the last 16 frame sets of tracks that
    # end by a template test: blurred tracks end that way far more often)
    assert 0.2 * len(tc) < len(tb) < len(tc)
    per = np.bincount(tb.frame, minlength=40)
    assert per.min() >= 60                                     # measured 125 (clean 504)
    assert 1.5 < eb["median_error_px"] / ec["median_error_px"] < 6.0   # measured 0.24 / 0.07
    assert eb["median_error_px"] < 0.5
    assert eb["within_tol"] > 0.75                             # measured 0.84-0.87 (clean 0.98)
    assert eb["association_precision"] > 0.95                  # measured 0.98-0.99
    assert 2 <= eb["median_track_length_frames"] <= ec["median_track_length_frames"]
    #                                                            measured 2-4 vs 6-7 frame sets


@slow
def test_blur_reconstruction_within_bounds(blur, clean):
    rep = blur["report"]
    assert rep["counts"]["registered"] == 40
    ev = rep["evaluation"]
    # measured 0.09-0.33 % (clean 0.08); with blur-matched templates (klt.blur_match) 0.62 /
    # 0.12 / 0.16 % on seeds 0 / 1 / 2 (before 0.21 / 0.13 / 0.33 %: isotropic blur matching
    # does not model a motion streak; this test is seed 0)
    assert ev["ate_rmse_percent_of_path"] < 0.8
    assert ev["ate_rmse_m"] < 0.14       # measured 1.5-5.5 cm; seed 0 with blur matching 10.5 cm
    from mvba.model import SparseModel

    model = SparseModel.load(blur["ws"])
    R_gt, t_gt = _truth(blur["seq"])
    pos, ang = _datum_errors(model, R_gt, t_gt)
    # the first keyframe's images are not of its mid-exposure (true) pose: frame set 0 lies on a
    # spline knot of the loop where the bank angle peaks with a kink, both halves of the exposure
    # bank less, and the image is the mean over a folded path (docs/faults.md, scenario 2).
    # The datum inherits that offset; against the exposure-mean orientation nothing is left but
    # drift.
    R_mean = _exposure_mean_rig_from_world(blur["seq"])
    offset0 = _rot_angle_gon(R_mean[0], R_gt[0])               # 0.539 gon (frame set 1: 0.011)
    assert abs(np.median(ang[1:6]) - offset0) < 0.1, (ang[1:6], offset0)   # measured 0.52-0.57
    _, ang_mean = _datum_errors(model, R_mean, t_gt)
    assert np.nanmax(ang_mean) < 0.4                           # measured 0.26 gon (clean 0.03)


def _rot_angle_gon(Ra, Rb) -> float:
    return math.acos(np.clip((np.trace(Ra @ Rb.T) - 1) / 2, -1, 1)) * GON


def _exposure_mean_rig_from_world(seq: Path) -> np.ndarray:
    """rig_from_world R (F,3,3) of the mean orientation over each frame set's exposure (the
    chordal mean of the sub-exposure poses of the simulator's blur): what a blurred image shows."""
    from mvba.synthetic import make_trajectory
    from mvba.synthetic.faults import FaultPlan

    cfg = load_simulate_config(str(seq / "truth" / "simulate.yaml"))
    traj = make_trajectory(cfg.trajectory, cfg.frames, cfg.rate_hz)
    plan = FaultPlan(cfg.faults, cfg.frames, Rig.load(seq / "rig.yaml").names, cfg.rate_hz)
    out = np.empty((cfg.frames, 3, 3))
    for f in range(cfg.frames):
        Rs, _ = traj.world_from_rig_at(plan.sub_times(f))     # world_from_rig
        U, _, Vt = np.linalg.svd(Rs.sum(axis=0))
        out[f] = (U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt).T
    return out


# ============================================================================ 3. dropped frames
@pytest.fixture(scope="module")
def drop(work):
    seq = _sequence(work, "fault_drop")
    out = work / "fault_drop"
    with pytest.raises(InputError) as e:
        _track(seq, out / "tracks_strict")
    tp = _track(seq, out / "tracks", allow_missing_frames=True)
    ws, rep = _reconstruct(tp, seq / "rig.yaml", seq, out / "rec")
    return {"seq": seq, "tracks": tp, "ws": ws, "report": rep, "strict_error": str(e.value)}


@slow
def test_drop_partial_images_clear_error(drop):
    msg = drop["strict_error"]
    assert "lacks 000008" in msg and "allow_missing_frames" in msg and "\n" not in msg


@slow
def test_drop_sequence_layout(drop):
    seq = drop["seq"]
    info = json.loads((seq / "truth" / "faults.json").read_text())
    assert info["dropped_frame_sets"] == list(range(20, 28))
    assert info["missing_images"] == {"cam1": [8, 9]}
    names = sorted(p.stem for p in (seq / "cam0").glob("*.png"))
    assert len(names) == 32 and "000019" in names and "000028" in names and "000020" not in names
    assert len((seq / "timestamps.txt").read_text().split()) == 32
    assert len(_truth(seq)[0]) == 32


@slow
def test_drop_tracking_survives(drop):
    tr = load_tracks(drop["tracks"])
    assert tr.num_frames == 32
    assert tr.frame_names[19:21] == ["000019", "000028"]
    expected = np.full((32, 4), FRAME_OK, np.int8)
    expected[8:10, 1] = FRAME_MISSING
    np.testing.assert_array_equal(tr.frame_status, expected)
    assert [(g["frame"], g["camera"]) for g in tr.stats["gaps"][:2]] == [(8, "cam1"), (9, "cam1")]
    dt = np.diff(tr.timestamps)
    assert np.isclose(dt[19], 9 / 14.0) and np.allclose(np.delete(dt, 19), 1 / 14.0)
    # KLT bridges the 1.1 m jump for part of the features (the rest restart)
    ids19 = tr.track_id[tr.frame == 19]
    ids20 = tr.track_id[tr.frame == 20]
    assert len(np.intersect1d(ids19, ids20)) >= 200            # measured 563


@slow
def test_drop_time_gap_reported_by_tracker(drop):
    tr = load_tracks(drop["tracks"])
    assert any(g["frame"] == 20 for g in tr.stats["gaps"])


@slow
def test_drop_resection_recovers_after_the_gap(drop):
    from mvba.model import SparseModel

    rep = drop["report"]
    assert rep["counts"]["registered"] == 32
    after = rep["frames"][20]                                  # 000028, 1.1 m after 000019
    assert after["registered"] and after["inliers"] >= 200
    # recovered from the constant-velocity prior (predicting 0.14 m of the 1.14 m) by the
    # robust iterative resection itself, or by the gP3P RANSAC fallback when that fails
    assert after["method"] in ("irls", "ransac+irls")
    pos, ang = _datum_errors(SparseModel.load(drop["ws"]), *_truth(drop["seq"]))
    assert pos[20] < 0.03 and ang[20] < 0.1                    # measured 1.7-14 mm, 0.01 gon
    assert np.nanmax(pos) < 0.05                               # measured 2.7-17 mm


# ============================================================================ 4. outlier tracks
@pytest.fixture(scope="module")
def outliers(clean, work):
    """10 % of the tracks get random pixels (all their observations), three corruptions; and
    the control of each: the same tracks removed instead of corrupted."""
    seq = clean["seq"]
    rig = Rig.load(seq / "rig.yaml")
    tracks = load_tracks(clean["tracks"])
    runs = []
    for seed in (1, 2, 3):
        bad, ids = corrupt_tracks(tracks, rig, 0.10, seed=seed)
        assert bad.stats["faults"]["corrupted_tracks"] == round(0.1 * len(np.unique(
            tracks.track_id)))
        path = bad.save(work / "fault_clean" / f"tracks_outliers_{seed}.npz")
        ws, rep = _reconstruct(path, seq / "rig.yaml", seq,
                               work / "fault_clean" / f"rec_outliers_{seed}")
        ctl = tracks.select(~np.isin(tracks.track_id, ids))
        path = ctl.save(work / "fault_clean" / f"tracks_removed_{seed}.npz")
        _, rep_ctl = _reconstruct(path, seq / "rig.yaml", seq,
                                  work / "fault_clean" / f"rec_removed_{seed}")
        runs.append({"ids": ids, "ws": ws, "report": rep, "control": rep_ctl})
    return runs


@slow
def test_outlier_tracks_rejected_and_accuracy_kept(clean, outliers):
    from mvba.model import SparseModel

    path_m = clean["report"]["evaluation"]["path_length_m"]
    for run in outliers:
        rep = run["report"]
        assert rep["counts"]["registered"] == 40
        model = SparseModel.load(run["ws"])
        obs_bad = np.isin(model.point_ids[model.obs_point], run["ids"])
        assert obs_bad.mean() < 0.002                          # measured <= 8 of 10k rays
        assert np.isin(model.point_ids, run["ids"]).sum() <= 10   # measured <= 4 of 1,100
        # clean 0.29 cm (0.017 % of the 16.9 m path); corrupted 0.14 / 0.94 / 1.69 cm
        assert rep["evaluation"]["ate_rmse_m"] < 0.0015 * path_m


@slow
def test_outlier_tracks_cost_no_more_than_removing_them(outliers):
    # was 1.00, 8.1, 5.9: a switched-off outlier point's last ray stayed in the BA's pose sums
    ratios = [r["report"]["evaluation"]["ate_rmse_m"] / r["control"]["evaluation"]["ate_rmse_m"]
              for r in outliers]
    assert max(ratios) <= 1.5, ratios                          # measured 1.00, 1.00, 1.00


# ============================================================================ 5. pure rotation
@pytest.fixture(scope="module")
def rotation(work):
    seq = _sequence(work, "fault_rotation")
    tp = _track(seq, work / "fault_rotation" / "tracks")
    ws, rep = _reconstruct(tp, seq / "rig.yaml", seq, work / "fault_rotation" / "rec")
    return {"seq": seq, "tracks": tp, "ws": ws, "report": rep}


@slow
def test_pure_rotation_truth(rotation):
    R, t = _truth(rotation["seq"])
    c = _centres(R, t)
    hold = slice(15, 36)
    assert np.ptp(c[hold], axis=0).max() < 1e-9                # the rig centre stands still
    yaw = np.degrees(np.arctan2(R[:, 0, 1], R[:, 0, 0]))       # rig x axis = row 0 of R
    assert abs((yaw[35] - yaw[15]) - 60.0) < 1.0
    assert np.linalg.norm(c[14] - c[0]) > 1.0                  # it flew before


@slow
def test_pure_rotation_invents_no_translation(rotation):
    from mvba.model import SparseModel

    rep = rotation["report"]
    assert rep["counts"]["registered"] == 50
    model = SparseModel.load(rotation["ws"])
    R_gt, t_gt = _truth(rotation["seq"])
    c = model.world_from_rig_positions()
    hold = np.arange(15, 36)
    spread = np.linalg.norm(c[hold] - c[hold].mean(axis=0), axis=1).max()
    # the noise of the run: rms of the frame-to-frame position error outside the hold
    e, _ = _datum_error_vectors(model, R_gt, t_gt)
    de = np.diff(e, axis=0)
    flying = np.ones(len(de), bool)
    flying[14:36] = False
    noise = float(np.sqrt(np.mean(np.sum(de[flying] ** 2, axis=1))))
    assert noise < 0.003                                       # measured 1.1 mm
    assert spread < max(6 * noise, 0.002), (spread, noise)     # measured 1.2-2.3 mm, 2-4 noise
    assert spread < 0.005
    # the rotation itself is measured: 60 degrees of yaw over the hold
    Rw = np.swapaxes(model.rig_from_world_R, 1, 2)
    dR = Rw[35] @ Rw[15].T
    turned = math.degrees(math.acos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    true_dR = R_gt[35].T @ R_gt[15]
    true_turn = math.degrees(math.acos(np.clip((np.trace(true_dR) - 1) / 2, -1, 1)))
    assert abs(turned - true_turn) < 0.1                       # measured < 0.01 deg
    assert rep["evaluation"]["ate_rmse_m"] < 0.01              # measured 3.5 mm
    kf_hold = [k for k in model.keyframes if 15 <= k <= 35]
    assert len(kf_hold) >= 2                                   # rotation keyframes (15 deg)


# ============================================================================ 6. textureless
@pytest.fixture(scope="module")
def fog(work):
    seq = _sequence(work, "fault_fog")
    out = work / "fault_fog"
    tp = _track(seq, out / "tracks")
    try:
        res = _reconstruct(tp, seq / "rig.yaml", seq, out / "rec")
        error = None
    except EstimationError as e:
        res, error = None, str(e)
    # the same with every frame set kept (to look at what was registered)
    ws0, rep0 = _reconstruct(tp, seq / "rig.yaml", seq, out / "rec_all",
                             min_registered_fraction=0.0)
    return {"seq": seq, "tracks": tp, "result": res, "error": error, "ws_all": ws0,
            "report_all": rep0}


@pytest.fixture(scope="module")
def fog_checked(work, fog):
    """The fog sequence tracked with a texture test that sees through vignetting (dark_std 10:
    a white-out has std 7.8 from vignetting alone, a textured frame 37-49)."""
    seq = fog["seq"]
    tp = _track(seq, work / "fault_fog" / "tracks_std10", dark_std=10.0)
    ws, rep = _reconstruct(tp, seq / "rig.yaml", seq, work / "fault_fog" / "rec_std10",
                           min_registered_fraction=0.0)
    return {"seq": seq, "tracks": tp, "ws": ws, "report": rep}


@slow
def test_fog_images_are_textureless(fog):
    seq = fog["seq"]
    vis = _fog_frames(seq)
    assert sorted(f for f, v in vis.items() if v == 0) == [12, 13, *range(36, 44)]
    assert sorted(f for f, v in vis.items() if v > 0) == [34, 35, 44, 45]   # ramps
    mask = cv2.erode(Rig.load(seq / "rig.yaml").cameras[0].camera.valid_mask().astype(np.uint8),
                     np.ones((5, 5), np.uint8)) > 0
    for f in (11, 12, 40, 46):
        img = cv2.imread(str(seq / "cam0" / f"{f:06d}.png"), cv2.IMREAD_GRAYSCALE)
        lap = cv2.Laplacian(img.astype(np.float64), cv2.CV_64F)[mask].std()
        # sensor noise alone (sigma 1) gives a Laplacian std of sqrt(20) = 4.5
        assert (lap < 5.0) == (f in (12, 40)), (f, lap)


@slow
def test_fog_textureless_frames_reported_by_tracker(fog):
    tr = load_tracks(fog["tracks"])
    whiteout = [f for f, v in _fog_frames(fog["seq"]).items() if v == 0]
    assert np.all(tr.frame_status[whiteout] == FRAME_DARK)


@slow
def test_fog_no_crash_no_invented_poses(fog):
    # default settings: either a clear error (too few frame sets registered) or a model
    if fog["error"] is not None:
        assert "registered" in fog["error"] and "\n" not in fog["error"]
    rep = fog["report_all"]
    vis = _fog_frames(fog["seq"])
    whiteout = [f for f, v in vis.items() if v == 0]
    frames = rep["frames"]
    assert not any(frames[f]["registered"] for f in whiteout)  # no pose without an image
    assert all(frames[f]["registered"] for f in range(12))     # the clear start
    for fi in frames:
        if not fi["registered"]:
            assert fi.get("reason")                            # every gap says why
    from mvba.model import SparseModel

    model = SparseModel.load(fog["ws_all"])
    pos, _ = _datum_errors(model, *_truth(fog["seq"]))
    # what is registered is right: the clear start to 2 cm; after the white-out (flagged by the
    # tracker, bridged by re-localisation) the map's drift continues (measured up to 3.9 cm)
    assert np.nanmax(pos[:12]) < 0.02
    assert np.nanmax(pos) < 0.06


@slow
def test_fog_new_map_segment_after_the_bank(fog):
    """No mapped track comes back after the fog bank (KLT has no descriptors: new track ids),
    so reconstruct starts a new map from the stereo pairs once the images clear: a second
    segment in its own datum, reported in report.json; the model keeps the first one."""
    tr = load_tracks(fog["tracks"])
    assert not np.intersect1d(tr.track_id[tr.frame <= 35], tr.track_id[tr.frame >= 44]).size
    rep = fog["report_all"]
    segs = [s for s in rep["segments"] if s["kept"]]
    assert [s["in_model"] for s in segs] == [True, False]
    first, second = segs
    assert (first["first_frame"], first["registered"]) == (0, 33)
    # 35 and 44 (27 m visibility ramps) start maps whose tracks all end there: dropped
    assert 44 <= second["init_frame"] <= 46 and second["last_frame"] == 53    # measured 45
    assert second["registered"] >= 53 - second["init_frame"]                  # measured 9 of 9
    frames = rep["frames"]
    for f in range(second["init_frame"], 54):
        assert not frames[f]["registered"] and frames[f]["segment_registered"]
        assert "segment" in frames[f]["reason"]
    from mvba.model import SparseModel

    model = SparseModel.load(fog["ws_all"])
    assert model.registered.sum() == 33 and not model.registered[35:].any()
    ev = second["evaluation"]
    assert ev["ate_rmse_m"] < 0.01 and ev["rotation_max_gon"] < 0.1     # measured 2.1 mm, 0.024
    # in the segment's own datum (world = rig frame of its first frame set): no alignment
    rows = np.asarray(second["world_from_rig"])
    f = rows[:, 0].astype(int)
    R_gt, t_gt = _truth(fog["seq"])
    c_gt = _centres(R_gt, t_gt)
    k0 = second["init_frame"]
    assert f[0] == k0 and np.allclose(rows[0, 1:], [0, 0, 0, 1, 0, 0, 0], atol=1e-12)
    c_true_in_k0 = (c_gt[f] - c_gt[k0]) @ R_gt[k0].T                   # rig frame of k0
    err = np.linalg.norm(rows[:, 1:4] - c_true_in_k0, axis=1)
    assert err.max() < 0.015, err                          # measured 7.5 mm over 1.2 m


@slow
def test_fog_bridged_by_relocalisation_when_flagged(fog_checked):
    """With the texture test seeing the fog: tracks pause over the 2-frame white-out, the first
    frame set after it is re-localised by gP3P RANSAC; after the 8-frame fog bank every track
    is gone and the rest of the flight is not in the model (a new map segment, reported apart)."""
    tr = load_tracks(fog_checked["tracks"])
    vis = _fog_frames(fog_checked["seq"])
    whiteout = sorted(f for f, v in vis.items() if v == 0)
    dark = np.flatnonzero(np.all(tr.frame_status == FRAME_DARK, axis=1))
    np.testing.assert_array_equal(dark, whiteout)
    frames = fog_checked["report"]["frames"]
    assert frames[14]["registered"] and frames[14]["method"] == "ransac+irls"
    assert all(frames[f]["registered"] for f in range(14, 35))
    assert not any(frames[f]["registered"] for f in whiteout)
    from mvba.model import SparseModel

    model = SparseModel.load(fog_checked["ws"])
    pos, ang = _datum_errors(model, *_truth(fog_checked["seq"]))
    # the re-localised pose continues the drift of the map (no jump across the white-out)
    e, _ = _datum_error_vectors(model, *_truth(fog_checked["seq"]))
    assert np.linalg.norm(e[14] - e[11]) < 0.01                # measured 3.3 mm (0.43 m flown)
    assert np.nanmax(pos) < 0.06                               # measured 3 mm-3.9 cm (drift)
    for f in range(44, 54):                                    # after the fog bank
        assert (not frames[f]["registered"] and frames[f].get("reason")) or pos[f] < 0.05


# ============================================================================ 7. rig off by 1 deg
ANGLE = 1.0


@pytest.fixture(scope="module")
def rig_off(clean, work):
    """Reconstruct the clean tracks with cam2's cam_from_rig rotated by 1 degree, then run the
    calibrating batch BA of compare-batch on that workspace."""
    from mvba.compare import CompareConfig, compare_batch

    seq = clean["seq"]
    true_rig = Rig.load(seq / "rig.yaml")
    bad_path = perturb_rig(true_rig, "cam2", ANGLE).save(work / "fault_clean" / "rig_off.yaml")
    ws, rep = _reconstruct(clean["tracks"], bad_path, seq, work / "fault_clean" / "rec_rig_off")
    cfg = CompareConfig()
    cfg.reference = False
    comp = json.loads(compare_batch(cfg, ws, sequence_dir=seq).read_text())
    return {"seq": seq, "ws": ws, "report": rep, "comparison": comp, "true_rig": true_rig}


def _sigma0(report) -> float:
    return float(np.median([fi["sigma0"] for fi in report["frames"] if "sigma0" in fi]))


@slow
def test_rig_off_shows_in_reconstruction_residuals(rig_off, clean):
    rep = rig_off["report"]
    assert any("calibration differs" in w for w in rep["warnings"])
    assert rep["counts"]["registered"] == 40
    ratio = _sigma0(rep) / _sigma0(clean["report"])
    assert 2.5 < ratio < 8.0, ratio                            # measured 0.77 / 0.19 = 4.1
    # the wrong backward pair biases the stereo depths: metric scale is lost
    assert rep["evaluation"]["ate_rmse_m"] > 10 * clean["report"]["evaluation"]["ate_rmse_m"]


def _changes(comparison) -> dict:
    assert comparison["solutions"]["ceres_batch"]["status"] == "ok", comparison["solutions"]
    return {e["camera"]: e for e in comparison["calibration_changes"]}


@slow
def test_rig_off_detected_by_calibrating_batch(rig_off):
    ch = _changes(rig_off["comparison"])
    rot = {k: v["cam_from_rig_rotation_change_gon"] for k, v in ch.items()}
    assert rot["cam0"] < 1e-9 and rot["cam1"] < 1e-9          # held: reference and scale
    assert max(rot, key=rot.get) == "cam2", rot                # the camera that is off
    sig = np.linalg.norm(ch["cam2"]["cam_from_rig_sigma_rotation_gon"])
    assert rot["cam2"] > 10 * sig                              # measured 0.73 gon, 15 sigma
    assert 0.5 < rot["cam2"] < 1.3                             # 1 deg = 1.11 gon
    # the refined camera is nearer the truth than the perturbed one
    from mvba.model import SparseModel

    refined = SparseModel.load(rig_off["ws"] / "batch_ceres").rig.cameras[2].cam_from_rig
    err = math.degrees(refined.angle_to(rig_off["true_rig"].cameras[2].cam_from_rig))
    assert err < 0.6 * ANGLE, err                              # measured 0.37 deg
    # the calibration prior (rig.yaml sigma, 0.004 deg) is tested and cam2's is rejected first
    prior = rig_off["comparison"]["solutions"]["ceres_batch"]["rig_prior"]
    assert prior["dropped"][:1] == ["cam2.cam_from_rig"], prior["dropped"]


@slow
def test_rig_off_recovered_from_a_good_model(clean, work):
    """The calibrating batch BA started from the clean reconstruction with only rig.yaml
    replaced by the perturbed one: it has to find the 1 degree itself."""
    from mvba.compare import CompareConfig, compare_batch
    from mvba.model import SparseModel

    ws = work / "fault_clean" / "rec_clean_rig_off"
    shutil.copytree(clean["ws"], ws)
    true_rig = Rig.load(clean["seq"] / "rig.yaml")
    perturb_rig(true_rig, "cam2", ANGLE).save(ws / "rig.yaml")
    cfg = CompareConfig()
    cfg.reference = False
    comp = json.loads(compare_batch(cfg, ws, sequence_dir=clean["seq"]).read_text())
    ch = _changes(comp)
    # rig.yaml's prior (0.004 deg) is off by 1 deg for cam2: flagged (|w| 59), dropped, re-solved
    prior = comp["solutions"]["ceres_batch"]["rig_prior"]
    assert prior["dropped"] == ["cam2.cam_from_rig"], prior["dropped"]
    change = ch["cam2"]["cam_from_rig_rotation_change_gon"] / GON      # rad
    assert 0.9 < math.degrees(change) / ANGLE < 1.1, change    # measured 0.98
    assert ch["cam3"]["cam_from_rig_rotation_change_gon"] < 0.05      # measured 0.0095 gon
    refined = SparseModel.load(ws / "batch_ceres").rig.cameras[2].cam_from_rig
    err = math.degrees(refined.angle_to(true_rig.cameras[2].cam_from_rig))
    assert err < 0.1, err                                      # measured 0.027 deg


@pytest.fixture(scope="module")
def true_rig_batch(clean, work) -> dict:
    """comparison.json of compare-batch on fault_clean's reconstruction with the true rig."""
    from mvba.compare import CompareConfig, compare_batch

    ws = work / "fault_clean" / "rec_true_rig_batch"
    shutil.copytree(clean["ws"], ws)
    cfg = CompareConfig()
    cfg.reference = False
    return json.loads(compare_batch(cfg, ws, sequence_dir=clean["seq"]).read_text())


@slow
def test_calibrating_batch_keeps_the_true_rig(true_rig_batch):
    comp = true_rig_batch
    ch = _changes(comp)
    # prior: the sigma blocks fault_clean's rig.yaml has (rig.calibration_sigma: the measured
    # room-calibration accuracy, focal 0.015 %, pp 0.02 px, 0.004 deg, 0.25 mm, distortion none);
    # without it cam2/cam3 moved 10.2-10.6 mm (scale 0.9947)
    prior = comp["solutions"]["ceres_batch"]["rig_prior"]
    assert prior["status"].startswith("rig_yaml") and not prior["flagged"], prior["status"]
    for cam in ("cam2", "cam3"):
        assert np.linalg.norm(ch[cam]["cam_from_rig_translation_change_mm"]) < 1.0  # measured 0.004
    for t in prior["tests"]:                  # intrinsics within their prior sigma
        assert np.all(np.abs(t["intrinsics"]["change_over_sigma_prior"]) < 1.0), t  # <= 0.17
    scale = comp["ground_truth"]["ceres_batch"]["keyframes"]["ate_sim3"]["scale"]
    assert abs(scale - 1.0) < 0.01   # measured 0.9959: not from the rig (all held: 0.9966)


@slow
def test_calibrating_batch_holds_a_calibration_without_sigma_blocks(clean, work):
    """rig.yaml without sigma blocks (an imported calibration: its precision is unknown): the
    Ceres batch holds the calibration, says so and why, and is about as good as the
    incremental solution against the truth (within a quarter: see below); the free
    self-calibration (`rig_prior: none`, the behaviour before) is not determined by this
    14-keyframe flight and is worse. Measured on fault_clean seeds 0-4 (docs/compare_batch.md
    6i, the tracks before `drop_unverified`), keyframe ATE (SE3) incremental / held / free:
    seed 0 2.53 / 2.35 / 4.62 cm (Sim3 0.149 / 0.153 / 0.191 cm); with today's tracks seed 0
    1.36 / 1.64 cm incremental / held."""
    from mvba.compare import CompareConfig, compare_batch
    from mvba.config import override

    why = "rig.yaml has no sigma blocks: its precision is unknown"
    out = {}
    for name, ceres in (("held", {}), ("free", {"rig_prior": "none"})):
        ws = work / "fault_clean" / f"rec_no_sigma_{name}"
        shutil.copytree(clean["ws"], ws)
        rig = Rig.load(ws / "rig.yaml")
        for c in range(len(rig)):
            rig = rig.replace_camera(c, sigma=None)
        rig.save(ws / "rig.yaml")
        cfg = override(CompareConfig(), {"reference": False, "mvba_batch": False,
                                         "ceres": ceres})
        out[name] = json.loads(compare_batch(cfg, ws, sequence_dir=clean["seq"]).read_text())
    comp = out["held"]
    cb = comp["solutions"]["ceres_batch"]
    assert cb["status"] == "ok" and cb["termination"] == "CONVERGENCE", cb.get("message")
    assert cb["rig_prior"]["status"].startswith(f"none ({why}")
    sc = cb["self_calibration"]
    assert sc["calibration_held"].startswith(why) and sc["parameters"] == []
    held = {(e["camera"], e["group"]) for e in sc["held"]}
    assert held == {(c, "intrinsics") for c in ("cam0", "cam1", "cam2", "cam3")} | \
        {("cam2", "cam_from_rig"), ("cam3", "cam_from_rig")}, held
    assert all(why in e["status"] and e["sigma_data_alone_at_start"] > 0 for e in sc["held"])
    for ch in comp["calibration_changes"]:
        assert ch["change"] == [0.0] * len(ch["change"]), ch["camera"]
        assert np.linalg.norm(ch["cam_from_rig_translation_change_mm"]) < 1e-9   # round trip
    from mvba.results import CeresBatchSummary

    text = str(CeresBatchSummary.from_dict({k: v for k, v in cb.items() if k != "status"}))
    assert f"the calibration held at rig.yaml's values ({len(sc['held'])} parameters): " \
           f"{why}" in text, text
    # against the truth: about as good as the incremental (which holds the calibration too).
    # With the tracks of `association.drop_unverified` (default since issue 15's twelfth
    # session) the incremental improved more than the batch on this seed: SE3 1.64 vs 1.36 cm,
    # Sim3 0.160 vs 0.140 cm, scale -0.34 vs -0.28 %; on seeds 1-3 the held batch is better
    # (SE3 1.00 / 1.56 / 0.62 vs 1.21 / 2.10 / 1.64 cm; the tracks before: 2.16 vs 2.30 cm on
    # this seed, docs/compare_batch.md 6i: held worse in 5 of 15 flights, within the scale
    # noise floor). So the margins: a quarter in SE3, a fifth in Sim3, 0.1 points of scale.
    gt = comp["ground_truth"]
    inc, cer = gt["incremental"]["keyframes"], gt["ceres_batch"]["keyframes"]
    assert cer["ate_se3"]["rmse"] <= 1.25 * inc["ate_se3"]["rmse"], (cer, inc)  # 1.64, 1.36 cm
    assert abs(cer["ate_sim3"]["scale"] - 1) <= abs(inc["ate_sim3"]["scale"] - 1) + 1e-3  # .34 .28
    assert cer["ate_sim3"]["rmse"] < 1.2 * inc["ate_sim3"]["rmse"]         # 0.160, 0.140 cm
    # contrast: the free self-calibration moves the rear pair and the scale (4.62 cm)
    free = out["free"]["ground_truth"]["ceres_batch"]["keyframes"]["ate_se3"]["rmse"]
    assert free > 1.5 * inc["ate_se3"]["rmse"], (free, inc["ate_se3"]["rmse"])


@slow
def test_calibrating_batch_scale_error_against_its_sigma(true_rig_batch):
    """fault_clean (40 frame sets, 14 keyframes, 17 m): the block's scale is only determined
    to a few tenths of a percent, and comparison.json says so. Measured over seeds 0-4 of this
    flight (docs/compare_batch.md §6c): Ceres scale error +0.41, -0.05, -0.13, +0.09, +0.39 %
    (RMS 0.26 %), the incremental's +0.06, +0.17, -0.21, +0.21, +0.72 % (RMS 0.35 %); the
    propagated sigma 0.77-0.94 % with the a-priori 0.5 px, 0.11-0.12 % with the a-posteriori
    sigma0 of the inliers (0.064 px) -- the tracks' errors are not white."""
    err = true_rig_batch["ground_truth"]["ceres_batch"]["scale_error"]
    assert err["status"] == "ok"
    assert 0.005 < err["sigma_relative"] < 0.015                    # measured 0.0094
    assert 0.0007 < err["sigma_relative_a_posteriori"] < 0.002      # measured 0.0012
    assert abs(err["relative"]) < 0.008                             # measured +0.0041
    assert abs(err["over_sigma"]) < 1.0                             # measured 0.44
    np.testing.assert_allclose(err["over_sigma"], err["relative"] / err["sigma_relative"])


@pytest.fixture(scope="module")
def long_flight(work) -> dict:
    """fault_clean's flight three times as long (120 frame sets, 50 m): reconstruct, then
    compare-batch with the true rig (its sigma blocks as the prior)."""
    from mvba.compare import CompareConfig, compare_batch
    from mvba.config import override

    seq = simulate(override(load_simulate_config("fault_clean"), {"frames": 120}),
                   work / "long_flight" / "seq")
    tp = _track(seq, work / "long_flight" / "tracks")
    ws, rep = _reconstruct(tp, seq / "rig.yaml", seq, work / "long_flight" / "rec")
    cfg = CompareConfig()
    cfg.reference = False
    return json.loads(compare_batch(cfg, ws, sequence_dir=seq).read_text())


@slow
def test_calibrating_batch_keeps_the_scale_of_a_longer_flight(long_flight):
    """Issue 6's 0.1 %: where the data determine the scale to that level. Measured on this
    flight, seeds 0-3: Ceres scale error -0.03, +0.04, -0.11, +0.12 % (RMS 0.09 %), the
    incremental's -0.15, +0.17, -0.10, +0.19 % (RMS 0.16 %); moved by the batch 0.12, 0.13,
    0.004, 0.07 %. Seed 0 (the preset's) is tested; seeds 2 and 3 are 0.01-0.02 % above."""
    gt = long_flight["ground_truth"]
    err = gt["ceres_batch"]["scale_error"]
    assert abs(err["relative"]) < 0.001, err                        # measured -0.0003
    assert abs(err["over_sigma_a_posteriori"]) < 3.0, err            # measured -0.42
    inc = gt["incremental"]["keyframes"]["ate_sim3"]["scale"]
    scale = gt["ceres_batch"]["keyframes"]["ate_sim3"]["scale"]
    assert abs(scale / inc - 1.0) < 0.002, (scale, inc)              # measured 0.12 %


@slow
def test_calibrating_batch_holds_the_cameras_without_a_sigma_block(clean, work):
    """rig.yaml with sigma blocks for some cameras only (cam3's removed): cam3's precision is
    unknown, so its refined intrinsics and cam_from_rig are held and reported so, while the
    other cameras are decided by their priors as with a full rig.yaml; the estimate of cam3
    is rig.yaml's and the trajectory about as good as the incremental solution's."""
    from mvba.compare import CompareConfig, compare_batch
    from mvba.config import override

    why = "rig.yaml has no sigma block for this camera: its precision is unknown"
    ws = work / "fault_clean" / "rec_cam3_no_sigma"
    shutil.copytree(clean["ws"], ws)
    rig = Rig.load(ws / "rig.yaml")
    rig.replace_camera(3, sigma=None).save(ws / "rig.yaml")
    cfg = override(CompareConfig(), {"reference": False, "mvba_batch": False})
    comp = json.loads(compare_batch(cfg, ws, sequence_dir=clean["seq"]).read_text())
    cb = comp["solutions"]["ceres_batch"]
    assert cb["status"] == "ok", cb.get("message")
    assert cb["rig_prior"]["status"] == "rig_yaml: cam0 sigma, cam1 sigma, cam2 sigma, cam3 none"
    sc = cb["self_calibration"]
    assert "calibration_held" not in sc
    cam3 = [e for e in sc["held"] if e["camera"] == "cam3"]
    assert {e["group"] for e in cam3} == {"intrinsics", "cam_from_rig"}
    assert all(why in e["status"] and e["sigma_data_alone_at_start"] > 0 for e in cam3)
    assert not [e for e in sc["parameters"] if e["camera"] == "cam3"]
    assert all(why not in e["status"] for e in sc["held"] if e["camera"] != "cam3")
    ch = {c["camera"]: c for c in comp["calibration_changes"]}["cam3"]
    assert ch["change"] == [0.0] * len(ch["change"])
    assert np.linalg.norm(ch["cam_from_rig_translation_change_mm"]) < 1e-9
    gt = comp["ground_truth"]
    inc, cer = gt["incremental"]["keyframes"], gt["ceres_batch"]["keyframes"]
    # measured 1.59 vs 1.36 cm (seeds 1-3: 0.76 / 1.76 / 0.61 vs 1.21 / 2.10 / 1.64 cm; the
    # margin as in the test above)
    assert cer["ate_se3"]["rmse"] <= 1.25 * inc["ate_se3"]["rmse"], (cer, inc)
