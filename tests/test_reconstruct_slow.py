"""Slow end-to-end checks of `mvba reconstruct` (marked slow; still run in CI):

- the bundled rendered sequence `sample_data/uav` through the real KLT tracker: pose for every
  frame set, ATE and rotation windows against groundtruth.txt, incremental vs batch, and the
  points at infinity against the true world (their rays cast into `truth/world.yaml` hit the sky);
- a 600-frame-set geometric sequence (~34 m, ~35 keyframes): accuracy, and the per-keyframe
  update cost does not grow with the sequence after the warm-up.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mvba.reconstruction import ReconstructConfig, reconstruct, run_reconstruction
from mvba.synthetic.observations import (ObservationConfig, evaluate_against_truth,
                                         simulate_observations)

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_data" / "uav"

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def sample_workspace(tmp_path_factory):
    if not (SAMPLE / "cam0").is_dir():
        pytest.skip("sample_data/uav is not bundled in this checkout")
    from mvba.tracking import track

    d = tmp_path_factory.mktemp("sample")
    tracks = track(None, SAMPLE, SAMPLE / "rig.yaml", d / "tracks")
    out = reconstruct(None, tracks, SAMPLE / "rig.yaml", d / "rec",
                      groundtruth=SAMPLE / "groundtruth.txt")
    return tracks, out


def test_sample_uav_trajectory(sample_workspace):
    _, out = sample_workspace
    rep = json.loads((out / "report.json").read_text())
    c, ev, b = rep["counts"], rep["evaluation"], rep["batch"]
    assert c["registered"] >= 0.95 * c["frames"]
    assert 4 <= c["keyframes"] <= 10                   # ~5.6 m at a keyframe per metre
    # rendered images, real KLT: a few mm over 5.6 m (measured 1.7 mm)
    assert 2e-4 < ev["ate_rmse_m"] < 0.02
    assert ev["ate_rmse_percent_of_path"] < 0.3
    assert ev["rotation_rmse_gon"] < 0.05
    assert b["max_position_deviation_m"] < 0.01 and b["max_rotation_deviation_gon"] < 0.02


def test_sample_uav_points_at_infinity_against_the_true_world(sample_workspace):
    """For every point the reconstruction puts at infinity: the true scene point along its
    estimated direction (cast into truth/world.yaml from the first camera that observes it)
    reprojects into every observing camera at its true pose within a few sigma, and its true
    parallax over the observing cameras is small compared with the ray noise (the point's
    depth is not significant: sky, mountains, or far points seen over a short baseline)."""
    from mvba.io.tum import read_tum
    from mvba.model import SparseModel
    from mvba.reconstruction import orientation_alignment
    from mvba.synthetic.stage import load_world

    _, out = sample_workspace
    m = SparseModel.load(out)
    gt = read_tum(SAMPLE / "groundtruth.txt")
    R_gt, t_gt = gt.rig_from_world()
    reg = m.registered
    Ro = orientation_alignment(np.swapaxes(m.rig_from_world_R[reg], 1, 2),
                               np.swapaxes(R_gt[reg], 1, 2))
    world = load_world(SAMPLE)
    rig = m.rig
    Rc, tc = rig.cam_from_rig_arrays()
    inf = np.flatnonzero(m.at_infinity())
    assert len(inf) > 20
    ok_dir, parallax_sigma = [], []
    for p in inf:
        o = np.flatnonzero(m.obs_point == p)
        f, c = m.obs_frame[o], m.obs_camera[o]
        # camera centres and poses at the truth
        R_cw = Rc[c] @ R_gt[f]                                    # cam_from_world rotation
        t_cw = np.einsum("nij,nj->ni", Rc[c], t_gt[f]) + tc[c]
        centres = -np.einsum("nji,nj->ni", R_cw, t_cw)
        d = Ro @ m.points[p, :3]
        X, _ = world.cast(centres[:1], d[None])
        X = X[0]
        pred = np.einsum("nij,j->ni", R_cw, X[:3]) + t_cw * X[3]
        rays = np.stack([rig.cameras[ci].camera.unproject(m.obs_pixel[k][None])[0]
                         for k, ci in zip(o, c)])
        sig = np.array([rig.cameras[ci].camera.ray_sigma(m.obs_pixel[k][None],
                                                         rig.cameras[ci].pixel_sigma)[0]
                        for k, ci in zip(o, c)])
        cosang = np.sum(rays * pred, 1) / np.linalg.norm(pred, axis=1)
        ang = np.arccos(np.clip(cosang, -1, 1))
        ok_dir.append(np.all(ang < 6 * sig + 2e-3))
        base = np.max(np.linalg.norm(centres - centres[0], axis=1))
        dist = np.inf if X[3] == 0 else np.linalg.norm(X[:3] / X[3] - centres[0])
        parallax_sigma.append(base / dist / np.median(sig))
    assert np.mean(ok_dir) > 0.9
    assert np.median(parallax_sigma) < 1.0
    assert np.mean(np.asarray(parallax_sigma) < 6.0) > 0.9


def test_600_frame_sets_accuracy_and_flat_update_cost():
    seq = simulate_observations(ObservationConfig(frames=600, seed=21))
    res = run_reconstruction(seq.tracks, seq.rig, ReconstructConfig())
    ev = evaluate_against_truth(res.model, seq)
    assert ev["registered_fraction"] >= 0.95
    assert 5e-4 < ev["ate_rmse_m"] and ev["ate_rmse_percent"] < 0.1
    assert ev["inf_direction_median_rad"] < 1.5e-3
    assert res.batch.max_position_deviation_m < 0.01
    assert res.batch.max_rotation_deviation_gon < 0.02
    ks = res.keyframe_stats
    # work per update (not wall time, which depends on the machine's load): affected points
    # after the warm-up do not grow with the number of keyframes
    work = np.array([k["affected_points"] for k in ks])
    n = len(work) // 3
    assert n >= 8
    assert np.median(work[-n:]) < 1.3 * np.median(work[n:2 * n])
    assert res.model.keyframes.size == len(ks)
