"""`mvba georeference`: a workspace's model in the local ENU frame of its GNSS fixes and in a
user CRS, by a robust rigid alignment of the antenna's path to the fixes.

This is the georeferencing of a finished reconstruction (the priors do not yet enter the
adjustments: docs/georeferencing.md). Steps:

1. read the fixes (`mvba.geo.gnss`), place every GNSS epoch between the two registered frame
   sets around it and interpolate their poses to it (`mvba.geo.segments.epoch_poses`: each fix
   enters once, at its own epoch);
2. the antenna's positions in the map frame at the epochs (lever arm ``antenna_in_rig``);
3. ``enu_from_map`` by Huber-reweighted Umeyama with 5-sigma rejection (`align_to_gnss`;
   with INS attitude columns, Gauss-Newton on positions and attitudes, `align_to_gnss_ins`),
   plus a Sim(3) fit whose scale checks the stereo baselines' metric scale;
4. the other kept map segments of report.json, each aligned to the fixes on its own
   (`mvba.geo.segments`): every segment's frame sets in the one ENU frame, the gaps reported;
5. write the folder: the model in ENU (model.npz + rig.yaml: a workspace `mvba export` reads),
   trajectory_enu.txt (TUM, every georeferenced segment), flight_path.geojson / .kml,
   trajectory_<crs>.txt, georeference.json.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mvba.errors import EstimationError, InputError
from mvba.geo.export import write_flight_path
from mvba.geo.gnss import GnssTrack, read_gnss
from mvba.geo.priors import GnssAlignment, antenna_positions
from mvba.geo.segments import (EpochPoses, align_poses, align_segment, epoch_poses,
                               gaps_between, segment_poses_from_report)
from mvba.geo.transform import model_in_frame

logger = logging.getLogger(__name__)

ADJUST_ORIENTATION_SIGMA_MAX_DEG = 1.0   # --adjust holds no frame: the fixes must fix the roll

__all__ = ["GeoreferenceResult", "georeference"]


@dataclass
class GeoreferenceResult:
    """What `georeference` wrote and measured."""
    folder: Path
    fixes_used: int             # GNSS epochs within the registered frame sets (each one fix)
    outliers: int               # of them rejected (beyond 5 sigma after the alignment)
    rms_m: float                # RMS residual of the kept fixes (m)
    sim3_scale: float           # scale of a Sim(3) fit (1 = the map's metric scale agrees)
    segments_joined: int = 1    # map segments in the ENU frame (the model's and the others)
    gaps: list = field(default_factory=list)    # per gap between them (georeference.json)
    weak_orientation: list = field(default_factory=list)   # (segment, rotation sigma deg)
    adjustment: dict | None = None  # the bundle adjustment with the priors (--adjust)

    def __str__(self) -> str:
        text = (f"georeferenced -> {self.folder} ({self.fixes_used} GNSS epochs, "
                f"{self.outliers} outliers rejected; residual RMS {100 * self.rms_m:.1f} cm; "
                f"map scale vs GNSS {100 * (self.sim3_scale - 1):+.3f} %)")
        if self.segments_joined > 1:
            text += (f"; {self.segments_joined} map segments in one frame across "
                     + ", ".join(f"a gap of {g['duration_s']:.1f} s ({g['frame_sets_unregistered']}"
                                 " frame sets)" for g in self.gaps))
        if self.adjustment is not None:
            a = self.adjustment
            text += (f"; adjusted with {a['frame_sets_with_prior']} keyframe priors: residual "
                     f"RMS {100 * (a['residual_rms_after_adjustment_m'] or 0):.1f} cm, "
                     f"{a['outliers_after_adjustment']} beyond 5 sigma")
        for k, sd in self.weak_orientation:
            text += (f"\nwarning: the fixes do not fix the orientation of map segment {k} "
                     f"(worst axis sigma {sd:.2g} deg: a short or straight path leaves its roll "
                     "about the path free); its positions are georeferenced, its map is not")
        return text


def _matched_epochs(model, gnss: GnssTrack, time_offset_s: float) -> EpochPoses:
    """The GNSS epochs between the model's registered frame sets with the poses interpolated
    to them (`epoch_poses`; ``epochs.frame`` indexes the registered frame sets)."""
    frames = np.flatnonzero(model.registered)
    pe = epoch_poses(model.rig_from_world_R[frames], model.rig_from_world_t[frames],
                     model.timestamps[frames], gnss, time_offset_s)
    if len(pe) < 3:
        t = model.timestamps[frames]
        raise InputError(f"GNSS fixes: {len(pe)} epochs within the {len(frames)} registered "
                         f"frame sets (frames {t.min():.3f}-{t.max():.3f} s, fixes "
                         f"{gnss.timestamps[0] + time_offset_s:.3f}-"
                         f"{gnss.timestamps[-1] + time_offset_s:.3f} s); expected the same "
                         "clock: check the file or pass --time-offset")
    return pe


def _report(gnss: GnssTrack, pe: EpochPoses, al: GnssAlignment, sim3, antenna, time_offset_s,
            crs: str | None, model) -> dict:
    return {"format": "mvba-georeference", "version": 1,
            "enu_origin": gnss.frame.to_dict(),
            "gnss_crs": gnss.crs, "output_crs": crs,
            "antenna_in_rig_m": list(map(float, antenna)),
            "time_offset_s": time_offset_s,
            "enu_from_map": al.enu_from_map.to_dict(),
            "sim3_scale": sim3.scale,
            "fixes_in_file": len(gnss), "frame_sets_registered": int(model.registered.sum()),
            "frame_sets_with_fix": int(len(pe)),      # GNSS epochs used (the name kept)
            "outliers": {"count": int((~al.inlier).sum()),
                         "timestamps": pe.times[~al.inlier].tolist(),
                         "rule": "|residual / sigma| / sqrt(3) > 5 after the alignment"},
            "residual_rms_m": al.rms_m,
            "rotation_sigma_deg": al.rotation_sigma_deg,
            "orientation_determined": al.orientation_determined,
            "ins_attitudes_used": (None if al.attitude_inlier is None
                                   else int(al.attitude_inlier.sum())),
            "ins_attitude_outliers": (None if al.attitude_inlier is None
                                      else int((~al.attitude_inlier).sum())),
            "residual_normalised_median": float(np.median(al.normalised)),
            "priors_in_adjustment": False}


def _other_segments(report: dict | None, model, gnss, antenna, time_offset_s):
    """(georeferenced segments, rig poses in ENU per segment, report rows) of the kept map
    segments of report.json outside the model."""
    segs = segment_poses_from_report(report, len(model.timestamps))
    done, rows = [], []
    for seg in segs:
        g = align_segment(seg, model.timestamps, gnss, antenna, time_offset_s)
        rows.append(g.to_dict())
        if g.alignment is None:
            logger.warning("map segment %d not georeferenced: %s", g.segment, g.reason)
            continue
        e = g.alignment.enu_from_map                 # rigid: x_enu = R_e x_map + t_e
        R = seg.rig_from_world_R @ e.R.T             # rig_from_enu = rig_from_map map_from_enu
        t = seg.rig_from_world_t - np.einsum("fab,b->fa", R, e.t)
        done.append((seg.segment, seg.frames, R, t))
    return done, rows


def _adjusted(enu_model, model, gnss, al, antenna_in_rig, time_offset_s):
    """`--adjust`: the ENU model bundle-adjusted with every GNSS epoch's fix (and INS
    attitude, where the alignment used them) as priors, each carried to its keyframe and
    checked there at 5 sigma (`mvba.geo.adjust.adjust_with_gnss`)."""
    from mvba.geo.adjust import adjust_with_gnss
    from mvba.geo.priors import GnssEpochs

    if al.attitude_inlier is None:
        _check_orientation_for_adjust(al)
    epochs = GnssEpochs.of_track(gnss, model.timestamps, time_offset_s,
                                 use_attitude=al.attitude_inlier is not None)
    return adjust_with_gnss(enu_model, epochs, antenna_in_rig)


def georeference(workspace: str | Path, gnss_path: str | Path | None,
                 out: str | Path | None = None, antenna_in_rig=(0.0, 0.0, 0.0),
                 time_offset_s: float = 0.0, crs: str | None = None,
                 overwrite: bool = False,
                 gnss_images: str | Path | None = None,
                 adjust: bool = False) -> GeoreferenceResult:
    """Georeference the model of `workspace` with the fixes of `gnss_path` (gnss.csv) or of
    the EXIF GPS tags of the images in `gnss_images` (a camera folder) into `out` (default
    ``workspace/georeferenced``; module docstring). Every fix enters at its own epoch, none
    is interpolated over a dropout (an epoch over a gap of > 2.5 median frame spacings is left
    out). `adjust`: then a bundle adjustment with the fixes as position priors
    (`mvba.geo.adjust`)."""
    from mvba.compare import _read_json, load_workspace
    from mvba.evaluation.alignment import umeyama
    from mvba.geo.frames import check_crs
    from mvba.io.atomic import atomic_dir, atomic_write_text, check_writable
    from mvba.io.tum import format_tum

    ws = Path(workspace)
    out = Path(out) if out is not None else ws / "georeferenced"
    if crs is not None:
        check_crs(crs)
    check_writable(out, overwrite, kind="georeference")
    if (gnss_path is None) == (gnss_images is None):
        raise InputError("georeference: give the GNSS fixes as a gnss.csv (--gnss) or as the "
                         "EXIF GPS tags of a camera folder (--gnss-images), exactly one")
    model = load_workspace(ws)
    if gnss_path is not None:
        gnss = read_gnss(gnss_path)
    else:
        from mvba.geo.exif import gnss_from_images

        gnss = gnss_from_images(gnss_images, model.frame_names, model.timestamps)
    pe = _matched_epochs(model, gnss, time_offset_s)
    ant = antenna_positions(pe.rig_from_world_R, pe.rig_from_world_t, antenna_in_rig)
    al = align_poses(pe, antenna_in_rig)
    sim3 = umeyama(ant[al.inlier], pe.epochs.enu[al.inlier], with_scale=True)
    enu_model = model_in_frame(model, al.enu_from_map)
    adjustment = None
    if adjust:
        adjustment = _adjusted(enu_model, model, gnss, al, antenna_in_rig, time_offset_s)
        enu_model = adjustment.model
    reg = np.flatnonzero(enu_model.registered)
    report_json = _read_json(ws / "report.json")
    others, segment_rows = _other_segments(report_json, model, gnss, antenna_in_rig,
                                           time_offset_s)
    parts = [(_model_segment(report_json), reg, enu_model.rig_from_world_R[reg],
              enu_model.rig_from_world_t[reg])] + others
    traj = _joined_trajectory(parts, model.timestamps)
    gaps = gaps_between([(k, f, _centres(R, t)) for k, f, R, t in parts], model.timestamps,
                        gnss, time_offset_s)
    report = _report(gnss, pe, al, sim3, antenna_in_rig, time_offset_s, crs, model)
    report.update(segments_joined=len(parts), other_segments=segment_rows, gaps=gaps)
    if adjustment is not None:
        report.update(adjustment.to_dict())
    enu_model.meta.update(world_frame=gnss.frame.world_frame_name(),
                          enu_origin=gnss.frame.to_dict(),
                          gauge="GNSS fixes" + (" (adjusted, no pose held)" if adjust
                                                else " (rigid alignment)"))
    with atomic_dir(out, overwrite=overwrite, kind="georeference") as tmp:
        enu_model.save(tmp)                         # model.npz and rig.yaml
        atomic_write_text(tmp / "trajectory_enu.txt", format_tum(
            traj, "world_from_rig in the local ENU frame of georeference.json (x east, "
                  "y north, z up, m)" + ("; every georeferenced map segment" if len(parts) > 1
                                        else "")))
        write_flight_path(tmp, gnss.frame, traj.positions, traj.timestamps, crs)
        atomic_write_text(tmp / "georeference.json", json.dumps(report, indent=1) + "\n")
    weak = [(parts[0][0], al.rotation_sigma_deg)] if not al.orientation_determined else []
    weak += [(r["segment"], r["rotation_sigma_deg"]) for r in segment_rows
             if r["georeferenced"] and not r["orientation_determined"]]
    return GeoreferenceResult(out, len(pe), int((~al.inlier).sum()), al.rms_m, sim3.scale,
                              len(parts), gaps, weak,
                              None if adjustment is None else adjustment.to_dict())


def _check_orientation_for_adjust(al: GnssAlignment) -> None:
    """The adjustment has no frame held: without INS attitudes (`al` then from the positions
    alone) the fixes must fix the orientation."""
    sd = al.rotation_sigma_deg
    if not sd <= ADJUST_ORIENTATION_SIGMA_MAX_DEG:
        raise EstimationError(f"georeference --adjust: the fixes' positions determine the "
                              f"map's orientation to {sd:.2g} deg only (expected <= "
                              f"{ADJUST_ORIENTATION_SIGMA_MAX_DEG} deg: a short or straight "
                              "path leaves the adjustment a free roll); georeference without "
                              "--adjust")


def _centres(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(F, 3) rig centres of rig_from_world poses (F, 3, 3), (F, 3)."""
    return -np.einsum("fba,fb->fa", R, t)


def _model_segment(report: dict | None) -> int:
    """The segment number of the model (report.json's ``in_model`` one; 0 without segments)."""
    for s in (report or {}).get("segments", []) or []:
        if isinstance(s, dict) and s.get("in_model"):
            return int(s.get("segment", 0))
    return 0


def _joined_trajectory(parts, timestamps: np.ndarray):
    """One TUM trajectory of every segment's frame sets (in time order)."""
    from mvba.io.tum import Trajectory

    f = np.concatenate([p[1] for p in parts])
    order = np.argsort(f, kind="stable")
    R = np.concatenate([p[2] for p in parts])[order]
    t = np.concatenate([p[3] for p in parts])[order]
    return Trajectory.from_rig_from_world(timestamps[f[order]], R, t)
