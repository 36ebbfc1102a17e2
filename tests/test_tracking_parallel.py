"""Worker processes per stereo-pair group (`mvba.tracking.parallel`): the rig split at its pairs,
exactly the threaded tracker's result (observations, ids, statistics, checkpoints), checkpoints
interchangeable, the stage resumable, worker errors and deaths reported, no process left."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from mvba.errors import InputError, MvbaError
from mvba.rig import Rig
from mvba.tracking import load_tracks, track
from mvba.tracking.config import TrackConfig
from mvba.tracking.parallel import ProcessRigTracker, camera_groups, split_rig
from mvba.tracking.stage import make_tracker
from mvba.tracking.tracker import RigTracker
from test_tracking_helpers import MiniWorld, interrupting_progress, trajectory, yaw_rig

N = 16


def _children() -> set[int]:
    """Pids of this process' live children (Linux /proc)."""
    out: set[int] = set()
    for task in Path(f"/proc/{os.getpid()}/task").iterdir():
        text = (task / "children").read_text().split()
        out.update(int(p) for p in text)
    return out


@pytest.fixture(scope="module")
def quad():
    """16 frame sets of a 4-camera rig with two stereo pairs (376x240 fisheyes), in memory; in
    cam2 frame 5 is missing and frames 8-9 of cam1 are black."""
    world = MiniWorld(4)
    rig = yaw_rig(376, 240, yaw_deg=60, baseline=0.25, n_pairs=2)
    poses = trajectory(N, speed=0.05, yaw_rate=0.012, wobble=0.02)
    frames = [[world.render(c.camera, p @ c.cam_from_rig.inverse()) for c in rig.cameras]
              for p in poses]
    clean = [list(f) for f in frames]
    frames = [list(f) for f in frames]
    frames[5][2] = None
    for i in (8, 9):
        frames[i][1] = np.zeros_like(frames[i][1])
    cfg = TrackConfig()
    cfg.outliers.long_gap = 8          # commits, long and three-view checks within 16 frames
    return rig, frames, cfg, clean


def _make(kind, rig, cfg, pairs=None):
    R, t = rig.cam_from_rig_arrays()
    pairs = rig.stereo_pairs if pairs is None else pairs
    cams = [c.camera for c in rig.cameras]
    if kind == "threads":
        return RigTracker(cams, R, t, pairs, cfg)
    return ProcessRigTracker(cams, R, t, pairs, cfg, processes=2, camera_names=rig.names)


def _run(tracker, frames, start=0):
    """(per-frame statistics, committed rows) of frames start.. (pipelined when possible)."""
    stats, rows = [], []
    for i, imgs in enumerate(frames, start):
        tracker.submit(i, imgs)
        while tracker.pending > tracker.lookahead:
            stats.append(tracker.collect())
    while tracker.pending:
        stats.append(tracker.collect())
    rows.append(tracker.pop_committed())
    return stats, rows


def _cat(rows):
    rows = [r for r in rows if r is not None]
    return {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}


def test_split_rig_keeps_pairs_whole_and_balances_cameras():
    assert camera_groups(5, [(0, 1), (2, 3)]) == [[0, 1], [2, 3], [4]]
    assert camera_groups(4, [(1, 2), (0, 1)]) == [[0, 1, 2], [3]]        # a chain of pairs
    assert camera_groups(3, []) == [[0], [1], [2]]
    assert split_rig(4, [(0, 1), (2, 3)], 2) == [[0, 1], [2, 3]]
    assert split_rig(4, [(0, 1), (2, 3)], 8) == [[0, 1], [2, 3]]          # no more than groups
    assert split_rig(4, [(0, 1), (2, 3)], 1) == [[0, 1, 2, 3]]
    assert split_rig(5, [(0, 1), (2, 3)], 2) == [[0, 1, 4], [2, 3]]       # a camera in no pair
    assert split_rig(4, [(0, 1), (1, 2)], 2) == [[0, 1, 2], [3]]
    assert split_rig(2, [(0, 1)], 2) == [[0, 1]]                          # nothing to split


