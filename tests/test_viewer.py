"""`mvba view`: a recording written headless and read back (rerun's own RRD reader), every
entity checked against the workspace it was drawn from."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cli.main import cli

SAMPLE_DATA = Path(__file__).resolve().parents[1] / "sample_data"
pytest.importorskip("rerun")


def _workspace(folder: Path, seed: int = 0) -> Path:
    """A saved SparseModel on the sample rig: 5 frame sets (frame set 3 not registered),
    keyframes 0, 2, 4; 30 finite points and 8 at infinity, observed by every camera of every
    registered frame set (2 observations for point 0, to test the colouring range)."""
    from mvba.geometry.pose import Rigid3
    from mvba.model import SparseModel
    from mvba.rig import Rig

    rng = np.random.default_rng(seed)
    rig = Rig.load(SAMPLE_DATA / "uav" / "rig.yaml")
    F = 5
    poses = [Rigid3.exp(np.r_[rng.normal(0, 0.1, 3), rng.normal(0, 1.0, 3)]) for _ in range(F)]
    R = np.stack([p.rotation_matrix for p in poses])
    t = np.stack([p.translation for p in poses])
    R[3], t[3] = np.nan, np.nan
    X = np.c_[rng.normal(0, 5, (38, 3)), np.ones(38)]
    X[30:, 3] = 0.0
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    of, oc, op = [a.ravel() for a in np.meshgrid([0, 1, 2, 4], range(len(rig)), range(1, 38),
                                                 indexing="ij")]
    of, oc, op = np.r_[of, 0, 2], np.r_[oc, 0, 0], np.r_[op, 0, 0]
    model = SparseModel(rig, [f"{i:06d}" for i in range(F)], np.arange(F) * 0.1, R, t,
                        [0, 2, 4], np.arange(38) + 100, X, of, oc, op,
                        rng.normal(300, 50, (len(of), 2)))
    return model.save(folder)


def _rows(rec: dict, entity: str, column: str) -> list:
    return [v for b in rec[entity] for v in b.column(column).to_pylist()]


def test_recording_holds_the_workspace(tmp_path):
    import json

    from mvba.model import SparseModel
    from mvba.viewer import load_scene, read_recording, write_recording

    ws = _workspace(tmp_path / "ws")
    (ws / "report.json").write_text(json.dumps({"frames": [
        {"frame": f, "registered": f != 3, "method": "irls", "inliers": 100 + f}
        for f in range(5)]}))
    model = SparseModel.load(ws)
    scene = load_scene(ws)
    path = write_recording(scene, save=tmp_path / "v.rrd")
    assert path == tmp_path / "v.rrd" and not list(tmp_path.glob(".mvba-view-*"))
    rec = read_recording(path)

    # finite points where the model has them, coloured dark (2 obs.) to bright (16 obs.)
    pts = np.array(_rows(rec, "/world/points", "Points3D:positions")[0])
    X = model.points
    np.testing.assert_allclose(pts, X[:30, :3] / X[:30, 3:], rtol=1e-6, atol=1e-6)
    col = np.array(_rows(rec, "/world/points", "Points3D:colors")[0])
    assert col.shape == (30,) and col[0] != col[1]            # packed RGBA, point 0 differs
    # points at infinity: their directions, on the sky sphere
    sky = np.array(_rows(rec, "/world/sky", "Points3D:positions")[0])
    rel = sky - scene.sky_centre
    np.testing.assert_allclose(np.linalg.norm(rel, axis=1), scene.sky_radius, rtol=1e-5)
    dirs = X[30:, :3] / np.linalg.norm(X[30:, :3], axis=1, keepdims=True)
    np.testing.assert_allclose(rel / scene.sky_radius, dirs, atol=1e-5)
    # trajectory through the 4 registered rig centres
    strip = np.array(_rows(rec, "/world/trajectory", "LineStrips3D:strips")[0][0])
    np.testing.assert_allclose(strip, model.world_from_rig_positions()[[0, 1, 2, 4]],
                               atol=1e-5)
    # keyframe frusta: world_from_rig (parent) @ rig_from_cam (child) = (cam_from_world)^-1
    for k, f in enumerate([0, 2, 4]):
        parent = _pose(rec, f"/world/keyframe/{k}")
        for rc in model.rig.cameras:
            child = _pose(rec, f"/world/keyframe/{k}/{rc.name}")
            expect = (rc.cam_from_rig @ model.rig_from_world(f)).inverse()
            got = parent @ child
            assert got.distance_to(expect) < 1e-5 and got.angle_to(expect) < 1e-5
            K = np.array(_rows(rec, f"/world/keyframe/{k}/{rc.name}",
                               "Pinhole:image_from_camera")[0][0]).reshape(3, 3).T
            fx, fy, cx, cy = rc.camera.params[:4]
            np.testing.assert_allclose(K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], rtol=1e-6)
    assert "/world/keyframe/3" not in rec
    # the frame-set timeline: the rig at every registered frame set, a status line for each
    assert _rows(rec, "/world/rig", "frame_set") == [0, 1, 2, 4]
    assert _pose(rec, "/world/rig", row=3).distance_to(model.rig_from_world(4).inverse()) < 1e-5
    status = [s[0] for s in _rows(rec, "/status", "TextLog:text")]
    assert len(status) == 5 and "keyframe 1" in status[2] and "not registered" in status[3]
    assert _rows(rec, "/status", "TextLog:level")[3] == ["WARN"]
    assert "registered (irls, 102 inliers), keyframe 1" in status[2]
    assert _rows(rec, "/status/inliers", "frame_set") == [0, 1, 2, 4]
    assert [v[0] for v in _rows(rec, "/status/inliers", "Scalars:scalars")] == \
        [100, 101, 102, 104]


def _pose(rec: dict, entity: str, row: int = 0):
    from mvba.geometry.pose import Rigid3

    q = np.array(_rows(rec, entity, "Transform3D:quaternion")[row][0], float)   # x y z w
    t = np.array(_rows(rec, entity, "Transform3D:translation")[row][0], float)
    return Rigid3(np.r_[q[3], q[:3]] / np.linalg.norm(q), t)


def test_mvba_view_cli_saves_refuses_and_replaces_its_own(tmp_path, monkeypatch):
    ws = _workspace(tmp_path / "run" / "reconstruction")
    out = tmp_path / "v.rrd"
    run = CliRunner()
    r = run.invoke(cli, ["view", str(tmp_path / "run"), "--save", str(out)])   # a run folder
    assert r.exit_code == 0, r.output
    assert "4 of 5 frame sets, 3 keyframes, 30 points, 8 at infinity" in r.output
    first = out.read_bytes()
    r = run.invoke(cli, ["view", str(ws), "--save", str(out)])
    assert r.exit_code == 1 and "--overwrite" in str(r.exception)
    r = run.invoke(cli, ["view", str(ws), "--save", str(out), "--overwrite"])
    assert r.exit_code == 0 and out.read_bytes()[:4] == first[:4] == b"RRF2"
    foreign = tmp_path / "mine.rrd"
    foreign.write_bytes(b"RRF2 not a recording of mvba")
    r = run.invoke(cli, ["view", str(ws), "--save", str(foreign), "--overwrite"])
    assert r.exit_code == 1 and "not written by mvba" in str(r.exception)
    assert foreign.read_bytes() == b"RRF2 not a recording of mvba"
    r = run.invoke(cli, ["view", str(ws), "--save", str(tmp_path / "v.txt")])
    assert r.exit_code == 1 and ".rrd" in str(r.exception)
    r = run.invoke(cli, ["view", str(tmp_path)])
    assert r.exit_code == 1 and "no model.npz" in str(r.exception)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    r = run.invoke(cli, ["view", str(ws)])
    assert r.exit_code == 1 and "no display" in str(r.exception)


def test_points_take_the_image_colours_of_points_ply(tmp_path):
    """Where `mvba reconstruct` coloured points.ply from the sequence's images (report.json
    says so), `mvba view` draws the finite points in those colours (the median of the image
    pixels under their observations); a points.ply that does not match the model is not used
    (observation-count colours)."""
    import json

    import cv2

    from mvba.io.colmap import image_point_colours
    from mvba.io.ply import write_ply
    from mvba.model import SparseModel
    from mvba.viewer import colours_by_count, load_scene, read_recording, write_recording

    ws = _workspace(tmp_path / "ws")
    model = SparseModel.load(ws)
    rng = np.random.default_rng(3)
    seq = tmp_path / "seq"
    for rc in model.rig.cameras:
        (seq / rc.name).mkdir(parents=True)
        for name in model.frame_names:
            img = rng.integers(1, 256, (rc.camera.height, rc.camera.width, 3), dtype=np.uint8)
            cv2.imwrite(str(seq / rc.name / f"{name}.png"), img)
    info = write_ply(model, ws / "points.ply", images=seq)
    assert info["coloured_from_images"] == 30
    (ws / "report.json").write_text(json.dumps({"points_ply": info}))
    scene = load_scene(ws)
    rgb, seen = image_point_colours(model, seq)
    assert seen[:30].all()
    np.testing.assert_array_equal(scene.point_colours, rgb[:30])
    rec = read_recording(write_recording(scene, save=tmp_path / "v.rrd"))
    packed = np.array(_rows(rec, "/world/points", "Points3D:colors")[0], np.uint64)
    want = (rgb[:30].astype(np.uint64) << np.array([24, 16, 8], np.uint64)).sum(1) + 255
    np.testing.assert_array_equal(packed, want)                 # RGBA, alpha 255
    # a points.ply of another model (one point fewer): not used
    other = SparseModel.load(ws)
    other.points = other.points[1:]
    write_ply(other, ws / "points.ply", images=None)
    assert load_scene(ws).point_colours is None
    assert not np.array_equal(colours_by_count(scene.point_observations), rgb[:30])
