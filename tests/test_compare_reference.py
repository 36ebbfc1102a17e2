"""pycolmap's reference pipeline: works on rendered images (slow), fails with a one-line message
on images it cannot register, never prints COLMAP's log to the terminal."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pycolmap")

from mvba.errors import EstimationError, InputError  # noqa: E402
from mvba.evaluation.reference import ReferenceConfig, run_reference  # noqa: E402
from mvba.evaluation.synthetic_model import make_sparse_model  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "uav"


def _blank_sequence(root: Path, model, value: int = 128) -> Path:
    import cv2

    seq = root / "seq"
    for rc in model.rig.cameras:
        (seq / rc.name).mkdir(parents=True)
        for name in model.frame_names:
            img = np.full((rc.camera.height, rc.camera.width), value, np.uint8)
            cv2.imwrite(str(seq / rc.name / f"{name}.png"), img)
    return seq


def test_unregistrable_images_fail_with_one_line_and_quiet_terminal(tmp_path, capfd):
    est, _ = make_sparse_model(seed=1, num_frames=3, num_points=50)
    seq = _blank_sequence(tmp_path, est)
    with pytest.raises(EstimationError) as ei:
        run_reference(est, seq, tmp_path / "ref", ReferenceConfig(frames="all"))
    msg = str(ei.value)
    assert "\n" not in msg and "registered" in msg and "colmap_reference.log" in msg
    out, err = capfd.readouterr()
    assert out == "" and err == ""                         # COLMAP's chatter went to the log
    assert (tmp_path / "ref" / "colmap_reference.log").stat().st_size > 100


def test_missing_images_are_an_input_error(tmp_path):
    est, _ = make_sparse_model(seed=1, num_frames=3, num_points=50)
    (tmp_path / "seq").mkdir()
    with pytest.raises(InputError, match="no images"):
        run_reference(est, tmp_path / "seq", tmp_path / "ref")


def test_compare_stage_records_reference_failure_and_keeps_model(tmp_path):
    import hashlib

    from mvba.compare import CompareConfig, compare_batch

    est, _ = make_sparse_model(seed=2, num_frames=3, num_points=150)
    ws = tmp_path / "ws"
    est.save(ws)
    digest = hashlib.sha256((ws / "model.npz").read_bytes()).hexdigest()
    seq = _blank_sequence(tmp_path, est)
    cfg = CompareConfig(mvba_batch=False, plots=False)
    cfg.reference_pipeline.frames = "all"
    d = json.loads(compare_batch(cfg, ws, sequence_dir=seq).read_text())
    ref = d["solutions"]["pycolmap_reference"]
    assert ref["status"] == "failed" and "registered" in ref["error"]
    assert d["solutions"]["ceres_batch"]["status"] == "ok"
    assert hashlib.sha256((ws / "model.npz").read_bytes()).hexdigest() == digest


@pytest.mark.slow
@pytest.mark.skipif(not (SAMPLE / "groundtruth.txt").is_file(), reason="sample_data/uav missing")
def test_reference_on_rendered_sample(tmp_path, capfd):
    from mvba.evaluation.metrics import ate, centres
    from mvba.io.tum import read_tum
    from mvba.model import SparseModel
    from mvba.rig import Rig

    rig = Rig.load(SAMPLE / "rig.yaml")
    gt = read_tum(SAMPLE / "groundtruth.txt")
    F = min(len(gt), 40)
    R, t = gt.rig_from_world()
    kf = np.arange(0, F, 5)                                 # 8 frame sets, 32 images
    model = SparseModel(rig=rig, frame_names=[f"{i:06d}" for i in range(F)],
                        timestamps=gt.timestamps[:F], rig_from_world_R=R[:F],
                        rig_from_world_t=t[:F], keyframes=kf, point_ids=np.zeros(0),
                        points=np.zeros((0, 4)), obs_frame=[], obs_camera=[], obs_point=[],
                        obs_pixel=np.zeros((0, 2)))
    res = run_reference(model, SAMPLE, tmp_path / "ref",
                        ReferenceConfig(max_num_features=1024, overlap=3))
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    assert res.registered[kf].sum() >= len(kf) - 1
    ok = res.registered
    c = centres(res.rig_from_world_R[ok], res.rig_from_world_t[ok])
    g = gt.positions[:F][ok]
    a = ate(c, g, "sim3")
    assert 0.0 < a["rmse"] < 0.05
    assert 0.95 < a["scale"] < 1.05          # rig held: metric up to a few percent
    assert res.times["extract_s"] > 0 and res.times["map_s"] > 0
