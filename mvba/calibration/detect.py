"""Calibration image sets and board-corner detection (OpenCV), with sub-pixel refinement.

Folder layout read by `list_images`::

    IMAGES_DIR/cam0/000000.png ...   one folder per camera; the same file stem in two folders
    IMAGES_DIR/cam1/000000.png ...   means the same instant (the board did not move in between)

A folder holding images directly (no camera sub-folders) is a one-camera set named ``cam0``.

Chessboards are found with `cv2.findChessboardCorners` (+ `cornerSubPix`) and, where that fails,
`cv2.findChessboardCornersSB` (exhaustive); ChArUco boards with `cv2.aruco.CharucoDetector`. The
`cornerSubPix` window shrinks with the local corner spacing, so the small, strongly distorted
squares near a fisheye's image circle are refined without pulling in neighbouring corners.

Chessboard labels are made unique from the image alone: the corner grid is relabelled so that it
has positive orientation in the image (the printed side is seen, board +z points away from the
camera) and so that the square diagonally outside corner 0 is dark. Two cameras looking at the
same board at the same instant thus label its corners the same (needs nx + ny odd).
"""
from __future__ import annotations

import logging
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mvba.calibration.aprilgrid import refine_tag_saddles, refine_whole_tags
from mvba.calibration.target import Target
from mvba.errors import InputError

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


@dataclass
class ImageSet:
    """The calibration images: `paths[c][f]` is camera c's image of frame f, or None."""
    root: Path
    camera_names: list[str]
    frame_names: list[str]
    paths: list[list[Path | None]]

    @property
    def num_images(self) -> int:
        return sum(p is not None for row in self.paths for p in row)


@dataclass
class Detections:
    """Detected board corners of a calibration set, as flat arrays over all corners."""
    camera_names: list[str]
    frame_names: list[str]
    image_sizes: list[tuple[int, int]]        # (width, height) per camera
    camera: np.ndarray                        # (N,) camera index of each corner
    frame: np.ndarray                         # (N,) frame index
    corner_id: np.ndarray                     # (N,) board corner id (Target.object_points row)
    pixel: np.ndarray                         # (N, 2) mvba pixel convention
    images: np.ndarray                        # (C, F) bool: camera c has an image of frame f
    found: np.ndarray                         # (C, F) bool: board detected there
    status: dict[tuple[int, int], str] = field(default_factory=dict)  # why not found

    @property
    def num_cameras(self) -> int:
        return len(self.camera_names)

    def select(self, mask: np.ndarray) -> "Detections":
        """A copy keeping only corners where `mask` (N,) is True."""
        found = np.zeros_like(self.found)
        found[self.camera[mask], self.frame[mask]] = True
        return Detections(self.camera_names, self.frame_names, self.image_sizes,
                          self.camera[mask], self.frame[mask], self.corner_id[mask],
                          self.pixel[mask], self.images, found, dict(self.status))


def _image_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir()
                  if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
                  and not p.name.startswith("."))


def _natural_key(name: str):
    import re

    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", name)]


def _camera_folders(root: Path, cameras: list[str] | None) -> list[tuple[str, list[Path]]]:
    """(name, image files) of the camera folders: `cameras` in that order, else every
    sub-folder holding images. An empty sub-folder, or a named camera without a folder of
    images, is an `InputError` (a camera is never dropped silently)."""
    if cameras:
        out = []
        for name in cameras:
            d = root / name
            files = _image_files(d) if d.is_dir() else []
            if not files:
                raise InputError(f"{d}: expected the images of camera {name} (it is listed in "
                                 "cameras), found " + ("no images" if d.is_dir() else
                                                       "no such folder")
                                 + "; fix the list or add the images")
            out.append((name, files))
        return out
    subdirs = sorted((d for d in root.iterdir() if d.is_dir() and not d.name.startswith(".")),
                     key=lambda d: _natural_key(d.name))
    found = [(d.name, f) for d in subdirs if (f := _image_files(d))]
    for d in subdirs if found else []:      # none with images: the caller says so
        if not any(not p.name.startswith(".") for p in d.iterdir()):
            raise InputError(f"{d}: empty folder among the camera folders of {root}; add the "
                             "camera's images, remove the folder, or list the cameras to "
                             "calibrate (--cameras cam0,cam1,...)")
    return found


def list_images(images_dir: str | Path, cameras: list[str] | None = None) -> ImageSet:
    """Find the camera folders and frames of a calibration set (`cameras`: those folders in
    that order; default every sub-folder with images); `InputError` if there are none."""
    root = Path(images_dir)
    if not root.is_dir():
        raise InputError(f"{root}: calibration image folder not found; expected IMAGES_DIR/cam0/"
                         "*.png, IMAGES_DIR/cam1/*.png, ... (one folder per camera)")
    per_camera = _camera_folders(root, cameras)
    if not per_camera:
        direct = _image_files(root)
        if not direct:
            raise InputError(f"{root}: no images found (looked for {', '.join(IMAGE_SUFFIXES)} in "
                             "camera sub-folders and in the folder itself); expected "
                             "IMAGES_DIR/cam0/*.png, IMAGES_DIR/cam1/*.png, ...")
        per_camera = [("cam0", direct)]
    frames = sorted({p.stem for _, files in per_camera for p in files}, key=_natural_key)
    index = {f: i for i, f in enumerate(frames)}
    paths: list[list[Path | None]] = []
    for name, files in per_camera:
        row: list[Path | None] = [None] * len(frames)
        for p in files:
            if row[index[p.stem]] is not None:
                raise InputError(f"{root / name}: two images for frame '{p.stem}' "
                                 f"({row[index[p.stem]].name}, {p.name}); keep one per frame")
            row[index[p.stem]] = p
        paths.append(row)
    return ImageSet(root, [n for n, _ in per_camera], frames, paths)


