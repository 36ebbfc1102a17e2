"""Kalibr's camchain.yaml (kalibr_calibrate_cameras; camchain-imucam.yaml of
kalibr_calibrate_imu_camera).

One mapping per camera, keys ``cam0, cam1, ...``::

    cam0:
      camera_model: pinhole          # pinhole | omni | ds | eucm
      intrinsics: [fu, fv, pu, pv]   # omni: [xi, fu, fv, pu, pv]; ds: [xi, alpha, fu, fv, pu, pv];
                                     # eucm: [alpha, beta, fu, fv, pu, pv]
      distortion_model: equidistant  # radtan [k1, k2, r1, r2] | equidistant [k1..k4] | fov [w]
                                     # | none
      distortion_coeffs: [k1, k2, k3, k4]
      resolution: [752, 480]
      cam_overlaps: [1]
      rostopic: /cam0/image_raw
      T_cam_imu: 4x4                 # camchain-imucam only: cam_from_imu
    cam1:
      T_cn_cnm1: 4x4                 # cam1_from_cam0: each camera from the one before it
      ...

Pixels: OpenCV's convention (mvba's). Rig frame on import: the IMU when every camera has
``T_cam_imu``, else cam0 (``T_cn_cnm1`` chained). Export writes ``T_cn_cnm1`` and, so that
mvba's rig frame survives a round trip, the rig frame as Kalibr's IMU frame (``T_cam_imu``;
kalibr_calibrate_cameras ignores it). Kalibr evaluates ``pinhole`` models (radtan, equidistant)
for rays in front of the camera only (z > 0), so a lens past 90 degrees is noted on export.
"""
from __future__ import annotations

import math
import re
from pathlib import Path

import yaml

from mvba.config import read_yaml, short_repr
from mvba.errors import ConfigError
from mvba.geometry import Rigid3
from mvba.rig import Rig, RigCamera
from mvba.rig_io import projections as pj
from mvba.rig_io.export import export_camera
from mvba.rig_io._common import (ImportOptions, RigConversion, convert_all, image_size, mapping,
                                 matrix_rows, numbers, pair_indices, pose_from_matrix)

_INTRINSICS = {"pinhole": 4, "omni": 5, "ds": 6, "eucm": 6}
_DISTORTION = {"none": 0, "radtan": 4, "equidistant": 4, "fov": 1}


def foreign_camera(entry: dict, source: str, key: str) -> pj.ForeignCamera:
    """The Kalibr camera of one ``camN`` entry."""
    mapping(entry, source, key, ("camera_model", "intrinsics", "resolution"))
    model = entry["camera_model"]
    dist = entry.get("distortion_model", "none")
    if not isinstance(model, str) or model not in _INTRINSICS:
        raise ConfigError(f"{source}: '{key}.camera_model' is {short_repr(model)}; Kalibr's "
                          f"models are {', '.join(_INTRINSICS)}")
    if not isinstance(dist, str) or dist not in _DISTORTION:
        raise ConfigError(f"{source}: '{key}.distortion_model' is {short_repr(dist)}; Kalibr's "
                          f"are {', '.join(_DISTORTION)}")
    intr = numbers(entry["intrinsics"], _INTRINSICS[model], source, f"{key}.intrinsics")
    k = tuple(numbers(entry.get("distortion_coeffs", []), _DISTORTION[dist], source,
                      f"{key}.distortion_coeffs"))
    w, h = image_size(entry["resolution"], source, f"{key}.resolution")
    label = f"kalibr {model}-{dist}"
    if model in ("ds", "eucm") and dist != "none":
        raise ConfigError(f"{source}: '{key}': Kalibr's {model} model takes no distortion, "
                          f"found distortion_model {dist}")
    return _camera(model, dist, intr, k, w, h, label)