@pytest.mark.parametrize("pairs", [None, [(0, 1)]], ids=["two_pairs", "cameras_in_no_pair"])
def test_worker_processes_give_the_threaded_result_exactly(quad, pairs):
    """Same observations (rows, order, ids), statistics and checkpoint state as one
    `RigTracker`, with a missing and a dark image in the sequence; ids unique across parts."""
    rig, frames, cfg, _ = quad
    a = _make("threads", rig, cfg, pairs)
    before = _children()
    b = _make("processes", rig, cfg, pairs)
    assert len(_children() - before) == 2 and b.parts == [[0, 1], [2, 3]]
    try:
        sa, ra = _run(a, frames)
        sb, rb = _run(b, frames)
        assert sa == sb
        state_a, state_b = a.state_dict(), b.state_dict()
        assert sorted(state_a) == sorted(state_b)
        for k in state_a:
            assert np.array_equal(state_a[k], state_b[k]), k
        a.flush()
        b.flush()
        ra.append(a.pop_committed())
        rb.append(b.pop_committed())
        fa, fb = _cat(ra), _cat(rb)
        for k in fa:
            assert fa[k].dtype == fb[k].dtype and np.array_equal(fa[k], fb[k]), k
        assert b.next_id == a.next_id
        assert all(np.array_equal(u, v) for u, v in zip(a.usable, b.usable))
        assert len(fa["frame"]) > 2000 and set(np.unique(fa["camera"])) == {0, 1, 2, 3}
        left = np.isin(fa["camera"], [0, 1])
        assert not np.intersect1d(fa["track_id"][left], fa["track_id"][~left]).size
        assoc_23 = sum(s["new_associations"][2] + s["new_associations"][3] for s in sb)
        assert (assoc_23 == 0) if pairs else (assoc_23 > 0)
        assert sb[5]["status"][2] == 1 and sb[8]["status"][1] == 2         # missing, dark
    finally:
        a.close()
        b.close()
    assert _children() <= before


def test_a_checkpoint_of_either_tracker_resumes_in_the_other(quad):
    rig, frames, cfg, _ = quad
    full = _make("threads", rig, cfg)
    _, rows = _run(full, frames)
    full.flush()
    rows.append(full.pop_committed())
    full.close()
    expected = _cat(rows)
    for first, second in (("threads", "processes"), ("processes", "threads")):
        t1 = _make(first, rig, cfg)
        _, part1 = _run(t1, frames[:7])
        state = {k: np.array(v) for k, v in t1.state_dict().items()}
        t1.close()
        t2 = _make(second, rig, cfg)
        try:
            t2.load_state_dict(state)
            _, part2 = _run(t2, frames[7:], 7)
            t2.flush()
            part2.append(t2.pop_committed())
        finally:
            t2.close()
        got = _cat(part1 + part2)
        for k in expected:
            assert np.array_equal(expected[k], got[k]), (first, second, k)


def test_a_worker_error_is_the_error_of_the_threaded_tracker(quad):
    """A bad image (float64) fails in the worker with the exception one process raises."""
    rig, frames, cfg, _ = quad
    bad = [list(f) for f in frames[:2]]
    bad[1][3] = bad[1][3].astype(np.float64)
    errors = []
    for kind in ("threads", "processes"):
        tr = _make(kind, rig, cfg)
        try:
            tr.process(0, bad[0])
            with pytest.raises(Exception) as e:
                tr.process(1, bad[1])
            errors.append((type(e.value), str(e.value)))
        finally:
            tr.close()
    assert errors[0] == errors[1] and errors[0][0] is cv2.error


def test_a_worker_that_dies_is_one_clear_error_and_nothing_is_left(quad):
    rig, frames, cfg, _ = quad
    before = _children()
    tr = _make("processes", rig, cfg)
    try:
        tr.process(0, frames[0])
        tr._procs[1].kill()
        tr._procs[1].wait()
        with pytest.raises(MvbaError, match=r"tracking worker for cam2, cam3 stopped "
                                            r"unexpectedly \(exit code -9\).*processes: 1"):
            tr.process(1, frames[1])
    finally:
        tr.close()
    assert _children() <= before