# ---------------------------------------------------------------------------- one image
def read_gray(path: Path) -> np.ndarray:
    """8-bit grayscale image; `InputError` if unreadable."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{path}: cannot read image (corrupt or unsupported format)")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return img


def _nearest_distance(px: np.ndarray) -> np.ndarray:
    d2 = np.sum((px[:, None, :] - px[None, :, :]) ** 2, axis=-1)
    np.fill_diagonal(d2, np.inf)
    return np.sqrt(d2.min(axis=1))


def _subpix_by_window(gray: np.ndarray, px: np.ndarray, half: np.ndarray) -> np.ndarray:
    """cv2.cornerSubPix of corners px (N, 2) with per-corner half windows `half` (N,) px, one
    call per window size; (N, 2) float32."""
    import cv2

    out = px.astype(np.float32).copy()
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
    for w in np.unique(half):
        sel = half == w
        pts = out[sel].reshape(-1, 1, 2).copy()
        cv2.cornerSubPix(gray, pts, (int(w), int(w)), (-1, -1), crit)
        out[sel] = pts.reshape(-1, 2)
    return out

def refine_corners(gray: np.ndarray, px: np.ndarray, max_half_window: int,
                   spacing_factor: float = 0.3, max_move: float = 1.0) -> np.ndarray:
    """`cv2.cornerSubPix` with a half window of min(max_half_window, spacing_factor x
    nearest-corner distance) per corner (at least 2 px), so that no window reaches a
    neighbouring corner (or, on ChArUco boards, the marker inside a square). A corner that the
    refinement moves by more than max_move x its half window keeps its input position."""

    if max_half_window <= 0 or len(px) < 2:
        return px
    half = np.clip(np.floor(spacing_factor * _nearest_distance(px)), 2,
                   max_half_window).astype(int)
    out = _subpix_by_window(gray, px, half)
    # cornerSubPix can run off to another corner in a blurred or clipped region: keep the
    # original estimate where the refinement moved a corner by more than its window.
    moved = np.linalg.norm(out - px, axis=1)
    back = moved > max_move * half
    out[back] = px[back]
    return out.astype(np.float64)


def _sample(gray: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Mean intensity of 3x3 patches around pts (N, 2)."""
    import cv2

    vals = [float(cv2.getRectSubPix(gray, (3, 3), (float(x), float(y))).mean()) for x, y in pts]
    return np.asarray(vals)


# A chessboard's inner corners are ideal X-junctions of full contrast: the strongest saddles of
# the image. The saddle strength s = Ixy^2 - Ixx Iyy of the image smoothed with sigma = 1 px
# (3x3 Sobel second derivatives), divided by the squared contrast of the image (2-98 %
# percentiles), is >= 0.22 at the 0.75 nx ny-th strongest saddle peak of every virtual view in
# which the classic finder found the board (rendered uav4 set, 1800 virtual views), and below
# 0.07 in 72 % of those where it found none. Virtual views below BOARD_SADDLE_MIN are not
# searched (the finder costs ~30 ms where it fails, the test ~2 ms). Not used on the fisheye
# images themselves: on the real CamOdoCal images a board the finder finds has only 37 saddles
# above 0.1 (41 needed), and the rendered images without a board reach 0.07-0.1.
BOARD_SADDLE_MIN = 0.07


def board_saddle_count(gray: np.ndarray, level: float) -> int:
    """Number of saddles of `gray` (H, W) uint8 stronger than `level` x the squared 2-98 %
    intensity range: local maxima (5x5) of Ixy^2 - Ixx Iyy of the image smoothed with
    sigma = 1 px (3x3 Sobel second derivatives)."""
    import cv2

    lo, hi = np.percentile(gray[::4, ::4], [2, 98])
    g = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), 1.0)
    xx = cv2.Sobel(g, cv2.CV_32F, 2, 0, ksize=3)
    yy = cv2.Sobel(g, cv2.CV_32F, 0, 2, ksize=3)
    xy = cv2.Sobel(g, cv2.CV_32F, 1, 1, ksize=3)
    s = cv2.subtract(cv2.multiply(xy, xy), cv2.multiply(xx, yy))
    peak = cv2.compare(s, cv2.dilate(s, np.ones((5, 5), np.uint8)), cv2.CMP_GE)
    strong = cv2.compare(s, level * max(float(hi) - float(lo), 1.0) ** 2, cv2.CMP_GE)
    return int(cv2.countNonZero(cv2.bitwise_and(peak, strong)))


def board_likely(gray: np.ndarray, target: Target) -> bool:
    """False where the image cannot hold a whole chessboard: fewer than 0.75 nx ny saddles
    of strength BOARD_SADDLE_MIN."""
    nx, ny = target.inner_corners
    return board_saddle_count(gray, BOARD_SADDLE_MIN) >= math.ceil(0.75 * nx * ny)


def canonical_chessboard(gray: np.ndarray, corners: np.ndarray, nx: int, ny: int) -> np.ndarray:
    """Relabel a detected (ny*nx, 2) corner grid (OpenCV row-major order) canonically.

    1. Orientation: the grid must turn positively in the image (x right, y down), i.e. the
       printed side is seen; else rows are reversed (a mirrored labelling).
    2. Colour: the squares of even parity (a + b) are dark, so the square diagonally outside
       corner 0 is dark; else the grid is turned by 180 degrees (changes parity iff nx + ny odd).
    """
    g = corners.reshape(ny, nx, 2)
    dx = g[:, 1:] - g[:, :-1]
    dy = g[1:, :] - g[:-1, :]
    cross = dx[:-1, :, 0] * dy[:, :-1, 1] - dx[:-1, :, 1] * dy[:, :-1, 0]
    if np.median(cross) < 0:
        g = g[::-1]
    if (nx + ny) % 2 == 1:
        # interior square (a, b), a in 1..nx-1, b in 1..ny-1: corners (a-1..a, b-1..b)
        centres = 0.25 * (g[:-1, :-1] + g[:-1, 1:] + g[1:, :-1] + g[1:, 1:])   # (ny-1, nx-1)
        bb, aa = np.mgrid[1:ny, 1:nx]
        vals = _sample(gray, centres.reshape(-1, 2))
        even = ((aa + bb) % 2 == 0).ravel()
        if vals[even].mean() > vals[~even].mean():
            g = g[::-1, ::-1]
    return np.ascontiguousarray(g.reshape(-1, 2))


