"""Calibration targets: chessboard and ChArUco boards, read from `configs/targets/*.yaml`.

Format (docs/formats.md §4)::

    type: chessboard            # or: charuco
    inner_corners: [9, 6]       # chessboard: inner corners per row, per column
    square_size: 0.12           # metres (the unit of every calibrated translation)
    # charuco only: squares: [7, 5], marker_size: 0.09, dictionary: DICT_5X5_100,
    #               legacy_pattern: false (OpenCV < 4.6 layout for boards with an even row count)
    #               first_marker: 0 (marker ids first_marker .. first_marker + n - 1; boards of a
    #               calibration room use disjoint ranges)

or Kalibr's AprilGrid description (its YAML as Kalibr reads it)::

    target_type: 'aprilgrid'
    tagCols: 6                  # tags per row
    tagRows: 6                  # tags per column
    tagSize: 0.088              # edge of a tag's black square (metres)
    tagSpacing: 0.3             # gap between tags / tagSize
    codeOffset: 0               # optional: id of the first tag (Kalibr's default 0)

AprilGrid: AprilTag 36h11 tags with a 2-bit black border (Kalibr's `blackTagBorder: 2`), tag
id k in column k % tagCols, row k // tagCols counted from the *bottom* of the printed grid (as
Kalibr numbers them), small black squares in the gaps at the tag corners (Kalibr's print), so
that every tag corner is a saddle. Corner id ``4 k + m``, m = 0..3 the tag's top-left,
top-right, bottom-right, bottom-left corner (OpenCV's marker corner order); board frame origin
at the top-left corner of the top-left tag, x right, y down (corner (i, j) of the 2 tagCols x
2 tagRows grid of tag corners at ``(i // 2 (1 + spacing) + i % 2, j // 2 (1 + spacing) +
j % 2) * tagSize``).

Board frame: x along a row of corners (index i), y along a column (index j), z = x cross y, the
board plane is z = 0. Corner ids are ``j * nx + i``. For a chessboard corner (i, j) sits at
``(i * s, j * s, 0)``; for ChArUco the board frame is OpenCV's (first inner corner at (s, s)).
A camera that looks at the printed side of the board sees it with +z pointing away from itself.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvba.config import read_yaml, short_repr
from mvba.errors import ConfigError

# margin / px_per_square only shape the board texture that `mvba simulate` renders; accepted
# so that one target file serves both stages.
_COMMON_KEYS = {"type", "square_size", "margin", "px_per_square"}
_APRILGRID_KEYS = {"target_type", "tagCols", "tagRows", "tagSize", "tagSpacing", "codeOffset",
                   "margin", "px_per_square"}
APRILGRID_DICTIONARY = "DICT_APRILTAG_36h11"
_KEYS = {
    "chessboard": _COMMON_KEYS | {"inner_corners"},
    "charuco": _COMMON_KEYS | {"squares", "marker_size", "dictionary", "legacy_pattern",
                               "first_marker"},
}


@dataclass(frozen=True)
class Target:
    """A planar calibration board."""
    type: str                          # "chessboard", "charuco" or "aprilgrid"
    square_size: float                 # edge of one square (metres)
    inner_corners: tuple[int, int]     # inner corners per row (nx), per column (ny)
    marker_size: float = 0.0           # charuco: edge of one ArUco marker (metres)
    dictionary: str = ""               # charuco: OpenCV predefined dictionary name
    legacy_pattern: bool = False       # charuco: OpenCV's pre-4.6 layout
    first_marker: int = 0              # charuco/aprilgrid: id of the first marker (consecutive)
    source: str = "<target>"           # file it was read from (for messages)
    tag_spacing: float = 0.0           # aprilgrid: gap between tags / tag size

    @property
    def tags(self) -> tuple[int, int]:
        """aprilgrid: (tag columns, tag rows)."""
        return self.inner_corners[0] // 2, self.inner_corners[1] // 2

    @property
    def num_corners(self) -> int:
        return self.inner_corners[0] * self.inner_corners[1]

    @property
    def squares(self) -> tuple[int, int]:
        return self.inner_corners[0] + 1, self.inner_corners[1] + 1

    def object_points(self) -> np.ndarray:
        """(num_corners, 3) corner positions in the board frame (metres), indexed by corner id."""
        if self.type == "charuco":
            return np.asarray(self.charuco_board().getChessboardCorners(), dtype=np.float64)
        if self.type == "aprilgrid":
            i, j = self.grid_index().T
            pitch = 1.0 + self.tag_spacing
            xy = np.stack([i // 2 * pitch + i % 2, j // 2 * pitch + j % 2], 1) * self.square_size
            return np.c_[xy, np.zeros(len(xy))]
        nx, ny = self.inner_corners
        j, i = np.mgrid[0:ny, 0:nx]
        pts = np.stack([i.ravel() * self.square_size, j.ravel() * self.square_size,
                        np.zeros(nx * ny)], axis=1)
        return pts.astype(np.float64)

    def grid_index(self) -> np.ndarray:
        """(num_corners, 2) integer (i, j) of each corner id."""
        nx, ny = self.inner_corners
        ids = np.arange(nx * ny)
        if self.type == "aprilgrid":          # tag k = ids // 4, corner m = ids % 4
            cols, rows = self.tags
            k, m = ids // 4, ids % 4
            top = rows - 1 - k // cols         # tag row from the top (Kalibr counts from below)
            i = 2 * (k % cols) + (m == 1) + (m == 2)
            j = 2 * top + (m >= 2)
            return np.stack([i, j], axis=1)
        return np.stack([ids % nx, ids // nx], axis=1)

    @property
    def orientation_unique(self) -> bool:
        """False for chessboards whose colour pattern is symmetric under a 180 degree turn
        (nx + ny even): two cameras may then label the same board differently."""
        if self.type in ("charuco", "aprilgrid"):
            return True
        return (self.inner_corners[0] + self.inner_corners[1]) % 2 == 1

    def charuco_board(self):
        """The `cv2.aruco.CharucoBoard` of a ChArUco target."""
        import cv2

        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard(self.squares, self.square_size, self.marker_size, d,
                                       np.asarray(self.marker_ids(), np.int32))
        if self.legacy_pattern:
            board.setLegacyPattern(True)
        return board

    @property
    def num_markers(self) -> int:
        """ArUco markers of a ChArUco board (in the white squares), 0 for a chessboard."""
        if self.type == "aprilgrid":
            return self.tags[0] * self.tags[1]
        return (self.squares[0] * self.squares[1]) // 2 if self.type == "charuco" else 0

    def marker_ids(self) -> range:
        """Dictionary ids of the markers of a ChArUco board (consecutive from first_marker)."""
        return range(self.first_marker, self.first_marker + self.num_markers)

    def describe(self) -> str:
        if self.type == "aprilgrid":
            ids = f", tags {self.first_marker}.." if self.first_marker else ""
            return (f"AprilGrid {self.tags[0]}x{self.tags[1]} tags of "
                    f"{self.square_size * 1000:g} mm, spacing {self.tag_spacing:g}, "
                    f"tag36h11{ids}")
        if self.type == "charuco":
            ids = f", markers {self.first_marker}.." if self.first_marker else ""
            return (f"ChArUco {self.squares[0]}x{self.squares[1]} squares of "
                    f"{self.square_size * 1000:g} mm, {self.dictionary}{ids}")
        return (f"chessboard {self.inner_corners[0]}x{self.inner_corners[1]} inner corners, "
                f"{self.square_size * 1000:g} mm squares")


def _int_pair(data: dict, key: str, source: str, minimum: int) -> tuple[int, int]:
    v = data.get(key)
    if v is None:
        raise ConfigError(f"{source}: '{key}' is missing (expected a pair of integers, "
                          f"e.g. {key}: [9, 6])")
    if (not isinstance(v, (list, tuple)) or len(v) != 2
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in v)):
        raise ConfigError(f"{source}: '{key}' must be a pair of integers, found {v!r}")
    if min(v) < minimum:
        raise ConfigError(f"{source}: '{key}' must be at least {minimum} each, found {v!r}")
    if max(v) > _MAX_BOARD_SIDE:        # issue 14: [1000000, 1000000] asked for 14.6 TiB
        raise ConfigError(f"{source}: '{key}' must be at most {_MAX_BOARD_SIDE} each, found "
                          f"{short_repr(v)}; check the board description")
    return int(v[0]), int(v[1])


_MAX_BOARD_SIDE = 1000


def _positive(data: dict, key: str, source: str) -> float:
    v = data.get(key)
    if v is None:
        raise ConfigError(f"{source}: '{key}' is missing (a length in metres)")
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
        raise ConfigError(f"{source}: '{key}' must be a positive number of metres, found {v!r}")
    return float(v)


def target_from_dict(data, source: str = "<target>") -> Target:
    """Validate a target mapping; unknown keys and bad values are `ConfigError`s naming them."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: a target file must be a mapping with a 'type' key")
    if "target_type" in data:
        return _aprilgrid_from_dict(data, source)
    kind = data.get("type")
    if kind not in _KEYS:
        raise ConfigError(f"{source}: 'type' must be 'chessboard' or 'charuco', found {kind!r}")
    for k in data:
        if k not in _KEYS[kind]:
            raise ConfigError(f"{source}: unknown key '{k}' for a {kind} target (known keys: "
                              f"{', '.join(sorted(_KEYS[kind]))}); check its spelling")
    square = _positive(data, "square_size", source)
    if kind == "chessboard":
        inner = _int_pair(data, "inner_corners", source, 2)
        return Target("chessboard", square, inner, source=source)
    import cv2

    squares = _int_pair(data, "squares", source, 3)
    marker = _positive(data, "marker_size", source)
    if marker >= square:
        raise ConfigError(f"{source}: 'marker_size' ({marker}) must be smaller than "
                          f"'square_size' ({square})")
    dictionary = data.get("dictionary")
    if not isinstance(dictionary, str) or not dictionary.startswith("DICT_") \
            or not hasattr(cv2.aruco, dictionary):
        raise ConfigError(f"{source}: 'dictionary' must name an OpenCV ArUco dictionary such as "
                          f"DICT_5X5_100, found {dictionary!r}")
    legacy = data.get("legacy_pattern", False)
    if not isinstance(legacy, bool):
        raise ConfigError(f"{source}: 'legacy_pattern' must be true or false, found {legacy!r}")
    first = data.get("first_marker", 0)
    if isinstance(first, bool) or not isinstance(first, int) or first < 0:
        raise ConfigError(f"{source}: 'first_marker' must be an integer >= 0 (the id of the "
                          f"board's first marker), found {first!r}")
    target = Target("charuco", square, (squares[0] - 1, squares[1] - 1), marker, dictionary,
                    legacy, int(first), source=source)
    n_markers = target.num_markers
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    if first + n_markers > d.bytesList.shape[0]:
        ids = f"ids {first}..{first + n_markers - 1}" if first else f"{n_markers} markers"
        raise ConfigError(f"{source}: a {squares[0]}x{squares[1]} ChArUco board needs "
                          f"{ids}, {dictionary} has only {d.bytesList.shape[0]}; use a larger "
                          "dictionary (e.g. DICT_4X4_250)")
    return target