@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="reads /proc (Linux)")
def test_workers_run_one_blas_thread_and_end_with_exit_code_0(quad):
    """A worker's environment holds its BLAS pools to one thread (the workers already fill the
    cores); close() tells all workers to stop and each ends by itself (code 0, not killed)."""
    rig, frames, cfg, _ = quad
    tr = _make("processes", rig, cfg)
    procs = list(tr._procs)
    try:
        tr.process(0, frames[0])
        for p in procs:
            env = Path(f"/proc/{p.pid}/environ").read_bytes().split(b"\0")
            for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
                assert f"{var}=1".encode() in env
    finally:
        tr.close()
    assert [p.returncode for p in procs] == [0] * len(procs)


def test_a_worker_imports_the_tracker_but_not_the_stage():
    """What a worker process imports (its start-up CPU): the tracker and the image reader, not
    the stage's writers (mvba.tracking's names are imported on first use)."""
    import subprocess
    import sys

    code = ("import sys; from mvba.tracking.parallel import _worker_main; "
            "import mvba.tracking.tracker, mvba.io.images; "
            "print(sorted(m for m in sys.modules if m.startswith('mvba.')))")
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env=env).stdout
    assert "'mvba.tracking.tracker'" in out
    for heavy in ("mvba.tracking.stage", "mvba.io.manifest", "mvba.io.atomic", "mvba.rig"):
        assert f"'{heavy}'" not in out, out


@pytest.mark.slow
def test_stage_uses_workers_and_resumes_to_the_one_process_result(quad, tmp_path):
    """`mvba track` with worker processes (default) equals `processes: 1`, also when resumed
    from a checkpoint made by the other and after Ctrl-C; no worker survives the stage."""
    rig, _, _, clean = quad
    root = tmp_path / "seq"
    for c, cam in enumerate(rig.names):
        (root / cam).mkdir(parents=True)
        for i, f in enumerate(clean):
            cv2.imwrite(str(root / cam / f"{i:06d}.png"), f[c])
    rig.save(root / "rig.yaml")
    quick = {"checkpoint_every": 5, "outliers": {"long_gap": 8}}
    assert isinstance(make_tracker(TrackConfig(), rig), ProcessRigTracker)
    one = load_tracks(track(dict(quick, processes=1), root, None, tmp_path / "one"))
    before = _children()
    two = load_tracks(track(quick, root, None, tmp_path / "two"))
    cols = ("frame", "camera", "track_id", "pixel", "ray", "quality", "frame_status")
    for k in cols:
        assert np.array_equal(getattr(one, k), getattr(two, k)), k
    for k in ("per_frame", "gaps", "run_fingerprint"):
        assert one.stats[k] == two.stats[k], k
    assert one.stats["summary"]["tracks"] == two.stats["summary"]["tracks"]
    # a checkpoint of one process, continued by the workers
    out = tmp_path / "r"
    track(dict(quick, processes=1), root, None, out, max_frames=7)
    resumed = load_tracks(track(quick, root, None, out))
    for k in cols:
        assert np.array_equal(getattr(one, k), getattr(resumed, k)), k

    # Ctrl-C while the workers run: no tracks file, checkpoint intact, workers gone
    out = tmp_path / "c"
    with pytest.raises(KeyboardInterrupt):
        track(quick, root, None, out, progress=interrupting_progress(12))
    assert not (out / "tracks.npz").exists() and (out / ".tracks.partial" / "state.npz").is_file()
    assert _children() <= before
    resumed = load_tracks(track(dict(quick, processes=1), root, None, out))
    for k in cols:
        assert np.array_equal(getattr(one, k), getattr(resumed, k)), k


def _write_quad(root: Path, rig, frames) -> Path:
    for c, cam in enumerate(rig.names):
        (root / cam).mkdir(parents=True)
        for i, f in enumerate(frames):
            cv2.imwrite(str(root / cam / f"{i:06d}.png"), f[c])
    rig.save(root / "rig.yaml")
    return root