def detect_chessboard(gray: np.ndarray, target: Target, subpix: int, fallback: str = "sb",
                      classic: bool = True, roi: tuple[int, int, int, int] | None = None
                      ) -> tuple[np.ndarray, np.ndarray, str]:
    """(ids (K,), pixels (K, 2), how) of a chessboard; K = 0 if not found.

    `cv2.findChessboardCorners` (adaptive threshold; fast, also where it fails), then where it
    fails (or with classic=False) `fallback`: "sb" (`findChessboardCornersSB`), "sb_exhaustive"
    (slower, finds more strongly distorted boards) or "none"; SB runs on `roi` (x0, y0, x1, y1)
    when given. Corners of both are refined by `refine_corners`: SB's own sub-pixel estimate is
    biased radially on strongly distorted fisheye boards (measured: ~0.1% of the focal length
    on rendered sets, against 0.02% after cornerSubPix).
    """
    import cv2

    nx, ny = target.inner_corners
    found, how, px = False, "board not found", None
    if classic:
        found, c = cv2.findChessboardCorners(
            gray, (nx, ny), flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if found:
            how = "classic"
            px = c.reshape(-1, 2).astype(np.float64)
    if not found and fallback != "none":
        flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY
        if fallback == "sb_exhaustive":
            flags |= cv2.CALIB_CB_EXHAUSTIVE
        x0, y0 = 0, 0
        sub = gray
        if roi is not None:
            x0, y0, x1, y1 = roi
            sub = np.ascontiguousarray(gray[y0:y1, x0:x1])
        found, c = cv2.findChessboardCornersSB(sub, (nx, ny), flags=flags)
        if found:
            how = fallback
            px = c.reshape(-1, 2).astype(np.float64) + [x0, y0]
    if not found:
        return np.zeros(0, int), np.zeros((0, 2)), "board not found"
    px = refine_corners(gray, px, subpix)
    px = canonical_chessboard(gray, px, nx, ny)
    return np.arange(nx * ny), px, how


# cornerSubPix half window of ChArUco corners, x the distance to the nearest corner. A wider
# window reaches the markers inside the white squares, which lie at different pixel distances
# on the two sides of a corner in a fisheye image and pull it outwards. Measured against the
# exact corners of the rendered sets (stereo2 60 frames / uav4 100 frames, detected corners):
# median error 0.058 / 0.060 px and mean radial error +0.005..+0.043 px (0-90 deg off-axis)
# with 0.15, against 0.090 / 0.094 px and +0.013..+0.106 px with 0.3 and 0.072 / 0.081 px,
# +0.012..+0.064 px with OpenCV's own refinement (docs/calibration.md).
CHARUCO_SPACING_FACTOR = 0.15

# On small, obliquely seen squares the white gap between a ChArUco corner and the markers is
# 1-2 px and cornerSubPix can slide onto a marker edge (0.4-0.8 px off) from a detector estimate
# that was within 0.2 px. A ChArUco corner moved by more than this fraction of its half window
# keeps the detector's estimate: on the rendered stereo2 set (60 frames, 10x7 board) the 95th
# percentile error falls from 0.475 to 0.345 px, the median stays 0.094 px (docs/calibration.md).
CHARUCO_MAX_MOVE = 0.2

# The ArUco detector runs on the image enlarged by this factor (bicubic): markers of 6-10 px
# (1-2 px per bit) are decoded there but not in the original. Measured on a rendered stereo2
# set (60 frames, 10x7 board, docs/calibration.md): 116 views / 4609 corners against 80 / 2959,
# none of them mislabelled; the corners are refined in the original image either way.
CHARUCO_UPSCALE = 2


def detect_charuco(gray: np.ndarray, target: Target, subpix: int,
                   upscale: int = CHARUCO_UPSCALE) -> tuple[np.ndarray, np.ndarray, str]:
    """(ids (K,), pixels (K, 2), how) of the ChArUco corners found (the detector on the image
    enlarged `upscale` times, corners refined in `gray`)."""
    import cv2

    if hasattr(target, "targets"):                   # a BoardSet (calibration room)
        return _detect_charuco_set(gray, target, subpix, upscale)
    params, cparams = _charuco_parameters()
    det = cv2.aruco.CharucoDetector(target.charuco_board(), cparams, params)
    big = _enlarged(gray, upscale)
    cc, ci, _, mi = det.detectBoard(big)
    if ci is None or len(ci) == 0:
        n = 0 if mi is None else len(mi)
        return np.zeros(0, int), np.zeros((0, 2)), f"board not found ({n} markers)"
    ids = ci.ravel().astype(int)
    # pixel centres: x_big = upscale * (x + 0.5) - 0.5
    px = (cc.reshape(-1, 2).astype(np.float64) + 0.5) / max(upscale, 1) - 0.5
    px = _refine_charuco(gray, ids, px, target, subpix)
    order = np.argsort(ids)
    return ids[order], px[order], "charuco"


# cornerSubPix half window of AprilGrid tag corners, x the tag's edge in pixels: the window
# stays inside the tag's 2-bit border (0.2 of its edge) and the gap's black square (0.3),
# where the corner is a saddle; wider windows reach the code bits (measured on a rendered
# stereo2 set: 0.05 px median error at 0.18 x 17 px, 3 px off at 0.3 x).
APRILGRID_WINDOW_FACTOR = 0.18
APRILGRID_UPSCALE = 3


def _aprilgrid_parameters():
    import cv2

    params = cv2.aruco.DetectorParameters()
    params.markerBorderBits = 2                      # Kalibr's tags: 2-bit black border
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE   # refined as saddles below
    return params


def detect_aprilgrid(gray: np.ndarray, target: Target, subpix: int,
                     upscale: int = APRILGRID_UPSCALE) -> tuple[np.ndarray, np.ndarray, str]:
    """(ids (K,), pixels (K, 2), how) of the AprilGrid tag corners found: tag36h11 markers
    (OpenCV's detector on the image enlarged `upscale` times), corner id 4 (tag - first) + m,
    refined in `gray` as saddles of the tag and the gap square that leave out the tag's
    interior (`mvba.calibration.aprilgrid.refine_tag_saddles`)."""
    import cv2

    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, target.dictionary))
    mc, mi, _ = cv2.aruco.ArucoDetector(d, _aprilgrid_parameters()).detectMarkers(
        _enlarged(gray, upscale))
    if mi is None or len(mi) == 0:
        return np.zeros(0, int), np.zeros((0, 2)), "board not found (0 tags)"
    tag = mi.ravel().astype(int) - target.first_marker
    mine = (tag >= 0) & (tag < target.num_markers)
    if not mine.any():
        return np.zeros(0, int), np.zeros((0, 2)), "board not found (no tag of the grid)"
    ids = (4 * tag[mine][:, None] + np.arange(4)).ravel()
    quads = np.stack([mc[i].reshape(4, 2) for i in np.flatnonzero(mine)]).astype(np.float64)
    quads = (quads + 0.5) / max(upscale, 1) - 0.5
    ids, first = np.unique(ids, return_index=True)     # a tag decoded twice: keep one
    if subpix <= 0:
        return ids, quads.reshape(-1, 2)[first], "aprilgrid"
    q, ok = refine_tag_saddles(gray, quads)
    px, kept = q.reshape(-1, 2)[first], ok.reshape(-1)[first]
    return ids[kept], px[kept], "aprilgrid"


