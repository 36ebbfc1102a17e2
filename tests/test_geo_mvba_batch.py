"""compare-batch's `mvba_batch` (mvba's own ray solver in batch mode) on a workspace
reconstructed with GNSS/INS priors (issue 18): the same priors, no keyframe fixed."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np

from tests.test_geo import _centres, _enu_workspace_and_sequence, _enu_workspace_case


def _moved_datum(model):
    """`model` with its whole datum moved rigidly (0.1 deg about a tilted axis through the
    first rig centre, then 5 cm): what a batch that keeps its start's datum keeps."""
    from mvba.evaluation.alignment import Similarity
    from mvba.geo.transform import model_in_frame
    from mvba.geometry import so3_exp

    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    R = so3_exp(np.radians(0.1) * axis)
    c0 = _centres(model)[model.keyframes[0]]
    t = c0 - R @ c0 + np.array([0.03, -0.03, 0.028])
    return model_in_frame(model, Similarity(1.0, R, t))


def _errors(R, t, c_true, R_true):
    """(centre errors (K,) m, rotation errors (K,) deg) of rig_from_world poses."""
    from mvba.geometry import so3_log

    c = -np.einsum("kba,kb->ka", R, t)
    ang = np.degrees(np.linalg.norm(so3_log(R @ np.swapaxes(R_true, 1, 2)), axis=1))
    return np.linalg.norm(c - c_true, axis=1), ang


def test_mvba_batch_takes_the_workspace_gnss_priors_and_fixes_no_keyframe(tmp_path):
    """`mvba_batch` on the 40-frame-set ENU workspace of tests/test_geo.py with INS attitudes
    (0.05 deg; 3 outlier fixes of 1-5 m; the true rig, since this batch holds the rig), its
    start's datum moved by 0.1 deg and 5 cm: with the workspace's priors the keyframes land
    within 0.3-1.6 cm RMS and 0.005-0.05 deg RMS of the truth in ENU with no alignment
    (measured 0.91 cm, 0.027 deg: the Ceres batch with the rig held gets 0.90 cm, 0.027 deg
    on the same case), the 3 outliers and no other fix rejected, 37 position and 40 attitude
    priors, the pose covariance absolute (errors / sigma 0.4-2 RMS). Holding the first
    keyframe (the behaviour before; `gnss_priors=False`) keeps the moved datum (>= 5 cm,
    >= 0.08 deg) and equals the run on the model without GNSS meta bit for bit."""
    from mvba.compare import mvba_batch

    model, c_true, R_true, out, truth = _enu_workspace_case(tmp_path, attitude=True)
    model = _moved_datum(replace(model, rig=truth.rig))
    kf = model.keyframes
    e0, a0 = _errors(model.rig_from_world_R[kf], model.rig_from_world_t[kf], c_true[kf],
                     R_true[kf])
    assert np.sqrt(np.mean(e0 ** 2)) > 0.05 and np.sqrt(np.mean(a0 ** 2)) > 0.08

    mb = mvba_batch(model)
    geo = mb["georeference"]
    assert geo["position_priors"] == 37 and geo["attitude_priors"] == 40, geo
    assert geo["fixes_rejected_frames"] == out.tolist() and geo["attitudes_rejected"] == 0
    assert geo["position_priors_beyond_reject_k"] == 0
    e, a = _errors(mb["R"], mb["t"], c_true[kf], R_true[kf])
    pos, rot = np.sqrt(np.mean(e ** 2)), np.sqrt(np.mean(a ** 2))
    assert 0.003 < pos < 0.016 and e.max() < 0.04, (pos, e.max())
    assert 0.005 < rot < 0.05, rot
    # no keyframe fixed: the first one moved (back towards its truth, 5.2 cm from it at the
    # start: by 4.0 cm measured); absolute sigmas
    assert np.linalg.norm(_centres(model)[kf[0]]
                          - (-mb["R"][0].T @ mb["t"][0])) > 0.02
    sigma = np.sqrt(np.trace(mb["pose_cov"][:, 3:, 3:], axis1=1, axis2=2))
    assert np.all(sigma > 0.002) and 0.4 < np.sqrt(np.mean((e / sigma) ** 2)) < 2.0

    held = mvba_batch(model, gnss_priors=False)
    assert held["georeference"] is None
    # (the solver re-orthonormalises the held rotation: round-off only)
    assert np.allclose(held["R"][0], model.rig_from_world_R[kf[0]], rtol=0, atol=1e-12)
    assert np.allclose(held["t"][0], model.rig_from_world_t[kf[0]], rtol=0, atol=1e-12)
    e, a = _errors(held["R"], held["t"], c_true[kf], R_true[kf])
    assert np.sqrt(np.mean(e ** 2)) > 0.05 and np.sqrt(np.mean(a ** 2)) > 0.08
    plain = mvba_batch(replace(model, meta={}))
    assert plain["georeference"] is None
    for k in ("R", "t", "pose_cov"):
        assert np.array_equal(held[k], plain[k]), k


