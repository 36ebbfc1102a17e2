"""`mvba view`: a reconstruction workspace as a rerun recording (`.rrd`), saved or shown live.

Why rerun (rerun-sdk on PyPI): one pip package with a native viewer, a file format the viewer
opens offline (`rerun file.rrd`), a timeline per frame set, and a Python reader of its own files
(`rerun.chunk.RrdReader`) so headless tests can check what was written. (viser needs a browser
and a running server; it writes no file to check.)

What is logged (entity paths; world = the workspace's world frame, the rig frame of its first
keyframe, metres; every camera in OpenCV axes x right, y down, z forward, as mvba's):
- ``world/trajectory``: the registered rig centres as one line strip, ``world/keyframes``: the
  keyframes' rig centres (static);
- ``world/keyframe/<k>/<camera>``: each keyframe's camera frusta, world_from_cam + a pinhole of
  the camera's fx, fy, cx, cy (fisheye cameras drawn as their pinhole core; no images, so the
  half-pixel difference of pixel conventions does not matter) (static);
- ``world/points``: finite points in their images' colour (points.ply's, where `mvba
  reconstruct` coloured it from the sequence), else by their number of BA observations
  (viridis, dark: 2, bright: most) (static);
- ``world/sky``: points at infinity as directions, on a sphere around the rig centroid of
  radius `sky_radius` (the radius of points.ply's far sphere) (static);
- timeline ``frame_set``: ``world/rig`` (world_from_rig) with ``world/rig/<camera>`` frusta per
  registered frame set, and ``status`` (a text line per frame set: registered by which method
  with how many inliers, keyframe or not, or why not registered), ``status/inliers`` (the
  inliers as a time series).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvba.errors import InputError

APPLICATION_ID = "mvba"
SKY_COLOUR = (110, 170, 255)          # as points.ply's far points (mvba.io.ply.FAR_COLOUR)
TRAJECTORY_COLOUR = (30, 120, 230)
KEYFRAME_COLOUR = (230, 60, 40)


@dataclass
class ViewScene:
    """What `mvba view` draws, in the workspace's world frame (metres)."""
    camera_names: list[str]
    frame_names: list[str]               # (F,)
    world_from_rig_R: np.ndarray         # (F, 3, 3) NaN where not registered
    world_from_rig_t: np.ndarray         # (F, 3) rig centres, NaN where not registered
    keyframes: np.ndarray                # (K,) frame indices
    cam_from_rig_R: np.ndarray           # (C, 3, 3)
    cam_from_rig_t: np.ndarray           # (C, 3)
    intrinsics: np.ndarray               # (C, 4) fx, fy, cx, cy (px)
    image_sizes: np.ndarray              # (C, 2) width, height (px)
    points: np.ndarray                   # (N, 3) finite points
    point_observations: np.ndarray       # (N,) BA observations of each finite point
    point_colours: np.ndarray | None     # (N, 3) uint8 RGB from the images (points.ply), or None
    sky_directions: np.ndarray           # (M, 3) unit directions of the points at infinity
    sky_centre: np.ndarray               # (3,) centre of the sky sphere
    sky_radius: float                    # m
    status: list[str]                    # (F,) one line per frame set
    inliers: np.ndarray                  # (F,) resection inliers (report.json), NaN: unknown
    world_frame: str = "rig frame of the first keyframe"

    @property
    def registered(self) -> np.ndarray:
        return np.all(np.isfinite(self.world_from_rig_t), axis=1)

    @property
    def frustum_size(self) -> float:
        """Image-plane distance of the drawn frusta (m): 3 % of the trajectory's extent,
        at least 5 cm."""
        c = self.world_from_rig_t[self.registered]
        extent = float(np.ptp(c, axis=0).max()) if len(c) > 1 else 1.0
        return max(0.05, 0.03 * extent)


def workspace_of(path: str | Path) -> Path:
    """The reconstruct workspace at `path`, or inside a `mvba run` output (`reconstruction/`)."""
    path = Path(path)
    for cand in (path, path / "reconstruction"):
        if (cand / "model.npz").is_file():
            return cand
    raise InputError(f"{path}: no model.npz here or in {path / 'reconstruction'}; expected an "
                     "output folder of `mvba reconstruct` or `mvba run`")


