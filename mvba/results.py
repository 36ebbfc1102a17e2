"""Typed results of the stages (the model: evo's ``main_ape.ape() -> Result``).

Each result is a dataclass with named, unit-bearing fields; ``to_dict()`` gives the JSON
object the stage writes (the fields in order: report.json "counts", "timing", "batch",
comparison.json's "ceres_batch" summary), ``from_dict()`` reads one back (the CLI's summary of
a reused output) and ``str()`` is the CLI's summary. docs/formats.md §5 lists the files.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields


def _from_dict(cls, d: dict):
    """`cls` from a JSON object: every field by name (a missing one is None)."""
    return cls(**{f.name: d.get(f.name) for f in fields(cls)})


def _as_dict(obj) -> dict:
    """The fields in order, values as they are (shallow: lists and dicts are not copied)."""
    return {f.name: getattr(obj, f.name) for f in fields(obj)}


# ============================================================================ reconstruct
@dataclass
class ReconstructionCounts:
    """report.json "counts": what the reconstruction holds."""
    frames: int                          # frame sets in the tracks
    registered: int                      # frame sets registered in the model's segment
    keyframes: int
    points: int                          # map points in the model (finite and at infinity)
    points_at_infinity: int
    observations: int                    # observations of the model's points
    ba_factors: int                      # ray factors in the incremental solver
    rejected_factors: int                # factors switched off as outliers
    dropped_points: int                  # solver points left out of the model
    points_entered_at_infinity: int      # intersected at infinity when they entered
    points_promoted_to_finite: int       # ... and finite in the end
    points_finite_to_infinity: int       # entered finite, at infinity in the end
    tracks: int
    bad_tracks: int                      # tracks rejected as a whole
    update_time_median_s: float | None   # per keyframe update of the incremental BA
    update_time_max_s: float | None
    segments: int                        # map segments kept (1: the map was never lost)
    registered_in_other_segments: int    # frame sets registered in a kept segment not in the model

    from_dict = classmethod(_from_dict)
    to_dict = _as_dict

    def __str__(self) -> str:
        s = (f"{self.registered}/{self.frames} frame sets registered, {self.keyframes} "
             f"keyframes, {self.points} points ({self.points_at_infinity} at infinity)")
        if self.update_time_median_s is not None:
            s += (f"\nincremental BA per keyframe: median "
                  f"{1e3 * self.update_time_median_s:.0f} ms, max "
                  f"{1e3 * self.update_time_max_s:.0f} ms")
        return s


@dataclass
class ReconstructionTiming:
    """report.json "timing" (wall-clock seconds of the steps)."""
    incremental_loop_s: float            # resection, keyframes, intersection, BA updates
    ba_updates_s: float                  # of which the incremental BA updates
    final_updates: list[dict]            # the updates after the last keyframe: time_s, ...
    batch_s: float | None                # the batch comparison (None: not run, not written)
    refine_frames_s: float               # final resection of the non-keyframes
    model_s: float                       # building the SparseModel
    total_s: float

    from_dict = classmethod(_from_dict)

    def to_dict(self) -> dict:
        d = _as_dict(self)
        if d["batch_s"] is None:
            del d["batch_s"]
        return d

    def __str__(self) -> str:
        return (f"{self.total_s:.1f} s (incremental loop {self.incremental_loop_s:.1f} s, of "
                f"which BA updates {self.ba_updates_s:.1f} s)")


@dataclass
class BatchComparison:
    """report.json "batch": the batch solve of the incremental solver's factors and the
    incremental (and online) keyframe poses' deviations from it (rig centres, rotations)."""
    time_s: float
    iterations: int
    converged: bool
    online_max_position_deviation_m: float    # online estimate (at each keyframe) vs batch
    online_max_rotation_deviation_gon: float
    initial_cost: float
    final_cost: float
    incremental_cost: float
    rejected_factors: int
    max_position_deviation_m: float           # final incremental estimate vs batch
    rms_position_deviation_m: float
    max_rotation_deviation_gon: float
    rms_rotation_deviation_gon: float
    per_keyframe_position_m: list[float] = field(default_factory=list)
    per_keyframe_rotation_gon: list[float] = field(default_factory=list)

    from_dict = classmethod(_from_dict)
    to_dict = _as_dict

    def __str__(self) -> str:
        return (f"incremental vs batch: max {1e3 * self.max_position_deviation_m:.2f} mm, "
                f"{1e3 * self.max_rotation_deviation_gon:.2f} mgon (batch {self.time_s:.1f} s)")