def refine_tag_corners(gray: np.ndarray, px: np.ndarray, edge: np.ndarray, subpix: int
                       ) -> tuple[np.ndarray, np.ndarray]:
    """AprilGrid corners px (n, 2) refined as saddles (`edge` (n,): their tag's edge, px):
    (refined pixels, kept (n,) bool). A corner that cornerSubPix moves by more than its half
    window is dropped: the tag's quad was off there (e.g. a contour merged with a gap square)
    and the detector's corner is ~0.5 px off even where it is right."""

    if subpix <= 0:
        return px, np.ones(len(px), bool)
    half = np.clip(np.floor(APRILGRID_WINDOW_FACTOR * np.asarray(edge, float)), 2,
                   subpix).astype(int)
    out = _subpix_by_window(gray, px, half)
    kept = np.linalg.norm(out - px, axis=1) <= half
    return out.astype(np.float64), kept


# Edge-band refinement of ChArUco corners (`refine_charuco_edges`): the band around each of
# the two board edges through a corner is EDGE_BAND_HALF_WIDTH px wide on either side and
# reaches EDGE_BAND_LENGTH x the distance to the nearest grid neighbour along the edge (from
# EDGE_BAND_MIN_T px off the corner); a corner it moves by more than EDGE_MAX_MOVE px keeps
# its cornerSubPix estimate. Measured on rendered stereo2 sets (60 frames, 10x7 board, seeds
# 1-8, docs/calibration.md "ChArUco corners, seeds 1-8"): corner error median 0.085-0.102 px
# (cornerSubPix) -> 0.026 px over the seeds' 39,900 corners, 95th percentile 0.35-0.37 -> 0.10
# px; narrower bands (+-1 px) are noisier. The corners on the border of the visible grid (one
# neighbour along an axis, ~half of a 10x7 board's) take the curve through their neighbour and
# the second neighbour: a straight chord there missed the curved edge by up to 0.1-0.3 px
# within the band and pulled the corners inwards, the more the longer the band (mean radial
# error -0.002 .. -0.017 px, focal -0.01 .. -0.07 % at 0.3 x, up to -0.09 % at 0.45 x). With
# the curve the bias is gone (-0.001 .. -0.003 px) and the longer band 0.45 x is the better one
# (0.3 x: median 0.035 px, rotation max 0.0060 deg; 0.45 x: 0.026 px, 0.0040 deg).
EDGE_BAND_HALF_WIDTH = 1.25
EDGE_BAND_LENGTH = 0.45
EDGE_BAND_MIN_T = 0.5
EDGE_BAND_MAX_PX = 20.0      # cap of the band length (px): bounds the work on large squares
EDGE_MAX_MOVE = 1.0
EDGE_ITERATIONS = 3


def grid_neighbours(grid: np.ndarray, step: int = 1) -> np.ndarray:
    """(n, 2, 2) row index of the (+step, -step) grid neighbour of each corner along i (axis 0)
    and j (axis 1), -1 where that neighbour is not among the n corners; grid (n, 2) integer
    (i, j)."""
    key = {(int(a), int(b)): k for k, (a, b) in enumerate(grid)}
    nb = np.full((len(grid), 2, 2), -1)
    for k, (i, j) in enumerate(grid):
        for a, (di, dj) in enumerate(((step, 0), (0, step))):
            nb[k, a, 0] = key.get((int(i) + di, int(j) + dj), -1)
            nb[k, a, 1] = key.get((int(i) - di, int(j) - dj), -1)
    return nb


