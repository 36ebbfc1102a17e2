"""`mvba reconstruct` on geometric synthetic sequences (mvba/synthetic/observations.py): accuracy
windows (two-sided), gross outliers, the stage outputs, bad input (one line, exit code 1,
nothing written), the rig without stereo pairs, keyframe selection and the config file."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mvba.config import load_config, to_dict
from mvba.errors import ConfigError, EstimationError, InputError, OutputError
from mvba.keyframes import KeyframeConfig, keyframe_decision
from mvba.model import SparseModel
from mvba.reconstruction import ReconstructConfig, reconstruct, run_reconstruction
from mvba.rig import Rig
from mvba.synthetic.observations import (ObservationConfig, evaluate_against_truth,
                                         simulate_observations)
from mvba.tracking.store import Tracks, load_tracks, rig_fingerprint

REPO = Path(__file__).resolve().parents[1]
FRAMES = 150          # ~8.7 m at 0.8 m/s and 14 Hz: 9 keyframes at 1 m


@pytest.fixture(scope="module")
def clean():
    seq = simulate_observations(ObservationConfig(frames=FRAMES, seed=5))
    res = run_reconstruction(seq.tracks, seq.rig, ReconstructConfig())
    return seq, res, evaluate_against_truth(res.model, seq)


@pytest.fixture(scope="module")
def dirty():
    seq = simulate_observations(ObservationConfig(frames=FRAMES, seed=5, outlier_fraction=0.10))
    res = run_reconstruction(seq.tracks, seq.rig, ReconstructConfig())
    return seq, res, evaluate_against_truth(res.model, seq)


# ------------------------------------------------------------------------- accuracy
def test_every_frame_set_registered_and_keyframes_every_metre(clean):
    seq, res, ev = clean
    assert ev["registered_fraction"] >= 0.95
    kf = res.model.keyframes
    c = res.model.world_from_rig_positions()[kf]
    step = np.linalg.norm(np.diff(c, axis=0), axis=1)
    assert 0.9 < np.median(step) < 1.3            # keyframe every ~1 m (config min_distance)
    assert ev["path_length_m"] / 1.3 < len(kf) < ev["path_length_m"] / 0.9 + 2


def _sim3_scale(model, seq) -> float:
    """Scale of the Sim(3) alignment of the registered rig centres onto the true ones."""
    from mvba.evaluation.metrics import ate

    R_gt, t_gt = seq.rig_from_world()
    reg = model.registered
    c_gt = -np.einsum("fji,fj->fi", R_gt, t_gt)
    return float(ate(model.world_from_rig_positions()[reg], c_gt[reg], align="sim3")["scale"])


def test_trajectory_accuracy_window(clean):
    """ATE (SE(3)) well below 0.1% of the path length, but not zero (noise is 0.3 px); the
    metric scale within the spread measured over seeds."""
    seq, res, ev = clean
    assert 1e-4 < ev["ate_rmse_m"]
    assert ev["ate_rmse_percent"] < 0.1 * 1.5       # short path: ~0.07% measured
    assert ev["keyframe_ate_rmse_m"] < 0.012
    assert 1e-4 < ev["rotation_rmse_gon"] < 0.1
    # the metric scale (from the rig's baselines) against the truth: the Sim(3) scale of the
    # rig centres onto the true ones; seeds 5 / 1 / 2 / 3 / 4 / 6 / 7 / 8: +0.24 / -0.24 /
    # -0.63 / -1.32 / +0.34 / +1.35 / +0.68 / +0.72 % on this 8.7 m path (20 cm baselines)
    assert 5e-4 <= abs(_sim3_scale(res.model, seq) - 1.0) <= 0.02


def test_incremental_close_to_batch(clean):
    _, res, _ = clean
    b = res.batch
    assert b.converged
    assert b.max_position_deviation_m < 0.01
    assert b.max_rotation_deviation_gon < 0.02
    assert b.final_cost <= b.incremental_cost * (1 + 1e-9)
    assert len(b.per_keyframe_position_m) == len(res.model.keyframes)


def test_typed_results_round_trip_through_report_json(clean):
    """counts / timing / batch: to_dict is the JSON object (fields in order), from_dict reads it
    back equal, str() is the CLI's summary with the numbers in their units."""
    import json

    from mvba.results import BatchComparison, ReconstructionCounts, ReconstructionTiming

    _, res, _ = clean
    for obj, cls in [(res.counts, ReconstructionCounts), (res.batch, BatchComparison),
                     (res.timing, ReconstructionTiming)]:
        d = json.loads(json.dumps(obj.to_dict()))
        assert list(d) == [k for k in obj.__dataclass_fields__ if k in d]
        assert cls.from_dict(d) == obj
    assert res.timing.batch_s == res.batch.time_s and "batch_s" in res.timing.to_dict()
    c, b = res.counts, res.batch
    assert str(c).startswith(f"{c.registered}/{c.frames} frame sets registered, "
                             f"{c.keyframes} keyframes, {c.points} points")
    assert f"max {1e3 * b.max_position_deviation_m:.2f} mm" in str(b)


