"""ROS camera_info YAML (camera_calibration_parsers; sensor_msgs/CameraInfo), one file per camera.

::

    image_width: 752
    image_height: 480
    camera_name: cam0
    camera_matrix: {rows: 3, cols: 3, data: [fx, 0, cx, 0, fy, cy, 0, 0, 1]}
    distortion_model: plumb_bob     # plumb_bob [k1 k2 p1 p2 k3] | rational_polynomial [k1 k2 p1
                                    # p2 k3 k4 k5 k6] | equidistant [k1 k2 k3 k4] (cv2.fisheye)
    distortion_coefficients: {rows: 1, cols: 5, data: [...]}
    rectification_matrix: {rows: 3, cols: 3, data: [...]}     # R: rect_from_cam
    projection_matrix: {rows: 3, cols: 4, data: [fx', 0, cx', Tx, 0, fy', cy', Ty, 0, 0, 1, 0]}

Pixels: OpenCV's convention (mvba's). camera_info holds extrinsics only for a rectified stereo
pair: right_from_left = R_right^T [R_left | (Tx / fx', Ty / fy', 0)] (Tx = -fx' * baseline).
An import therefore reads one camera or a pair (left first; the rig frame is the left camera's);
an export writes one camera (R = I, P = [K | 0]) or a pair with its rectification (computed
here: rectified x axis along the baseline). ROS's models are pinhole-based: rays in front of the
camera (z > 0) only, noted on export for lenses past 90 degrees.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from mvba.config import read_yaml, short_repr
from mvba.errors import ConfigError
from mvba.geometry import Rigid3
from mvba.rig import Rig, RigCamera
from mvba.rig_io import projections as pj
from mvba.rig_io._common import ImportOptions, RigConversion, convert_all, mapping, numbers
from mvba.rig_io.export import export_camera

_DISTORTION = {"plumb_bob": (4, 5), "rational_polynomial": (8,), "equidistant": (4,)}


def _matrix(data: dict, key: str, shape, source: str) -> np.ndarray:
    m = mapping(data.get(key), source, key, ("data",))
    vals = numbers(m["data"], shape[0] * shape[1], source, f"{key}.data")
    return np.array(vals).reshape(shape)


def foreign_camera(data: dict, source: str) -> pj.ForeignCamera:
    """The camera of one camera_info mapping."""
    mapping(data, source, "", ("image_width", "image_height", "camera_matrix",
                               "distortion_model", "distortion_coefficients"))
    w, h = data["image_width"], data["image_height"]
    for k, v in (("image_width", w), ("image_height", h)):
        if isinstance(v, bool) or not isinstance(v, int) or not 0 < v <= 100_000:
            raise ConfigError(f"{source}: '{k}' must be a positive integer, found "
                              f"{short_repr(v)}")
    K = _matrix(data, "camera_matrix", (3, 3), source)
    if abs(K[0, 1]) > 1e-9 or not np.allclose(K[2], [0, 0, 1]) or abs(K[1, 0]) > 1e-9:
        raise ConfigError(f"{source}: 'camera_matrix' must be [fx, 0, cx, 0, fy, cy, 0, 0, 1] "
                          f"(no skew), found {K.ravel().tolist()}")
    model = data["distortion_model"]
    if not isinstance(model, str) or model not in _DISTORTION:
        raise ConfigError(f"{source}: 'distortion_model' is {short_repr(model)}; mvba reads "
                          f"{', '.join(_DISTORTION)}")
    d = mapping(data["distortion_coefficients"], source, "distortion_coefficients", ("data",))
    k = numbers(d["data"], None, source, "distortion_coefficients.data")
    if len(k) not in _DISTORTION[model]:
        raise ConfigError(f"{source}: {model} takes {' or '.join(map(str, _DISTORTION[model]))} "
                          f"distortion coefficients, found {len(k)}")
    f = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    label = f"ros {model}"
    if model == "equidistant":
        return pj.ForeignCamera(label, w, h, f, pj.equidistant(*f, tuple(k), past_90=False),
                                pj.ATAN_DOMAIN, exact=("OPENCV_FISHEYE", f + tuple(k)))
    k = tuple(k) + (0.0,) * (8 - len(k))
    proj = pj.perspective(*f, k)
    if not any(k[4:]):
        return pj.ForeignCamera(label, w, h, f, proj, pj.PINHOLE_DOMAIN,
                                exact=("OPENCV", f + k[:4]))
    return pj.ForeignCamera(label, w, h, f, proj, pj.PINHOLE_DOMAIN, fit_models=("OPENCV",))


def _rectification(data: dict, source: str) -> tuple[np.ndarray, np.ndarray]:
    R = _matrix(data, "rectification_matrix", (3, 3), source) \
        if "rectification_matrix" in data else np.eye(3)
    P = _matrix(data, "projection_matrix", (3, 4), source) \
        if "projection_matrix" in data else np.zeros((3, 4))
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-5 or np.linalg.det(R) <= 0:
        raise ConfigError(f"{source}: 'rectification_matrix' is not a rotation")
    return R, P


def read(paths: list[str | Path], options: ImportOptions = ImportOptions()) -> RigConversion:
    """Read one camera_info YAML (mono) or two (a stereo pair, left first)."""
    if not 1 <= len(paths) <= 2:
        raise ConfigError(f"ros: {len(paths)} camera_info files given; camera_info holds "
                          "extrinsics only for a stereo pair: pass one file or two (left, "
                          "right), or use kalibr/basalt for a larger rig")
    datas = [mapping(read_yaml(p), str(p), "") for p in paths]
    names = []
    for i, (_p, d) in enumerate(zip(paths, datas)):
        n = d.get("camera_name")
        names.append(n if isinstance(n, str) and n and n.isprintable() else f"cam{i}")
    if len(set(names)) != len(names):
        names = [f"cam{i}" for i in range(len(paths))]
    fcs = [(n, foreign_camera(d, str(p))) for n, d, p in zip(names, datas, paths)]
    cams, convs = convert_all(fcs, options)
    poses, notes = [Rigid3.identity()], [f"rig frame: {names[0]} (camera_info's left camera)"]
    pairs = []
    if len(paths) == 2:
        poses.append(_right_from_left(datas, [str(p) for p in paths]))
        pairs = [(0, 1)]
    rig = Rig([RigCamera(n, c, p, options.pixel_sigma) for n, c, p in zip(names, cams, poses)],
              pairs)
    return RigConversion(rig, convs, notes)


def _right_from_left(datas, sources) -> Rigid3:
    R1, P1 = _rectification(datas[0], sources[0])
    R2, P2 = _rectification(datas[1], sources[1])
    if P2[0, 0] <= 0 or P2[1, 1] <= 0:
        raise ConfigError(f"{sources[1]}: 'projection_matrix' has no positive focal length; "
                          "a stereo pair needs the right camera's P (with Tx = -fx' baseline)")
    t = np.array([P2[0, 3] / P2[0, 0], P2[1, 3] / P2[1, 1], 0.0])
    if np.linalg.norm(t) == 0 and np.allclose(R1, R2):
        raise ConfigError(f"{sources[1]}: the pair has no baseline (Tx = Ty = 0, same "
                          "rectification): camera_info gives no extrinsics; use a stereo "
                          "calibration (camera_calibration --approximate) or kalibr")
    return Rigid3.from_matrix(np.hstack([R2.T @ R1, (R2.T @ t)[:, None]]), atol=1e-5)


# ----------------------------------------------------------------------------- export
def _info(rc: RigCamera, camera, R: np.ndarray, P: np.ndarray) -> dict:
    p = [float(v) for v in camera.params]
    fx, fy, cx, cy = p[:4]
    if camera.model_name == "OPENCV_FISHEYE":
        model, d = "equidistant", p[4:8]
    elif camera.model_name == "OPENCV":
        model, d = "plumb_bob", p[4:8] + [0.0]
    else:
        model, d = "plumb_bob", [0.0] * 5
    return {"image_width": int(camera.width), "image_height": int(camera.height),
            "camera_name": rc.name,
            "camera_matrix": {"rows": 3, "cols": 3, "data": [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0,
                                                             1.0]},
            "distortion_model": model,
            "distortion_coefficients": {"rows": 1, "cols": len(d), "data": d},
            "rectification_matrix": {"rows": 3, "cols": 3,
                                     "data": [float(v) for v in R.ravel()]},
            "projection_matrix": {"rows": 3, "cols": 4, "data": [float(v) for v in P.ravel()]}}


def _pair_rectification(left: RigCamera, right: RigCamera):
    """(R_left, R_right, baseline m): rectified x axis along the baseline."""
    rl = right.cam_from_rig @ left.cam_from_rig.inverse()           # right_from_left
    centre = -rl.rotation_matrix.T @ rl.translation                 # right centre, left frame
    baseline = float(np.linalg.norm(centre))
    e1 = centre / baseline
    e2 = np.cross([0.0, 0.0, 1.0], e1)
    if np.linalg.norm(e2) < 1e-6:                                    # cameras along the axis
        e2 = np.cross(e1, [1.0, 0.0, 0.0])
    e2 /= np.linalg.norm(e2)
    R1 = np.stack([e1, e2, np.cross(e1, e2)])
    return R1, R1 @ rl.rotation_matrix.T, baseline


def write(rig: Rig, folder: str | Path) -> tuple[dict[str, str], RigConversion]:
    """{file name: camera_info text} for a rig of one camera or a stereo pair, and the report.
    Cameras whose model ROS lacks (EUCM, DOUBLE_SPHERE) are fitted with equidistant
    (Kannala-Brandt)."""
    if len(rig) > 2:
        raise ConfigError(f"ros: the rig has {len(rig)} cameras; camera_info holds one camera "
                          "or a stereo pair: pass --cameras A,B (or export kalibr/basalt)")
    cams, convs = [], []
    for rc in rig.cameras:
        cams.append(pj.in_models(rc.camera, rc.name, ("OPENCV_FISHEYE", "OPENCV", "PINHOLE")))
    Rs = [np.eye(3)] * len(rig)
    Ts = [0.0] * len(rig)
    if len(rig) == 2:
        R1, R2, b = _pair_rectification(*rig.cameras)
        Rs, Ts = [R1, R2], [0.0, -b]
    files = {}
    fp = np.mean([[c.params[0], c.params[1]] for c in cams], axis=0)
    for i, (rc, cam) in enumerate(zip(rig.cameras, cams)):
        P = np.array([[fp[0], 0, cam.params[2], fp[0] * Ts[i]], [0, fp[1], cam.params[3], 0],
                      [0, 0, 1, 0]]) if len(rig) == 2 else \
            np.array([[cam.params[0], 0, cam.params[2], 0], [0, cam.params[1], cam.params[3], 0],
                      [0, 0, 1, 0]])
        info = _info(rc, cam, Rs[i], P)
        back = foreign_camera(info, str(folder))
        convs.append(export_camera(rc, back, "ROS", exact=cam is rc.camera))
        files[f"{rc.name}.yaml"] = yaml.safe_dump(info, sort_keys=False,
                                                  default_flow_style=None, width=100)
    notes = [f"rig frame: {rig.cameras[0].name} (camera_info's left camera)"]
    return files, RigConversion(rig, convs, notes)
