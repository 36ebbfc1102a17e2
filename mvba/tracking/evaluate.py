"""Accuracy of tracks against the ground truth of a rendered sequence (`mvba simulate` output).

The true point of a track is what its *first* observation's pixel sees: `world.cast` of that
pixel's ray from the true camera pose (a homogeneous point; Xh = 0 for the sky). Every later
observation of the track, in any camera, is compared with the projection of that point through
the true poses (`groundtruth.txt`) and the rig. An association (the first observation of a track
in a camera other than the track's first camera) is *correct* when it lies within `assoc_tol_px`
of the true projection there. Recall of the association: of the observations in camera A of a
stereo pair whose true point is visible in B at the same frame (in B's usable field of view,
not occluded), the share whose track is also observed in B at that frame.

    report = evaluate_tracks(load_tracks(out), "sample_data/uav")

Works with any world offering `cast(origins, dirs) -> (X (N,4), surface_id)`.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvba.rig import Rig
from mvba.tracking.klt import fov_mask, in_mask


def true_points(tracks, rig: Rig, world_from_rig_R: np.ndarray, world_from_rig_t: np.ndarray,
                world, occluder_radius_px: float = 0.0
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(unique track ids, true homogeneous world point (T, 4) of each, first-row index).

    With `occluder_radius_px` > 0 the pixel is also cast at 8 neighbours that far away and the
    nearest hit wins: a corner on an occluding contour belongs to the occluder even when its
    sub-pixel centre falls just outside the silhouette (the strict definition, radius 0, then
    assigns the background behind the edge, which the corner does not follow).
    """
    order = np.lexsort((tracks.camera, tracks.frame, tracks.track_id))
    tid = tracks.track_id[order]
    first = order[np.r_[True, tid[1:] != tid[:-1]]] if len(tid) else order
    r = float(occluder_radius_px)
    offsets = [(0.0, 0.0)] + ([(dx * r, dy * r) for dx in (-1, 0, 1) for dy in (-1, 0, 1)
                               if dx or dy] if r > 0 else [])
    best_X = np.zeros((len(first), 4))
    best_d = np.full(len(first), np.inf)
    for k, (dx, dy) in enumerate(offsets):
        origins = np.zeros((len(first), 3))
        dirs = np.zeros((len(first), 3))
        for c, cam in enumerate(rig.cameras):
            sel = tracks.camera[first] == c
            rows = first[sel]
            if not len(rows):
                continue
            px = tracks.pixel[rows].astype(np.float64) + np.array([dx, dy])
            rays = cam.camera.unproject(px)
            R_rc = cam.cam_from_rig.rotation_matrix.T
            c_r = -R_rc @ cam.cam_from_rig.translation           # camera centre in the rig
            Rw = world_from_rig_R[tracks.frame[rows]]
            tw = world_from_rig_t[tracks.frame[rows]]
            origins[sel] = np.einsum("nij,j->ni", Rw, c_r) + tw
            dirs[sel] = np.einsum("nij,nj->ni", Rw, rays @ R_rc.T)
        if not len(first):
            break
        X, _ = world.cast(origins, dirs)
        fin = X[:, 3] > 1e-12
        dist = np.where(fin, np.linalg.norm(X[:, :3] / np.where(fin, X[:, 3], 1.0)[:, None]
                                            - origins, axis=1), np.inf)
        if k == 0:
            best_X, best_d = X, dist
        else:
            nearer = dist < best_d * 0.95
            best_X = np.where(nearer[:, None], X, best_X)
            best_d = np.where(nearer, dist, best_d)
    return tracks.track_id[first], best_X, first


def project_points(X: np.ndarray, frames: np.ndarray, cams: np.ndarray, rig: Rig,
                   world_from_rig_R: np.ndarray, world_from_rig_t: np.ndarray):
    """Pixels (N, 2), validity (N,) and camera-frame directions (N, 3) of homogeneous world
    points X (N, 4) seen by camera cams[i] at frame frames[i]."""
    pix = np.full((len(X), 2), np.nan)
    valid = np.zeros(len(X), bool)
    Xc = np.zeros((len(X), 3))
    R_rw = np.swapaxes(world_from_rig_R, 1, 2)
    for c, cam in enumerate(rig.cameras):
        rows = np.flatnonzero(cams == c)
        if not len(rows):
            continue
        Rr = R_rw[frames[rows]]
        tr = -np.einsum("nij,nj->ni", Rr, world_from_rig_t[frames[rows]])
        Xr = np.einsum("nij,nj->ni", Rr, X[rows, :3]) + tr * X[rows, 3:4]
        R_cr = cam.cam_from_rig.rotation_matrix
        x = Xr @ R_cr.T + cam.cam_from_rig.translation * X[rows, 3:4]
        p, v = cam.camera.project(x)
        pix[rows], valid[rows], Xc[rows] = p, v, x
    return pix, valid, Xc