def test_points_at_infinity(clean):
    seq, res, ev = clean
    m = res.model
    assert ev["inf_true_and_est"] > 30
    assert ev["inf_direction_median_rad"] < 2e-3      # short sequence; 1 mrad on the benchmark
    assert ev["inf_true_est_finite"] <= 0.05 * ev["inf_true_and_est"]
    # points at infinity are exactly Xh = 0 in the model, finite ones have Xh > 0
    inf = m.at_infinity()
    assert np.all(m.points[inf, 3] == 0.0) and np.all(m.points[~inf, 3] > 0)
    np.testing.assert_allclose(np.linalg.norm(m.points, axis=1), 1.0, atol=1e-12)
    assert res.point_at_infinity.sum() == inf.sum()
    # far points enter at infinity (stereo baseline 20 cm) and some become finite as the
    # baseline grows; counts are consistent
    c = res.counts
    assert c.points_entered_at_infinity > c.points_promoted_to_finite > 0
    assert c.points_entered_at_infinity - c.points_promoted_to_finite + \
        c.points_finite_to_infinity == c.points_at_infinity
    # their uncertainty is stated and plausible (sigma 2 mrad per ray, several rays)
    s = res.point_sigma_dir[inf]
    assert np.all(np.isfinite(s)) and 1e-5 < np.median(s) < 3e-3


def test_model_is_consistent(clean):
    _, res, _ = clean
    m = res.model
    assert set(np.unique(m.obs_frame)) <= set(m.keyframes.tolist())
    assert m.obs_point.min() >= 0 and m.obs_point.max() < len(m.points)
    assert len(np.unique(m.point_ids)) == len(m.point_ids)
    assert np.all(np.isfinite(m.pose_cov[m.keyframes[1:]]))
    assert np.all(np.isnan(m.pose_cov[np.setdiff1d(np.arange(m.num_frames), m.keyframes)]))
    assert m.point_cov.shape == (len(m.points), 3, 3)
    # observations are those of the factors: pixels of the tracks
    assert np.all(np.isfinite(m.obs_pixel))


def test_ten_percent_outlier_tracks(clean, dirty):
    seq, res, ev = dirty
    _, _, ev0 = clean
    assert len(seq.outlier_tracks) > 50
    assert ev["registered_fraction"] >= 0.95
    assert ev["ate_rmse_m"] <= 1.5 * ev0["ate_rmse_m"] + 1e-3
    assert ev["rotation_rmse_gon"] <= 1.5 * ev0["rotation_rmse_gon"] + 5e-3
    assert res.batch.max_position_deviation_m < 0.01
    # gross observations (> 3 px, i.e. > 10 sigma) at keyframes mostly never reach the BA (the
    # innovation gate and the intersection checks stop them) ...
    t = seq.tracks
    at_kf = np.isin(t.frame, res.model.keyframes)
    gross_kf = np.flatnonzero(at_kf & (seq.gross_offset_px > 3.0))
    rows = res.solver_factor_rows
    assert len(gross_kf) > 100
    assert np.isin(gross_kf, rows).mean() < 0.2
    # ... and what the BA keeps active is consistent with the solution (below reject_sigma);
    # almost no clean factor is lost
    ba = res.solver
    f = ba.factors
    R, tt = ba.pose_estimates()
    X = ba.point_estimates(local=True)
    A = ba.point_anchors()
    from mvba.estimation.residuals import ray_residuals
    n = f.n
    Rk = R[f.kf[:n]]
    r = ray_residuals(X[f.pt[:n]], Rk, tt[f.kf[:n]] + (Rk @ A[f.pt[:n]][:, :, None])[:, :, 0],
                      ba.cam_R[f.cam[:n]], ba.cam_t[f.cam[:n]], f.ray[:n], f.sigma[:n])
    act = ba.factor_active() & ba.point_active()[f.pt[:n]]
    assert np.linalg.norm(r, axis=1)[act].max() < ba.opt.reject_sigma
    clean_f = seq.gross_offset_px[rows] == 0
    assert np.mean(~ba.factor_active()[clean_f]) < 0.005