@pytest.mark.slow
def test_workers_decode_their_images_with_the_one_process_result(quad, tmp_path, monkeypatch,
                                                                 caplog):
    """The workers read their own cameras' images (the main process decodes none): missing,
    unreadable, dark and wrongly sized images give the same tracks, gaps, warnings and errors
    as `processes: 1`."""
    rig, _, _, clean = quad
    root = _write_quad(tmp_path / "seq", rig, clean)
    (root / "cam2" / "000005.png").unlink()                            # missing
    for i in (8, 9):                                                   # dark
        cv2.imwrite(str(root / "cam1" / f"{i:06d}.png"), np.zeros((240, 376), np.uint8))
    (root / "cam3" / "000011.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")   # unreadable
    cv2.imwrite(str(root / "cam0" / "000013.png"), np.full((200, 300), 99, np.uint8))  # size
    quick = {"checkpoint_every": 5, "outliers": {"long_gap": 8}, "allow_missing_frames": True}
    with caplog.at_level("WARNING", logger="mvba.tracking.stage"):
        one = load_tracks(track(dict(quick, processes=1), root, None, tmp_path / "one"))
    warned_one = sorted(r.getMessage() for r in caplog.records)
    caplog.clear()

    import mvba.io.images

    def no_decoding_here(*a, **k):
        raise AssertionError("the main process decoded an image")

    monkeypatch.setattr(mvba.io.images.cv2, "imread", no_decoding_here)
    with caplog.at_level("WARNING", logger="mvba.tracking.stage"):
        two = load_tracks(track(quick, root, None, tmp_path / "two"))
    assert sorted(r.getMessage() for r in caplog.records) == warned_one
    for k in ("frame", "camera", "track_id", "pixel", "ray", "quality", "frame_status"):
        assert np.array_equal(getattr(one, k), getattr(two, k)), k
    for k in ("per_frame", "gaps", "run_fingerprint"):
        assert one.stats[k] == two.stats[k], k
    st = two.frame_status
    assert st[5, 2] == st[11, 3] == st[13, 0] == 1 and st[8, 1] == st[9, 1] == 2
    assert (st != 0).sum() == 5
    reasons = {(g["frame"], g["camera"]): g["reason"] for g in two.stats["gaps"]}
    assert "000011.png: cannot be decoded" in reasons[(11, "cam3")]
    assert reasons[(13, "cam0")] == "cam0/000013: image is 300x200, the rig's cam0 is 376x240"
    monkeypatch.undo()
    # a first image of the wrong size: the same one-line error, for the first such camera
    # (cam1 and cam2; with pairs cam0-cam2 and cam1-cam3, cam2 is in the first worker), and
    # no tracks file
    for c in (1, 2):
        cv2.imwrite(str(root / rig.names[c] / "000000.png"), np.full((200, 300), 99, np.uint8))
    crossed = Rig(rig.cameras, [(0, 2), (1, 3)])
    crossed.save(tmp_path / "crossed.yaml")
    assert split_rig(4, crossed.stereo_pairs, 2) == [[0, 2], [1, 3]]
    errors = []
    for n in (1, 2):
        with pytest.raises(InputError) as e:
            track(dict(quick, processes=n), root, tmp_path / "crossed.yaml", tmp_path / f"bad{n}")
        assert not (tmp_path / f"bad{n}" / "tracks.npz").exists()
        errors.append(str(e.value))
    assert errors[0] == errors[1] == ("cam1/000000: image is 300x200, the rig's cam1 is "
                                      "376x240; pass the rig.yaml of this camera (--rig)")


@pytest.mark.slow
def test_workers_read_videos_and_resume_mid_video(quad, tmp_path):
    """One video per camera: the workers decode them (seeking to the checkpoint's frame set on
    resume) and give the `processes: 1` result."""
    rig, _, _, clean = quad
    root = tmp_path / "vid"
    root.mkdir()
    for c, cam in enumerate(rig.names):
        vw = cv2.VideoWriter(str(root / f"{cam}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 20.0,
                             (376, 240), False)
        for f in clean:
            vw.write(f[c])
        vw.release()
    rig.save(root / "rig.yaml")
    quick = {"checkpoint_every": 5, "outliers": {"long_gap": 8}}
    one = load_tracks(track(dict(quick, processes=1), root, None, tmp_path / "one"))
    out = tmp_path / "two"
    track(quick, root, None, out, max_frames=7)                  # checkpoint at frame set 7
    two = load_tracks(track(quick, root, None, out))
    assert len(one) > 2000 and one.num_frames == N
    for k in ("frame", "camera", "track_id", "pixel", "ray", "quality", "frame_status"):
        assert np.array_equal(getattr(one, k), getattr(two, k)), k
    assert one.stats["per_frame"] == two.stats["per_frame"]