def edge_frame(q: np.ndarray, Pn: np.ndarray, nbp: np.ndarray, nbm: np.ndarray,
                nbp2: np.ndarray | None = None, nbm2: np.ndarray | None = None):
    """Local frame of one board edge through corners q (m, 2): unit direction u and normal n
    (m, 2), the distance s (m,) to the nearest neighbour along it, and the coefficients b, c
    (m,) of the edge's offset h(t) = b t + c t^2 from the line (q, u): the parabola through
    both neighbours nbp, nbm (m,) or, where one of them is missing (a corner on the border of
    the visible grid), through the other one and the second neighbour nbp2 / nbm2 beyond it on
    the same side; c = 0 with a single neighbour. Pn (n + 1, 2) are the neighbour pixels (last
    row NaN, the index of a missing neighbour)."""
    vp, vm = Pn[nbp] - q, Pn[nbm] - q
    hp, hm = np.isfinite(vp[:, 0]), np.isfinite(vm[:, 0])
    vp0, vm0 = np.nan_to_num(vp), np.nan_to_num(vm)
    chord = np.where((hp & hm)[:, None], vp0 - vm0, np.where(hp[:, None], vp0, -vm0))
    u = chord / np.linalg.norm(chord, axis=1, keepdims=True)
    n = np.stack([-u[:, 1], u[:, 0]], -1)
    s = np.minimum(np.where(hp, np.linalg.norm(vp0, axis=1), np.inf),
                   np.where(hm, np.linalg.norm(vm0, axis=1), np.inf))
    if nbp2 is not None and nbm2 is not None:
        # one-sided corners: the second neighbour on the present side stands in for the
        # missing one (the parabola is then extrapolated onto the other half-edge)
        vp2, vm2 = Pn[nbp2] - q, Pn[nbm2] - q
        use_p2 = hp & ~hm & np.isfinite(vp2[:, 0])
        use_m2 = hm & ~hp & np.isfinite(vm2[:, 0])
        vm0 = np.where(use_p2[:, None], vp2, vm0)
        vp0 = np.where(use_m2[:, None], vm2, vp0)
        hp, hm = hp | use_m2, hm | use_p2
        vp0, vm0 = np.nan_to_num(vp0), np.nan_to_num(vm0)
    tp, xp = np.sum(vp0 * u, 1), np.sum(vp0 * n, 1)
    tm, xm = np.sum(vm0 * u, 1), np.sum(vm0 * n, 1)
    den = tp * tm * (tm - tp)
    two = hp & hm & (np.abs(den) > 1e-9)
    d = np.where(two, den, 1.0)
    b = np.where(two, (xp * tm ** 2 - xm * tp ** 2) / d, 0.0)
    c = np.where(two, (xm * tp - xp * tm) / d, 0.0)
    return u, n, s, b, c