def visible_from(X: np.ndarray, frames: np.ndarray, cams: np.ndarray, rig: Rig,
                 world_from_rig_R, world_from_rig_t, world, rel_tol: float = 2e-3) -> np.ndarray:
    """True where nothing lies between the camera and the point X (N, 4) (no occlusion)."""
    if not len(X):
        return np.zeros(0, bool)
    centres = np.zeros((len(X), 3))
    for c, cam in enumerate(rig.cameras):
        rows = np.flatnonzero(cams == c)
        c_r = -cam.cam_from_rig.rotation_matrix.T @ cam.cam_from_rig.translation
        centres[rows] = np.einsum("nij,j->ni", world_from_rig_R[frames[rows]], c_r) + \
            world_from_rig_t[frames[rows]]
    at_inf = X[:, 3] <= 1e-12
    P = X[:, :3] / np.where(at_inf, 1.0, X[:, 3])[:, None]
    d = np.where(at_inf[:, None], X[:, :3], P - centres)
    dist = np.linalg.norm(d, axis=1)
    hit, _ = world.cast(centres, d)
    hit_inf = hit[:, 3] <= 1e-12
    Ph = hit[:, :3] / np.where(hit_inf, 1.0, hit[:, 3])[:, None]
    hit_dist = np.where(hit_inf, np.inf, np.linalg.norm(Ph - centres, axis=1))
    return np.where(at_inf, hit_inf, hit_dist >= dist * (1 - rel_tol))


@dataclass
class TrueProjections:
    """Where each observation of `tracks` should be: the projection of its track's true point
    (`true_points`) through the true poses of a rendered sequence."""
    track_ids: np.ndarray      # (T,) unique track ids
    points: np.ndarray         # (T, 4) their true homogeneous world points
    first: np.ndarray          # (T,) row index of each track's first observation
    obs_points: np.ndarray     # (N, 4) each observation's true point
    pixel: np.ndarray          # (N, 2) its projection (NaN where not valid)
    valid: np.ndarray          # (N,) the projection exists
    cam_point: np.ndarray      # (N, 3) the point in the observing camera's frame
    world_from_rig_R: np.ndarray   # (F, 3, 3) the true poses used
    world_from_rig_t: np.ndarray   # (F, 3)


def true_projections(tracks, sequence_dir: str | Path, rig: Rig | None = None, world=None,
                     occluder_radius_px: float = 0.0) -> TrueProjections:
    """`TrueProjections` of `tracks` in the rendered sequence `sequence_dir` (its rig.yaml,
    groundtruth.txt and world unless given)."""
    from mvba.io.tum import read_tum

    sequence_dir = Path(sequence_dir)
    rig = rig or Rig.load(sequence_dir / "rig.yaml")
    if world is None:
        from mvba.synthetic.stage import load_world

        world = load_world(sequence_dir)
    traj = read_tum(sequence_dir / "groundtruth.txt")
    Rw, tw = traj.world_from_rig_R, traj.positions
    uid, X, first = true_points(tracks, rig, Rw, tw, world, occluder_radius_px)
    Xobs = X[np.searchsorted(uid, tracks.track_id)]
    pix, valid, Xc = project_points(Xobs, tracks.frame, tracks.camera, rig, Rw, tw)
    return TrueProjections(uid, X, first, Xobs, pix, valid, Xc, Rw, tw)