def load_scene(workspace: str | Path) -> ViewScene:
    """Read model.npz (+ report.json for the per-frame-set status) of a workspace."""
    from mvba.io.ply import auto_far_radius
    from mvba.model import SparseModel

    ws = workspace_of(workspace)
    model = SparseModel.load(ws)
    report = _report(ws)
    R_wr = np.swapaxes(model.rig_from_world_R, 1, 2)
    X = np.asarray(model.points, float)
    inf = model.at_infinity()
    ok = np.all(np.isfinite(X), axis=1) & (np.linalg.norm(X, axis=1) > 0)
    fin = ok & ~inf
    counts = np.bincount(model.obs_point, minlength=len(X))
    reg = model.registered
    centre = model.world_from_rig_positions()[reg].mean(axis=0) if np.any(reg) else np.zeros(3)
    radius = (report.get("points_ply") or {}).get("far_radius_m") or auto_far_radius(model)
    sky = X[ok & inf, :3]
    R_cr, t_cr = model.rig.cam_from_rig_arrays()
    cams = [rc.camera for rc in model.rig.cameras]
    segs = report.get("segments") or [{}]
    return ViewScene(
        camera_names=list(model.rig.names), frame_names=list(model.frame_names),
        world_from_rig_R=R_wr, world_from_rig_t=model.world_from_rig_positions(),
        keyframes=np.asarray(model.keyframes), cam_from_rig_R=R_cr, cam_from_rig_t=t_cr,
        intrinsics=np.array([np.asarray(c.params, float)[:4] for c in cams]),
        image_sizes=np.array([[c.width, c.height] for c in cams]),
        points=X[fin, :3] / X[fin, 3:4], point_observations=counts[fin],
        point_colours=image_colours(ws, report, X[fin, :3] / X[fin, 3:4], ok, inf),
        sky_directions=sky / np.linalg.norm(sky, axis=1, keepdims=True),
        sky_centre=centre, sky_radius=float(radius),
        status=frame_status(model, report), inliers=frame_inliers(model, report),
        world_frame=segs[0].get("world_frame") or "rig frame of the first keyframe")


def image_colours(ws: Path, report: dict, points: np.ndarray, ok: np.ndarray,
                  inf: np.ndarray) -> np.ndarray | None:
    """(N, 3) uint8 colours of the finite `points` (N, 3) from the workspace's points.ply when
    report.json says `mvba reconstruct` coloured it from the images, else None. points.ply
    holds every point with finite coordinates (`ok` (P,) bool) in model order, those at
    infinity (`inf`) on its far sphere; a file that does not match the model is not used."""
    info = report.get("points_ply") or {}
    if not info.get("coloured_from_images") or not (ws / "points.ply").is_file():
        return None
    from mvba.io.ply import read_ply

    try:
        pos, col, far = read_ply(ws / "points.ply")
    except InputError:
        return None
    if col is None or far is None or len(pos) != int(ok.sum()):
        return None
    on = far.astype(bool) == inf[ok]
    near = (far == 0)
    if not on.all() or not np.allclose(pos[near], points, rtol=1e-9, atol=1e-9):
        return None
    col = np.asarray(col)
    return (col[near] if col.dtype == np.uint8 else np.rint(255 * col[near])).astype(np.uint8)