def refine_charuco_edges(gray: np.ndarray, px: np.ndarray, grid: np.ndarray,
                         half_width: float = EDGE_BAND_HALF_WIDTH,
                         length: float = EDGE_BAND_LENGTH, min_t: float = EDGE_BAND_MIN_T,
                         iterations: int = EDGE_ITERATIONS, max_move: float = EDGE_MAX_MOVE
                         ) -> np.ndarray:
    """ChArUco corners px (n, 2) of one view (board grid indices grid (n, 2)) refined on the
    two board edges through each corner instead of a square window.

    cornerSubPix's condition g^T (p - q) = 0 is kept only for pixels p in a band of
    +-half_width px around each edge, from min_t px to length x the neighbour distance along
    it (at most EDGE_BAND_MAX_PX; 3x3 Sobel gradient g; per half-edge only pixels whose
    gradient is within 45 deg of the edge normal and has the half-edge's dominant sign). The
    squares' edges are curved in a fisheye image: each edge is modelled by the parabola
    through the corner and its two grid neighbours (a corner with a neighbour on one side only:
    that neighbour and the second one beyond it; a single neighbour: a straight line), the
    pixels are moved onto the straight line and g replaced by its component along the line's
    normal; then q is the least-squares intersection of the two lines (iterated). The markers
    inside the white squares, which a square window reaches on squares of 7-15 px (1/8 square
    from the corner), lie off the bands and their edges have the opposite gradient sign.
    Corners without a neighbour along both grid axes, without two edge directions, or moved by
    more than max_move px keep their position."""
    import cv2

    out = px.astype(np.float64).copy()
    nb = grid_neighbours(grid) if len(px) > 1 else np.full((len(px), 2, 2), -1)
    nb2 = grid_neighbours(grid, 2) if len(px) > 1 else np.full((len(px), 2, 2), -1)
    idx = np.flatnonzero(np.all((nb >= 0).any(2), 1))
    if not len(idx):
        return out
    g32 = gray.astype(np.float32)
    gx = cv2.Sobel(g32, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(g32, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    H, W = gray.shape
    Pn = np.vstack([out, np.full((1, 2), np.nan)])      # neighbours: the input positions
    q = out[idx].copy()
    ok = np.ones(len(idx), bool)
    for _ in range(iterations):
        A = np.zeros((len(idx), 2, 2))
        rhs = np.zeros((len(idx), 2))
        for a in (0, 1):
            u, n, s, b, c = edge_frame(q, Pn, nb[idx, a, 0], nb[idx, a, 1],
                                        nb2[idx, a, 0], nb2[idx, a, 1])
            tmax = np.minimum(length * s, EDGE_BAND_MAX_PX)                       # (m,)
            R = int(np.ceil(np.max(tmax))) + int(np.ceil(half_width)) + 1
            o = np.arange(-R, R + 1)
            off = np.stack(np.meshgrid(o, o), -1).reshape(-1, 2)                 # (K, 2)
            p = np.round(q)[:, None, :] + off[None]                              # (m, K, 2)
            xi = np.clip(p[..., 0], 0, W - 1).astype(int)
            yi = np.clip(p[..., 1], 0, H - 1).astype(int)
            g = np.stack([gx[yi, xi], gy[yi, xi]], -1).astype(np.float64)
            t = np.einsum("mki,mi->mk", p - q[:, None, :], u)
            pc = p - (b[:, None] * t + c[:, None] * t * t)[..., None] * n[:, None, :]
            h = np.einsum("mki,mi->mk", pc - q[:, None, :], n)
            gn = np.einsum("mki,mi->mk", g, n)
            band = (np.abs(h) <= half_width) & (np.abs(t) >= min_t) \
                & (np.abs(t) <= tmax[:, None]) \
                & (np.abs(gn) > 0.7 * np.linalg.norm(g, axis=-1))
            for side in (1.0, -1.0):
                sb = band & (np.sign(t) == side)
                sign = np.sign(np.sum(np.where(sb, gn, 0.0), 1))[:, None]
                w = np.where(sb & (gn * sign > 0), gn * gn, 0.0)                # (m, K)
                A += np.einsum("mk,mi,mj->mij", w, n, n)
                rhs += np.einsum("mk,mi,mkj,mj->mi", w, n, pc, n)
        det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] ** 2
        good = det > 1e-6 * np.maximum(A[:, 0, 0] + A[:, 1, 1], 1e-12) ** 2
        ok &= good
        Ad = np.where(good[:, None, None], A, np.eye(2))
        q = np.where(good[:, None], np.linalg.solve(Ad, np.where(good[:, None], rhs, q)[..., None]
                                                    )[..., 0], q)
    ok &= np.linalg.norm(q - out[idx], axis=1) <= max_move
    out[idx[ok]] = q[ok]
    return out


def _refine_charuco(gray: np.ndarray, ids: np.ndarray, px: np.ndarray, target: Target,
                    subpix: int) -> np.ndarray:
    """ChArUco corners px (n, 2) with board ids `ids` (n,) refined in `gray`: cornerSubPix
    (`refine_corners`, narrow window), then on the board edges (`refine_charuco_edges`)."""
    if subpix <= 0:
        return px
    px = refine_corners(gray, px, subpix, CHARUCO_SPACING_FACTOR, CHARUCO_MAX_MOVE)
    return refine_charuco_edges(gray, px, _board_grid(target, ids))


def _board_grid(target, ids: np.ndarray) -> np.ndarray:
    """(n, 2) grid index (i, j) of corner ids (n,) of a Target, or of a BoardSet (global ids;
    board b's i is offset by 1000 b, so that no corner neighbours one of another board)."""
    if not hasattr(target, "targets"):
        return target.grid_index()[ids]
    b = target.board_of()[ids]
    local = ids - target.offsets[b]
    grid = np.zeros((len(ids), 2), int)
    for k, t in enumerate(target.targets):
        m = b == k
        grid[m] = t.grid_index()[local[m]] + np.array([1000 * k, 0])
    return grid


def _charuco_parameters():
    import cv2

    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    cparams = cv2.aruco.CharucoParameters()
    cparams.tryRefineMarkers = True
    return params, cparams


def _enlarged(gray: np.ndarray, upscale: int) -> np.ndarray:
    import cv2

    return gray if upscale <= 1 else cv2.resize(gray, None, fx=upscale, fy=upscale,
                                                interpolation=cv2.INTER_CUBIC)


def _detect_charuco_set(gray: np.ndarray, boards, subpix: int, upscale: int
                        ) -> tuple[np.ndarray, np.ndarray, str]:
    """ChArUco boards of a `BoardSet` in one image, with global corner ids (board b's after
    boards 0..b-1). The markers are detected once per dictionary (not once per board); then,
    per board, as `cv2.aruco.CharucoDetector.detectBoard` does for one board: markers the board
    layout predicts are recovered from the rejected candidates (`refineDetectedMarkers`) and
    the corners interpolated from the board's markers and refined (`refine_corners`)."""
    import cv2

    params, cparams = _charuco_parameters()
    big = _enlarged(gray, upscale)
    markers: dict = {}
    ids_out, px_out = [], []
    n_markers = 0
    for b, t in enumerate(boards.targets):
        board = t.charuco_board()
        if t.dictionary not in markers:
            ad = cv2.aruco.ArucoDetector(board.getDictionary(), params)
            markers[t.dictionary] = ad.detectMarkers(big)
        mc, mi, rej = markers[t.dictionary]
        if mi is None or len(mi) == 0:
            continue
        mine = np.isin(mi.ravel(), np.asarray(t.marker_ids()))
        n_markers += int(mine.sum())
        if not mine.any():
            continue
        ad = cv2.aruco.ArucoDetector(board.getDictionary(), params)
        mc_b, mi_b, _, _ = ad.refineDetectedMarkers(big, board, tuple(c.copy() for c in mc),
                                                    mi.copy(), tuple(r.copy() for r in rej))
        cd = cv2.aruco.CharucoDetector(board, cparams, params)
        cc, ci, _, _ = cd.detectBoard(big, markerCorners=mc_b, markerIds=mi_b)
        if ci is None or len(ci) == 0:
            continue
        px = (cc.reshape(-1, 2).astype(np.float64) + 0.5) / max(upscale, 1) - 0.5
        ids_out.append(ci.ravel().astype(int) + int(boards.offsets[b]))
        px_out.append(_refine_charuco(gray, ci.ravel().astype(int), px, t, subpix))
    if not ids_out:
        return np.zeros(0, int), np.zeros((0, 2)), f"board not found ({n_markers} markers)"
    ids, px = np.concatenate(ids_out), np.concatenate(px_out)
    order = np.argsort(ids)
    return ids[order], px[order], "charuco"


@dataclass
class VirtualView:
    """A perspective view rendered from a fisheye image: pixel (u, v) of the view sees the ray
    cam_from_view @ K^-1 [u, v, 1]; `map_x`, `map_y` are the fisheye pixels of its pixels."""
    K: np.ndarray                 # (3, 3) intrinsics of the view
    cam_from_view: np.ndarray     # (3, 3) rotation
    map_x: np.ndarray             # (h, w) float32
    map_y: np.ndarray


def virtual_views(cam, off_axis_deg: float = 62.0, half_fov_deg: float = 48.0,
                  azimuths: int = 8, max_size: int = 640) -> list[VirtualView]:
    """Perspective views covering a fisheye's field of view: one along the optical axis and a
    ring of `azimuths` views `off_axis_deg` off it (reaching off_axis + half_fov from the axis),
    at the fisheye's central pixel density. A board far off the axis, strongly distorted in the
    fisheye image, looks nearly like a pinhole view of it in the view that faces it."""
    from mvba.geometry import so3_exp

    # the fisheye's central pixel density, but views of at most max_size pixels
    f = min(float(cam.params[0]), max_size / (2 * math.tan(math.radians(half_fov_deg))))
    n = int(2 * f * math.tan(math.radians(half_fov_deg)))
    K = np.array([[f, 0.0, (n - 1) / 2], [0.0, f, (n - 1) / 2], [0.0, 0.0, 1.0]])
    vv, uu = np.mgrid[0:n, 0:n].astype(np.float64)
    rays_v = np.stack([(uu - K[0, 2]) / f, (vv - K[1, 2]) / f, np.ones_like(uu)], -1)
    rays_v = rays_v.reshape(-1, 3)
    dirs = [np.zeros(3)]
    a = math.radians(off_axis_deg)
    for k in range(azimuths):
        ph = 2 * math.pi * k / azimuths
        dirs.append(a * np.array([-math.sin(ph), math.cos(ph), 0.0]))   # axis of the tilt
    views = []
    for w in dirs:
        R = so3_exp(w)
        px, valid = cam.project(rays_v @ R.T)
        valid &= cam.in_image(px)
        if valid.mean() < 0.3:
            continue
        px = np.where(valid[:, None], px, -10.0).astype(np.float32)
        views.append(VirtualView(K, R, px[:, 0].reshape(n, n).copy(),
                                 px[:, 1].reshape(n, n).copy()))
    return views


def detect_chessboard_virtual(gray: np.ndarray, target: Target, cam, views: list[VirtualView],
                              subpix: int) -> tuple[np.ndarray, np.ndarray, str]:
    """The classic finder in perspective views rendered from the fisheye image (see
    `virtual_views`); corners found there are mapped back through the camera model and refined
    in the original image."""
    import cv2

    nx, ny = target.inner_corners
    for i, v in enumerate(views):
        img = cv2.remap(gray, v.map_x, v.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=128)
        if not board_likely(img, target):
            continue
        found, c = cv2.findChessboardCorners(
            img, (nx, ny), flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not found:
            continue
        c = cv2.cornerSubPix(img, c.reshape(-1, 1, 2).astype(np.float32), (3, 3), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 1e-3))
        c = c.reshape(-1, 2).astype(np.float64)
        rays = np.c_[(c - v.K[:2, 2]) / v.K[0, 0], np.ones(len(c))] @ v.cam_from_view.T
        px, valid = cam.project(rays)
        if not (valid.all() and cam.in_image(px).all()):
            continue
        px = refine_corners(gray, px, subpix)
        px = canonical_chessboard(gray, px, nx, ny)
        return np.arange(nx * ny), px, f"virtual view {i}"
    return np.zeros(0, int), np.zeros((0, 2)), "board not found"


def detect_charuco_virtual(gray: np.ndarray, target: Target, cam, views: list[VirtualView],
                           subpix: int) -> tuple[np.ndarray, np.ndarray, str]:
    """ChArUco corners found in perspective views rendered from the fisheye image (markers
    near the image circle are too distorted for the ArUco detector in the fisheye image). A
    corner seen in several views is taken from the view whose centre it is closest to; all are
    refined in the original image."""
    import cv2

    best: dict[int, tuple[float, np.ndarray]] = {}
    for v in views:
        img = cv2.remap(gray, v.map_x, v.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=128)
        ids, pv, _ = (detect_aprilgrid if target.type == "aprilgrid" else detect_charuco)(
            img, target, 0)
        if not len(ids):
            continue
        rays = np.c_[(pv - v.K[:2, 2]) / v.K[0, 0], np.ones(len(pv))] @ v.cam_from_view.T
        px, valid = cam.project(rays)
        ok = valid & cam.in_image(px)
        dist = np.linalg.norm(pv - v.K[:2, 2], axis=1)
        for i in np.flatnonzero(ok):
            k = int(ids[i])
            if k not in best or dist[i] < best[k][0]:
                best[k] = (float(dist[i]), px[i])
    if not best:
        return np.zeros(0, int), np.zeros((0, 2)), "board not found"
    ids = np.array(sorted(best))
    px = np.array([best[k][1] for k in ids])
    if target.type == "aprilgrid":
        px, kept = _refine_grid_corners(gray, ids, px, subpix)
        return ids[kept], px[kept], "aprilgrid virtual views"
    return ids, _refine_charuco(gray, ids, px, target, subpix), "charuco virtual views"


def _refine_grid_corners(gray, ids, px, subpix: int) -> tuple[np.ndarray, np.ndarray]:
    """AprilGrid corners refined: those of tags found whole as saddles leaving out the tag's
    interior (`refine_whole_tags`), the others by cornerSubPix with their tag's edge measured
    from the tag's other corners found (or, for a lone corner, the median edge of the view)."""
    tag = ids // 4
    edge = np.full(len(ids), np.nan)
    for k in np.unique(tag):
        m = np.flatnonzero(tag == k)
        if len(m) > 1:
            d = np.linalg.norm(px[m][:, None] - px[m][None], axis=2)
            edge[m] = np.min(d + np.eye(len(m)) * 1e9, axis=1)   # a side (not the diagonal)
    edge[np.isnan(edge)] = np.nanmedian(edge) if np.isfinite(edge).any() else 10.0
    if subpix <= 0:
        return px, np.ones(len(px), bool)
    q, done, whole = refine_whole_tags(gray, ids, px)    # mvba.calibration.aprilgrid
    rest, kept = refine_tag_corners(gray, px, edge, subpix)
    return np.where(whole[:, None], q, rest), np.where(whole, done, kept)


def _detect_one(args) -> tuple[tuple[int, int] | None, np.ndarray, np.ndarray, str]:
    path, target, subpix, fallback, classic, roi = args
    try:
        gray = read_gray(Path(path))
    except InputError as e:
        return None, np.zeros(0, int), np.zeros((0, 2)), str(e)
    size = (gray.shape[1], gray.shape[0])
    if isinstance(roi, tuple) and len(roi) == 2 and roi[0] == "virtual":
        if target.type in ("charuco", "aprilgrid"):
            ids, px, how = detect_charuco_virtual(gray, target, roi[1][0], roi[1][1], subpix)
        else:
            ids, px, how = detect_chessboard_virtual(gray, target, roi[1][0], roi[1][1],
                                                     subpix)
    elif target.type == "charuco":
        ids, px, how = detect_charuco(gray, target, subpix)
    elif target.type == "aprilgrid":
        ids, px, how = detect_aprilgrid(gray, target, subpix)
    else:
        ids, px, how = detect_chessboard(gray, target, subpix, fallback, classic, roi)
    return size, ids, px, how


def _run_jobs(jobs: list, workers: int, progress, desc: str) -> list:
    """`_detect_one` of every job, in order, in `workers` threads (0: one per core). Threads,
    not processes: OpenCV releases the GIL in imread and the finders, and threads avoid
    fork-after-threads deadlocks and process start-up. OpenCV's own pool is limited to one
    thread meanwhile (restored afterwards) so that workers do not oversubscribe cores."""
    n_workers = workers if workers > 0 else (os.cpu_count() or 1)
    n_workers = max(1, min(n_workers, len(jobs)))
    import cv2

    cv_threads = cv2.getNumThreads()
    pool = None
    if n_workers > 1:
        cv2.setNumThreads(1)
        pool = ThreadPoolExecutor(max_workers=n_workers)
        it = pool.map(_detect_one, jobs)
    else:
        it = map(_detect_one, jobs)
    if progress is not None and jobs:
        it = progress(it, total=len(jobs), desc=desc)
    results = []
    try:
        for r in it:
            results.append(r)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
        cv2.setNumThreads(cv_threads)
    return results


def detect_corners(images: ImageSet, target: Target, *, subpix_half_window: int = 5,
                   min_corners: int = 6, workers: int = 0, fallback: str = "sb",
                   classic: bool = True, only: dict | None = None, progress=None,
                   desc: str = "detect corners") -> Detections:
    """Detect the board in every image (in `workers` threads; 0 = one per core).

    `only` restricts detection to {(camera, frame): roi or None} (other images count as
    "not searched"); a roi ("virtual", (camera model, views)) searches virtual perspective
    views instead (`detect_chessboard_virtual`). Raises `InputError` for unreadable images
    and for images of different sizes within one camera. A view with fewer than
    `min_corners` corners counts as "board not found".
    """
    jobs, keys = [], []
    for c, row in enumerate(images.paths):
        for f, p in enumerate(row):
            if p is not None and (only is None or (c, f) in only):
                roi = None if only is None else only[(c, f)]
                jobs.append((str(p), target, subpix_half_window, fallback, classic, roi))
                keys.append((c, f))
    results = _run_jobs(jobs, workers, progress, desc)
    C, F = len(images.camera_names), len(images.frame_names)
    sizes: list[dict[tuple[int, int], list[str]]] = [dict() for _ in range(C)]
    cam, frm, cid, pix = [], [], [], []
    has = np.zeros((C, F), bool)
    found = np.zeros((C, F), bool)
    status: dict[tuple[int, int], str] = {}
    for (c, f), (size, ids, px, how) in zip(keys, results):
        if size is None:
            raise InputError(how)
        has[c, f] = True
        sizes[c].setdefault(size, []).append(images.paths[c][f].name)
        if len(ids) < min_corners:
            status[(c, f)] = how if len(ids) == 0 else f"only {len(ids)} corners found"
            continue
        found[c, f] = True
        status[(c, f)] = how
        cam.append(np.full(len(ids), c))
        frm.append(np.full(len(ids), f))
        cid.append(ids)
        pix.append(px)
    image_sizes = []
    for c in range(C):
        if len(sizes[c]) > 1:
            desc = "; ".join(f"{w}x{h}: {len(n)} images (e.g. {n[0]})"
                             for (w, h), n in sizes[c].items())
            raise InputError(f"{images.root / images.camera_names[c]}: images of different "
                             f"sizes in one camera ({desc}); every image of a camera must have "
                             "the same size")
        image_sizes.append(next(iter(sizes[c])) if sizes[c] else (0, 0))
    if cam:
        cat = np.concatenate
        det = Detections(list(images.camera_names), list(images.frame_names), image_sizes,
                         cat(cam), cat(frm), cat(cid), cat(pix), has, found, status)
    else:
        det = Detections(list(images.camera_names), list(images.frame_names), image_sizes,
                         np.zeros(0, int), np.zeros(0, int), np.zeros(0, int),
                         np.zeros((0, 2)), has, found, status)
    return det


def merge_detections(first: Detections, second: Detections) -> Detections:
    """`first` plus the views that `second` found and `first` did not (same image set)."""
    add = second.found & ~first.found
    m = add[second.camera, second.frame]
    found = first.found | add
    status = dict(first.status)
    for k, v in second.status.items():
        if add[k] or k not in status:
            status[k] = v
    return Detections(first.camera_names, first.frame_names, first.image_sizes,
                      np.concatenate([first.camera, second.camera[m]]),
                      np.concatenate([first.frame, second.frame[m]]),
                      np.concatenate([first.corner_id, second.corner_id[m]]),
                      np.concatenate([first.pixel, second.pixel[m]]),
                      first.images | second.images, found, status)


def union_detections(first: Detections, second: Detections, min_corners: int) -> Detections:
    """Per view the corners of `first` plus those of `second` with ids `first` lacks (the
    same image set); views reaching `min_corners` count as found."""
    F = len(first.frame_names)
    k1 = (first.camera * F + first.frame) * 100000 + first.corner_id
    k2 = (second.camera * F + second.frame) * 100000 + second.corner_id
    new = ~np.isin(k2, k1)
    cam = np.concatenate([first.camera, second.camera[new]])
    frm = np.concatenate([first.frame, second.frame[new]])
    cid = np.concatenate([first.corner_id, second.corner_id[new]])
    pix = np.concatenate([first.pixel, second.pixel[new]])
    counts = np.zeros(first.found.shape, int)
    np.add.at(counts, (cam, frm), 1)
    found = counts >= min_corners
    keep = found[cam, frm]
    status = dict(first.status)
    for key, v in second.status.items():
        if found[key] and not first.found[key]:
            status[key] = v
        elif found[key] and np.any(new & (second.camera == key[0]) & (second.frame == key[1])):
            status[key] = f"{status.get(key, '')} + {v}".strip(" +")
    return Detections(first.camera_names, first.frame_names, first.image_sizes, cam[keep],
                      frm[keep], cid[keep], pix[keep], first.images | second.images, found,
                      status)