def evaluate_tracks(tracks, sequence_dir: str | Path, rig: Rig | None = None, world=None,
                    tol_px: float = 1.0, assoc_tol_px: float = 2.0, erosion_px: int = 8,
                    max_recall_samples: int = 200_000, seed: int = 0,
                    occluder_radius_px: float = 0.0,
                    truth: TrueProjections | None = None) -> dict:
    """Accuracy, association precision/recall, track lengths, coverage (see module docstring).
    `truth`: the tracks' `true_projections` when the caller has them (with the same
    `occluder_radius_px`), else computed here."""
    sequence_dir = Path(sequence_dir)
    rig = rig or Rig.load(sequence_dir / "rig.yaml")
    if world is None:
        from mvba.synthetic.stage import load_world

        world = load_world(sequence_dir)
    tp = truth if truth is not None else \
        true_projections(tracks, sequence_dir, rig, world, occluder_radius_px)
    uid, X, first, Xobs, pix, valid = tp.track_ids, tp.points, tp.first, tp.obs_points, \
        tp.pixel, tp.valid
    Rw, tw = tp.world_from_rig_R, tp.world_from_rig_t
    err = np.where(valid, np.linalg.norm(tracks.pixel - pix, axis=1), np.inf)
    inf_track = X[:, 3] <= 1e-9
    inf_obs = Xobs[:, 3] <= 1e-9

    # first observation of each (track, camera); associations = not the track's first camera
    key = tracks.track_id * 64 + tracks.camera
    o = np.lexsort((tracks.frame, key))
    k = key[o]
    firsts = o[np.r_[True, k[1:] != k[:-1]]] if len(k) else o
    first_cam = tracks.camera[first][np.searchsorted(uid, tracks.track_id[firsts])]
    assoc_rows = firsts[tracks.camera[firsts] != first_cam]
    a_err = err[assoc_rows]

    rec_hit, rec_tot, rec_inf_hit, rec_inf_tot = _association_recall(
        tracks, Xobs, inf_obs, rig, Rw, tw, world, erosion_px, max_recall_samples, seed)
    per_track, per_cam_track, span = _track_lengths(tracks, uid, k)

    def frac(x, tol):
        return float(np.mean(x < tol)) if len(x) else float("nan")

    bias = _track_bias(tracks, pix, valid, uid, first, first_cam_of=tracks.camera[first])

    cams = {}
    for c, cam in enumerate(rig.cameras):
        m = tracks.camera == c
        cams[cam.name] = {"observations": int(m.sum()), "within_tol": frac(err[m], tol_px)}
    return {
        "observations": int(len(tracks)),
        "tracks": int(len(uid)),
        "within_tol": frac(err, tol_px),
        "tol_px": tol_px,
        "occluder_radius_px": occluder_radius_px,
        "within_0_3px": frac(err, 0.3),
        "median_error_px": float(np.median(err)) if len(err) else float("nan"),
        "track_bias": bias,
        "p95_error_px": float(np.percentile(err, 95)) if len(err) else float("nan"),
        "at_infinity": {"tracks": int(inf_track.sum()), "observations": int(inf_obs.sum()),
                        "within_tol": frac(err[inf_obs], tol_px),
                        "associations": int(inf_obs[assoc_rows].sum()),
                        "association_precision": frac(a_err[inf_obs[assoc_rows]], assoc_tol_px),
                        "association_recall": rec_inf_hit / rec_inf_tot if rec_inf_tot else
                        float("nan")},
        "finite": {"observations": int((~inf_obs).sum()),
                   "within_tol": frac(err[~inf_obs], tol_px)},
        "associations": int(len(assoc_rows)),
        "association_precision": frac(a_err, assoc_tol_px),
        "association_precision_1px": frac(a_err, 1.0),
        "assoc_tol_px": assoc_tol_px,
        "association_recall": rec_hit / rec_tot if rec_tot else float("nan"),
        "recall_candidates": rec_tot,
        "multi_camera_tracks": int(len(np.unique(tracks.track_id[assoc_rows]))),
        "median_track_length_obs": float(np.median(per_track)) if len(per_track) else 0.0,
        "median_track_length_frames": float(np.median(span)) if len(span) else 0.0,
        "median_camera_track_length_obs": float(np.median(per_cam_track))
        if len(per_cam_track) else 0.0,
        "per_camera": cams,
    }