def test_update_report_fields(clean):
    _, res, _ = clean
    ks = res.keyframe_stats
    assert len(ks) == len(res.model.keyframes)
    for k in ks:
        for key in ("update_time_s", "relinearized_variables", "new_factors", "affected_blocks",
                    "affected_points", "affected_poses", "backsubstituted_points"):
            assert key in k
    assert all(k["new_factors"] > 0 for k in ks)
    assert all(k["update_time_s"] > 0 for k in ks)       # speed: bench/bench_reconstruct.py
    assert sum(k["relinearized_variables"] for k in ks[1:]) > 0
    fs = [f for f in res.frame_stats if f.get("method") not in (None, "init")]
    it = np.array([f["iterations"] for f in fs])
    assert np.median(it) <= 3                      # resection from the previous pose: 2-3


def test_deterministic():
    seq = simulate_observations(ObservationConfig(frames=60, seed=8))
    a = run_reconstruction(seq.tracks, seq.rig, ReconstructConfig(batch=False))
    b = run_reconstruction(seq.tracks, seq.rig, ReconstructConfig(batch=False))
    np.testing.assert_array_equal(a.model.rig_from_world_t, b.model.rig_from_world_t)
    np.testing.assert_array_equal(a.model.points, b.model.points)


# ------------------------------------------------------------------------- the stage
@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    seq = simulate_observations(ObservationConfig(frames=100, seed=9))
    paths = seq.write(d / "seq")
    out = reconstruct(None, paths["tracks"], paths["rig"], d / "ws",
                      groundtruth=paths["groundtruth"])
    return seq, paths, out


def test_stage_writes_every_output(workspace):
    seq, paths, out = workspace
    names = {p.name for p in out.iterdir()}
    for n in ("model.npz", "rig.yaml", "trajectory.txt", "points.ply", "points_at_infinity.json",
              "report.json", "trajectory.png", "timing.png", "deviations.png"):
        assert n in names, n
    assert [n for n in names if n.startswith(".")] == [".mvba-output.json"]   # no leftovers
    for png in ("trajectory.png", "timing.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (out / png).stat().st_size > 10_000


def test_stage_outputs_are_readable_and_agree(workspace):
    from mvba.io.ply import read_ply
    from mvba.io.tum import read_tum

    seq, paths, out = workspace
    m = SparseModel.load(out)
    rep = json.loads((out / "report.json").read_text())
    traj = read_tum(out / "trajectory.txt")
    assert len(traj) == int(m.registered.sum()) == rep["counts"]["registered"]
    np.testing.assert_allclose(traj.positions, m.world_from_rig_positions()[m.registered],
                               atol=1e-8)
    pos, col, far = read_ply(out / "points.ply")
    assert len(pos) == len(m.points)
    # every point at infinity is on the sphere (mvba.io.ply also puts finite points beyond the
    # stated radius there); the radius and counts are reported
    assert np.all(far[m.at_infinity()] == 1)
    assert int(m.at_infinity().sum()) == rep["counts"]["points_at_infinity"]
    assert rep["points_ply"]["far_on_sphere"] == int(far.sum())
    r = rep["points_ply"]["far_radius_m"]
    centre = m.world_from_rig_positions()[m.registered].mean(axis=0)
    np.testing.assert_allclose(np.linalg.norm(pos[far == 1] - centre, axis=1), r, rtol=1e-5)
    pinf = json.loads((out / "points_at_infinity.json").read_text())
    assert pinf["count"] == int(m.at_infinity().sum())
    d = np.array([p["direction"] for p in pinf["points"]])
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-9)
    assert all(p["sigma_direction_mrad"] > 0 for p in pinf["points"])
    ev = rep["evaluation"]
    assert ev["align"] == "se3" and 0 < ev["ate_rmse_percent_of_path"] < 0.2
    assert ev["groundtruth_coverage"] == {"matched_frame_sets": m.num_frames,
                                          "frame_sets": m.num_frames}
    assert rep["scale_arbitrary"] is False
    assert len(rep["keyframes"]) == len(m.keyframes) and len(rep["frames"]) == m.num_frames
    assert Rig.load(out / "rig.yaml").names == seq.rig.names


def test_stage_skips_finished_work_and_overwrites(workspace, tmp_path):
    seq, paths, out = workspace
    before = (out / "model.npz").stat().st_mtime_ns
    reconstruct(None, paths["tracks"], paths["rig"], out)
    assert (out / "model.npz").stat().st_mtime_ns == before
    # an existing folder that is not a finished workspace is not replaced silently
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(OutputError, match="mvba never replaces what it did not write"):
        reconstruct(None, paths["tracks"], paths["rig"], other, overwrite=True)
    assert (other / "keep.txt").is_file()


def _cli(*args):
    return subprocess.run([sys.executable, "-c", "from cli.main import main; main()", *args],
                          cwd=REPO, capture_output=True, text=True, timeout=300)