def _camera(model, dist, intr, k, w, h, label) -> pj.ForeignCamera:
    if model == "pinhole":
        f = tuple(intr)
        if dist == "none":
            return pj.ForeignCamera(label, w, h, f, pj.perspective(*f), pj.PINHOLE_DOMAIN,
                                    exact=("PINHOLE", f))
        if dist == "radtan":
            return pj.ForeignCamera(label, w, h, f, pj.perspective(*f, k), pj.PINHOLE_DOMAIN,
                                    exact=("OPENCV", f + k))
        if dist == "equidistant":
            return pj.ForeignCamera(label, w, h, f, pj.equidistant(*f, k, past_90=False),
                                    pj.ATAN_DOMAIN, exact=("OPENCV_FISHEYE", f + k))
        return pj.ForeignCamera(label, w, h, f, pj.fov_model(*f, k[0]), math.pi / 2 + 0.5,
                                fit_models=("OPENCV_FISHEYE", "EUCM"))
    if model == "omni":
        xi, f = intr[0], tuple(intr[1:])
        if xi < 0:
            raise ConfigError(f"{label}: xi must be >= 0, found {xi}")
        if dist in ("none", "radtan") and not any(k):
            a = xi / (1 + xi)                      # unified model = EUCM with beta 1
            exact = ("EUCM", (f[0] * (1 - a), f[1] * (1 - a), f[2], f[3], a, 1.0))
            return pj.ForeignCamera(label, w, h, f, pj.omni(*f, xi), _omni_domain(xi),
                                    exact=exact)
        if dist != "radtan":
            raise ConfigError(f"{label}: mvba reads omni with radtan or no distortion")
        return pj.ForeignCamera(label, w, h, f, pj.omni(*f, xi, k), _omni_domain(xi),
                                fit_models=("EUCM", "OPENCV_FISHEYE"))
    if model == "ds":
        xi, alpha, f = intr[0], intr[1], tuple(intr[2:])
        return pj.ForeignCamera(label, w, h, f, pj.double_sphere(*f, xi, alpha),
                                pj.double_sphere_domain(xi, alpha),
                                exact=("DOUBLE_SPHERE", f + (xi, alpha)),
                                fit_models=("EUCM", "OPENCV_FISHEYE"))
    alpha, beta, f = intr[0], intr[1], tuple(intr[2:])
    return pj.ForeignCamera(label, w, h, f, pj.mvba_projector(_eucm(w, h, f, alpha, beta)),
                            _eucm(w, h, f, alpha, beta).model_angle_limit,
                            exact=("EUCM", f + (alpha, beta)))


def _eucm(w, h, f, alpha, beta):
    from mvba.cameras import EUCM
    return EUCM(w, h, list(f) + [alpha, beta])


def _omni_domain(xi: float) -> float:
    return math.acos(-min(xi, 1.0 / xi)) if xi > 0 else math.pi / 2


def _camera_keys(data: dict, source: str) -> list[str]:
    keys = sorted((k for k in data if isinstance(k, str) and re.fullmatch(r"cam\d+", k)),
                  key=lambda k: int(k[3:]))
    if not keys:
        raise ConfigError(f"{source}: no 'cam0', 'cam1', ... entries; expected a Kalibr "
                          "camchain.yaml")
    if keys != [f"cam{i}" for i in range(len(keys))]:
        raise ConfigError(f"{source}: camera keys must be cam0..cam{len(keys) - 1} without "
                          f"gaps, found {', '.join(keys)}")
    return keys


def read(path: str | Path, options: ImportOptions = ImportOptions()) -> RigConversion:
    """Read a Kalibr camchain.yaml into an mvba rig (see the module docstring)."""
    source = str(path)
    data = mapping(read_yaml(path), source, "")
    keys = _camera_keys(data, source)
    entries = [mapping(data[k], source, k) for k in keys]
    fcs = [(k, foreign_camera(e, source, k)) for k, e in zip(keys, entries)]
    cams, convs = convert_all(fcs, options)
    poses, note = _poses(entries, keys, source)
    rig_cams = [RigCamera(k, c, p, options.pixel_sigma) for k, c, p in zip(keys, cams, poses)]
    if options.stereo_pairs is not None:
        pairs = pair_indices(keys, options.stereo_pairs, source)
    else:
        pairs = _overlap_pairs(entries, keys, source)
    return RigConversion(Rig(rig_cams, pairs), convs, [note])


