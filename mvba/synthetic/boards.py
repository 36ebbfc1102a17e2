"""Calibration targets: target descriptions (configs/targets/*.yaml) and their board textures.

Target description (docs/formats.md §4)::

    type: chessboard            # or: charuco
    inner_corners: [9, 6]       # chessboard: corners per row, per column
    square_size: 0.08           # metres
    # charuco only: squares: [7, 5], marker_size: 0.06, dictionary: DICT_5X5_100,
    #               first_marker: 0 (marker ids first_marker.. : boards of a room use disjoint ids)

The board frame is the frame of OpenCV's object points (x right and y down along the printed
pattern, z into the board; the pattern faces the z < 0 side):

- chessboard: origin at the first inner corner, corner (i, j) at (i s, j s, 0), row-major with
  `inner_corners[0]` corners per row (`cv2.findChessboardCorners(img, (cols, rows))` order);
- charuco: `cv2.aruco.CharucoBoard` coordinates, origin at the outer top-left corner of the
  squares, corner id k at `board.getChessboardCorners()[k]`.

A white margin of `margin` squares surrounds the pattern (not part of the target description).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mvba.config import read_yaml
from mvba.errors import ConfigError

_TARGET_KEYS = {"chessboard": {"type", "inner_corners", "square_size"},
                "charuco": {"type", "squares", "square_size", "marker_size", "dictionary"}}
_OPTIONAL_KEYS = {"chessboard": set(), "charuco": {"first_marker"}}
_RENDER_KEYS = {"margin", "px_per_square"}


def load_target(path: str | Path) -> dict:
    """Read and validate a target description; `ConfigError` naming the file and key."""
    data = read_yaml(path)
    return validate_target(data, str(path))


def validate_target(data, source: str = "<target>") -> dict:
    """Check a target description dict (also accepts `margin`, `px_per_square`)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: a target description must be a mapping with 'type'")
    if "target_type" in data:
        return _validate_aprilgrid(data, source)
    kind = data.get("type")
    if kind not in _TARGET_KEYS:
        raise ConfigError(f"{source}: 'type' must be 'chessboard' or 'charuco', found {kind!r}")
    known = _TARGET_KEYS[kind] | _OPTIONAL_KEYS[kind] | _RENDER_KEYS
    for k in data:
        if k not in known:
            raise ConfigError(f"{source}: unknown key '{k}' for a {kind} target "
                              f"(known keys: {', '.join(sorted(known))})")
    for k in _TARGET_KEYS[kind]:
        if k not in data:
            raise ConfigError(f"{source}: '{k}' is missing")
    out = dict(data)
    pair_key = "inner_corners" if kind == "chessboard" else "squares"
    pair = data[pair_key]
    if (not isinstance(pair, (list, tuple)) or len(pair) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 2 for v in pair)):
        raise ConfigError(f"{source}: '{pair_key}' must be two integers >= 2, found {pair!r}")
    out[pair_key] = [int(pair[0]), int(pair[1])]
    for k in ("square_size", "marker_size"):
        if k in _TARGET_KEYS[kind]:
            v = data[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                raise ConfigError(f"{source}: '{k}' must be a positive number (metres), "
                                  f"found {v!r}")
            out[k] = float(v)
    if kind == "charuco":
        if out["marker_size"] >= out["square_size"]:
            raise ConfigError(f"{source}: 'marker_size' must be smaller than 'square_size'")
        if not hasattr(cv2.aruco, str(data["dictionary"])):
            raise ConfigError(f"{source}: unknown ArUco dictionary {data['dictionary']!r} "
                              "(e.g. DICT_5X5_100)")
        first = data.get("first_marker", 0)
        if isinstance(first, bool) or not isinstance(first, int) or first < 0:
            raise ConfigError(f"{source}: 'first_marker' must be an integer >= 0, "
                              f"found {first!r}")
        out["first_marker"] = int(first)
    out.setdefault("margin", 1)
    out.setdefault("px_per_square", 128)
    m, p = out["margin"], out["px_per_square"]
    if isinstance(m, bool) or not isinstance(m, int) or m < 0:
        raise ConfigError(f"{source}: 'margin' must be an integer >= 0 (squares), found {m!r}")
    if isinstance(p, bool) or not isinstance(p, int) or p < 16 or p & (p - 1):
        raise ConfigError(f"{source}: 'px_per_square' must be a power of two >= 16, found {p!r}")
    return out


def _validate_aprilgrid(data: dict, source: str) -> dict:
    """Kalibr's AprilGrid description (checked by `mvba.calibration.target`) plus `margin`
    (white border, in tags; default 1) and `px_per_square` (texels per tag, default 160): a
    multiple of 10 (a tag36h11 with a 2-bit border is 10 cells wide) with tagSpacing x
    px_per_square a whole number of texels (the gaps are drawn exactly)."""
    from mvba.calibration.target import target_from_dict

    target_from_dict(data, source)
    out = dict(data)
    out.setdefault("margin", 1)
    out.setdefault("px_per_square", 160)
    m, p = out["margin"], out["px_per_square"]
    if isinstance(m, bool) or not isinstance(m, int) or m < 0:
        raise ConfigError(f"{source}: 'margin' must be an integer >= 0 (tags), found {m!r}")
    if isinstance(p, bool) or not isinstance(p, int) or p < 20 or p % 10 or \
            abs(out["tagSpacing"] * p - round(out["tagSpacing"] * p)) > 1e-9:
        raise ConfigError(f"{source}: 'px_per_square' (texels per tag) must be a multiple of 10 "
                          f"with tagSpacing x px_per_square whole, found {p!r}")
    return out


def _aprilgrid_texture(spec: dict) -> tuple[np.ndarray, int]:
    """(texture, texels from the texture's edge to the board origin) of an AprilGrid: tags
    with a 2-bit border, a black square of the gap's size at every tag corner."""
    cols, rows, P = spec["tagCols"], spec["tagRows"], spec["px_per_square"]
    g = int(round(spec["tagSpacing"] * P))
    pitch = P + g
    off = g + spec["margin"] * P
    img = np.full((rows * pitch - g + 2 * off, cols * pitch - g + 2 * off), 255, np.uint8)
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    first = int(spec.get("codeOffset", 0))
    for k in range(cols * rows):
        x0, y0 = off + (k % cols) * pitch, off + (rows - 1 - k // cols) * pitch
        img[y0:y0 + P, x0:x0 + P] = cv2.aruco.generateImageMarker(d, first + k, P, borderBits=2)
    for j in range(rows + 1):
        for i in range(cols + 1):
            x0, y0 = off + i * pitch - g, off + j * pitch - g
            img[y0:y0 + g, x0:x0 + g] = 0
    return img, off


def charuco_board(spec: dict) -> "cv2.aruco.CharucoBoard":
    """The OpenCV CharucoBoard of a charuco target description (marker ids from
    `first_marker`, default 0)."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec["dictionary"]))
    sx, sy = spec["squares"]
    first = int(spec.get("first_marker", 0))
    ids = np.arange(first, first + (sx * sy) // 2, dtype=np.int32)
    return cv2.aruco.CharucoBoard((sx, sy), spec["square_size"], spec["marker_size"], d, ids)


def make_board(spec: dict):
    """A `World.Board` (texture, extent, corner object points) for a target description."""
    from mvba.synthetic.world import Board

    spec = validate_target(spec)
    if "target_type" in spec:
        from mvba.calibration.target import target_from_dict

        tg = target_from_dict({k: v for k, v in spec.items() if k not in _RENDER_KEYS})
        img, off = _aprilgrid_texture(spec)
        texel = tg.square_size / spec["px_per_square"]
        img = (20 + img.astype(np.float32) * (215.0 / 255.0)).round().astype(np.uint8)
        corners = tg.object_points()
        return Board(spec=spec, x0=-off * texel, y0=-off * texel, width=img.shape[1] * texel,
                     height=img.shape[0] * texel, texel=texel, image=img, corners=corners,
                     corner_ids=np.arange(len(corners)))
    s = spec["square_size"]
    m = spec["margin"]
    P = spec["px_per_square"]
    if spec["type"] == "chessboard":
        cols, rows = spec["inner_corners"]
        nx, ny = cols + 1 + 2 * m, rows + 1 + 2 * m
        img = np.full((ny * P, nx * P), 255, np.uint8)
        for b in range(rows + 1):
            for a in range(cols + 1):
                if (a + b) % 2 == 0:
                    y0, x0 = (b + m) * P, (a + m) * P
                    img[y0:y0 + P, x0:x0 + P] = 0
        jj, ii = np.mgrid[0:rows, 0:cols]
        corners = np.stack([ii.ravel() * s, jj.ravel() * s, np.zeros(ii.size)], axis=1)
        ids = np.arange(len(corners))
        x0 = y0 = -(m + 1) * s
    else:
        board = charuco_board(spec)
        sx, sy = spec["squares"]
        nx, ny = sx + 2 * m, sy + 2 * m
        img = board.generateImage((nx * P, ny * P), marginSize=m * P, borderBits=1)
        corners = np.asarray(board.getChessboardCorners(), np.float64).reshape(-1, 3)
        ids = np.arange(len(corners))
        x0 = y0 = -m * s
    # keep black at 20 and white at 235 (printed paper is not ideal; no clipping with noise)
    img = (20 + img.astype(np.float32) * (215.0 / 255.0)).round().astype(np.uint8)
    return Board(spec=spec, x0=float(x0), y0=float(y0), width=nx * s, height=ny * s,
                 texel=s / P, image=img, corners=corners, corner_ids=ids)
