"""`mvba run` on the bundled sample: every stage chained with the rig it calibrated, results
checked against the ground truth (windows: docs/calibration.md, "The sample calibration set")."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cli.main import cli

SAMPLE_DATA = Path(__file__).resolve().parents[1] / "sample_data"

# Measured on sample_data/calib (23 frame sets of the ChArUco room, seed 1) and on seeds 2, 3
# of the same config (worst camera per set; cam_from_rig of cam1..3 in cam0's frame):
# rotation 0.0072 / 0.0029 / 0.0025 deg, translation 0.098 / 0.152 / 0.108 mm, focal 0.010 /
# 0.013 / 0.006 %, principal point 0.018 / 0.009 / 0.009 px; errors over calibrate's own sigma
# (the sandwich covariance), RMS per set: rotation 1.62 / 0.89 / 0.86, translation 1.39 / 1.32 /
# 1.15 (white covariance: 1.96 / 1.05 / 1.06, 1.65 / 1.40 / 1.15). The windows hold the
# spread of the three sets; their upper ends are issue 3's targets where those are tighter.
ROT_DEG = (0.0015, 0.010)            # worst camera's cam_from_cam0 rotation error
ROT_CAM_DEG = 0.010                  # every camera
TRANS_MM = (0.04, 0.30)              # worst camera's translation error
FOCAL_PERCENT = (0.003, 0.03)        # worst focal length error
PP_PX = (0.004, 0.04)                # worst principal point error
Z_RMS = (0.5, 3.0)                   # RMS of the errors over the reported sigma
# reconstruct with that rig, camera 0's trajectory against the truth (40 frame sets, 5.70 m):
# ATE 0.014 %, Sim(3) scale error +0.027 %; with the rigs of seeds 2, 3 and of a 25-frame room
# 0.031 / 0.034 / 0.054 %, +0.097 / -0.108 / +0.179 %; with the true rig 0.026 %, +0.078 %
ATE_PERCENT = (0.005, 0.06)          # issue 12's target: <= 0.1 %
SCALE_ERROR_PERCENT = 0.2            # |Sim(3) scale - 1|: issue 12's target, the spread's max


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory):
    if not (SAMPLE_DATA / "uav" / "rig.yaml").is_file():
        pytest.fail("sample_data/uav is missing: the bundled sample must be in the repository")
    out = tmp_path_factory.mktemp("run") / "run"
    result = CliRunner().invoke(cli, ["run", "--out", str(out), "--no-reference", "--quiet"])
    assert result.exit_code == 0, result.output
    return out, result.output


def _worst(rows, key):
    return max(max(np.atleast_1d(r[key])) for r in rows)


@pytest.mark.slow
def test_mvba_run_on_sample_data(sample_run):
    out, output = sample_run
    for stage in ("calibrate", "track", "reconstruct", "export", "compare-batch"):
        assert f"{stage}:" in output
    assert f"results are in {out}" in output
    assert "reconstruct vs ground truth (cam0 trajectory" in output
    import pycolmap

    rec = pycolmap.Reconstruction(str(out / "reconstruction" / "colmap"))
    assert rec.num_reg_images() >= 0.95 * 40 * 4 and rec.num_points3D() > 100
    # a second run reuses every finished stage
    again = CliRunner().invoke(cli, ["run", "--out", str(out), "--no-reference", "--quiet"])
    assert again.exit_code == 0, again.output


@pytest.mark.slow
def test_mvba_run_calibration_against_truth(sample_run):
    """The calibration room of sample_data/calib against the rig it was rendered with."""
    out, _ = sample_run
    calib = json.loads((out / "calibration" / "calibration_vs_rig.json").read_text())
    rows, others = calib["cameras"], calib["cameras"][1:]
    assert ROT_DEG[0] <= _worst(others, "rotation_error_deg") <= ROT_DEG[1], others
    assert all(r["rotation_error_deg"] <= ROT_CAM_DEG for r in others), others
    assert TRANS_MM[0] <= _worst(others, "translation_error_mm") <= TRANS_MM[1], others
    assert FOCAL_PERCENT[0] <= _worst(rows, "focal_error_percent") <= FOCAL_PERCENT[1], rows
    assert PP_PX[0] <= _worst(rows, "principal_point_error_px") <= PP_PX[1], rows
    for key in ("rotation_over_sigma", "translation_over_sigma"):
        z = np.array([r[key] for r in others]).ravel()
        assert Z_RMS[0] <= np.sqrt(np.mean(z ** 2)) <= Z_RMS[1], (key, z)


@pytest.mark.slow
def test_mvba_run_uses_its_calibration_and_evaluates_in_camera_0(sample_run):
    """Track, reconstruct and compare-batch ran with the calibrated rig (rig frame = cam0), so
    the trajectories are compared with the truth as camera 0's trajectory, in both stages."""
    out, _ = sample_run
    report = json.loads((out / "reconstruction" / "report.json").read_text())
    assert report["inputs"]["rig"] == str(out / "calibration" / "rig.yaml")
    from mvba.rig import Rig
    from mvba.tracking import load_tracks
    from mvba.tracking.store import rig_fingerprint

    tracks = load_tracks(out / "tracks" / "tracks.npz")
    calibrated = Rig.load(out / "calibration" / "rig.yaml")
    assert tracks.rig_fingerprint == rig_fingerprint(calibrated)
    assert tracks.rig_fingerprint != rig_fingerprint(Rig.load(SAMPLE_DATA / "uav" / "rig.yaml"))
    ev = report["evaluation"]
    assert ev["frame"]["kind"] == "camera" and ev["frame"]["name"] == "cam0"
    assert ev["frames"] == 40 and len(report["keyframes"]) >= 4
    assert ATE_PERCENT[0] <= ev["ate_rmse_percent_of_path"] <= ATE_PERCENT[1], ev
    comparison = json.loads((out / "reconstruction" / "comparison.json").read_text())
    gt = comparison["ground_truth"]
    assert gt["frame"]["kind"] == "camera"
    inc = gt["incremental"]["all_frame_sets"]
    # the same frame, frame sets and alignment as report.json: the same ATE
    assert inc["ate_se3"]["rmse"] == pytest.approx(ev["ate_rmse_m"], rel=1e-9)
    assert abs(1.0 / inc["ate_sim3"]["scale"] - 1.0) <= SCALE_ERROR_PERCENT / 100, inc
    assert gt["ceres_batch"]["keyframes"]["status"] == "ok"
    check = json.loads((out / "calibration" / "batch_calibration_vs_rig.json").read_text())
    assert [r["camera"] for r in check["cameras"]] == ["cam0", "cam1", "cam2", "cam3"]


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="issue 12: the Ceres batch meets ATE (0.017 %) and scale "
                   "(-0.029 %) but holds the rotations the 6-keyframe flight does not determine "
                   "at the calibration: cam1/cam2/cam3 about x -1.8 / +2.1 / +3.7 sigma of "
                   "calibrate's sandwich sigma (white sigma: 2.3 / 2.4 / 4.5), 0.0033 / 0.0045 "
                   "/ 0.0072 deg; the common tilt of camera 0 by the corners' heavy-tailed, "
                   "rim-weighted errors, not a bias (docs/calibration.md, 'Honest sigma'); "
                   "remove this mark when they are within 2 sigma")
