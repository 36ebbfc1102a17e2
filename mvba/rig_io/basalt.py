"""Basalt's calibration JSON (basalt_calibrate; the cereal archive of basalt::Calibration).

::

    {"value0": {
        "T_imu_cam": [{"px": .., "py": .., "pz": .., "qx": .., "qy": .., "qz": .., "qw": ..}, ...],
        "intrinsics": [{"camera_type": "kb4", "intrinsics": {"fx": .., "fy": .., "cx": ..,
                                                             "cy": .., "k1": .., ...}}, ...],
        "resolution": [[752, 480], ...],
        "calib_accel_bias": [9], "calib_gyro_bias": [12], "imu_update_rate": .., ...}}

``camera_type``: ``pinhole`` (fx fy cx cy), ``kb4`` (+ k1..k4; theta = atan2(r, z), past 90
degrees), ``ds`` (+ xi, alpha), ``eucm`` (+ alpha, beta), ``ucm`` (+ alpha), ``fov`` (+ w),
``pinhole-radtan8`` (+ k1 k2 p1 p2 k3 k4 k5 k6 rpmax). ``T_imu_cam`` is imu_from_cam (Hamilton
quaternion): the rig frame is the IMU's. Pixels: OpenCV's convention (mvba's).
Export writes the IMU fields Basalt's reader requires with neutral values (zero biases, i.e.
no IMU calibration) and Basalt's EuRoC noise figures, and says so in its report.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from mvba.config import short_repr
from mvba.errors import ConfigError
from mvba.geometry import Rigid3
from mvba.rig import Rig, RigCamera
from mvba.rig_io import projections as pj
from mvba.rig_io._common import (ImportOptions, RigConversion, convert_all, image_size, mapping,
                                 number, pair_indices)
from mvba.rig_io.export import export_camera

_FIELDS = {
    "pinhole": (),
    "kb4": ("k1", "k2", "k3", "k4"),
    "ds": ("xi", "alpha"),
    "eucm": ("alpha", "beta"),
    "ucm": ("alpha",),
    "fov": ("w",),
    "pinhole-radtan8": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "rpmax"),
}
_POSE_KEYS = ("px", "py", "pz", "qx", "qy", "qz", "qw")
# Basalt's data/euroc_ds_calib.json IMU figures: written because Basalt's reader needs them.
_IMU_PLACEHOLDERS = {"imu_update_rate": 200.0, "accel_noise_std": 0.016,
                     "gyro_noise_std": 0.000282, "accel_bias_std": 0.001,
                     "gyro_bias_std": 0.0001, "cam_time_offset_ns": 0}


def foreign_camera(entry, size, source: str, key: str) -> pj.ForeignCamera:
    """The Basalt camera of one ``intrinsics`` entry and its resolution."""
    mapping(entry, source, key, ("camera_type", "intrinsics"))
    kind = entry["camera_type"]
    if not isinstance(kind, str) or kind not in _FIELDS:
        raise ConfigError(f"{source}: '{key}.camera_type' is {short_repr(kind)}; mvba reads "
                          f"Basalt's {', '.join(_FIELDS)}")
    values = mapping(entry["intrinsics"], source, f"{key}.intrinsics",
                     ("fx", "fy", "cx", "cy") + _FIELDS[kind])
    v = {k: number(values[k], source, f"{key}.intrinsics.{k}") for k in values}
    f = (v["fx"], v["fy"], v["cx"], v["cy"])
    w, h = size
    label = f"basalt {kind}"
    if kind == "pinhole":
        return pj.ForeignCamera(label, w, h, f, pj.perspective(*f), pj.PINHOLE_DOMAIN,
                                exact=("PINHOLE", f))
    if kind == "kb4":
        k = tuple(v[n] for n in _FIELDS["kb4"])
        return pj.ForeignCamera(label, w, h, f, pj.equidistant(*f, k, past_90=True),
                                math.radians(179.0), exact=("OPENCV_FISHEYE", f + k))
    if kind == "ds":
        return pj.ForeignCamera(label, w, h, f, pj.double_sphere(*f, v["xi"], v["alpha"]),
                                pj.double_sphere_domain(v["xi"], v["alpha"]),
                                exact=("DOUBLE_SPHERE", f + (v["xi"], v["alpha"])),
                                fit_models=("EUCM", "OPENCV_FISHEYE"))
    if kind in ("eucm", "ucm"):
        params = f + (v["alpha"], v.get("beta", 1.0))
        from mvba.cameras import EUCM
        try:
            cam = EUCM(w, h, params)
        except ValueError as e:
            raise ConfigError(f"{source}: '{key}': {e}") from None
        return pj.ForeignCamera(label, w, h, f, pj.mvba_projector(cam), cam.model_angle_limit,
                                exact=("EUCM", params))
    if kind == "fov":
        return pj.ForeignCamera(label, w, h, f, pj.fov_model(*f, v["w"]), math.radians(179.0),
                                fit_models=("OPENCV_FISHEYE", "EUCM"))
    k = tuple(v[n] for n in _FIELDS[kind][:8])
    domain = min(math.atan(v["rpmax"]), pj.PINHOLE_DOMAIN) if v["rpmax"] > 0 else \
        pj.PINHOLE_DOMAIN
    if not any(k[4:]):
        return pj.ForeignCamera(label, w, h, f, pj.perspective(*f, k), domain,
                                exact=("OPENCV", f + k[:4]))
    return pj.ForeignCamera(label, w, h, f, pj.perspective(*f, k), domain,
                            fit_models=("OPENCV",))


def _pose(entry, source: str, key: str) -> Rigid3:
    mapping(entry, source, key, _POSE_KEYS)
    v = {k: number(entry[k], source, f"{key}.{k}") for k in _POSE_KEYS}
    q = [v["qw"], v["qx"], v["qy"], v["qz"]]
    norm = math.sqrt(sum(x * x for x in q))
    if abs(norm - 1.0) > 1e-3:
        raise ConfigError(f"{source}: '{key}' quaternion must have unit norm, found {norm:.6g}")
    return Rigid3([x / norm for x in q], [v["px"], v["py"], v["pz"]])


def _load_json(path) -> object:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found; pass the path of a Basalt calibration "
                          "JSON") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path}: not a readable JSON file ({e}); expected a Basalt "
                          "calibration JSON") from None


def read(path: str | Path, options: ImportOptions = ImportOptions()) -> RigConversion:
    """Read a Basalt calibration JSON into an mvba rig (see the module docstring)."""
    source = str(path)
    data = mapping(_load_json(path), source, "", ("value0",))
    calib = mapping(data["value0"], source, "value0", ("T_imu_cam", "intrinsics", "resolution"))
    lists = {k: calib[k] for k in ("T_imu_cam", "intrinsics", "resolution")}
    for k, v in lists.items():
        if not isinstance(v, list) or not v:
            raise ConfigError(f"{source}: 'value0.{k}' must be a non-empty list, found "
                              f"{short_repr(v)}")
    n = len(lists["intrinsics"])
    if len(lists["T_imu_cam"]) != n or len(lists["resolution"]) != n:
        raise ConfigError(f"{source}: value0 has {len(lists['T_imu_cam'])} T_imu_cam, {n} "
                          f"intrinsics and {len(lists['resolution'])} resolution entries; "
                          "expected one of each per camera")
    names = [f"cam{i}" for i in range(n)]
    fcs = [(names[i], foreign_camera(lists["intrinsics"][i],
                                     image_size(lists["resolution"][i], source,
                                                f"value0.resolution[{i}]"),
                                     source, f"value0.intrinsics[{i}]")) for i in range(n)]
    cams, convs = convert_all(fcs, options)
    poses = [_pose(p, source, f"value0.T_imu_cam[{i}]").inverse()
             for i, p in enumerate(lists["T_imu_cam"])]
    pairs = pair_indices(names, options.stereo_pairs or (), source)
    rig = Rig([RigCamera(nm, c, p, options.pixel_sigma) for nm, c, p in zip(names, cams, poses)],
              pairs)
    notes = ["rig frame: Basalt's IMU frame (T_imu_cam)"]
    if options.stereo_pairs is None and n > 1:
        notes.append("Basalt's file names no stereo pairs: pass --stereo-pairs to set them")
    return RigConversion(rig, convs, notes)


# ----------------------------------------------------------------------------- export
def entry_for(camera) -> dict:
    """Basalt's description of an mvba camera (exact for every mvba model)."""
    p = [float(v) for v in camera.params]
    base = dict(zip(("fx", "fy", "cx", "cy"), p[:4]))
    kind = {"OPENCV_FISHEYE": "kb4", "EUCM": "eucm", "PINHOLE": "pinhole",
            "OPENCV": "pinhole-radtan8", "DOUBLE_SPHERE": "ds"}.get(camera.model_name)
    if kind is None:
        raise ConfigError(f"Basalt has no model for mvba's {camera.model_name}")
    extra = p[4:]
    if kind == "pinhole-radtan8":
        extra = extra + [0.0] * 4 + [math.tan(camera.max_ray_angle)]
    return {"camera_type": kind, "intrinsics": {**base, **dict(zip(_FIELDS[kind], extra))}}


