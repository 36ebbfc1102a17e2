"""COLMAP's rig configuration (``colmap rig_configurator --rig_config_path``) and cameras.txt.

rig_config.json (COLMAP's doc/rigs.rst)::

    [{"cameras": [
        {"image_prefix": "cam0/", "ref_sensor": true,
         "camera_model_name": "OPENCV_FISHEYE", "camera_params": [fx, fy, cx, cy, k1, ...]},
        {"image_prefix": "cam1/",
         "cam_from_rig_rotation": [qw, qx, qy, qz], "cam_from_rig_translation": [x, y, z], ...}]}]

The reference sensor defines the rig frame (identity cam_from_rig). ``camera_model_name`` /
``camera_params`` are optional; COLMAP's rig config holds no image size, so the import also
takes a cameras.txt (``CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]``) whose cameras, in increasing
CAMERA_ID, are the rig config's cameras in order (as ``feature_extractor
--ImageReader.single_camera_per_folder 1`` numbers the sorted folders). Where both give
parameters, the rig config's are used. COLMAP's pixels have the top-left pixel centre at
(0.5, 0.5): 0.5 is subtracted from cx, cy. A camera is named by the last folder of its prefix.
COLMAP's fisheye models (OPENCV_FISHEYE, RADIAL_FISHEYE, FOV, ...) take theta = atan(r / z),
rays in front of the camera only. Export writes both files (cameras.txt beside the JSON); the
rig frame becomes the first camera's.
"""
from __future__ import annotations

import json
from pathlib import Path

from mvba.config import short_repr
from mvba.errors import ConfigError
from mvba.geometry import Rigid3
from mvba.rig import Rig, RigCamera
from mvba.rig_io import projections as pj
from mvba.rig_io._common import (ImportOptions, RigConversion, convert_all, numbers,
                                 pair_indices, pose_from_quaternion)
from mvba.rig_io.export import export_camera

_NUM_PARAMS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5,
               "OPENCV": 8, "FULL_OPENCV": 12, "OPENCV_FISHEYE": 8, "SIMPLE_FISHEYE": 3,
               "FISHEYE": 4, "SIMPLE_RADIAL_FISHEYE": 4, "RADIAL_FISHEYE": 5, "FOV": 5,
               "EUCM": 6}
_CAMERA_KEYS = {"image_prefix", "ref_sensor", "cam_from_rig_rotation",
                "cam_from_rig_translation", "camera_model_name", "camera_params"}


def foreign_camera(model: str, width: int, height: int, params, label_src: str
                   ) -> pj.ForeignCamera:
    """The COLMAP camera `model` with `params` in COLMAP's pixel convention."""
    if not isinstance(model, str) or model not in _NUM_PARAMS:
        raise ConfigError(f"{label_src}: COLMAP model {short_repr(model)} is not read by mvba "
                          f"(it reads {', '.join(_NUM_PARAMS)})")
    p = numbers(params, _NUM_PARAMS[model], label_src, f"{model} params")
    if model.startswith("SIMPLE_") or model in ("RADIAL", "RADIAL_FISHEYE"):
        p = [p[0], p[0]] + p[1:]                  # one focal length -> fx = fy
    p[2] -= 0.5
    p[3] -= 0.5
    f, k = tuple(p[:4]), tuple(p[4:])
    label = f"colmap {model}"
    if model in ("SIMPLE_PINHOLE", "PINHOLE"):
        return pj.ForeignCamera(label, width, height, f, pj.perspective(*f), pj.PINHOLE_DOMAIN,
                                exact=("PINHOLE", f))
    if model in ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"):
        k = (k + (0.0,) * 8)[:8]
        proj = pj.perspective(*f, k)
        if not any(k[4:]):
            return pj.ForeignCamera(label, width, height, f, proj, pj.PINHOLE_DOMAIN,
                                    exact=("OPENCV", f + k[:4]))
        return pj.ForeignCamera(label, width, height, f, proj, pj.PINHOLE_DOMAIN,
                                fit_models=("OPENCV",))
    if model == "FOV":
        return pj.ForeignCamera(label, width, height, f, pj.fov_model(*f, k[0]),
                                pj.ATAN_DOMAIN, fit_models=("OPENCV_FISHEYE", "EUCM"))
    if model == "EUCM":
        from mvba.cameras import EUCM
        try:
            cam = EUCM(width, height, f + k)
        except ValueError as e:
            raise ConfigError(f"{label_src}: {e}") from None
        return pj.ForeignCamera(label, width, height, f, pj.mvba_projector(cam),
                                cam.model_angle_limit, exact=("EUCM", f + k))
    k = (k + (0.0,) * 4)[:4]
    return pj.ForeignCamera(label, width, height, f, pj.equidistant(*f, k, past_90=False),
                            pj.ATAN_DOMAIN, exact=("OPENCV_FISHEYE", f + k))


