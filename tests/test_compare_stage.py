"""The compare-batch and export stages on a synthetic workspace, and their CLI commands."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pycolmap")

from click.testing import CliRunner  # noqa: E402

from mvba.compare import CompareConfig, compare_batch, export  # noqa: E402
from mvba.errors import InputError, OutputError  # noqa: E402
from mvba.evaluation.synthetic_model import make_sparse_model  # noqa: E402
from mvba.io.tum import Trajectory, read_tum, write_tum  # noqa: E402


def _fast_config(**kw) -> CompareConfig:
    """The workspace's rig.yaml is perturbed (as an incremental solution's calibration is off)
    and has no sigma blocks: the calibrating batch from the data alone (`rig_prior: none`;
    the default would hold the calibration, `test_cli_summary_says_the_calibration_is_held`)."""
    cfg = CompareConfig(**kw)
    cfg.ceres.rig_prior = "none"
    return cfg


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("cmp")
    est, truth = make_sparse_model(seed=7, num_frames=8, num_points=500, rig_radius=0.6,
                                   pixel_sigma=0.3)
    ws = root / "ws"
    est.save(ws)
    seq = root / "seq"
    seq.mkdir()
    write_tum(seq / "groundtruth.txt",
              Trajectory.from_rig_from_world(est.timestamps, truth.rig_from_world_R,
                                             truth.rig_from_world_t))
    digest = hashlib.sha256((ws / "model.npz").read_bytes()).hexdigest()
    path = compare_batch(_fast_config(), ws, sequence_dir=seq)
    return {"ws": ws, "seq": seq, "est": est, "truth": truth, "json": path, "digest": digest}


def test_comparison_json_contents(workspace):
    d = json.loads(Path(workspace["json"]).read_text())
    est = workspace["est"]
    K = len(est.keyframes)
    sol = d["solutions"]
    assert sol["incremental"]["status"] == "ok"
    assert sol["ceres_batch"]["status"] == "ok"
    assert sol["mvba_batch"]["status"] == "ok"
    # no images in the sequence folder: the reference fails with a one-line reason, the stage
    # completes
    assert sol["pycolmap_reference"]["status"] == "failed"
    assert "no images" in sol["pycolmap_reference"]["error"]
    # handover counts per camera and reason are part of the Ceres entry
    lo = sol["ceres_batch"]["handover"]["observations_left_out"]
    assert set(lo["ray_beyond_colmap_limit"]) == set(est.rig.names)
    # incremental vs batch: per keyframe x, y, z, angle with sigmas, max and RMS
    for name in ("ceres_batch", "mvba_batch"):
        dev = d["incremental_vs_batch"][name]
        pk = dev["per_keyframe"]
        for key in ("dx", "dy", "dz", "angle_gon", "sigma_x", "dx_norm", "angle_norm"):
            assert len(pk[key]) == K, key
        sm = dev["summary"]
        assert sm["dx"]["max_abs"] >= sm["dx"]["rms"] > 0
        assert pk["dx"][0] == pytest.approx(0.0, abs=1e-9)      # shared datum
    # the perturbed "incremental" input is ~1 cm off; the batches are closer to the truth
    gt = d["ground_truth"]
    assert gt["available"]
    inc = gt["incremental"]["keyframes"]["ate_se3"]["rmse"]
    cer = gt["ceres_batch"]["keyframes"]["ate_se3"]["rmse"]
    assert 0.0005 < cer < inc < 0.05
    assert 0.99 < gt["ceres_batch"]["keyframes"]["ate_sim3"]["scale"] < 1.01
    assert gt["ceres_batch"]["keyframes"]["rpe"]["translation"]["n"] == K - 1
    # calibration changes with sigma for every camera and parameter
    ch = d["calibration_changes"]
    assert [c["camera"] for c in ch] == est.rig.names
    assert all(s is not None and s > 0 for s in ch[1]["sigma"])
    # run times side by side
    t = d["timings_s"]
    for key in ("ceres_batch_solve_s", "ceres_batch_covariance_s", "mvba_batch_s",
                "compare_total_s"):
        assert t[key] > 0, key


def test_outputs_written_and_incremental_untouched(workspace):
    ws = workspace["ws"]
    for name in ("compare_deviations.png", "compare_trajectory.png", "compare_calibration.png",
                 "compare_timings.png"):
        data = (ws / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name
    assert hashlib.sha256((ws / "model.npz").read_bytes()).hexdigest() == workspace["digest"]
    # the refined model is a workspace of its own (exportable), with its COLMAP model and log
    from mvba.model import SparseModel

    b = SparseModel.load(ws / "batch_ceres")
    assert b.pose_cov is not None and "ceres_batch" in b.meta
    assert (ws / "batch_ceres" / "colmap" / "frames.bin").is_file()
    assert (ws / "batch_ceres" / "ceres.log").is_file()


def test_rerun_skips_unless_overwrite(workspace):
    p = Path(workspace["json"])
    mtime = p.stat().st_mtime_ns
    again = compare_batch(_fast_config(), workspace["ws"], sequence_dir=workspace["seq"])
    assert again == p and p.stat().st_mtime_ns == mtime


def test_no_reference_and_no_mvba_batch(tmp_path):
    est, _ = make_sparse_model(seed=8, num_frames=5, num_points=250)
    est.save(tmp_path / "ws")
    cfg = _fast_config(reference=False, mvba_batch=False, plots=False, write_models=False)
    p = compare_batch(cfg, tmp_path / "ws")
    d = json.loads(p.read_text())
    assert d["solutions"]["pycolmap_reference"]["status"] == "not run"
    assert d["solutions"]["mvba_batch"]["status"] == "not run"
    assert d["ground_truth"]["available"] is False
    assert not (tmp_path / "ws" / "batch_ceres").exists()


def test_bad_workspaces(tmp_path):
    with pytest.raises(InputError, match="workspace folder not found"):
        compare_batch(None, tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no model.npz"):
        compare_batch(None, tmp_path / "empty")
    est, _ = make_sparse_model(seed=9, num_frames=4, num_points=100)
    est.save(tmp_path / "norig")
    (tmp_path / "norig" / "rig.yaml").unlink()
    with pytest.raises(InputError, match="no rig.yaml"):
        compare_batch(None, tmp_path / "norig")
    # a model file of an older version
    est.save(tmp_path / "old")
    import io
    import zipfile
    z = np.load(tmp_path / "old" / "model.npz")
    arrays = {k: z[k] for k in z.files}
    arrays["version"] = np.array(0)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    (tmp_path / "old" / "model.npz").write_bytes(buf.getvalue())
    with pytest.raises(InputError, match="model version 0"):
        compare_batch(None, tmp_path / "old")
    assert zipfile.is_zipfile(tmp_path / "old" / "model.npz")


@pytest.mark.parametrize("fmt", ["colmap", "colmap-text", "ply", "json", "tum"])
def test_export_every_format(workspace, tmp_path, fmt):
    suffix = {"ply": ".ply", "json": ".json", "tum": ".txt"}.get(fmt, "")
    out = tmp_path / f"out_{fmt}{suffix}"
    path, info = export(None, workspace["ws"], fmt, out)
    est = workspace["est"]
    if fmt.startswith("colmap"):
        import pycolmap

        rec = pycolmap.Reconstruction(str(path))
        assert rec.num_frames() == int(est.registered.sum())
        # far points and points at infinity are left out (listed in far_points.json)
        assert rec.num_points3D() == info["points_written"] == \
            info["points_handed_over"] - info["far_points_left_out"]
        assert info["far_points_left_out"] == int(est.at_infinity().sum()) > 0
    elif fmt == "ply":
        import open3d as o3d

        assert len(o3d.io.read_point_cloud(str(path)).points) == len(est.points)
    elif fmt == "json":
        d = json.loads(path.read_text())
        assert len(d["frames"]) == est.num_frames
    else:
        t = read_tum(path)
        np.testing.assert_allclose(t.positions, est.world_from_rig_positions()[est.registered],
                                   atol=1e-8)
    with pytest.raises(OutputError, match="already exists"):
        export(None, workspace["ws"], fmt, out)
    export(None, workspace["ws"], fmt, out, overwrite=True)


def test_export_of_the_batch_result(workspace, tmp_path):
    path, _ = export(None, workspace["ws"] / "batch_ceres", "json", tmp_path / "b.json")
    d = json.loads(path.read_text())
    assert "sigma_position_m" in d["frames"][1]


def test_cli_export_and_compare(workspace, tmp_path):
    from cli.main import cli

    runner = CliRunner()
    r = runner.invoke(cli, ["export", str(workspace["ws"]), "--format", "tum", "--out",
                            str(tmp_path / "t.txt")], standalone_mode=False)
    assert r.exit_code == 0, r.output
    assert "exported tum" in r.output
    r = runner.invoke(cli, ["export", str(workspace["ws"]), "--format", "colmap", "--out",
                            str(tmp_path / "c")], standalone_mode=False)
    assert r.exit_code == 0 and "left out" in r.output, r.output
    free = tmp_path / "free.yaml"            # the fixture's config: reused, not recomputed
    free.write_text("ceres:\n  rig_prior: none\n")
    r = runner.invoke(cli, ["compare-batch", str(workspace["ws"]), "--quiet", "--config",
                            str(free)], standalone_mode=False)
    assert r.exit_code == 0, r.output
    assert "ceres_batch" in r.output and "ATE" in r.output


def test_cli_summary_states_the_scale_error_and_its_sigma(workspace, tmp_path):
    import shutil

    from cli.main import cli

    ws = tmp_path / "ws"
    shutil.copytree(workspace["ws"], ws)
    free = tmp_path / "free.yaml"
    free.write_text("ceres:\n  rig_prior: none\n")
    r = CliRunner().invoke(cli, ["compare-batch", str(ws), "--sequence", str(workspace["seq"]),
                                 "--no-reference", "--quiet", "--overwrite", "--config",
                                 str(free)], standalone_mode=False)
    assert r.exit_code == 0, r.output
    se = json.loads((ws / "comparison.json").read_text())["ground_truth"]["ceres_batch"][
        "scale_error"]
    assert se["status"] == "ok" and se["sigma_relative"] > 0
    assert abs(se["over_sigma"]) < 4.0, se            # a synthetic block: consistent with it
    line = [x for x in r.output.splitlines() if x.strip().startswith("scale error")]
    assert line == [f"  scale error (ceres_batch vs truth) {100 * se['relative']:+.3f} %, sigma "
                    f"{100 * se['sigma_relative']:.3f} % a priori, "
                    f"{100 * se['sigma_relative_a_posteriori']:.3f} % a posteriori"], r.output


def test_cli_summary_states_cost_observations_and_self_calibration(workspace, tmp_path):
    """The CLI summary of compare-batch: Ceres' final cost (the one in comparison.json), the
    observations used / beyond 90 deg / left out, and per camera which calibration parameters
    the data determine (here with sigma blocks added to the workspace's rig.yaml)."""
    import shutil

    from cli.main import cli
    from mvba.rig import CalibrationSigma, Rig

    ws = tmp_path / "ws"
    shutil.copytree(workspace["ws"], ws)
    rig = Rig.load(ws / "rig.yaml")
    for c, rc in enumerate(rig.cameras):      # loose on cam_from_rig, tight on the focal
        p = np.full(len(rc.camera.params), np.nan)
        p[:2] = 1e-5 * np.asarray(rc.camera.params[:2])
        rig = rig.replace_camera(c, sigma=CalibrationSigma(p, np.full(3, 0.01), np.full(3, 0.05)))
    rig.save(ws / "rig.yaml")
    r = CliRunner().invoke(cli, ["compare-batch", str(ws), "--sequence", str(workspace["seq"]),
                                 "--no-reference", "--quiet", "--overwrite"],
                           standalone_mode=False)
    assert r.exit_code == 0, r.output
    cb = json.loads((ws / "comparison.json").read_text())["solutions"]["ceres_batch"]
    out = r.output
    assert f"final cost {cb['final_cost']:.6g} (Ceres" in out, out
    ho = cb["handover"]
    assert f"observations used {ho['observations_used_total']} " in out
    assert f"{ho['observations_used_beyond_90deg']} beyond 90 deg" in out
    sc = cb["self_calibration"]
    assert sc["status"] == "ok" and "self-calibration (determined" in out, out
    with_prior = [e for e in sc["parameters"] if e["sigma_prior"] is not None]
    assert any(e["group"] == "cam_from_rig" and e["determined"] for e in with_prior)
    for e in with_prior:        # each with its verdict and ratio
        line = next(x for x in out.splitlines() if x.strip().startswith(
            f"{e['camera']} {e['group']}:"))
        assert f"{e['param']} ({e['sigma_ratio']:.2f})" in line, (e, line)
    # the synthetic workspace's intrinsics are ~0.5 px off its rig.yaml: the 1e-5 focal prior
    # is contradicted, flagged and dropped, and the summary says so
    dropped = cb["rig_prior"]["dropped"]
    assert dropped and all(d.endswith(".intrinsics") for d in dropped), dropped
    assert "prior dropped" in out and all(d in out for d in dropped), out


def test_cli_summary_says_the_calibration_is_held(workspace, tmp_path):
    """A rig.yaml without sigma blocks (the default config): the Ceres batch holds every
    calibration parameter at rig.yaml's values, and comparison.json and the CLI summary say so
    and why, with the a-posteriori sigma the data alone would give each parameter."""
    import shutil

    from cli.main import cli

    ws = tmp_path / "ws"
    shutil.copytree(workspace["ws"], ws)
    r = CliRunner().invoke(cli, ["compare-batch", str(ws), "--sequence", str(workspace["seq"]),
                                 "--no-reference", "--quiet", "--overwrite"],
                           standalone_mode=False)
    assert r.exit_code == 0, r.output
    d = json.loads((ws / "comparison.json").read_text())
    cb = d["solutions"]["ceres_batch"]
    why = "rig.yaml has no sigma blocks: its precision is unknown"
    assert cb["rig_prior"]["status"].startswith(f"none ({why}")
    sc = cb["self_calibration"]
    assert sc["calibration_held"].startswith(why) and "rig_prior: none" in sc["calibration_held"]
    est = workspace["est"]
    n = sum(len(rc.camera.params) for rc in est.rig.cameras) + 6 * (len(est.rig) - 2)
    assert len(sc["held"]) == n and sc["parameters"] == [], sc
    for e in sc["held"]:
        assert why in e["status"] and e["sigma_data_alone_at_start"] > 0, e
    assert cb["held_cameras"]["cam2"] == f"{why} (calibration held)"
    for ch in d["calibration_changes"]:            # nothing moved; each says why
        assert ch["change"] == [0.0] * len(ch["change"])
        assert set(ch["self_calibration"].values()) == {f"held: {why}"}, ch
    line = next(x for x in r.output.splitlines() if "self-calibration" in x)
    assert f"the calibration held at rig.yaml's values ({n} parameters): {why}" in line, line
    assert "the data alone would determine it to" in r.output and " mm" in r.output, r.output


def test_cli_errors_are_one_line(tmp_path):
    import subprocess
    import sys

    exe = Path(sys.executable).parent / "mvba"
    if not exe.exists():
        pytest.skip("mvba console script not installed")
    r = subprocess.run([str(exe), "compare-batch", str(tmp_path / "nope")], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 1
    assert r.stderr.strip().count("\n") == 0
    assert r.stderr.startswith("mvba: error:") and "workspace folder not found" in r.stderr
    r = subprocess.run([str(exe), "export", str(tmp_path), "--format", "xyz", "--out", "x"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2


def test_shipped_config_is_the_defaults_and_unknown_keys_fail(tmp_path):
    from mvba.config import load_config, to_dict
    from mvba.errors import ConfigError

    root = Path(__file__).resolve().parents[1]
    cfg = load_config(CompareConfig, root / "configs" / "compare_batch.yaml")
    assert to_dict(cfg) == to_dict(CompareConfig())
    bad = tmp_path / "bad.yaml"
    bad.write_text("ceres:\n  loss_scal_px: 2\n")
    with pytest.raises(ConfigError, match="loss_scal_px"):
        load_config(CompareConfig, bad)