def _aprilgrid_from_dict(data: dict, source: str) -> Target:
    """Kalibr's AprilGrid description (`target_type: aprilgrid`; Kalibr's checkerboard and
    circlegrid descriptions: use mvba's `type: chessboard`)."""
    import cv2

    if data["target_type"] != "aprilgrid":
        raise ConfigError(f"{source}: 'target_type' {data['target_type']!r} is not read by mvba "
                          "(it reads Kalibr's 'aprilgrid'; for a checkerboard write type: "
                          "chessboard, inner_corners, square_size)")
    for k in data:
        if k not in _APRILGRID_KEYS:
            raise ConfigError(f"{source}: unknown key '{k}' for an aprilgrid target (known "
                              f"keys: {', '.join(sorted(_APRILGRID_KEYS))}); check its spelling")
    cols, rows = (_int_pair({"tags": [data.get("tagCols"), data.get("tagRows")]}, "tags",
                            source, 1) if "tagCols" in data and "tagRows" in data else
                  _missing(source, "tagCols" if "tagCols" not in data else "tagRows"))
    size = _positive(data, "tagSize", source)
    spacing = data.get("tagSpacing")
    if isinstance(spacing, bool) or not isinstance(spacing, (int, float)) or \
            not 0 < spacing < 10:
        raise ConfigError(f"{source}: 'tagSpacing' must be the gap between tags over tagSize "
                          f"(a number in (0, 10), e.g. 0.3), found {spacing!r}")
    first = data.get("codeOffset", 0)
    if isinstance(first, bool) or not isinstance(first, int) or first < 0:
        raise ConfigError(f"{source}: 'codeOffset' must be an integer >= 0, found {first!r}")
    n = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, APRILGRID_DICTIONARY)) \
        .bytesList.shape[0]
    if first + cols * rows > n:
        raise ConfigError(f"{source}: {cols}x{rows} tags from id {first} need ids up to "
                          f"{first + cols * rows - 1}; tag36h11 has {n}")
    return Target("aprilgrid", size, (2 * cols, 2 * rows), size, APRILGRID_DICTIONARY, False,
                  int(first), source=source, tag_spacing=float(spacing))


def _missing(source: str, key: str):
    raise ConfigError(f"{source}: '{key}' is missing (Kalibr's aprilgrid needs tagCols, "
                      "tagRows, tagSize, tagSpacing)")


def load_target(path: str | Path) -> Target:
    """Read a target description (YAML); `ConfigError` naming the file for every problem."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: target file not found; pass --target with a YAML file such "
                          "as configs/targets/chessboard.yaml")
    return target_from_dict(read_yaml(path), source=str(path))
