"""Map segments joined through the GNSS fixes.

When a flight loses every track (fog, a turn over water), `mvba reconstruct` starts a new map
segment with its own datum (its first keyframe); the model holds one segment and report.json's
``segments`` the poses of the other kept ones (docs/incremental_ba.md, map segments). Nothing in
the images relates the segments; the fixes do: each segment's antenna path is aligned to the
fixes on its own (`mvba.geo.priors.align_to_gnss`: the segment's poses interpolated to each
GNSS epoch, `epoch_poses`), which puts every segment into the one ENU
frame, and the gaps between them are reported. The segments' maps are not merged (their
points are not written outside the model's segment).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mvba.errors import InputError
from mvba.geo.priors import (GnssAlignment, GnssEpochs, align_to_gnss, align_to_gnss_ins,
                             antenna_positions, poses_at)
from mvba.geometry import quat_to_matrix

__all__ = ["SegmentPoses", "segment_poses_from_report", "EpochPoses", "epoch_poses",
           "align_segment", "align_poses", "gaps_between"]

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


@dataclass(frozen=True)
class EpochPoses:
    """The GNSS epochs within a run of registered frame sets and the poses interpolated to
    them: every fix (and INS attitude) at its own epoch, once."""
    epochs: "GnssEpochs"            # frame: index into the poses given (0..F-1)
    rig_from_world_R: np.ndarray    # (E, 3, 3) at the epochs
    rig_from_world_t: np.ndarray    # (E, 3)

    def __len__(self) -> int:
        return len(self.epochs.frame)

    @property
    def times(self) -> np.ndarray:
        """(E,) the epochs' times on the sequence's clock (s)."""
        return self.epochs.time

    @property
    def with_attitude(self) -> bool:
        """Whether every epoch has an INS attitude."""
        ep = self.epochs
        return ep.att is not None and bool(np.all(np.isfinite(ep.att_sigma)))


def epoch_poses(rig_from_world_R, rig_from_world_t, timestamps, gnss, time_offset_s: float,
                use_attitude: bool = True) -> EpochPoses:
    """The epochs of the GNSS track `gnss` between the registered frame sets with poses
    (F, 3, 3), (F, 3) at `timestamps` (F,) s (increasing; GNSS time + `time_offset_s` =
    sequence time), and those poses interpolated to each epoch (`GnssEpochs.of_track` on
    these frame sets only, so an epoch over more than 2.5 median spacings of them is left
    out; `poses_at`)."""
    R = np.asarray(rig_from_world_R, float).reshape(-1, 3, 3)
    t = np.asarray(rig_from_world_t, float).reshape(-1, 3)
    if not len(R):                                    # no registered frame set: no epoch
        none = GnssEpochs(np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3)),
                          np.zeros((0, 3)), time=np.zeros(0))
        return EpochPoses(none, np.empty((0, 3, 3)), np.empty((0, 3)))
    ep = GnssEpochs.of_track(gnss, np.asarray(timestamps, float), time_offset_s, use_attitude)
    Re, te = poses_at(R, t, ep.frame, ep.w)
    return EpochPoses(ep, Re, te)


def align_segment(seg: SegmentPoses, timestamps: np.ndarray, gnss, antenna_in_rig,
                  time_offset_s: float, use_attitude: bool = True) -> SegmentGeoreference:
    """The robust rigid alignment of one segment's antenna path to the GNSS epochs within
    its registered frame sets (`timestamps`: of all frame sets, (N,) s), the poses
    interpolated to each epoch (`epoch_poses`); ``fixes_used`` counts epochs."""
    pe = epoch_poses(seg.rig_from_world_R, seg.rig_from_world_t, timestamps[seg.frames], gnss,
                     time_offset_s, use_attitude)
    n = len(pe)
    if n < MIN_SEGMENT_FIXES:
        return SegmentGeoreference(seg.segment, seg.frames, None, n,
                                   f"{n} GNSS epochs within its {len(seg.frames)} frame sets "
                                   f"(at least {MIN_SEGMENT_FIXES} needed)")
    return SegmentGeoreference(seg.segment, seg.frames, align_poses(pe, antenna_in_rig), n)


def align_poses(pe: EpochPoses, antenna_in_rig) -> GnssAlignment:
    """enu_from_map of the poses at the GNSS epochs `pe` (`epoch_poses`): the antenna at each
    epoch aligned to that epoch's fix, with the INS attitudes where every epoch has one (the
    per-epoch `inlier` / `attitude_inlier` of the result are the epochs')."""
    ep = pe.epochs
    ant = antenna_positions(pe.rig_from_world_R, pe.rig_from_world_t, antenna_in_rig)
    if not pe.with_attitude:
        return align_to_gnss(ant, ep.enu, ep.sigma)
    return align_to_gnss_ins(ant, ep.enu, ep.sigma, np.swapaxes(pe.rig_from_world_R, 1, 2),
                             ep.att, ep.att_sigma)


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