def read_cameras_txt(path: str | Path) -> list[tuple[int, str, int, int, list[float]]]:
    """cameras.txt lines as (id, model, width, height, params), by increasing id."""
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found; pass a COLMAP cameras.txt") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read ({e}); expected a COLMAP cameras.txt") from None
    out = []
    for i, line in enumerate(lines, 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        try:
            cid, w, h = int(tok[0]), int(tok[2]), int(tok[3])
            params = [float(t) for t in tok[4:]]
        except (ValueError, IndexError):
            raise ConfigError(f"{path}: line {i} is not 'CAMERA_ID MODEL WIDTH HEIGHT "
                              f"PARAMS[]': {short_repr(line)}") from None
        out.append((cid, tok[1], w, h, params))
    if not out:
        raise ConfigError(f"{path}: no camera lines; expected a COLMAP cameras.txt")
    return sorted(out)


def _name(prefix: str) -> str:
    parts = [p for p in prefix.replace("\\", "/").split("/") if p]
    return parts[-1] if parts else prefix


def _load_rig_config(path) -> list[dict]:
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found; pass a COLMAP rig_config.json") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path}: not a readable JSON file ({e}); expected a COLMAP rig "
                          "config") from None
    if not isinstance(data, list) or len(data) != 1 or not isinstance(data[0], dict) \
            or not isinstance(data[0].get("cameras"), list) or not data[0]["cameras"]:
        found = f"{len(data)} rigs" if isinstance(data, list) else type(data).__name__
        raise ConfigError(f"{path}: expected a list with one rig {{'cameras': [...]}}, found "
                          f"{found}; mvba reads one rig per file")
    cams = data[0]["cameras"]
    for i, c in enumerate(cams):
        if not isinstance(c, dict) or not isinstance(c.get("image_prefix"), str):
            raise ConfigError(f"{path}: 'cameras[{i}]' must be a mapping with an "
                              f"image_prefix, found {short_repr(c)}")
        unknown = set(c) - _CAMERA_KEYS
        if unknown:
            raise ConfigError(f"{path}: 'cameras[{i}]' has unknown key(s) "
                              f"{', '.join(sorted(unknown))} (known: "
                              f"{', '.join(sorted(_CAMERA_KEYS))})")
    return cams


def read(path: str | Path, cameras_txt: str | Path | None,
         options: ImportOptions = ImportOptions()) -> RigConversion:
    """Read a COLMAP rig config (+ cameras.txt) into an mvba rig (see the module docstring)."""
    source = str(path)
    cams = _load_rig_config(path)
    if cameras_txt is None:
        raise ConfigError(f"{source}: COLMAP's rig config has no image sizes; pass "
                          "--cameras cameras.txt (the cameras of the rig, in order)")
    lines = read_cameras_txt(cameras_txt)
    if len(lines) != len(cams):
        raise ConfigError(f"{cameras_txt}: {len(lines)} cameras, the rig config {source} has "
                          f"{len(cams)}; expected one camera per rig camera, in order")
    refs = [i for i, c in enumerate(cams) if c.get("ref_sensor") is True]
    if len(refs) != 1:
        raise ConfigError(f"{source}: {len(refs)} cameras have ref_sensor: true; COLMAP needs "
                          "exactly one reference sensor")
    names = [_name(c["image_prefix"]) for c in cams]
    if len(set(names)) != len(names):
        raise ConfigError(f"{source}: image prefixes give camera names {names}; they must "
                          "differ in their last folder")
    fcs, poses = [], []
    for i, (c, (cid, model, w, h, params)) in enumerate(zip(cams, lines)):
        if "camera_model_name" in c or "camera_params" in c:
            model, params = c.get("camera_model_name", model), c.get("camera_params", params)
        fcs.append((names[i], foreign_camera(model, w, h, params,
                                             f"{source} cameras[{i}] ({cameras_txt} {cid})")))
        poses.append(_pose(c, i == refs[0], source, f"cameras[{i}]"))
    converted, convs = convert_all(fcs, options)
    pairs = pair_indices(names, options.stereo_pairs or (), source)
    rig = Rig([RigCamera(n, c, p, options.pixel_sigma)
               for n, c, p in zip(names, converted, poses)], pairs)
    notes = [f"rig frame: COLMAP's reference sensor {names[refs[0]]}"]
    if options.stereo_pairs is None and len(names) > 1:
        notes.append("COLMAP's rig config names no stereo pairs: pass --stereo-pairs to set them")
    return RigConversion(rig, convs, notes)