# ============================================================================ track
@dataclass
class TrackSummary:
    """The totals of `mvba track` (tracks.npz stats["summary"], also in track_report.json,
    which holds more: per-camera feature and rejection counts)."""
    frame_sets: int
    observations: int
    tracks: int
    seconds: float | None                     # the tracking loop, wall clock
    frame_sets_per_second: float | None
    frames_missing: list[int]                 # per camera: frames missing in the sequence
    frames_dark: list[int]                    # per camera: frames too dark to track
    time_gaps: int                            # frame sets missing from the timestamps

    from_dict = classmethod(_from_dict)
    to_dict = _as_dict

    @classmethod
    def load(cls, tracks_path) -> TrackSummary:
        """Of a tracks.npz: from track_report.json beside it (small), else from the file."""
        import json
        from pathlib import Path

        report = Path(tracks_path).with_name("track_report.json")
        if report.is_file():
            return cls.from_dict(json.loads(report.read_text(encoding="utf-8"))["summary"])
        from mvba.tracking.store import load_tracks

        return cls.from_dict(load_tracks(tracks_path).stats.get("summary", {}))

    def __str__(self) -> str:
        rate = "?" if self.frame_sets_per_second is None else self.frame_sets_per_second
        lines = [f"{self.observations} observations of {self.tracks} tracks in "
                 f"{self.frame_sets} frame sets ({rate} frame sets/s)"]
        if any(int(v) for v in (self.frames_missing or []) + (self.frames_dark or [])):
            lines.append(f"gaps: missing {self.frames_missing}, dark {self.frames_dark} frames "
                         "per camera (see stats['gaps'])")
        if self.time_gaps:
            lines.append(f"time gaps: {self.time_gaps} (frame sets missing from the "
                         "timestamps; see stats['gaps'], kind time_gap)")
        return "\n".join(lines)


# ============================================================================ Ceres batch
# (group, parameters, label, factor from rad / m / px, unit) of the held calibration's CLI line
_DATA_ALONE_GROUPS = (("intrinsics", ("fx", "fy"), "fx, fy", 1.0, "px"),
                      ("intrinsics", ("cx", "cy"), "cx, cy", 1.0, "px"),
                      ("cam_from_rig", ("rx", "ry", "rz"), "cam_from_rig rotation",
                       180.0 / math.pi, "deg"),
                      ("cam_from_rig", ("tx", "ty", "tz"), "translation", 1e3, "mm"))


def _data_alone_line(held: list[dict]) -> list[str]:
    """The range of the a-posteriori sigmas the data alone give the held calibration at the
    start (focal, principal point, cam_from_rig rotation and translation; [] without any)."""
    parts = []
    for group, names, label, k, unit in _DATA_ALONE_GROUPS:
        v = [k * e["sigma_data_alone_at_start"] for e in held if e["group"] == group
             and e["param"] in names and e.get("sigma_data_alone_at_start") is not None]
        if v:
            parts.append(f"{label} {min(v):.3g}-{max(v):.3g} {unit}")
    if not parts:
        return []
    return ["  the data alone would determine it to (a-posteriori sigma at the start; per "
            "parameter and correlations in comparison.json): " + ", ".join(parts)]