def test_compare_batch_reports_the_georeferenced_mvba_batch(tmp_path, capsys):
    """`mvba compare-batch` of that workspace (datum not moved), the sequence naming the
    truth's ENU origin: comparison.json's mvba batch says it was georeferenced (37 position /
    40 attitude priors, the 3 outliers rejected, no keyframe fixed, the deviations' datum the
    shared ENU frame) and its absolute errors in ENU are the ones computed here from
    `mvba_batch`'s poses and the truth (to 1e-7 m / deg), within 0.3-1.6 cm and 0.005-0.05
    deg; the CLI prints them. `mvba_batch_gnss_priors: false` holds its first keyframe."""
    from mvba.compare import mvba_batch
    from tests._cli import run_cli

    model, c_true, R_true, out, truth = _enu_workspace_case(tmp_path, attitude=True)
    model = replace(model, rig=truth.rig)
    ws, seq = _enu_workspace_and_sequence(tmp_path, model, truth)
    base = ("reference: false\nplots: false\nwrite_models: false\n"
            "ceres:\n  rig_prior: none\n")
    (tmp_path / "cmp.yaml").write_text(base)
    rc, err = run_cli(["compare-batch", str(ws), "--sequence", str(seq), "--config",
                       str(tmp_path / "cmp.yaml")])
    assert rc == 0, err
    text = capsys.readouterr().out
    doc = json.loads((ws / "comparison.json").read_text())
    sol = doc["solutions"]["mvba_batch"]
    assert sol["status"] == "ok" and "no keyframe fixed" in sol["solver"]
    geo = sol["georeference"]
    assert geo["position_priors"] == 37 and geo["attitude_priors"] == 40
    assert geo["fixes_rejected_frames"] == out.tolist()
    assert "ENU" in doc["incremental_vs_batch"]["mvba_batch"]["datum"]
    ab = doc["ground_truth"]["mvba_batch"]["absolute_enu"]["keyframes"]
    kf = model.keyframes
    mb = mvba_batch(model)
    e, a = _errors(mb["R"], mb["t"], c_true[kf], R_true[kf])
    assert abs(ab["position_rms_m"] - np.sqrt(np.mean(e ** 2))) < 1e-7
    assert abs(ab["rotation_rms_deg"] - np.sqrt(np.mean(a ** 2))) < 1e-7
    assert 0.003 < ab["position_rms_m"] < 0.016 and 0.005 < ab["rotation_rms_deg"] < 0.05, ab
    assert "mvba_batch georeferenced" in text and "no keyframe fixed" in text
    assert "absolute (keyframes, ENU, no alignment) mvba_batch" in text
    # off: the first keyframe held (its deviation from the incremental is exactly 0)
    (tmp_path / "cmp.yaml").write_text(base + "mvba_batch_gnss_priors: false\n")
    rc, err = run_cli(["compare-batch", str(ws), "--sequence", str(seq), "--config",
                       str(tmp_path / "cmp.yaml"), "--overwrite"])
    assert rc == 0, err
    doc = json.loads((ws / "comparison.json").read_text())
    assert "georeference" not in doc["solutions"]["mvba_batch"]
    dev = doc["incremental_vs_batch"]["mvba_batch"]
    assert "ENU" not in dev.get("datum", "")


def test_mvba_batch_without_a_kept_fix_holds_its_first_keyframe_and_says_so(tmp_path,
                                                                            monkeypatch, caplog):
    """A GNSS workspace where the check rejects every fix (here: the priors' fixes emptied
    after `batch_gnss_priors`): nothing gives the datum, so the mvba batch holds its first
    keyframe as without GNSS (bit for bit the `gnss_priors=False` run), reports no
    georeference and warns once."""
    import logging
    from dataclasses import replace as dc_replace

    import mvba.geo.batch as geo_batch
    from mvba.compare import mvba_batch

    model, _, _, _, truth = _enu_workspace_case(tmp_path, attitude=True)
    model = replace(model, rig=truth.rig)
    real = geo_batch.batch_gnss_priors

    def every_fix_rejected(*a, **k):
        pri = real(*a, **k)
        return dc_replace(pri, fixes={}, fixes_used=0)

    monkeypatch.setattr(geo_batch, "batch_gnss_priors", every_fix_rejected)
    with caplog.at_level(logging.WARNING):
        mb = mvba_batch(model)
    assert mb["georeference"] is None
    assert sum("no GNSS fix kept" in r.getMessage() for r in caplog.records) == 1
    held = mvba_batch(model, gnss_priors=False)
    for k in ("R", "t", "pose_cov"):
        assert np.array_equal(mb[k], held[k]), k
    kf0 = model.keyframes[0]
    assert np.allclose(mb["R"][0], model.rig_from_world_R[kf0], rtol=0, atol=1e-12)
    assert np.allclose(mb["t"][0], model.rig_from_world_t[kf0], rtol=0, atol=1e-12)