def _poses(entries, keys, source) -> tuple[list[Rigid3], str]:
    chain = [Rigid3.identity()]
    for i in range(1, len(entries)):
        if "T_cn_cnm1" not in entries[i]:
            if all("T_cam_imu" in e for e in entries):
                chain = None
                break
            raise ConfigError(f"{source}: '{keys[i]}.T_cn_cnm1' is missing (the pose of "
                              f"{keys[i]} from {keys[i - 1]}); needed for a rig")
        T = pose_from_matrix(entries[i]["T_cn_cnm1"], source, f"{keys[i]}.T_cn_cnm1")
        chain.append(T @ chain[-1])
    if not all("T_cam_imu" in e for e in entries):
        return chain, "rig frame: cam0 (the file has no T_cam_imu for every camera)"
    imu = [pose_from_matrix(e["T_cam_imu"], source, f"{k}.T_cam_imu")
           for k, e in zip(keys, entries)]
    if chain is not None:
        for i in range(1, len(imu)):
            rel = imu[i] @ imu[0].inverse()
            if rel.angle_to(chain[i]) > 1e-5 or rel.distance_to(chain[i]) > 1e-5:
                raise ConfigError(f"{source}: '{keys[i]}.T_cn_cnm1' disagrees with the "
                                  f"cameras' T_cam_imu ({math.degrees(rel.angle_to(chain[i])):.3g}"
                                  f" deg, {rel.distance_to(chain[i]):.3g} m); fix the file")
    return imu, "rig frame: Kalibr's IMU frame (T_cam_imu)"


def _overlap_pairs(entries, keys, source) -> list[tuple[int, int]]:
    pairs = set()
    for i, e in enumerate(entries):
        for j in e.get("cam_overlaps", []) or []:
            if not isinstance(j, int) or not 0 <= j < len(keys) or j == i:
                raise ConfigError(f"{source}: '{keys[i]}.cam_overlaps' holds {short_repr(j)}; "
                                  f"expected indices of other cameras (0..{len(keys) - 1})")
            pairs.add((min(i, j), max(i, j)))
    return sorted(pairs)


# ----------------------------------------------------------------------------- export
def entry_for(camera) -> dict:
    """Kalibr's description of an mvba camera model (exact for every mvba model)."""
    p = [float(v) for v in camera.params]
    f = p[:4]
    if camera.model_name == "OPENCV_FISHEYE":
        return {"camera_model": "pinhole", "intrinsics": f, "distortion_model": "equidistant",
                "distortion_coeffs": p[4:8]}
    if camera.model_name == "OPENCV":
        return {"camera_model": "pinhole", "intrinsics": f, "distortion_model": "radtan",
                "distortion_coeffs": p[4:8]}
    if camera.model_name == "PINHOLE":
        return {"camera_model": "pinhole", "intrinsics": f, "distortion_model": "none",
                "distortion_coeffs": []}
    if camera.model_name == "EUCM":
        return {"camera_model": "eucm", "intrinsics": p[4:6] + f, "distortion_model": "none",
                "distortion_coeffs": []}
    if camera.model_name == "DOUBLE_SPHERE":
        return {"camera_model": "ds", "intrinsics": p[4:6] + f, "distortion_model": "none",
                "distortion_coeffs": []}
    raise ConfigError(f"Kalibr has no model for mvba's {camera.model_name}")


def write(rig: Rig, path: str | Path) -> tuple[str, RigConversion]:
    """The camchain.yaml text for `rig` and the conversion report."""
    out, convs = {}, []
    for i, rc in enumerate(rig.cameras):
        entry = entry_for(rc.camera)
        entry["resolution"] = [int(rc.camera.width), int(rc.camera.height)]
        entry["cam_overlaps"] = sorted({b if a == i else a for a, b in rig.stereo_pairs
                                        if i in (a, b)})
        entry["rostopic"] = f"/{rc.name}/image_raw"
        if i > 0:
            prev = rig.cameras[i - 1].cam_from_rig
            entry["T_cn_cnm1"] = matrix_rows(rc.cam_from_rig @ prev.inverse())
        entry["T_cam_imu"] = matrix_rows(rc.cam_from_rig)
        back = foreign_camera(dict(entry), str(path), f"cam{i}")
        convs.append(export_camera(rc, back, "Kalibr"))
        out[f"cam{i}"] = entry
    notes = ["rig frame written as Kalibr's IMU frame (T_cam_imu); camera names "
             + ", ".join(f"cam{i}={c.name}" for i, c in enumerate(rig.cameras))]
    text = yaml.safe_dump(out, sort_keys=False, default_flow_style=None, width=100)
    return text, RigConversion(rig, convs, notes)
