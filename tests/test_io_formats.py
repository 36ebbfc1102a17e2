"""TUM (evo conventions), PLY (open3d reads it) and JSON exports of a SparseModel."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mvba.errors import InputError
from mvba.evaluation.synthetic_model import make_sparse_model
from mvba.geometry import Rigid3, so3_exp
from mvba.io.json_io import model_to_json_dict, point_uncertainties, write_model_json
from mvba.io.tum import Trajectory, associate, format_tum, read_tum, write_tum


@pytest.fixture(scope="module")
def model():
    est, _ = make_sparse_model(seed=5, num_frames=5, num_points=200, frac_at_infinity=0.2)
    return est


def test_tum_line_is_world_from_rig_scalar_last(tmp_path):
    # rig rotated 90 deg about world z, standing at (1, 2, 3): rig_from_world = inverse of that
    R_wr = so3_exp(np.array([0.0, 0.0, math.pi / 2]))
    c = np.array([1.0, 2.0, 3.0])
    R_rw = R_wr.T
    t_rw = -R_rw @ c
    traj = Trajectory.from_rig_from_world([12.5], R_rw[None], t_rw[None])
    text = format_tum(traj)
    line = [ln for ln in text.splitlines() if not ln.startswith("#")][0]
    vals = [float(v) for v in line.split()]
    assert len(vals) == 8
    s = math.sqrt(0.5)
    # timestamp tx ty tz qx qy qz qw: translation = rig centre, quaternion of world_from_rig
    np.testing.assert_allclose(vals, [12.5, 1, 2, 3, 0, 0, s, s], atol=1e-9)
    p = write_tum(tmp_path / "t.txt", traj)
    back = read_tum(p)
    np.testing.assert_allclose(back.positions, [c], atol=1e-9)
    R2, t2 = back.rig_from_world()
    np.testing.assert_allclose(R2[0], R_rw, atol=1e-9)
    np.testing.assert_allclose(t2[0], t_rw, atol=1e-8)


def test_tum_reads_comments_commas_and_rejects_garbage(tmp_path):
    p = tmp_path / "gt.txt"
    p.write_text("# comment\n\n0.0 1 2 3 0 0 0 1\n0.1,1,2,3,0,0,0,1\n")
    t = read_tum(p)
    assert len(t) == 2 and t.timestamps[1] == pytest.approx(0.1)
    np.testing.assert_allclose(t.quat_wxyz[0], [1, 0, 0, 0])
    p.write_text("0.0 1 2 3 0 0 0\n")
    with pytest.raises(InputError, match="expected 8 numbers"):
        read_tum(p)
    p.write_text("0.0 1 2 3 0 0 0 2\n")
    with pytest.raises(InputError, match="unit quaternion"):
        read_tum(p)
    with pytest.raises(InputError, match="not found"):
        read_tum(tmp_path / "missing.txt")


def test_associate_nearest_within_tolerance():
    idx = associate([0.0, 0.1, 0.26, 5.0], [0.0, 0.1, 0.2, 0.3], max_dt=0.05)
    np.testing.assert_array_equal(idx, [0, 1, 3, -1])


def test_ply_read_by_open3d_with_far_flag(model, tmp_path):
    o3d = pytest.importorskip("open3d")
    from mvba.io.ply import read_ply, write_ply

    info = write_ply(model, tmp_path / "points.ply", far_radius=500.0)
    pc = o3d.io.read_point_cloud(str(tmp_path / "points.ply"))     # the legacy reader
    pts = np.asarray(pc.points)
    n_inf = int(model.at_infinity().sum())
    assert len(pts) == len(model.points) == info["points"]
    assert info["far_on_sphere"] == n_inf > 0
    assert pc.has_colors()
    pos, col, far = read_ply(tmp_path / "points.ply")
    assert far is not None and int(far.sum()) == info["far_on_sphere"]
    centre = model.world_from_rig_positions()[model.registered].mean(0)
    np.testing.assert_allclose(np.linalg.norm(pos[far == 1] - centre, axis=1), 500.0, rtol=1e-9)
    fin = ~model.at_infinity()
    E = model.points[fin, :3] / model.points[fin, 3:]
    np.testing.assert_allclose(pos[far == 0], E, atol=1e-9)
    # with far_distance, finite points beyond it go on the sphere as well
    info2 = write_ply(model, tmp_path / "p2.ply", far_radius=500.0, far_distance=15.0)
    pos2, _, far2 = read_ply(tmp_path / "p2.ply")
    beyond = np.linalg.norm(E - centre, axis=1) > 15.0
    assert 0 < beyond.sum() < fin.sum()
    assert info2["far_on_sphere"] == n_inf + int(beyond.sum()) == int(far2.sum())
    np.testing.assert_allclose(pos2[far2 == 0], E[~beyond], atol=1e-9)


def test_json_export_poses_points_and_infinity_uncertainty(model, tmp_path):
    from dataclasses import replace

    rng = np.random.default_rng(1)
    A = rng.normal(size=(len(model.points), 3, 3)) * 1e-3
    m = replace(model, point_cov=A @ np.swapaxes(A, 1, 2) + 1e-8 * np.eye(3))
    p = write_model_json(m, tmp_path / "model.json")
    d = json.loads(p.read_text())
    assert d["format"] == "mvba-sparse-json"
    assert len(d["frames"]) == m.num_frames
    f1 = d["frames"][1]
    pose = Rigid3(f1["rig_from_world"]["rotation_wxyz"], f1["rig_from_world"]["translation"])
    np.testing.assert_allclose(pose.matrix(), m.rig_from_world(1).matrix(), atol=1e-9)
    np.testing.assert_allclose(f1["world_position"], m.world_from_rig_positions()[1], atol=1e-9)
    n_inf = int(m.at_infinity().sum())
    assert len(d["points_at_infinity"]) == d["counts"]["points_at_infinity"] == n_inf
    assert len(d["points"]) == len(m.points) - n_inf
    e = d["points_at_infinity"][0]
    assert np.linalg.norm(e["direction"]) == pytest.approx(1.0)
    assert e["sigma_direction_mrad"] > 0 and e["min_distance_3sigma_m"] > 0
    # direction sigma: numerical check against a direct propagation for one point
    unc = point_uncertainties(m)
    k = int(np.flatnonzero(m.at_infinity())[0])
    from mvba.geometry import null_space
    J = null_space(m.points[k])
    S = J @ m.point_cov[k] @ J.T
    d0 = m.points[k, :3] / np.linalg.norm(m.points[k, :3])
    Pm = np.eye(3) - np.outer(d0, d0)
    expect = math.sqrt(np.trace(Pm @ S[:3, :3] @ Pm.T) / 2) / np.linalg.norm(m.points[k, :3])
    assert unc["sigma_dir"][k] == pytest.approx(expect, rel=1e-9)
    # finite point sigma by Monte Carlo of the reduced coordinates
    j = int(np.flatnonzero(~m.at_infinity())[0])
    from mvba.geometry import sphere_retract, to_euclidean
    L = np.linalg.cholesky(m.point_cov[j])
    dx = (L @ rng.normal(size=(3, 20000))).T
    samples = to_euclidean(sphere_retract(np.broadcast_to(m.points[j], (20000, 4)), dx))
    emp = samples.std(axis=0)
    np.testing.assert_allclose(unc["sigma_xyz"][j], emp, rtol=0.05)
    d2 = model_to_json_dict(m)
    json.dumps(d2, allow_nan=False)