def _association_recall(tracks, Xobs: np.ndarray, inf_obs: np.ndarray, rig: Rig, Rw, tw, world,
                        erosion_px: int, max_recall_samples: int, seed: int
                        ) -> tuple[int, int, int, int]:
    """Recall over the stereo pairs, both directions, sampled: (hits, candidates, hits at
    infinity, candidates at infinity). A candidate is an observation in A whose true point
    `Xobs` (N, 4) is in B's usable field of view and not occluded; a hit, one whose track is
    also observed in B at that frame."""
    rng = np.random.default_rng(seed)
    masks = [fov_mask(c.camera, erosion_px) for c in rig.cameras]
    rec_hit, rec_tot, rec_inf_hit, rec_inf_tot = 0, 0, 0, 0
    frame_cam = tracks.frame.astype(np.int64) * 64 + tracks.camera
    obs_key = set()
    if len(tracks):
        obs_key = np.unique(tracks.track_id * (64 * (int(tracks.frame.max()) + 1)) + frame_cam)
    for a, b in rig.stereo_pairs:
        for src, dst in ((a, b), (b, a)):
            rows = np.flatnonzero(tracks.camera == src)
            if len(rows) > max_recall_samples:
                rows = np.sort(rng.choice(rows, max_recall_samples, replace=False))
            if not len(rows):
                continue
            dst_cam = np.full(len(rows), dst)
            p, v, _ = project_points(Xobs[rows], tracks.frame[rows], dst_cam, rig, Rw, tw)
            v &= in_mask(masks[dst], p)
            cand = rows[v]
            vis = visible_from(Xobs[cand], tracks.frame[cand], np.full(len(cand), dst), rig,
                               Rw, tw, world)
            cand = cand[vis]
            want = tracks.track_id[cand] * (64 * (int(tracks.frame.max()) + 1)) + \
                tracks.frame[cand].astype(np.int64) * 64 + dst
            hit = np.isin(want, obs_key)
            rec_hit += int(hit.sum())
            rec_tot += len(cand)
            rec_inf_hit += int(hit[inf_obs[cand]].sum())
            rec_inf_tot += int(inf_obs[cand].sum())
    return rec_hit, rec_tot, rec_inf_hit, rec_inf_tot


def _track_lengths(tracks, uid: np.ndarray, k: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Observations per track (T,), per (track, camera) run of the sorted keys `k`, and frames
    spanned per track (T,)."""
    per_track = np.bincount(np.searchsorted(uid, tracks.track_id), minlength=len(uid))
    per_cam_track = np.diff(np.r_[0, np.flatnonzero(np.r_[k[1:] != k[:-1], True]) + 1]) \
        if len(k) else np.zeros(0)
    span = np.zeros(len(uid))
    if len(uid):
        idx = np.searchsorted(uid, tracks.track_id)
        lo = np.full(len(uid), np.iinfo(np.int64).max)
        hi = np.full(len(uid), -1)
        np.minimum.at(lo, idx, tracks.frame)
        np.maximum.at(hi, idx, tracks.frame)
        span = hi - lo + 1
    return per_track, per_cam_track, span


def _track_bias(tracks, truth_pix: np.ndarray, valid: np.ndarray, uid: np.ndarray,
                first: np.ndarray, first_cam_of: np.ndarray, min_obs: int = 5) -> dict:
    """The constant part of the error along tracks: per (track, camera) with at least `min_obs`
    valid observations (the track's very first one, error 0 by definition, left out), the
    length (px) of the mean error vector; medians and 90th percentiles over them, for the
    track's first camera and for the cameras it was associated into."""
    keep = valid.copy()
    keep[first] = False
    e = (tracks.pixel.astype(np.float64) - truth_pix)[keep]
    ti = np.searchsorted(uid, tracks.track_id[keep])
    cam = tracks.camera[keep].astype(np.int64)
    key = ti * 64 + cam
    ukey, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    mean = np.stack([np.bincount(inv, e[:, k], len(ukey)) for k in (0, 1)], 1) / cnt[:, None]
    norm = np.linalg.norm(mean, axis=1)
    ok = cnt >= min_obs
    is_first = (ukey % 64) == first_cam_of[ukey // 64]
    out = {"min_obs": min_obs}
    for name, sel in (("all", ok), ("first_camera", ok & is_first),
                      ("associated_camera", ok & ~is_first)):
        v = norm[sel]
        out[name] = {"tracks": int(sel.sum()),
                     "median_px": float(np.median(v)) if len(v) else float("nan"),
                     "p90_px": float(np.percentile(v, 90)) if len(v) else float("nan")}
    return out