def _pose(c: dict, is_ref: bool, source: str, key: str) -> Rigid3:
    has = [k in c for k in ("cam_from_rig_rotation", "cam_from_rig_translation")]
    if is_ref:
        if any(has):
            raise ConfigError(f"{source}: '{key}' is the reference sensor and must not give "
                              "cam_from_rig (it is the identity)")
        return Rigid3.identity()
    if not all(has):
        raise ConfigError(f"{source}: '{key}' has no cam_from_rig_rotation/translation; COLMAP "
                          "would estimate it from images, mvba needs the calibrated pose")
    q = numbers(c["cam_from_rig_rotation"], 4, source, f"{key}.cam_from_rig_rotation")
    t = numbers(c["cam_from_rig_translation"], 3, source, f"{key}.cam_from_rig_translation")
    return pose_from_quaternion(q, t, source, f"{key}.cam_from_rig_rotation")


# ----------------------------------------------------------------------------- export
def colmap_params(camera) -> list[float]:
    p = [float(v) for v in camera.params]
    p[2] += 0.5
    p[3] += 0.5
    return p


def write(rig: Rig, path: str | Path) -> tuple[str, str, RigConversion]:
    """(rig_config.json text, cameras.txt text, report) for `rig`; the rig frame becomes the
    first camera's (COLMAP's reference sensor). A DOUBLE_SPHERE camera (no COLMAP model) is
    fitted with OPENCV_FISHEYE."""
    ref_from_rig = rig.cameras[0].cam_from_rig
    entries, lines, convs = [], [], []
    for i, rc in enumerate(rig.cameras):
        cam = pj.in_models(rc.camera, rc.name, tuple(_NUM_PARAMS))
        model, params = cam.model_name, colmap_params(cam)
        entry = {"image_prefix": f"{rc.name}/"}
        if i == 0:
            entry["ref_sensor"] = True
        else:
            pose = rc.cam_from_rig @ ref_from_rig.inverse()
            entry["cam_from_rig_rotation"] = [float(v) for v in pose.rotation_wxyz]
            entry["cam_from_rig_translation"] = [float(v) for v in pose.translation]
        entry["camera_model_name"] = model
        entry["camera_params"] = params
        entries.append(entry)
        lines.append(f"{i + 1} {model} {rc.camera.width} {rc.camera.height} "
                     + " ".join(repr(v) for v in params))
        back = foreign_camera(model, rc.camera.width, rc.camera.height, params, str(path))
        convs.append(export_camera(rc, back, "COLMAP", exact=cam is rc.camera))
    cameras_txt = ("# Camera list with one line of data per camera:\n"
                   "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
                   f"# Number of cameras: {len(lines)}\n" + "\n".join(lines) + "\n")
    notes = [f"rig frame: moved to the reference sensor {rig.cameras[0].name} (COLMAP's rig "
             "frame is its reference camera)"]
    text = json.dumps([{"cameras": entries}], indent=2) + "\n"
    return text, cameras_txt, RigConversion(rig, convs, notes)
