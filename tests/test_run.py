"""`mvba run` on the bundled sample: every stage chained, results checked against ground truth."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from cli.main import cli

SAMPLE_DATA = Path(__file__).resolve().parents[1] / "sample_data"


@pytest.mark.slow
def test_mvba_run_on_sample_data(tmp_path):
    if not (SAMPLE_DATA / "uav" / "rig.yaml").is_file():
        pytest.fail("sample_data/uav is missing: the bundled sample must be in the repository")
    out = tmp_path / "run"
    result = CliRunner().invoke(cli, ["run", "--out", str(out), "--no-reference", "--quiet"])
    assert result.exit_code == 0, result.output
    for stage in ("calibrate", "track", "reconstruct", "export", "compare-batch"):
        assert f"{stage}:" in result.output
    assert f"results are in {out}" in result.output

    # calibration of the sample calibration set vs the rig it was rendered with
    calib = json.loads((out / "calibration" / "calibration_vs_rig.json").read_text())
    for cam in calib["cameras"]:
        assert max(cam["focal_error_percent"]) < 1.0, cam
        assert max(cam["principal_point_error_px"]) < 1.5, cam

    # reconstruction: a pose for >= 95% of frame sets, ATE a small fraction of the path
    report = json.loads((out / "reconstruction" / "report.json").read_text())
    ev = report["evaluation"]
    assert ev["frames"] >= 0.95 * 40
    assert 0 < ev["ate_rmse_m"] < 0.05
    assert 0 < ev["ate_rmse_percent_of_path"] < 1.0
    assert len(report["keyframes"]) >= 4

    import pycolmap

    rec = pycolmap.Reconstruction(str(out / "reconstruction" / "colmap"))
    assert rec.num_reg_images() >= 0.95 * 40 * 4 and rec.num_points3D() > 100

    comparison = json.loads((out / "reconstruction" / "comparison.json").read_text())
    assert comparison  # content is checked in tests/test_compare_stage.py

    # a second run reuses every finished stage
    again = CliRunner().invoke(cli, ["run", "--out", str(out), "--no-reference", "--quiet"])
    assert again.exit_code == 0, again.output


def test_mvba_run_missing_sequence(tmp_path):
    p = subprocess.run([sys.executable, "-c", "from cli.main import main; main()", "run",
                        str(tmp_path / "nope"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert p.returncode == 1
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "sequence folder not found" in lines[0], p.stderr
    assert not (tmp_path / "o").exists()