def test_cli_success_prints_summary(workspace, tmp_path):
    seq, paths, _ = workspace
    r = _cli("reconstruct", str(paths["tracks"]), "--rig", str(paths["rig"]), "--out",
             str(tmp_path / "ws"), "--quiet", "--groundtruth", str(paths["groundtruth"]))
    assert r.returncode == 0, r.stderr
    assert "frame sets registered" in r.stdout and "incremental vs batch" in r.stdout
    assert (tmp_path / "ws" / "report.json").is_file()


def _assert_one_line_error(r, needle):
    assert r.returncode == 1, (r.returncode, r.stdout, r.stderr)
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    err = [ln for ln in lines if ln.startswith("mvba: error:")]
    assert len(err) == 1, r.stderr
    assert needle in err[0], err[0]
    assert "Traceback" not in r.stderr


def test_cli_tracks_of_another_version(workspace, tmp_path):
    seq, paths, _ = workspace
    d = dict(np.load(paths["tracks"], allow_pickle=False))
    d["version"] = np.array(99)
    bad = tmp_path / "tracks.npz"
    np.savez(bad, **d)
    r = _cli("reconstruct", str(bad), "--rig", str(paths["rig"]), "--out", str(tmp_path / "ws"))
    _assert_one_line_error(r, "version 99")
    assert not (tmp_path / "ws").exists()


def test_cli_tracks_of_another_rig(workspace, tmp_path):
    seq, paths, _ = workspace
    rig = seq.rig
    other = Rig(rig.cameras[:2], [(0, 1)])                 # two of the four cameras
    other.save(tmp_path / "rig.yaml")
    r = _cli("reconstruct", str(paths["tracks"]), "--rig", str(tmp_path / "rig.yaml"), "--out",
             str(tmp_path / "ws"))
    _assert_one_line_error(r, "cameras")
    assert not (tmp_path / "ws").exists()


def test_cli_rig_yaml_with_other_image_size(workspace, tmp_path):
    from mvba.synthetic.rigs import scale_rig

    seq, paths, _ = workspace
    scale_rig(seq.rig, 640, 400).save(tmp_path / "rig.yaml")
    r = _cli("reconstruct", str(paths["tracks"]), "--rig", str(tmp_path / "rig.yaml"), "--out",
             str(tmp_path / "ws"))
    _assert_one_line_error(r, "sizes")
    assert not (tmp_path / "ws").exists()


def test_cli_no_stereo_overlap_at_start(tmp_path):
    seq = simulate_observations(ObservationConfig(frames=60, seed=10, no_stereo_frames=60))
    paths = seq.write(tmp_path / "seq")
    r = _cli("reconstruct", str(paths["tracks"]), "--rig", str(paths["rig"]), "--out",
             str(tmp_path / "ws"))
    _assert_one_line_error(r, "no stereo overlap")
    assert not (tmp_path / "ws").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".ws")]


def test_cli_missing_tracks_and_bad_config(tmp_path, workspace):
    seq, paths, _ = workspace
    r = _cli("reconstruct", str(tmp_path / "nope.npz"), "--rig", str(paths["rig"]), "--out",
             str(tmp_path / "ws"))
    _assert_one_line_error(r, "not found")
    cfg = tmp_path / "c.yaml"
    cfg.write_text("keyframes:\n  min_distanse: 2.0\n")
    r = _cli("reconstruct", str(paths["tracks"]), "--rig", str(paths["rig"]), "--out",
             str(tmp_path / "ws"), "--config", str(cfg))
    _assert_one_line_error(r, "min_distanse")


def test_changed_calibration_recomputes_rays(workspace, tmp_path, caplog):
    """Same cameras and sizes, different intrinsics: a warning, rays recomputed from pixels."""
    seq, paths, _ = workspace
    rig = seq.rig
    cam = rig.cameras[0].camera
    p = np.array(cam.params)
    p[0] *= 1.0005
    rig2 = rig.replace_camera(0, camera=cam.with_params(p))
    rig2.save(tmp_path / "rig.yaml")
    assert rig_fingerprint(rig2) != load_tracks(paths["tracks"]).rig_fingerprint
    out = reconstruct(ReconstructConfig(batch=False, plots=False), paths["tracks"],
                      tmp_path / "rig.yaml", tmp_path / "ws")
    rep = json.loads((out / "report.json").read_text())
    assert any("recomputed" in w for w in rep["warnings"])


