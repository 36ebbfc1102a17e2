"""The `mvba track` stage end to end on small ray-cast sequences: accuracy against ground truth,
points at infinity, association, coverage, determinism, resume, re-runs, bad inputs, CLI."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from mvba.errors import InputError, OutputError
from mvba.rig import Rig
from mvba.tracking import check_tracks_match_rig, load_tracks, track
from mvba.tracking.store import FRAME_DARK, FRAME_MISSING, FRAME_OK
from test_tracking_helpers import (MiniWorld, interrupting_progress, trajectory, true_pixels,
                                   write_sequence, yaw_rig)

N_FRAMES = 24
QUICK = {"checkpoint_every": 7, "outliers": {"long_gap": 8}}


@pytest.fixture(scope="module")
def mini_seq(tmp_path_factory):
    """24 frame sets of a 2-camera stereo rig (376x240 fisheyes, 190 deg) over a textured
    ground under a sky at infinity, with ground truth."""
    root = tmp_path_factory.mktemp("mini") / "seq"
    world = MiniWorld(3)
    rig = yaw_rig(376, 240, yaw_deg=60, baseline=0.25)
    poses = trajectory(N_FRAMES, speed=0.05, yaw_rate=0.012, wobble=0.02)
    write_sequence(root, world, rig, poses)
    return root, world, rig, poses


@pytest.fixture(scope="module")
def mini_run(mini_seq, tmp_path_factory):
    root, world, rig, poses = mini_seq
    out = tmp_path_factory.mktemp("mini_out")
    path = track(QUICK, root, None, out, preview_dir=out / "preview")
    return out, path, load_tracks(path)


def test_tracks_file_is_complete_and_matches_the_rig(mini_seq, mini_run):
    root, _, rig, _ = mini_seq
    out, path, t = mini_run
    assert path == out / "tracks.npz"
    assert check_tracks_match_rig(t, Rig.load(root / "rig.yaml")) is True
    assert t.stats["image_sizes"] == [[376, 240], [376, 240]]
    assert t.num_frames == N_FRAMES and t.camera_names == ["cam0", "cam1"]
    assert np.all(t.frame_status == FRAME_OK)
    pf = t.stats["per_frame"]
    for key in ("features", "tracked", "fb_rejected", "msac_rejected", "new", "associated",
                "occupied_cells"):
        assert np.asarray(pf[key]).shape == (N_FRAMES, 2), key
    assert np.all(np.diff(t.frame) >= 0)                                 # sorted rows
    rays = t.ray.astype(float)
    assert np.allclose(np.linalg.norm(rays, axis=1), 1, atol=1e-5)
    for c, cam in enumerate(rig.cameras):                                 # rays from the model
        m = t.camera == c
        assert np.abs(cam.camera.unproject(t.pixel[m].astype(float)) - rays[m]).max() < 1e-5
    # one observation per (frame, camera, track)
    key = (t.frame.astype(np.int64) * 4 + t.camera) * (t.track_id.max() + 1) + t.track_id
    assert len(np.unique(key)) == len(t)
    assert np.all((0 <= t.quality) & (t.quality <= 1))
    assert (out / "track_report.json").is_file()
    assert not (out / ".tracks.partial").exists()


def test_observations_follow_the_true_points(mini_seq, mini_run):
    """>= 98 % within 1 px of the projection of what the first observation saw."""
    _, world, rig, poses = mini_seq
    _, _, t = mini_run
    pix, vis = true_pixels(world, rig, poses, t)
    err = np.where(vis, np.linalg.norm(t.pixel - pix, axis=1), np.inf)
    assert len(t) > 3000
    assert np.mean(err < 1.0) >= 0.98
    assert 0.005 < np.median(err) < 0.3             # not trivially zero: real measurements
    # points at infinity: tracks whose first observation sees the sky
    order = np.lexsort((t.frame, t.track_id))
    tid = t.track_id[order]
    first = order[np.r_[True, tid[1:] != tid[:-1]]]
    o, d = [], []
    for r in first:
        cam = rig.cameras[t.camera[r]]
        w = poses[t.frame[r]] @ cam.cam_from_rig.inverse()
        o.append(w.translation)
        d.append(w.rotation_matrix @ cam.camera.unproject(t.pixel[r].astype(float)))
    Xf, _ = world.cast(np.array(o), np.array(d))
    inf_ids = set(t.track_id[first][Xf[:, 3] == 0].tolist())
    sky = np.isin(t.track_id, list(inf_ids))
    assert 0.2 < sky.mean() < 0.8
    assert np.mean(err[sky] < 1.0) >= 0.98
    assert np.mean(err[~sky] < 1.0) >= 0.97


def test_association_precision_and_points_at_infinity(mini_seq, mini_run):
    _, world, rig, poses = mini_seq
    _, _, t = mini_run
    pix, vis = true_pixels(world, rig, poses, t)
    err = np.where(vis, np.linalg.norm(t.pixel - pix, axis=1), np.inf)
    key = t.track_id * 8 + t.camera
    o = np.lexsort((t.frame, key))
    k = key[o]
    firsts = o[np.r_[True, k[1:] != k[:-1]]]
    ord2 = np.lexsort((t.frame, t.track_id))
    tid = t.track_id[ord2]
    track_first_cam = dict(zip(tid[np.r_[True, tid[1:] != tid[:-1]]].tolist(),
                               t.camera[ord2][np.r_[True, tid[1:] != tid[:-1]]].tolist()))
    assoc = np.array([r for r in firsts if t.camera[r] != track_first_cam[int(t.track_id[r])]])
    assert len(assoc) > 100
    assert np.mean(err[assoc] < 2.0) >= 0.99                             # precision
    summary = t.stats["summary"]
    assert summary["new_associations"][0] == summary["new_associations"][1] > 100


def test_features_cover_the_image_circles(mini_run):
    _, _, t = mini_run
    s = t.stats["summary"]
    for c in range(2):
        assert s["mean_occupied_cells"][c] >= 0.85 * s["usable_cells"][c]
        assert 100 < s["mean_features_per_camera"][c] < 12 * 8 * 3 * 2


def test_preview_pictures_are_written(mini_run):
    out, _, _ = mini_run
    frames = sorted((out / "preview").glob("frame_*.png"))
    pairs = sorted((out / "preview").glob("pair_cam0_cam1_*.png"))
    assert [p.name for p in frames] == ["frame_000000.png", "frame_000010.png",
                                        "frame_000020.png"]
    assert len(pairs) == 3
    img = cv2.imread(str(frames[1]))
    assert img.shape == (240, 752, 3)
    assert (np.abs(img[:, :, 1].astype(int) - img[:, :, 0]) > 60).sum() > 200   # coloured marks


def test_same_result_with_one_thread_and_rerun_is_skipped(mini_seq, mini_run, tmp_path):
    root = mini_seq[0]
    out, path, t = mini_run
    cfg = dict(QUICK, threads=1)
    p1 = track(cfg, root, None, tmp_path / "a")
    t1 = load_tracks(p1)
    for k in ("frame", "camera", "track_id", "pixel", "quality"):
        assert np.array_equal(getattr(t, k), getattr(t1, k)), k
    mtime = p1.stat().st_mtime_ns
    assert track(cfg, root, None, tmp_path / "a") == p1                    # skipped
    assert p1.stat().st_mtime_ns == mtime
    with pytest.raises(OutputError, match="--overwrite"):
        track(dict(cfg, seed=5), root, None, tmp_path / "a")               # other settings
    track(dict(cfg, seed=5), root, None, tmp_path / "a", overwrite=True)
    assert load_tracks(p1).stats["config"]["seed"] == 5


def test_tracks_of_changed_images_or_timestamps_are_not_reused(mini_seq, tmp_path):
    """A re-run reuses tracks.npz only while the images (names, sizes, modification times)
    and the timestamps are those it was made from (issue 14: never reuse a result whose
    inputs changed; the frame names alone were the same)."""
    root = tmp_path / "seq"
    shutil.copytree(mini_seq[0], root)
    out = tmp_path / "o"
    cfg = dict(QUICK, threads=1)
    p = track(cfg, root, None, out)
    assert track(cfg, root, None, out) == p                                # unchanged: reused
    img = root / "cam1" / sorted(os.listdir(root / "cam1"))[5]
    cv2.imwrite(str(img), 255 - cv2.imread(str(img), cv2.IMREAD_UNCHANGED))  # other content
    with pytest.raises(OutputError, match="made from other inputs"):
        track(cfg, root, None, out)
    track(cfg, root, None, out, overwrite=True)
    assert track(cfg, root, None, out) == p                                # fresh again
    times = np.arange(N_FRAMES) / 20.0 + 100.0                           # other timestamps
    (root / "timestamps.txt").write_text("".join(f"{v:.6f}\n" for v in times))
    with pytest.raises(OutputError, match="made from other inputs"):
        track(cfg, root, None, out)


def test_interrupted_run_resumes_to_the_same_tracks(mini_seq, mini_run, tmp_path):
    root = mini_seq[0]
    _, _, full = mini_run
    out = tmp_path / "r"
    part = track(QUICK, root, None, out, max_frames=10)
    assert part == out / ".tracks.partial" and not (out / "tracks.npz").exists()
    assert (part / "state.json").is_file() and list(part.glob("chunk_*.npz"))
    track(QUICK, root, None, out, max_frames=5)          # continues to frame 15, still partial
    resumed = load_tracks(track(QUICK, root, None, out))
    for k in ("frame", "camera", "track_id", "pixel", "ray", "quality"):
        assert np.array_equal(getattr(full, k), getattr(resumed, k)), k
    assert resumed.stats["per_frame"]["features"] == full.stats["per_frame"]["features"]
    # --overwrite starts over instead of continuing
    track(QUICK, root, None, out / "o", max_frames=6)
    again = load_tracks(track(QUICK, root, None, out / "o", overwrite=True))
    assert np.array_equal(again.track_id, full.track_id)


# ----------------------------------------------------------------------------- bad input
def _copy(mini_seq, tmp_path) -> Path:
    dst = tmp_path / "seq"
    shutil.copytree(mini_seq[0], dst)
    return dst


def test_missing_camera_folder_is_one_clear_error(mini_seq, tmp_path):
    seq = _copy(mini_seq, tmp_path)
    shutil.rmtree(seq / "cam1")
    with pytest.raises(InputError, match="cam1") as e:
        track(QUICK, seq, None, tmp_path / "out")
    assert "\n" not in str(e.value)
    r = subprocess.run([sys.executable, "-m", "cli.main", "track", str(seq), "--out",
                        str(tmp_path / "out"), "--quiet"], capture_output=True, text=True,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 1
    assert r.stderr.startswith("mvba: error:") and "cam1" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_different_frame_counts_error_or_gaps(mini_seq, tmp_path):
    seq = _copy(mini_seq, tmp_path)
    for i in (20, 21, 22, 23):
        (seq / "cam1" / f"{i:06d}.png").unlink()
    with pytest.raises(InputError, match=r"cam0: 24, cam1: 20"):
        track(QUICK, seq, None, tmp_path / "out")
    t = load_tracks(track(dict(QUICK, allow_missing_frames=True), seq, None, tmp_path / "o2"))
    assert t.num_frames == 24
    assert np.all(t.frame_status[20:, 1] == FRAME_MISSING)
    assert np.all(t.frame_status[:20] == FRAME_OK) and np.all(t.frame_status[:, 0] == FRAME_OK)
    assert not np.any((t.camera == 1) & (t.frame >= 20))
    assert np.any((t.camera == 0) & (t.frame >= 20))


def test_unreadable_image_in_the_middle_is_a_gap_tracks_survive(mini_seq, tmp_path):
    seq = _copy(mini_seq, tmp_path)
    (seq / "cam0" / "000011.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    t = load_tracks(track(QUICK, seq, None, tmp_path / "out"))
    assert t.frame_status[11, 0] == FRAME_MISSING
    assert (t.frame_status == FRAME_MISSING).sum() == 1
    gaps = t.stats["gaps"]
    assert any(g["frame"] == 11 and g["camera"] == "cam0" and "000011" in g["reason"]
               for g in gaps)
    assert not np.any((t.frame == 11) & (t.camera == 0))
    before = set(t.track_id[(t.frame == 10) & (t.camera == 0)].tolist())
    after = set(t.track_id[(t.frame == 12) & (t.camera == 0)].tolist())
    assert len(before & after) > 0.5 * len(before)             # tracked across the gap


def test_camera_black_for_a_while_is_reported_and_recovers(mini_seq, tmp_path):
    seq = _copy(mini_seq, tmp_path)
    black = np.zeros((240, 376), np.uint8)
    for i in range(6, 16):                                         # 10 of 24 frames
        cv2.imwrite(str(seq / "cam1" / f"{i:06d}.png"), black)
    t = load_tracks(track(QUICK, seq, None, tmp_path / "out"))
    assert np.all(t.frame_status[6:16, 1] == FRAME_DARK)
    assert np.all(t.frame_status[:, 0] == FRAME_OK)
    assert not np.any((t.camera == 1) & (t.frame >= 6) & (t.frame < 16))
    feats = np.asarray(t.stats["per_frame"]["features"])
    assert feats[17, 1] > 100 and feats[10, 0] > 100               # cam1 came back, cam0 went on
    assert t.stats["summary"]["frames_dark"] == [0, 10]
    assert sum(1 for g in t.stats["gaps"] if g["status"] == FRAME_DARK) == 10


def test_image_size_not_matching_the_rig_is_an_error(mini_seq, tmp_path):
    seq = _copy(mini_seq, tmp_path)
    rig = Rig.load(seq / "rig.yaml")
    bigger = rig.replace_camera(1, camera=rig.cameras[1].camera.__class__(
        400, 240, rig.cameras[1].camera.params))
    bigger.save(tmp_path / "other_rig.yaml")
    with pytest.raises(InputError, match=r"376x240.*400x240"):
        track(QUICK, seq, tmp_path / "other_rig.yaml", tmp_path / "out")


def test_timestamps_file_is_used_and_checked(mini_seq, tmp_path):
    seq = _copy(mini_seq, tmp_path)
    (seq / "timestamps.txt").write_text("\n".join(f"{10 + 0.05 * i:.3f}" for i in range(24)))
    t = load_tracks(track(QUICK, seq, None, tmp_path / "out"))
    assert np.allclose(t.timestamps, 10 + 0.05 * np.arange(24))
    (seq / "timestamps.txt").write_text("1\n2\n")
    with pytest.raises(InputError, match="2 timestamps for 24 frame sets"):
        track(QUICK, seq, None, tmp_path / "out2")


def test_time_gap_in_the_timestamps_is_reported(mini_seq, tmp_path, caplog):
    """Frame sets never recorded (dropped before they reached the disk) show only in the
    timestamps: the frame set after the hole gets a 'time_gap' record, its images stay ok."""
    seq = _copy(mini_seq, tmp_path)
    stamps = 0.05 * np.arange(24)
    stamps[15:] += 0.05 * 6                                   # 6 frame sets missing before 15
    (seq / "timestamps.txt").write_text("\n".join(f"{v:.3f}" for v in stamps))
    with caplog.at_level("WARNING", logger="mvba.tracking.stage"):
        t = load_tracks(track(QUICK, seq, None, tmp_path / "out"))
    tg = [g for g in t.stats["gaps"] if g.get("kind") == "time_gap"]
    assert len(tg) == 1 and tg[0]["frame"] == 15 and tg[0]["camera"] is None
    assert tg[0]["missing_frame_sets"] == 6 and np.isclose(tg[0]["dt_s"], 0.35)
    assert np.isclose(tg[0]["expected_dt_s"], 0.05) and "time gap" in tg[0]["reason"]
    assert t.stats["summary"]["time_gaps"] == 1
    assert np.all(t.frame_status == FRAME_OK)
    assert any("time gap" in r.getMessage() for r in caplog.records)
    # the mini sequence's own timestamps (frame index / rate) have no gap
    (seq / "timestamps.txt").unlink()
    t = load_tracks(track(QUICK, seq, None, tmp_path / "out2"))
    assert not any(g.get("kind") == "time_gap" for g in t.stats["gaps"])
    assert t.stats["summary"]["time_gaps"] == 0


# ----------------------------------------------------------------------------- rendered sample
@pytest.mark.slow
def test_bundled_uav_sample_against_ground_truth(repo_root, tmp_path):
    """sample_data/uav (4 cameras, 2 stereo pairs, buildings, sky): accuracy, association,
    points at infinity, coverage, track length, measured with mvba.tracking.evaluate."""
    from mvba.tracking.evaluate import evaluate_tracks

    seq = repo_root / "sample_data" / "uav"
    if not (seq / "truth" / "world.yaml").is_file():
        pytest.skip("sample_data/uav is not there")
    t = load_tracks(track(None, seq, None, tmp_path / "out"))
    r = evaluate_tracks(t, seq)
    assert r["observations"] > 29000      # 30,303 at c66dbac, 29,940 with the NCC-drop test
    assert r["within_tol"] >= 0.99                                 # <= 1 px of the true point
    assert r["within_0_3px"] >= 0.95                               # issue 15's target
    assert r["association_precision_1px"] >= 0.995
    assert 0.01 < r["median_error_px"] < 0.2
    assert r["association_precision"] >= 0.99                     # <= 2 px
    assert 0.7 <= r["association_recall"] <= 1.0
    assert r["at_infinity"]["tracks"] >= 100                       # the sky is tracked ...
    assert r["at_infinity"]["within_tol"] >= 0.98
    assert r["at_infinity"]["associations"] >= 50                  # ... and associated
    assert r["at_infinity"]["association_precision"] >= 0.98
    assert r["median_track_length_frames"] >= 10
    s = t.stats["summary"]
    for c in range(4):
        assert s["mean_occupied_cells"][c] >= 0.9 * s["usable_cells"][c]
    # the caller's own true projections give the same evaluation (bench_flight_scale's path),
    # and they are the ones used: shifted by 0.5 px, no observation is within 0.3 px of them
    from dataclasses import replace

    from mvba.tracking.evaluate import true_projections

    tp = true_projections(t, seq)
    assert evaluate_tracks(t, seq, truth=tp) == r
    shifted = evaluate_tracks(t, seq, truth=replace(tp, pixel=tp.pixel + 0.5))
    assert shifted["within_0_3px"] < 0.1 < r["within_0_3px"]


def test_crash_mid_run_leaves_a_valid_checkpoint(mini_seq, mini_run, tmp_path):
    """Ctrl-C (here: raised by the progress callback) after frame 12: no tracks.npz, the last
    checkpoint (frame 7) is intact, and a re-run finishes with the uninterrupted result."""
    root = mini_seq[0]
    _, _, full = mini_run

    out = tmp_path / "c"
    with pytest.raises(KeyboardInterrupt):
        track(QUICK, root, None, out, progress=interrupting_progress(12))
    assert not (out / "tracks.npz").exists()
    import json

    state = json.loads((out / ".tracks.partial" / "state.json").read_text())
    assert state["next_frame"] == 7 and (out / ".tracks.partial" / "state.npz").is_file()
    resumed = load_tracks(track(QUICK, root, None, out))
    for k in ("frame", "camera", "track_id", "pixel"):
        assert np.array_equal(getattr(full, k), getattr(resumed, k)), k


def test_camera_black_for_50_frames(tmp_path):
    """One camera of a pair goes black for 50 of 64 frame sets: the run survives, the gap is in
    frame_status and stats, the other camera tracks on, the black one recovers."""
    world = MiniWorld(11)
    rig = yaw_rig(188, 120)
    seq = write_sequence(tmp_path / "seq", world, rig, trajectory(64, speed=0.03))
    black = np.zeros((120, 188), np.uint8)
    for i in range(5, 55):
        cv2.imwrite(str(seq / "cam1" / f"{i:06d}.png"), black)
    t = load_tracks(track(None, seq, None, tmp_path / "out"))
    assert np.all(t.frame_status[5:55, 1] == FRAME_DARK)
    assert (t.frame_status == FRAME_DARK).sum() == 50
    assert t.stats["summary"]["frames_dark"] == [0, 50]
    assert not np.any((t.camera == 1) & (t.frame >= 5) & (t.frame < 55))
    feats = np.asarray(t.stats["per_frame"]["features"])
    assert np.all(feats[5:55, 0] > 30) and np.all(feats[56:, 1] > 30)
    # cam0's tracks run through the gap; cam1's tracks do not (new ids after it), and its new
    # features are associated with cam0 again
    through = set(t.track_id[(t.camera == 0) & (t.frame == 4)].tolist()) & \
        set(t.track_id[(t.camera == 0) & (t.frame == 56)].tolist())
    before = set(t.track_id[(t.camera == 1) & (t.frame < 5)].tolist())
    after = set(t.track_id[(t.camera == 1) & (t.frame >= 55)].tolist())
    assert len(through) > 20
    assert before and after and not (before & after)
    assert np.asarray(t.stats["per_frame"]["new_associations"])[55:, 1].sum() > 30
