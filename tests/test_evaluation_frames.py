"""mvba.evaluation.frames: estimate and ground truth compared in the frame both rigs share."""
from __future__ import annotations

import numpy as np
import pytest

from mvba.errors import InputError
from mvba.evaluation.frames import evaluation_frame, groundtruth_frame, map_rig_from_world
from mvba.evaluation.metrics import ate, centres
from mvba.geometry.pose import Rigid3
from mvba.synthetic.rigs import rig_preset


def _random_pose(rng, scale=1.0) -> Rigid3:
    return Rigid3.exp(np.concatenate([rng.normal(size=3), scale * rng.normal(size=3)]))


def _arrays(poses):
    return (np.array([p.rotation_matrix for p in poses]),
            np.array([p.translation for p in poses]))


def _in_cam0_frame(rig):
    """The same physical rig expressed in its camera 0's frame (what `mvba calibrate` writes)."""
    rig_from_cam0 = rig.cameras[0].cam_from_rig.inverse()
    out = rig
    for i, cam in enumerate(rig.cameras):
        out = out.replace_camera(i, cam_from_rig=cam.cam_from_rig @ rig_from_cam0)
    return out


def test_map_rig_from_world_is_composition_over_random_poses():
    rng = np.random.default_rng(0)
    A = _random_pose(rng)
    poses = [_random_pose(rng, 10) for _ in range(50)]
    R, t = map_rig_from_world(A, *_arrays(poses))
    for k, p in enumerate(poses):
        q = A @ p
        assert np.allclose(R[k], q.rotation_matrix, atol=1e-12)
        assert np.allclose(t[k], q.translation, atol=1e-12)
    R[0], t[0] = np.nan, np.nan          # no pose stays no pose
    Rn, tn = map_rig_from_world(A, R, t)
    assert np.all(np.isnan(tn[0])) and np.all(np.isfinite(tn[1:]))


def test_camera_frame_makes_the_same_trajectory_agree_exactly():
    """The true rig (body frame, camera 0 14 cm off it) and the same rig in camera 0's frame:
    the same flight compared through camera 0 has zero error; compared as rig centres it has
    the lever arm's error."""
    rng = np.random.default_rng(1)
    truth = rig_preset("uav4")
    est = _in_cam0_frame(truth)
    frame = evaluation_frame(est, truth)
    assert frame.kind == "camera" and frame.name == "cam0"
    truth_poses = [_random_pose(rng, 5) for _ in range(40)]          # true rig_from_world
    cam0_from_rig = truth.cameras[0].cam_from_rig
    est_poses = [cam0_from_rig @ p for p in truth_poses]              # estimate's rig = cam0
    Re, te = frame.map_estimate(*_arrays(est_poses))
    Rg, tg = frame.map_truth(*_arrays(truth_poses))
    assert np.max(np.abs(Re - Rg)) < 1e-12 and np.max(np.abs(te - tg)) < 1e-9
    assert ate(centres(Re, te), centres(Rg, tg), "se3")["rmse"] < 1e-9
    naive = ate(centres(*_arrays(est_poses)), centres(*_arrays(truth_poses)), "se3")["rmse"]
    assert 0.05 < naive < 0.2                        # |cam0 centre in the rig| = 0.14 m
    # the truth expressed as the trajectory of the estimate's rig frame: the estimate itself
    Rr, tr = frame.truth_in_estimate_rig(*_arrays(truth_poses))
    Rx, tx = _arrays(est_poses)
    assert np.max(np.abs(Rr - Rx)) < 1e-12 and np.max(np.abs(tr - tx)) < 1e-9


def test_same_rig_frame_is_the_rig_and_for_estimate_rig_follows_a_refined_rig():
    truth = rig_preset("uav4")
    frame = evaluation_frame(truth, truth)
    assert frame.kind == "rig"
    assert frame.estimate_frame_from_rig == Rigid3.identity()
    est = _in_cam0_frame(truth)
    cam_frame = evaluation_frame(est, truth)
    moved = Rigid3.exp([1e-3, 0, 0, 0.01, 0, 0])
    refined = est.replace_camera(0, cam_from_rig=moved)
    again = cam_frame.for_estimate_rig(refined)
    assert again.estimate_frame_from_rig == moved
    assert again.truth_frame_from_rig == cam_frame.truth_frame_from_rig
    assert frame.for_estimate_rig(refined) is frame          # rig kind: unchanged


def test_body_from_rig_maps_the_estimate_into_the_truth_body_frame(tmp_path):
    rng = np.random.default_rng(2)
    body_from_rig = _random_pose(rng, 0.2)
    truth_poses = [_random_pose(rng, 5) for _ in range(10)]           # body_from_world
    est_poses = [body_from_rig.inverse() @ p for p in truth_poses]    # rig_from_world
    path = tmp_path / "body_from_rig.yaml"
    q, t = body_from_rig.rotation_wxyz, body_from_rig.translation
    path.write_text(f"body_from_rig:\n  rotation_wxyz: {q.tolist()}\n"
                    f"  translation: {t.tolist()}\n")
    (tmp_path / "groundtruth.txt").write_text("")
    rig = rig_preset("stereo2")
    rig.save(tmp_path / "rig.yaml")                  # the body file wins over the rig
    frame = groundtruth_frame(tmp_path / "groundtruth.txt", rig)
    assert frame.kind == "body" and frame.truth_source == str(path)
    Re, te = frame.map_estimate(*_arrays(est_poses))
    Rg, tg = frame.map_truth(*_arrays(truth_poses))
    assert np.max(np.abs(Re - Rg)) < 1e-9 and np.max(np.abs(te - tg)) < 1e-9


def test_groundtruth_frame_finds_the_true_rig_or_assumes_the_same_frame(tmp_path):
    truth = rig_preset("uav4")
    gt = tmp_path / "groundtruth.txt"
    gt.write_text("")
    assert groundtruth_frame(gt, truth).kind == "rig"                 # nothing beside it
    assert "assumed" in groundtruth_frame(gt, truth).description
    truth.save(tmp_path / "rig.yaml")
    f = groundtruth_frame(gt, _in_cam0_frame(truth))
    assert f.kind == "camera" and f.to_dict()["truth_source"] == str(tmp_path / "rig.yaml")
    assert groundtruth_frame(gt, truth).kind == "rig"


@pytest.mark.parametrize("text", ["body_from_rig: [1, 2]", "nothing: 1",
                                  "body_from_rig: {rotation_wxyz: [2, 0, 0, 0], "
                                  "translation: [0, 0, 0]}", ": : :"])
def test_bad_body_from_rig_is_one_line_error(tmp_path, text):
    (tmp_path / "body_from_rig.yaml").write_text(text)
    with pytest.raises(InputError) as e:
        groundtruth_frame(tmp_path / "groundtruth.txt", rig_preset("stereo2"))
    assert "body_from_rig.yaml" in str(e.value) and "\n" not in str(e.value)


def test_estimate_camera_missing_in_the_true_rig_is_an_input_error():
    truth = rig_preset("uav4")
    est = _in_cam0_frame(truth).replace_camera(0, name="front")
    with pytest.raises(InputError, match="no camera 'front'"):
        evaluation_frame(est, truth, truth_source="truth/rig.yaml")
