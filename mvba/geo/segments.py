"""Map segments joined through the GNSS fixes.

When a flight loses every track (fog, a turn over water), `mvba reconstruct` starts a new map
segment with its own datum (its first keyframe); the model holds one segment and report.json's
``segments`` the poses of the other kept ones (docs/incremental_ba.md, map segments). Nothing in
the images relates the segments; the fixes do: each segment's antenna path is aligned to the
fixes on its own (`mvba.geo.priors.align_to_gnss`), which puts every segment into the one ENU
frame, and the gaps between them are reported. The segments' maps are not merged (their
points are not written outside the model's segment).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mvba.errors import InputError
from mvba.geo.priors import GnssAlignment, align_to_gnss, align_to_gnss_ins, antenna_positions
from mvba.geometry import quat_to_matrix

__all__ = ["SegmentPoses", "segment_poses_from_report", "align_segment", "align_poses",
           "gaps_between"]

MIN_SEGMENT_FIXES = 3           # fewer fixes cannot fix a rigid transform


@dataclass(frozen=True)
class SegmentPoses:
    """The registered frame sets of one map segment, in the segment's own datum."""
    segment: int
    frames: np.ndarray              # (F,) frame-set indices, increasing
    rig_from_world_R: np.ndarray    # (F, 3, 3)
    rig_from_world_t: np.ndarray    # (F, 3) m


def segment_poses_from_report(report: dict | None, n_frames: int) -> list[SegmentPoses]:
    """The kept segments outside the model from a report.json (`report`, None or no
    ``segments``: none). Rows ``frame, tx, ty, tz, qw, qx, qy, qz`` of world_from_rig."""
    out = []
    for s in (report or {}).get("segments", []) or []:
        if not (isinstance(s, dict) and s.get("kept") and not s.get("in_model")):
            continue
        rows = s.get("world_from_rig")
        if not rows:
            continue
        try:
            a = np.asarray(rows, float)
        except (TypeError, ValueError):
            a = np.empty((0, 0))
        if (a.ndim != 2 or a.shape[1] != 8 or not np.all(np.isfinite(a))
                or np.any(np.abs(np.linalg.norm(a[:, 4:8], axis=1) - 1.0) > 1e-6)):
            raise InputError(f"report.json: segment {s.get('segment')}'s world_from_rig is not "
                             "rows of 8 finite numbers (frame, tx, ty, tz, unit qw, qx, qy, qz); "
                             "re-run mvba reconstruct")
        frames = a[:, 0].astype(np.int64)
        if (np.any(frames != a[:, 0]) or np.any(frames < 0) or np.any(frames >= n_frames)
                or np.any(np.diff(frames) <= 0)):
            raise InputError(f"report.json: segment {s.get('segment')}'s frame indices are not "
                             f"increasing integers in 0..{n_frames - 1}; re-run mvba reconstruct")
        q = a[:, 4:8]
        R_wr = quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))
        R = np.swapaxes(R_wr, 1, 2)
        t = -np.einsum("fab,fb->fa", R, a[:, 1:4])
        out.append(SegmentPoses(int(s.get("segment", -1)), frames, R, t))
    return out


@dataclass(frozen=True)
class SegmentGeoreference:
    """One segment put into the ENU frame (alignment None: too few fixes, `reason`)."""
    segment: int
    frames: np.ndarray              # (F,)
    alignment: GnssAlignment | None
    fixes_used: int
    reason: str = ""

    def to_dict(self) -> dict:
        d = {"segment": self.segment, "first_frame": int(self.frames[0]),
             "last_frame": int(self.frames[-1]), "frame_sets": int(len(self.frames)),
             "fixes_used": self.fixes_used, "georeferenced": self.alignment is not None}
        if self.alignment is None:
            d["reason"] = self.reason
        else:
            al = self.alignment
            d.update(enu_from_segment=al.enu_from_map.to_dict(),
                     outliers=int((~al.inlier).sum()), residual_rms_m=al.rms_m,
                     rotation_sigma_deg=al.rotation_sigma_deg,
                     orientation_determined=al.orientation_determined,
                     attitudes_used=(None if al.attitude_inlier is None
                                     else int(al.attitude_inlier.sum())))
        return d


def align_segment(seg: SegmentPoses, timestamps: np.ndarray, gnss, antenna_in_rig,
                  max_gap_s: float, time_offset_s: float) -> SegmentGeoreference:
    """The robust rigid alignment of one segment's antenna path to the fixes interpolated at
    its frame sets' `timestamps` (all frame sets, (N,) s)."""
    enu, sigma, valid = gnss.at(timestamps[seg.frames], max_gap_s, time_offset_s)
    n = int(valid.sum())
    if n < MIN_SEGMENT_FIXES:
        return SegmentGeoreference(seg.segment, seg.frames, None, n,
                                   f"{n} of {len(seg.frames)} frame sets have a GNSS fix "
                                   f"(at least {MIN_SEGMENT_FIXES} needed)")
    al = align_poses(seg.rig_from_world_R[valid], seg.rig_from_world_t[valid],
                     timestamps[seg.frames][valid], enu[valid], sigma[valid], gnss,
                     antenna_in_rig, max_gap_s, time_offset_s)
    return SegmentGeoreference(seg.segment, seg.frames, al, n)


def align_poses(rig_from_world_R, rig_from_world_t, timestamps, enu, sigma, gnss,
                antenna_in_rig, max_gap_s: float, time_offset_s: float) -> GnssAlignment:
    """enu_from_map of poses (K, 3, 3), (K, 3) at `timestamps` (K,) with fixes `enu`, `sigma`
    (K, 3) interpolated there: with the INS attitudes of `gnss` where it has them."""
    ant = antenna_positions(rig_from_world_R, rig_from_world_t, antenna_in_rig)
    att, sig_att, valid = gnss.attitude_at(timestamps, max_gap_s, time_offset_s)
    if not valid.all():
        return align_to_gnss(ant, enu, sigma)
    return align_to_gnss_ins(ant, enu, sigma, np.swapaxes(rig_from_world_R, 1, 2), att,
                             sig_att)


def gaps_between(parts: list[tuple[int, np.ndarray, np.ndarray]], timestamps: np.ndarray,
                 gnss, time_offset_s: float) -> list[dict]:
    """The gaps between consecutive georeferenced segments. `parts`: (segment, frames (F,),
    rig centres in ENU (F, 3)) per segment. Per gap: the frame sets and seconds without
    registration, the fixes inside it, the straight distance across it and the GNSS path
    length over it (m)."""
    parts = sorted(parts, key=lambda p: int(p[1][0]))
    ts = gnss.timestamps + time_offset_s
    out = []
    for (sa, fa, ca), (sb, fb, cb) in zip(parts, parts[1:]):
        f0, f1 = int(fa[-1]), int(fb[0])
        t0, t1 = float(timestamps[f0]), float(timestamps[f1])
        inside = (ts > t0) & (ts < t1)
        path = gnss.enu[inside]
        ends = np.vstack([ca[-1], path, cb[0]]) if len(path) else np.vstack([ca[-1], cb[0]])
        out.append({"after_segment": sa, "before_segment": sb, "last_frame": f0,
                    "first_frame": f1, "frame_sets_unregistered": f1 - f0 - 1,
                    "duration_s": t1 - t0, "fixes_in_gap": int(inside.sum()),
                    "distance_m": float(np.linalg.norm(cb[0] - ca[-1])),
                    "gnss_path_m": float(np.linalg.norm(np.diff(ends, axis=0), axis=1).sum())})
    return out