def write(rig: Rig, path: str | Path) -> tuple[str, RigConversion]:
    """The Basalt calibration JSON text for `rig` and the conversion report."""
    entries, convs = [], []
    for i, rc in enumerate(rig.cameras):
        entry = entry_for(rc.camera)
        size = (int(rc.camera.width), int(rc.camera.height))
        back = foreign_camera(json.loads(json.dumps(entry)), size, str(path), f"cam{i}")
        convs.append(export_camera(rc, back, "Basalt"))
        entries.append(entry)
    poses = []
    for rc in rig.cameras:
        imu_from_cam = rc.cam_from_rig.inverse()
        w, x, y, z = (float(v) for v in imu_from_cam.rotation_wxyz)
        px, py, pz = (float(v) for v in imu_from_cam.translation)
        poses.append({"px": px, "py": py, "pz": pz, "qx": x, "qy": y, "qz": z, "qw": w})
    value = {"T_imu_cam": poses, "intrinsics": entries,
             "resolution": [[int(c.camera.width), int(c.camera.height)] for c in rig.cameras],
             "calib_accel_bias": [0.0] * 9, "calib_gyro_bias": [0.0] * 12,
             **_IMU_PLACEHOLDERS, "vignette": []}
    notes = ["rig frame written as Basalt's IMU frame (T_imu_cam); camera names "
             + ", ".join(f"cam{i}={c.name}" for i, c in enumerate(rig.cameras)),
             "IMU fields are placeholders (zero biases, Basalt's EuRoC noise figures): mvba "
             "calibrates no IMU"]
    return json.dumps({"value0": value}, indent=4) + "\n", RigConversion(rig, convs, notes)