def test_too_few_registered_frame_sets_writes_nothing(tmp_path):
    """Tracking lost after 30 of 90 frame sets: an error, and no model that looks complete."""
    seq = simulate_observations(ObservationConfig(frames=90, seed=11))
    t = seq.tracks
    keep = t.frame < 30
    lost = t.select(np.flatnonzero(keep))
    with pytest.raises(EstimationError, match="registered"):
        run_reconstruction(lost, seq.rig, ReconstructConfig(batch=False))
    lost.save(tmp_path / "tracks.npz")
    seq.rig.save(tmp_path / "rig.yaml")
    with pytest.raises(EstimationError):
        reconstruct(None, tmp_path / "tracks.npz", tmp_path / "rig.yaml", tmp_path / "ws")
    assert not (tmp_path / "ws").exists()


def _tracks_lost_between(tracks, lost: range) -> Tracks:
    """Every track cut at `lost`: nothing observed in those frame sets, new track ids after them
    (as a KLT tracker without descriptors gives after a fog bank)."""
    keep = np.flatnonzero(~np.isin(tracks.frame, list(lost)))
    out = tracks.select(keep)
    after = out.frame >= lost.stop
    out.track_id = np.where(after, out.track_id + 10 ** 6, out.track_id)
    return out


@pytest.mark.parametrize("cut, main", [(range(45, 50), 0), (range(30, 35), 1)])
def test_new_map_segment_after_total_track_loss(cut, main):
    """All tracks lost for 5 frame sets: a new map from the stereo pairs after the loss (own
    gauge); the model holds the larger segment, the other one is reported with its poses."""
    seq = simulate_observations(ObservationConfig(frames=90, seed=11))
    tracks = _tracks_lost_between(seq.tracks, cut)
    res = run_reconstruction(tracks, seq.rig, ReconstructConfig(batch=False))
    segs = res.segments
    assert [(s["first_frame"], s["init_frame"], s["kept"]) for s in segs] == \
        [(0, 0, True), (cut.stop, cut.stop, True)]      # the lost frame sets: segment 0
    assert [s["in_model"] for s in segs] == [main == 0, main == 1]
    assert segs[0]["registered"] == cut.start and segs[1]["registered"] == 90 - cut.stop
    frames = np.arange(90)
    in_main = frames < cut.start if main == 0 else frames >= cut.stop
    np.testing.assert_array_equal(res.model.registered, in_main)
    assert res.model.keyframes[0] == (0 if main == 0 else cut.stop)
    other = 1 - main
    for f in frames[~in_main]:
        fi = res.frame_stats[f]
        assert not fi["registered"] and fi["reason"] and fi["segment"] == (other if f not in cut
                                                                           else 0)
        assert fi.get("segment_registered", False) == (f not in cut)
    assert res.counts.registered_in_other_segments == segs[other]["registered"]
    assert any("new map segment 1" in w for w in res.warnings)
    # each segment is right in its own datum (SE(3)-aligned: < 1 cm on 2-3.5 m)
    seg_model = res.segment_models[other]
    assert res.segment_models[main] is None and seg_model.keyframes[0] == segs[other]["init_frame"]
    from mvba.reconstruction import evaluate_against_groundtruth

    for m in (res.model, seg_model):
        ev = evaluate_against_groundtruth(m, *seq.rig_from_world())
        # measured 3.6-4.7 mm; 14 mm for the map started at 35, as a run on those tracks alone
        assert 1e-5 < ev["ate_rmse_m"] < 0.006 * ev["path_length_m"], ev["ate_rmse_m"]
    # the new segment is exactly the reconstruction of the tracks from its first frame set on
    start = segs[1]["init_frame"]
    alone = run_reconstruction(tracks.select(np.flatnonzero(tracks.frame >= start)), seq.rig,
                               load_config(ReconstructConfig, {
                                   "batch": False, "min_registered_fraction": 0.0,
                                   "init": {"search_frames": 90}}, source="test"))
    seg1 = res.model if main == 1 else seg_model
    np.testing.assert_array_equal(alone.model.registered, seg1.registered)
    np.testing.assert_allclose(alone.model.rig_from_world_t[start:],
                               seg1.rig_from_world_t[start:], atol=1e-9)
    rows = np.asarray(segs[other]["world_from_rig"])
    np.testing.assert_array_equal(rows[:, 0], frames[seg_model.registered])
    np.testing.assert_allclose(rows[:, 1:4], seg_model.world_from_rig_positions()[
        seg_model.registered], atol=1e-12)