def test_mvba_run_compare_batch_meets_issue_12_targets(sample_run):
    """Issue 12's targets after compare-batch with the user's own calibration: camera-0 ATE
    <= 0.05 % of the path, scale error <= 0.2 %, refined relative rotations within 0.01 deg
    and 2 sigma (the batch's own) of the truth."""
    out, _ = sample_run
    comparison = json.loads((out / "reconstruction" / "comparison.json").read_text())
    kf = comparison["ground_truth"]["ceres_batch"]["keyframes"]
    assert kf["ate_se3"]["rmse"] / kf["path_length_m"] <= 0.05 / 100, kf["ate_se3"]
    assert abs(1.0 / kf["ate_sim3"]["scale"] - 1.0) <= 0.2 / 100, kf["ate_sim3"]
    rows = json.loads((out / "calibration" / "batch_calibration_vs_rig.json").read_text())
    for r in rows["cameras"][1:]:
        assert r["rotation_error_deg"] <= 0.01, r
        assert np.all(np.abs(r["rotation_over_sigma"]) <= 2), r


def test_mvba_run_missing_sequence(tmp_path):
    p = subprocess.run([sys.executable, "-c", "from cli.main import main; main()", "run",
                        str(tmp_path / "nope"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert p.returncode == 1
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "sequence folder not found" in lines[0], p.stderr
    assert not (tmp_path / "o").exists()


def test_with_room_boards_lists_the_rendered_boards_in_order(tmp_path):
    from mvba.calibration import CalibrationConfig
    from mvba.pipeline import with_room_boards

    target = tmp_path / "target.yaml"
    for name in ("target.yaml", "target_board2.yaml", "target_board10.yaml",
                 "target_board1.yaml", "other_board3.yaml", "target_board4x.yaml"):
        (tmp_path / name).write_text("type: chessboard\n")
    cfg = with_room_boards(CalibrationConfig(), target)
    assert cfg.extra_targets == [str(tmp_path / f"target_board{j}.yaml") for j in (1, 2, 10)]
    given = CalibrationConfig(extra_targets=["mine.yaml"])
    assert with_room_boards(given, target).extra_targets == ["mine.yaml"]
    alone = tmp_path / "alone"
    alone.mkdir()
    assert with_room_boards(CalibrationConfig(), alone / "t.yaml").extra_targets == []


def test_stage_rig_is_the_calibrated_rig_when_there_is_one(tmp_path):
    from mvba.pipeline import stage_rig

    assert stage_rig({"calibrate": tmp_path / "c" / "rig.yaml"}, tmp_path) == \
        tmp_path / "c" / "rig.yaml"
    assert stage_rig({}, tmp_path) == tmp_path / "rig.yaml"


def test_compare_rigs_errors_over_sigma_of_a_perturbed_rig(tmp_path):
    """A rig in camera 0's frame with a sigma block, cam1 rotated by 2 sigma about x and moved
    by -3 sigma along z: compare_rigs reports those errors and ratios per axis."""
    from mvba.geometry.pose import Rigid3
    from mvba.pipeline import compare_rigs
    from mvba.rig import CalibrationSigma
    from mvba.synthetic.rigs import rig_preset

    truth = rig_preset("stereo2")
    r0 = truth.cameras[0].cam_from_rig.inverse()
    est = truth
    for i, cam in enumerate(truth.cameras):
        est = est.replace_camera(i, cam_from_rig=cam.cam_from_rig @ r0)
    sig = CalibrationSigma(np.full(8, 0.02), np.full(3, 1e-4), np.full(3, 2e-4))
    c1 = est.cameras[1]
    moved = Rigid3.exp([2e-4, 0, 0, 0, 0, 0]) @ c1.cam_from_rig
    moved = Rigid3(moved.rotation_wxyz, c1.cam_from_rig.translation + [0, 0, -6e-4])
    est = est.replace_camera(1, cam_from_rig=moved, sigma=sig)
    truth.save(tmp_path / "truth.yaml")
    est.save(tmp_path / "est.yaml")
    rows = json.loads(compare_rigs(tmp_path / "est.yaml", tmp_path / "truth.yaml",
                                   tmp_path / "c.json").read_text())["cameras"]
    r = rows[1]
    assert r["rotation_over_sigma"] == pytest.approx([2, 0, 0], abs=1e-3)
    assert r["translation_over_sigma"] == pytest.approx([0, 0, -3], abs=1e-3)
    assert r["translation_error_mm"] == pytest.approx(0.6, abs=1e-4)
    assert r["focal_over_sigma"] == pytest.approx([0, 0], abs=1e-9)
    assert "rotation_over_sigma" not in rows[0]          # camera 0: no sigma block


# ------------------------------------------------------------------ the quality table
def _projected_model(seed: int = 0):
    """A SparseModel on the sample rig: 3 frame sets, 40 finite points and 10 at infinity,
    every observation the exact projection of its point (valid rays only)."""
    from mvba.geometry.pose import Rigid3
    from mvba.model import SparseModel
    from mvba.quality import reprojection_errors
    from mvba.rig import Rig

    rng = np.random.default_rng(seed)
    rig = Rig.load(SAMPLE_DATA / "uav" / "rig.yaml")
    F = 3
    poses = [Rigid3.exp(np.r_[rng.normal(0, 0.05, 3), rng.normal(0, 0.3, 3)]) for _ in range(F)]
    X = np.c_[rng.normal(0, 4, (50, 3)), np.ones(50)]
    X[40:, 3] = 0.0                                               # directions only
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    of, oc, op = [a.ravel() for a in np.meshgrid(range(F), range(len(rig)), range(50),
                                                 indexing="ij")]
    model = SparseModel(rig, [f"{i:06d}" for i in range(F)], np.arange(F) * 0.1,
                        np.stack([p.rotation_matrix for p in poses]),
                        np.stack([p.translation for p in poses]), np.arange(F),
                        np.arange(50), X, of, oc, op, np.zeros((len(of), 2)))
    # measured pixel = projection by the camera model, computed one observation at a time
    pix = np.full((len(of), 2), np.nan)
    for o in range(len(of)):
        cam_from_world = rig.cameras[oc[o]].cam_from_rig @ poses[of[o]]
        ray = cam_from_world.apply_homogeneous(X[op[o]])[:3]
        p, ok = rig.cameras[oc[o]].camera.project(ray)
        pix[o] = p if ok else np.nan
    keep = np.all(np.isfinite(pix), axis=1)
    model = SparseModel(rig, model.frame_names, model.timestamps, model.rig_from_world_R,
                        model.rig_from_world_t, model.keyframes, model.point_ids, X,
                        of[keep], oc[keep], op[keep], pix[keep])
    assert np.all(np.isfinite(reprojection_errors(model)))
    return model


def test_reprojection_errors_zero_for_exact_and_known_offsets():
    """Exact projections (points at infinity by rotation only) -> 0 px; each observation moved
    by a random offset -> exactly its length."""
    from mvba.quality import reprojection_errors

    for seed in range(3):
        model = _projected_model(seed)
        assert model.obs_point.size > 100 and np.any(model.points[model.obs_point, 3] == 0)
        assert np.max(reprojection_errors(model)) < 1e-9
        off = np.random.default_rng(seed).normal(0, 2, model.obs_pixel.shape)
        model.obs_pixel = model.obs_pixel + off
        assert reprojection_errors(model) == pytest.approx(np.linalg.norm(off, axis=1),
                                                            abs=1e-9)


def test_correlation_kinds():
    from mvba.quality import correlation_kind

    assert correlation_kind("cam3.k3", "cam3.k4") == "one camera's distortion"
    assert correlation_kind("cam0.fx", "cam0.fy") == "fx ~ fy"
    assert correlation_kind("board1.board0_from_board.rx",
                            "board3.board0_from_board.ty") == "board poses"
    for a, b in (("cam0.k1", "cam1.k1"), ("cam0.cx", "cam0.k1"),
                 ("cam1.cam_from_rig.tx", "cam1.fx"), ("cam0.fx", "cam1.fx")):
        assert correlation_kind(a, b) == "structural", (a, b)


def test_calibrate_warns_only_about_correlations_beyond_the_harmless_kinds():
    """The sample's 23 pairs (distortion coefficients, fx ~ fy, board poses) are listed in the
    report but not warned about (the quality table grades them good); a pair with the
    principal point or a cam_from_rig is, naming the strongest such pair."""
    from mvba.calibration.correlations import correlation_warning

    harmless = [dict(a="cam1.k3", b="cam1.k4", rho=-0.993), dict(a="cam0.fx", b="cam0.fy",
                rho=0.99), dict(a="board1.board0_from_board.rx",
                                 b="board2.board0_from_board.ty", rho=0.97)]
    assert correlation_warning(harmless, 0.95) is None
    assert correlation_warning([], 0.95) is None
    weak = [harmless[0], dict(a="cam2.cam_from_rig.tx", b="cam2.cx", rho=0.96), harmless[1],
            dict(a="cam0.cx", b="cam0.k1", rho=0.955)]
    msg = correlation_warning(weak, 0.95)
    assert msg.startswith("2 parameter pairs correlate with |rho| > 0.95 beyond the harmless")
    assert "cam2.cam_from_rig.tx ~ cam2.cx, rho = 0.960" in msg and "2 more within" in msg


def test_grade_and_table_text():
    from mvba.quality import RunQuality, gon_deg, grade

    assert gon_deg(0.059) == "0.0590 gon (0.0531 deg)"
    assert gon_deg(2.9e-5) == "0.029 mgon (0.026 mdeg)"

    assert [grade(v, 1, 3) for v in (0.5, 1.0, 2.0, 3.5, None, float("nan"))] == \
        ["good", "good", "check", "bad", "check", "check"]
    q = RunQuality("out")
    q.add("truth", "ATE", 0.2, "%", "0.2 %", "check", "meaning of the ATE")
    q.add("calibrate", "RMS", 0.1, "px", "0.1 px", "good", "meaning of the RMS")
    assert q.worst == "check"
    text = str(q).splitlines()
    assert "overall: check" in text[0]
    assert "GOOD" in text[1] and "calibrate: RMS" in text[1]     # stages in pipeline order
    assert "CHECK" in text[3] and text[4].strip() == "meaning of the ATE"
    d = q.to_dict()
    assert d["overall"] == "check" and [f["name"] for f in d["figures"]] == ["RMS", "ATE"]
    with pytest.raises(ValueError):
        q.add("truth", "x", 1, "", "1", "fine", "")


def test_run_summary_refuses_a_foreign_file(tmp_path):
    from mvba.errors import OutputError
    from mvba.pipeline import run_summary

    (tmp_path / "run_summary.json").write_text('{"mine": 1}\n')
    with pytest.raises(OutputError, match="not written by mvba"):
        run_summary({}, tmp_path)
    assert (tmp_path / "run_summary.json").read_text() == '{"mine": 1}\n'


@pytest.mark.slow
def test_mvba_run_prints_and_writes_the_quality_table(sample_run):
    """The table's figures are those of the stage files (ATE, counts), each with a verdict and
    a stated threshold; on the sample every figure is within its threshold."""
    out, output = sample_run
    summary = json.loads((out / "run_summary.json").read_text())
    assert summary["format"] == "mvba-run-summary"
    figs = {f"{f['stage']}: {f['name']}": f for f in summary["figures"]}
    report = json.loads((out / "reconstruction" / "report.json").read_text())
    n, ev = report["counts"], report["evaluation"]
    assert figs["reconstruct: frame sets registered"]["text"].startswith(
        f"{n['registered']} of {n['frames']}")
    assert figs["reconstruct: points"]["text"] == \
        f"{n['points'] - n['points_at_infinity']} finite, {n['points_at_infinity']} at infinity"
    ate = figs["truth: reconstruct vs ground truth (cam0 trajectory)"]
    assert ate["value"] == pytest.approx(ev["ate_rmse_percent_of_path"])
    assert 0.0 < figs["reconstruct: reprojection RMS"]["value"] < 1.0
    for key in ("calibrate: reprojection RMS", "calibrate: parameter correlations",
                "calibrate: calibration sigma (worst)",
                "compare-batch: incremental vs Ceres batch (calibrating)",
                "compare-batch: Ceres batch reprojection RMS"):
        assert key in figs, sorted(figs)
    for f in summary["figures"]:
        assert f["verdict"] in ("good", "info"), f
        assert f["verdict"] == "info" or "good" in f["meaning"], f
    assert "quality summary (overall: good" in output
    assert "parameter correlations" in output and "harmless" in output


def test_quality_table_of_a_partial_run_reads_what_is_there(tmp_path):
    """A workspace without ground truth and a comparison.json of unexpected content: the rows
    that can be read, and a 'check' row naming the file that could not (no exception)."""
    from mvba.quality import run_quality

    model = _projected_model(1)
    ws = model.save(tmp_path / "reconstruction")
    (ws / "report.json").write_text(json.dumps({"counts": {
        "frames": 3, "registered": 3, "segments": 1, "keyframes": 3,
        "points": 50, "points_at_infinity": 10}}))
    (ws / "comparison.json").write_text(json.dumps({"incremental_vs_batch": {"x": 1}}))
    q = run_quality({"reconstruct": ws, "compare-batch": ws / "comparison.json"}, tmp_path)
    figs = {f.name: f for f in q.figures}
    assert figs["frame sets registered"].verdict == "good"
    assert figs["points"].text == "40 finite, 10 at infinity"
    assert figs["reprojection RMS"].value < 1e-9                  # exact projections
    bad = figs["figures of comparison.json"]
    assert bad.verdict == "check" and "unexpected content" in bad.meaning
    assert q.worst == "check" and not any(f.stage == "truth" for f in q.figures)


@pytest.mark.slow
def test_mvba_view_of_the_sample_run_holds_its_counts(sample_run, tmp_path):
    """`mvba view OUT --save` on the sample run: as many finite points, sky directions and
    status lines as report.json counts, a frustum per keyframe and camera; the points in the
    images' colours (`mvba run` colours points.ply from the sequence)."""
    pytest.importorskip("rerun")
    from mvba.viewer import read_recording

    out, _ = sample_run
    rrd = tmp_path / "run.rrd"
    r = CliRunner().invoke(cli, ["view", str(out), "--save", str(rrd)])
    assert r.exit_code == 0, r.output
    report = json.loads((out / "reconstruction" / "report.json").read_text())
    n = report["counts"]
    assert report["points_ply"]["coloured_from_images"] > 0.9 * (n["points"]
                                                                 - n["points_at_infinity"])
    rec = read_recording(rrd)

    def rows(entity, column):
        return [v for b in rec[entity] for v in b.column(column).to_pylist()]

    assert len(rows("/world/points", "Points3D:positions")[0]) == \
        n["points"] - n["points_at_infinity"]
    assert len(rows("/world/sky", "Points3D:positions")[0]) == n["points_at_infinity"]
    from mvba.io.ply import read_ply

    _, col, far = read_ply(out / "reconstruction" / "points.ply")
    rgba = (col[far == 0].astype(np.uint64) << np.array([24, 16, 8], np.uint64)).sum(1) + 255
    np.testing.assert_array_equal(rows("/world/points", "Points3D:colors")[0], rgba)
    assert len(rows("/status", "TextLog:text")) == n["frames"]
    assert len(rows("/world/rig", "frame_set")) == n["registered"]
    cams = [e for e in rec if e.startswith("/world/keyframe/") and e.count("/") == 4]
    assert len(cams) == 4 * n["keyframes"]


def test_mvba_run_refuses_a_calibration_set_it_would_skip(tmp_path):
    """--calib (or --target) with --no-calibrate would be silently ignored: one line, exit 1,
    nothing written."""
    from _cli import message_lines, run_cli

    for extra in (["--calib", str(tmp_path)], ["--target", str(tmp_path / "board.yaml")]):
        code, err = run_cli(["run", "--no-calibrate", *extra, "--out", str(tmp_path / "o")])
        lines = message_lines(err)
        assert code == 1 and len(lines) == 1, err
        assert "--no-calibrate skips the calibration" in lines[0] and extra[0] in lines[0]
        assert not (tmp_path / "o").exists()


def test_run_config_paths_are_relative_to_the_config_file(tmp_path):
    from mvba.config import load_config
    from mvba.pipeline import RunConfig

    folder = tmp_path / "cfgs"
    folder.mkdir()
    (folder / "run.yaml").write_text("track_config: track.yaml\n"
                                     f"compare_config: {tmp_path / 'abs.yaml'}\n")
    cfg = load_config(RunConfig, folder / "run.yaml").relative_to(folder)
    assert cfg.track_config == str(folder / "track.yaml")
    assert cfg.compare_config == str(tmp_path / "abs.yaml")      # absolute paths kept
    assert cfg.reconstruct_config is None and cfg.calibrate_config is None
