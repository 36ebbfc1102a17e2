"""`mvba georeference`: a workspace's model in the local ENU frame of its GNSS fixes and in a
user CRS, by a robust rigid alignment of the antenna's path to the fixes.

This is the georeferencing of a finished reconstruction (the priors do not yet enter the
adjustments: docs/georeferencing.md). Steps:

1. read the fixes (`mvba.geo.gnss`), interpolate them at the registered frame sets' times;
2. the antenna's positions in the map frame (lever arm ``antenna_in_rig``);
3. ``enu_from_map`` by Huber-reweighted Umeyama with 5-sigma rejection (`align_to_gnss`),
   plus a Sim(3) fit whose scale checks the stereo baselines' metric scale;
4. write the folder: the model in ENU (model.npz + rig.yaml: a workspace `mvba export` reads),
   trajectory_enu.txt (TUM), flight_path.geojson / .kml, trajectory_<crs>.txt, georeference.json.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvba.errors import InputError
from mvba.geo.export import write_flight_path
from mvba.geo.gnss import GnssTrack, read_gnss
from mvba.geo.priors import GnssAlignment, align_to_gnss, antenna_positions
from mvba.geo.transform import model_in_frame

logger = logging.getLogger(__name__)

__all__ = ["GeoreferenceResult", "georeference"]


@dataclass
class GeoreferenceResult:
    """What `georeference` wrote and measured."""
    folder: Path
    fixes_used: int             # frame sets with an interpolated fix
    outliers: int               # of them rejected (beyond 5 sigma after the alignment)
    rms_m: float                # RMS residual of the kept fixes (m)
    sim3_scale: float           # scale of a Sim(3) fit (1 = the map's metric scale agrees)

    def __str__(self) -> str:
        return (f"georeferenced -> {self.folder} ({self.fixes_used} frame sets with GNSS, "
                f"{self.outliers} outliers rejected; residual RMS {100 * self.rms_m:.1f} cm; "
                f"map scale vs GNSS {100 * (self.sim3_scale - 1):+.3f} %)")


def _matched_fixes(model, gnss: GnssTrack, time_offset_s: float, max_gap_s: float | None):
    """(frame indices (M,), fixes (M, 3), sigma (M, 3)) of the registered frame sets with a
    fix interpolated within `max_gap_s` (default: 2.5 times the median fix spacing)."""
    if max_gap_s is None:
        max_gap_s = 2.5 * float(np.median(np.diff(gnss.timestamps)))
    frames = np.flatnonzero(model.registered)
    enu, sigma, valid = gnss.at(model.timestamps[frames], max_gap_s, time_offset_s)
    if valid.sum() < 3:
        t = model.timestamps[frames]
        raise InputError(f"GNSS fixes cover {int(valid.sum())} of {len(frames)} registered "
                         f"frame sets (frames {t.min():.3f}-{t.max():.3f} s, fixes "
                         f"{gnss.timestamps[0] + time_offset_s:.3f}-"
                         f"{gnss.timestamps[-1] + time_offset_s:.3f} s); expected the same "
                         "clock: check the file or pass --time-offset")
    return frames[valid], enu[valid], sigma[valid]


def _report(gnss: GnssTrack, frames, al: GnssAlignment, sim3, antenna, time_offset_s,
            crs: str | None, model) -> dict:
    return {"format": "mvba-georeference", "version": 1,
            "enu_origin": gnss.frame.to_dict(),
            "gnss_crs": gnss.crs, "output_crs": crs,
            "antenna_in_rig_m": list(map(float, antenna)),
            "time_offset_s": time_offset_s,
            "enu_from_map": al.enu_from_map.to_dict(),
            "sim3_scale": sim3.scale,
            "fixes_in_file": len(gnss), "frame_sets_registered": int(model.registered.sum()),
            "frame_sets_with_fix": int(len(frames)),
            "outliers": {"count": int((~al.inlier).sum()),
                         "timestamps": model.timestamps[frames[~al.inlier]].tolist(),
                         "rule": "|residual / sigma| / sqrt(3) > 5 after the alignment"},
            "residual_rms_m": al.rms_m,
            "residual_normalised_median": float(np.median(al.normalised)),
            "priors_in_adjustment": False}


def georeference(workspace: str | Path, gnss_path: str | Path | None,
                 out: str | Path | None = None, antenna_in_rig=(0.0, 0.0, 0.0),
                 time_offset_s: float = 0.0, crs: str | None = None,
                 max_gap_s: float | None = None, overwrite: bool = False,
                 gnss_images: str | Path | None = None) -> GeoreferenceResult:
    """Georeference the model of `workspace` with the fixes of `gnss_path` (gnss.csv) or of
    the EXIF GPS tags of the images in `gnss_images` (a camera folder) into `out` (default
    ``workspace/georeferenced``; module docstring)."""
    from mvba.compare import load_workspace
    from mvba.evaluation.alignment import umeyama
    from mvba.geo.frames import check_crs
    from mvba.io.atomic import atomic_dir, atomic_write_text, check_writable
    from mvba.io.tum import Trajectory, format_tum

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
    frames, fixes, sigma = _matched_fixes(model, gnss, time_offset_s, max_gap_s)
    ant = antenna_positions(model.rig_from_world_R[frames], model.rig_from_world_t[frames],
                            antenna_in_rig)
    al = align_to_gnss(ant, fixes, sigma)
    sim3 = umeyama(ant[al.inlier], fixes[al.inlier], with_scale=True)
    enu_model = model_in_frame(model, al.enu_from_map)
    reg = np.flatnonzero(enu_model.registered)
    traj = Trajectory.from_rig_from_world(enu_model.timestamps[reg],
                                          enu_model.rig_from_world_R[reg],
                                          enu_model.rig_from_world_t[reg])
    with atomic_dir(out, overwrite=overwrite, kind="georeference") as tmp:
        enu_model.save(tmp)                         # model.npz and rig.yaml
        atomic_write_text(tmp / "trajectory_enu.txt", format_tum(
            traj, "world_from_rig in the local ENU frame of georeference.json (x east, "
                  "y north, z up, m)"))
        write_flight_path(tmp, gnss.frame, traj.positions, traj.timestamps, crs)
        atomic_write_text(tmp / "georeference.json", json.dumps(
            _report(gnss, frames, al, sim3, antenna_in_rig, time_offset_s, crs, model),
            indent=1) + "\n")
    return GeoreferenceResult(out, len(frames), int((~al.inlier).sum()), al.rms_m, sim3.scale)