def test_no_new_map_segment_when_switched_off_or_map_reachable():
    seq = simulate_observations(ObservationConfig(frames=90, seed=11))
    tracks = _tracks_lost_between(seq.tracks, range(45, 50))
    cfg = ReconstructConfig(batch=False)
    cfg.init.new_segments = False
    res = run_reconstruction(tracks, seq.rig, cfg)
    assert len(res.segments) == 1 and res.counts.registered == 45
    assert all(fi["reason"] == "too few mapped tracks" for fi in res.frame_stats[45:])
    # the same gap with the track ids kept (tracks resume after it): the old map re-localises
    keep = np.flatnonzero(~np.isin(seq.tracks.frame, list(range(45, 50))))
    res = run_reconstruction(seq.tracks.select(keep), seq.rig, ReconstructConfig(batch=False))
    assert len(res.segments) == 1 and res.counts.registered == 85
    assert res.frame_stats[50]["method"] == "ransac+irls"


def test_empty_tracks_is_an_input_error():
    seq = simulate_observations(ObservationConfig(frames=20, seed=12))
    empty = seq.tracks.select(np.zeros(0, np.int64))
    with pytest.raises(InputError, match="no observations"):
        run_reconstruction(empty, seq.rig)


# ------------------------------------------------------------------------- no stereo pairs
def test_rig_without_stereo_pairs_uses_relative_pose_and_says_scale_is_arbitrary(caplog):
    seq = simulate_observations(ObservationConfig(frames=120, seed=13, stereo_association=0.0))
    rig = Rig(seq.rig.cameras, [])
    res = run_reconstruction(seq.tracks, rig, ReconstructConfig())
    assert res.scale_arbitrary
    assert any("scale is arbitrary" in w for w in res.warnings)
    assert any("scale is arbitrary" in r.getMessage() for r in caplog.records)
    assert res.model.meta["scale_arbitrary"] is True
    ev = evaluate_against_truth(res.model, seq, scale_arbitrary=True)
    assert ev["registered_fraction"] >= 0.95
    assert ev["align"] == "sim3"
    assert ev["ate_rmse_percent"] < 1.0            # up to a similarity, the shape is right
    assert ev["rotation_rmse_gon"] < 0.5


def test_single_camera_rig_fixes_the_scale_gauge():
    """A central rig (one camera): the relative-pose baseline is the unit of length."""
    cfg = ObservationConfig(frames=120, seed=14, rig="mono1", features_per_camera=250)
    seq = simulate_observations(cfg)
    res = run_reconstruction(seq.tracks, seq.rig, ReconstructConfig())
    assert res.scale_arbitrary
    m = res.model
    c = m.world_from_rig_positions()
    assert abs(np.linalg.norm(c[m.keyframes[1]] - c[m.keyframes[0]]) - 1.0) < 0.05
    ev = evaluate_against_truth(m, seq, scale_arbitrary=True)
    assert ev["registered_fraction"] >= 0.9
    assert ev["ate_rmse_percent"] < 2.0


# ------------------------------------------------------------------------- keyframes, config
def test_keyframe_decision_criteria():
    cfg = KeyframeConfig(min_distance=1.0, min_rotation_deg=10.0, min_mapped_tracks=40,
                         min_mapped_fraction=0.3)
    I, z = np.eye(3), np.zeros(3)
    move = lambda d: -np.array([d, 0.0, 0.0])               # noqa: E731 (t of a rig at x = d)
    assert not keyframe_decision(cfg, I, z, I, move(0.5), 100, 100).is_keyframe
    d = keyframe_decision(cfg, I, z, I, move(1.0), 100, 100)
    assert d.is_keyframe and d.reason == "distance" and abs(d.distance - 1.0) < 1e-12
    from mvba.geometry import so3_exp
    R = so3_exp(np.array([0, 0, math.radians(11)]))
    d = keyframe_decision(cfg, I, z, R, z, 100, 100)
    assert d.is_keyframe and d.reason == "rotation" and abs(d.rotation_deg - 11) < 1e-9
    assert keyframe_decision(cfg, I, z, I, z, 39, 100).reason == "tracks"
    assert keyframe_decision(cfg, I, z, I, z, 50, 200).reason == "tracks"
    assert not keyframe_decision(cfg, I, z, I, z, 70, 200).is_keyframe
    cfg.max_frames = 5
    assert keyframe_decision(cfg, I, z, I, z, 70, 200, frames_since_last=5).reason == "interval"


def test_config_file_matches_defaults_and_rejects_unknown_keys(tmp_path):
    cfg = load_config(ReconstructConfig, REPO / "configs" / "reconstruct.yaml")
    assert to_dict(cfg) == to_dict(ReconstructConfig())
    with pytest.raises(ConfigError, match="relin_treshold"):
        load_config(ReconstructConfig, {"ba": {"relin_treshold": 1.0}})
    with pytest.raises(ConfigError, match="min_distance"):
        load_config(ReconstructConfig, {"keyframes": {"min_distance": -1.0}})
    with pytest.raises(ConfigError):
        load_config(ReconstructConfig, {"ba": {"robust_kernel": "l1"}})