def _report(ws: Path) -> dict:
    try:
        return json.loads((ws / "report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def frame_status(model, report: dict) -> list[str]:
    """One line per frame set from report.json's 'frames' (the model's own flags without it)."""
    rows = {r.get("frame"): r for r in report.get("frames") or [] if isinstance(r, dict)}
    kf = {int(f): k for k, f in enumerate(model.keyframes)}
    out = []
    for f, name in enumerate(model.frame_names):
        r = rows.get(f, {})
        head = f"frame set {f} ({name}): "
        if model.registered[f]:
            how = f"registered ({r.get('method', 'pose')}"
            how += f", {r['inliers']} inliers)" if r.get("inliers") is not None else ")"
            how += f", keyframe {kf[f]}" if f in kf else ""
            out.append(head + how)
        else:
            why = r.get("reason") or r.get("error") or r.get("method")
            out.append(head + "not registered" + (f" ({why})" if why else ""))
    return out


def frame_inliers(model, report: dict) -> np.ndarray:
    """(F,) inliers of each frame set's registration from report.json's 'frames' (NaN where
    not given or not registered)."""
    out = np.full(model.num_frames, np.nan)
    for r in report.get("frames") or []:
        f = r.get("frame") if isinstance(r, dict) else None
        if isinstance(f, int) and 0 <= f < len(out) and isinstance(r.get("inliers"), int):
            out[f] = r["inliers"] if model.registered[f] else np.nan
    return out


def colours_by_count(counts: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 viridis colours of observation counts (2 -> dark, max -> bright)."""
    from matplotlib import colormaps

    if counts.size == 0:
        return np.zeros((0, 3), np.uint8)
    lo, hi = 2.0, max(float(counts.max()), 3.0)
    g = np.clip((counts - lo) / (hi - lo), 0, 1)
    return (255 * colormaps["viridis"](g)[:, :3]).astype(np.uint8)


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Quaternions x, y, z, w (rerun's order) of rotations (..., 3, 3)."""
    from mvba.geometry import matrix_to_quat

    return matrix_to_quat(R)[..., [1, 2, 3, 0]]


def log_scene(rec, scene: ViewScene) -> None:
    """Log `scene` into the rerun RecordingStream `rec` (entities: module docstring)."""
    import rerun as rr

    reg = scene.registered
    rec.log("world", rr.TextDocument(f"world frame: {scene.world_frame}; metres; cameras in "
                                     "OpenCV axes (x right, y down, z forward)"), static=True)
    rec.log("world/trajectory", rr.LineStrips3D([scene.world_from_rig_t[reg]],
                                                colors=[TRAJECTORY_COLOUR]), static=True)
    kf = scene.keyframes[reg[scene.keyframes]] if len(scene.keyframes) else scene.keyframes
    rec.log("world/keyframes", rr.Points3D(scene.world_from_rig_t[kf], colors=KEYFRAME_COLOUR,
                                           radii=0.3 * scene.frustum_size), static=True)
    for k, f in enumerate(kf):
        _log_rig(rec, f"world/keyframe/{k}", scene, int(f), static=True)
    colours = scene.point_colours if scene.point_colours is not None else \
        colours_by_count(scene.point_observations)
    rec.log("world/points", rr.Points3D(scene.points, colors=colours,
                                        radii=0.1 * scene.frustum_size), static=True)
    sky = scene.sky_centre + scene.sky_radius * scene.sky_directions
    rec.log("world/sky", rr.Points3D(sky, colors=SKY_COLOUR,
                                     radii=0.005 * scene.sky_radius), static=True)
    for f, line in enumerate(scene.status):
        rec.set_time("frame_set", sequence=f)
        rec.log("status", rr.TextLog(line, level="INFO" if reg[f] else "WARN"))
        if np.isfinite(scene.inliers[f]):
            rec.log("status/inliers", rr.Scalars(float(scene.inliers[f])))
        if reg[f]:
            _log_rig(rec, "world/rig", scene, f, static=False)


def _log_rig(rec, path: str, scene: ViewScene, f: int, static: bool) -> None:
    """world_from_rig of frame set f at `path`, each camera's frustum below it."""
    import rerun as rr

    rec.log(path, rr.Transform3D(translation=scene.world_from_rig_t[f],
                                 quaternion=rr.Quaternion(xyzw=_quat_xyzw(
                                     scene.world_from_rig_R[f]))), static=static)
    for c, name in enumerate(scene.camera_names):
        R_rc = scene.cam_from_rig_R[c].T                    # rig_from_cam
        t_rc = -R_rc @ scene.cam_from_rig_t[c]
        fx, fy, cx, cy = scene.intrinsics[c]
        rec.log(f"{path}/{name}", rr.Transform3D(translation=t_rc,
                                                 quaternion=rr.Quaternion(xyzw=_quat_xyzw(R_rc))),
                rr.Pinhole(focal_length=[fx, fy], principal_point=[cx, cy],
                           resolution=scene.image_sizes[c].tolist(),
                           image_plane_distance=scene.frustum_size), static=static)


def write_recording(scene: ViewScene, save: str | Path | None = None,
                    spawn: bool = False) -> Path | None:
    """Log `scene` to a new recording: into the file `save` (atomically, `.rrd`) and/or a
    spawned rerun viewer. Returns the file written (None when only spawned)."""
    import rerun as rr

    from mvba.io.atomic import atomic_write_bytes

    rec = rr.RecordingStream(APPLICATION_ID)
    tmp = None
    if save is not None:
        tmp = Path(save).resolve().parent / f".mvba-view-{os.getpid()}-{Path(save).name}"
    if spawn:
        rec.spawn(connect=tmp is None)      # starts the viewer; with a file: both sinks
        if tmp is not None:
            rec.set_sinks(rr.FileSink(str(tmp)), rr.GrpcSink())
    elif tmp is not None:
        rec.save(tmp)
    try:
        log_scene(rec, scene)
        rec.flush()
    except BaseException:
        rec.disconnect()
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        raise
    rec.disconnect()
    if tmp is None:
        return None
    try:
        data = Path(tmp).read_bytes()
    finally:
        Path(tmp).unlink(missing_ok=True)
    return atomic_write_bytes(save, data)


def recording_is_mvba(path: str | Path) -> bool:
    """True when `path` is a rerun recording whose every store was written by `mvba view`."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            if f.read(4) != b"RRF2":
                return False
        from rerun.chunk import RrdReader

        stores = RrdReader(path).recordings()
    except Exception:        # noqa: BLE001 - any unreadable file is "not ours"
        return False
    return bool(stores) and all(s.application_id == APPLICATION_ID for s in stores)


def read_recording(path: str | Path) -> dict[str, list]:
    """{entity path: [pyarrow RecordBatch, ...]} of a recording file (tests, `rerun`-less
    checks). Entity paths start with '/'."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for chunk in RrdReader(path).stream():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out