@dataclass
class CeresBatchSummary:
    """The calibrating Ceres batch BA (`mvba.ba.colmap_batch.run_ceres_batch`): comparison.json
    "solutions" / "ceres_batch" (with "status"), the refined model's meta["ceres_batch"]."""
    solver: str
    termination: str                     # Ceres' termination type of the last solve
    message: str
    iterations: int                      # over all rounds
    rounds: list[dict]                   # per Ceres solve: method, iterations, costs
    far_points_as_directions: int        # points held as directions (at infinity)
    wide_observations: int               # rays beyond COLMAP's camera: mvba's residual blocks
    wide_observations_not_in_problem: int
    initial_cost: float                  # 0.5 sum rho(|r|^2), px^2
    final_cost: float
    cost: str                            # what the cost is
    outlier_rejection: dict | str        # "none" or the rejection's counts and threshold
    rig_prior: dict                      # the calibration prior: status, tests, dropped groups
    self_calibration: dict               # per parameter: sigma ratio, determined or not
    num_residuals: int
    num_threads_used: int
    linear_solver: str
    datum_frame: int                     # frame set whose rig pose is held (the gauge)
    datum_frame_name: str
    gauge: str
    scale_camera: str | None             # camera whose cam_from_rig fixes the scale
    held_cameras: dict[str, str]         # camera -> why its cam_from_rig is held
    loss: str
    loss_scale_px: float
    sigma0_a_priori_px: float
    sigma0_a_posteriori_px: float | None  # None: no redundancy
    redundancy: int                      # observations (and prior rows) minus unknowns
    residuals_after: dict                # reprojection residuals at the solution, px
    covariance: dict                     # back-end, status, trajectory-scale sigma
    handover: dict                       # what went into the problem and what was left out
    times: dict[str, float]              # s per step

    from_dict = classmethod(_from_dict)
    to_dict = _as_dict

    def __str__(self) -> str:
        """Final cost, observations used / left out, the self-calibration."""
        return "\n".join(self._cost_line() + self._calibration_lines())

    def _cost_line(self) -> list[str]:
        ho = self.handover
        left = sum(ho["observations_left_out_total"].values())
        wide = sum(ho.get("observations_wide", {}).values())
        return [f"ceres batch: final cost {self.final_cost:.6g} (Ceres, {self.iterations} "
                f"iterations, {self.termination}); observations used "
                f"{ho['observations_used_total']} ({wide} beyond {ho['max_ray_angle_deg']:g} "
                f"deg by mvba's camera model, {ho.get('observations_used_beyond_90deg', 0)} "
                f"beyond 90 deg), left out {left}"
                + (": " + ", ".join(f"{k} {v}" for k, v in
                                    ho["observations_left_out_total"].items() if v)
                   if left else "")]

    def _calibration_lines(self) -> list[str]:
        sc = self.self_calibration or {}
        params = sc.get("parameters") or []
        with_prior = [e for e in params if e.get("sigma_prior") is not None]
        if sc.get("calibration_held"):
            return [f"self-calibration: none, the calibration held at rig.yaml's values "
                    f"({len(sc.get('held') or [])} parameters): {sc['calibration_held']}"] + \
                _data_alone_line(sc.get("held") or [])
        if sc.get("status") != "ok":
            return []
        if not (with_prior or sc.get("held")):
            why = (self.rig_prior or {}).get("status", "none")
            why = why[6:-1] if why.startswith("none (") else why
            return [f"self-calibration: no calibration prior ({why}): every refined parameter "
                    "estimated from the data alone"]
        lines = [f"self-calibration (determined: sigma_post <= {sc['determined_ratio']:.2f}"
                 " x sigma_prior; ratio in brackets):"]
        groups: dict = {}
        for e in with_prior:
            groups.setdefault((e["camera"], e["group"]), []).append(e)
        for (cam, grp), es in groups.items():
            det = [f"{e['param']} ({e['sigma_ratio']:.2f})" for e in es if e["determined"]]
            und = [f"{e['param']} ({e['sigma_ratio']:.2f})" for e in es if not e["determined"]]
            lines.append(f"  {cam} {grp}: determined {' '.join(det) or '-'}; not determined "
                         f"(estimated with the prior) {' '.join(und) or '-'}")
        unknown = [e for e in sc.get("held", []) if "sigma_data_alone_at_start" in e]
        held = [f"{e['camera']}.{e['param']}"
                + (f" ({e['sigma_ratio_at_start']:.2f})" if e.get("sigma_ratio_at_start")
                   is not None else "") for e in sc.get("held", []) if e not in unknown]
        if held:
            lines.append(f"  held at the calibration (not determined at the start): "
                         f"{' '.join(held)}")
        if unknown:
            lines.append("  held at the calibration (no sigma block in rig.yaml: precision "
                         "unknown): " + " ".join(f"{e['camera']}.{e['param']}" for e in unknown))
        dropped = (self.rig_prior or {}).get("dropped") or []
        if dropped:
            lines.append(f"  prior dropped (contradicted by the data, |w| > "
                         f"{self.rig_prior['flag_threshold']:g}): {' '.join(dropped)}")
        free = [e for e in params if e.get("sigma_prior") is None]
        if free:
            lines.append(f"  {len(free)} parameters without a prior estimated from the data "
                         "alone (sigmas in comparison.json)")
        return lines