def test_cli_summary_names_the_map_segments(tmp_path):
    """The CLI summary says that the map was lost, which segment the model holds and what became
    of the others."""
    seq = simulate_observations(ObservationConfig(frames=90, seed=11))
    _tracks_lost_between(seq.tracks, range(30, 35)).save(tmp_path / "tracks.npz")
    seq.rig.save(tmp_path / "rig.yaml")
    r = _cli("reconstruct", str(tmp_path / "tracks.npz"), "--rig", str(tmp_path / "rig.yaml"),
             "--out", str(tmp_path / "ws"), "--quiet")
    assert r.returncode == 0, r.stderr
    line = [ln for ln in r.stdout.splitlines() if "map segments (" in ln]
    assert line == ["  2 map segments (map lost, new map started): the model holds segment 1 "
                    "(frame sets 35..89); segment 0: 30 registered"], r.stdout


def test_batched_resection_equals_one_by_one():
    """`refine_rig_poses` (the final re-resection, vectorised over frame sets) takes the same
    decisions and gives the same poses as `refine_rig_pose` frame set by frame set, with
    outliers, points at infinity, a frame set with too few rays and one that cannot converge."""
    from mvba.estimation.resection import refine_rig_pose, refine_rig_poses
    from mvba.geometry import from_direction, from_euclidean, null_space, se3_exp
    from mvba.synthetic.rigs import rig_preset

    rng = np.random.default_rng(4)
    Rc, tc = rig_preset("uav4").cam_from_rig_arrays()
    Xs, rays, cams, frs, sig, pR, pt_, truth = [], [], [], [], [], [], [], []
    for m in range(12):
        R, t = se3_exp(np.r_[rng.normal(0, 0.3, 3), rng.normal(0, 2, 3)])
        n = 2 if m == 5 else int(rng.integers(20, 80))
        P = rng.normal(0, 8, (n, 3))
        X = np.vstack([from_euclidean(P[: n - n // 5]), from_direction(P[n - n // 5:])])
        c = rng.integers(0, len(Rc), n)
        d = (Rc[c] @ (X[:, :3] @ R.T + X[:, 3:] * t)[:, :, None])[:, :, 0] + X[:, 3:] * tc[c]
        u = d / np.linalg.norm(d, axis=1, keepdims=True)
        s = 2e-3 * (1 + rng.random(n))
        u = u + (null_space(u) @ (rng.normal(0, 1, (n, 2, 1)) * s[:, None, None]))[:, :, 0]
        bad = rng.random(n) < 0.1
        u[bad] += rng.normal(0, 0.2, (bad.sum(), 3))
        dR, dt = se3_exp(np.r_[rng.normal(0, 0.01, 3), rng.normal(0, 0.05, 3)] *
                         (30 if m == 7 else 1))
        Xs.append(X), rays.append(u), cams.append(c), frs.append(np.full(n, m)), sig.append(s)
        pR.append(dR @ R), pt_.append(dR @ t + dt), truth.append((R, t))
    kw = dict(kernel="huber", max_iterations=4, outlier_k=3.5, min_inliers=6)
    many = refine_rig_poses(np.vstack(Xs), np.vstack(rays), np.concatenate(cams), (Rc, tc),
                            np.concatenate(frs), np.array(pR), np.array(pt_),
                            np.concatenate(sig), **kw)
    ok = 0
    for m, res in enumerate(many):
        one = refine_rig_pose(Xs[m], rays[m], cams[m], (Rc, tc), (pR[m], pt_[m]), sig[m], **kw)
        assert (res.success, res.reason, res.iterations) == (one.success, one.reason,
                                                           one.iterations)
        np.testing.assert_array_equal(res.inliers, one.inliers)
        np.testing.assert_allclose(res.rig_from_world_R, one.rig_from_world_R, atol=1e-12)
        np.testing.assert_allclose(res.rig_from_world_t, one.rig_from_world_t, atol=1e-10)
        if one.success:
            np.testing.assert_allclose(res.sigma0, one.sigma0, rtol=1e-9)
            np.testing.assert_allclose(res.cov, one.cov, rtol=1e-7, atol=1e-14)
            ok += 1
    assert ok == 10 and not many[5].success and "not converged" in many[7].reason


def test_points_ply_coloured_from_the_images(workspace, tmp_path):
    """With the sequence's images (`images`, as `mvba run` and `--images` pass them) the
    workspace's points.ply takes the images' colours (the median of the pixels under each
    point's keyframe observations, as the COLMAP export) and report.json says how many;
    without them it stays grey by height (the workspace fixture)."""
    import cv2

    from mvba.io.colmap import image_point_colours
    from mvba.io.ply import point_cloud_arrays, read_ply

    seq, paths, out = workspace
    _, grey, far0 = read_ply(out / "points.ply")
    assert np.all(grey[far0 == 0, 0] == grey[far0 == 0, 1])
    m = SparseModel.load(out)
    images = tmp_path / "images"
    rng = np.random.default_rng(2)
    for rc in m.rig.cameras:
        (images / rc.name).mkdir(parents=True)
        for f in m.keyframes.tolist():         # only keyframes carry observations
            img = rng.integers(0, 256, (rc.camera.height, rc.camera.width, 3), np.uint8)
            cv2.imwrite(str(images / rc.name / f"{m.frame_names[f]}.png"), img)
    ws = reconstruct(ReconstructConfig(images=str(images), plots=False), paths["tracks"],
                     paths["rig"], tmp_path / "ws")
    m2 = SparseModel.load(ws)
    pos, col, far = read_ply(ws / "points.ply")
    rgb, seen = image_point_colours(m2, images)
    rows = point_cloud_arrays(m2)[3]
    use = seen[rows] & (far == 0)
    rep = json.loads((ws / "report.json").read_text())
    assert rep["points_ply"]["coloured_from_images"] == int(use.sum()) > 100
    np.testing.assert_array_equal(col[use], rgb[rows[use]])
    assert np.mean(col[use, 0] != col[use, 1]) > 0.9            # not grey


def test_exact_ray_weighting_in_the_incremental_and_mvba_batch(clean):
    """``ray_weighting: exact``: every BA factor carries the 2x2 square-root information of its
    pixel (`CameraModel.ray_sqrt_information`), the incremental agrees with its own batch as
    tightly as the isotropic one, the trajectory stays in the isotropic one's window, and
    `mvba_batch` takes the weighting from the model's config."""
    from mvba.compare import mvba_batch
    from mvba.reconstruction import ray_sqrt_information

    seq, iso, ev_iso = clean
    res = run_reconstruction(seq.tracks, seq.rig, ReconstructConfig(ray_weighting="exact"))
    ba = res.solver
    tracks = seq.tracks.sorted()
    rows = res.solver_factor_rows
    n = ba.factors.n
    assert len(rows) == n
    W = ray_sqrt_information(seq.rig, tracks.camera[rows], tracks.pixel[rows], np.ones(n))
    np.testing.assert_allclose(ba.factors.W[:n], W, rtol=1e-12, atol=0)
    # not the isotropic weights: the fisheye's radial and tangential sigmas differ
    iso_W = np.eye(2) / iso.solver.factors.sigma[:iso.solver.factors.n, None, None]
    assert not np.allclose(np.linalg.svd(W, compute_uv=False)[:, 0],
                           np.linalg.svd(W, compute_uv=False)[:, 1], rtol=1e-3)
    assert np.allclose(iso.solver.factors.W[:iso.solver.factors.n], iso_W)
    b = res.batch
    assert b.converged and b.max_position_deviation_m < 0.01
    assert b.max_rotation_deviation_gon < 0.02
    ev = evaluate_against_truth(res.model, seq)
    assert 0.5 * ev_iso["ate_rmse_m"] <= ev["ate_rmse_m"] <= 1.5 * ev_iso["ate_rmse_m"]
    assert res.model.meta["config"]["ray_weighting"] == "exact"
    mb_exact, mb_iso = mvba_batch(res.model), mvba_batch(res.model, ray_weighting="isotropic")
    dev = np.abs(mb_exact["t"] - mb_iso["t"]).max()
    assert 1e-6 < dev < 0.01          # a different (close) estimator, not the same solve
    with pytest.raises(ConfigError, match="ray_weighting"):
        ReconstructConfig(ray_weighting="anisotropic").validate()


def test_keyframe_poses_that_lost_every_ray_are_warned_once_per_increase():
    """The solver holds a keyframe pose whose rays were all rejected (`held_poses`); the
    pipeline says so in its warnings, once per new such pose, not at every keyframe."""
    from mvba.reconstruction import _Pipeline

    P = object.__new__(_Pipeline)          # only the warning state is needed
    P.warnings, P.held_poses_warned = [], 0
    for f, held in ((10, 0), (11, 1), (12, 1), (13, 3), (14, 2)):
        P._warn_held_poses(f, held)
    assert len(P.warnings) == 2
    assert P.warnings[0].startswith("frame set 11: 1 keyframe pose(s) without an active ray")
    assert P.warnings[1].startswith("frame set 13: 3 keyframe pose(s)")
