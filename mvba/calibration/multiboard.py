"""Several distinct boards (a calibration room): one corner-id space over all boards and the
detection of every board in every image (ChArUco: markers detected once per image for all
boards, `mvba.calibration.detect._detect_charuco_set`).

A `BoardSet` numbers the corners of board b after those of boards 0..b-1, so that
`Detections.corner_id` stays one integer per corner and `board_of[corner_id]` gives the board.
Chessboards are told apart by their inner-corner counts only: no board may contain another's
pattern (in either orientation), otherwise the finder of the smaller one could lock onto a part of
the larger one. ChArUco boards are told apart by their marker ids: boards whose dictionaries share
codes (the same marker bits, e.g. DICT_4X4_50 and DICT_4X4_250) need disjoint id ranges
(`first_marker`). A set is all chessboards or all ChArUco boards.

The calibration models the boards as static relative to each other (`board0_from_board[b]`,
see `mvba.calibration.bundle`): a rig turned inside a room of fixed boards, or one rigid target
made of several boards.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mvba.calibration.detect import Detections
from mvba.calibration.target import Target
from mvba.errors import ConfigError


def _family(dictionary: str) -> str:
    """Dictionaries sharing codes: DICT_4X4_50/100/250/1000 are prefixes of one another."""
    parts = dictionary.split("_")
    return "_".join(parts[:2]) if len(parts) == 3 and "X" in parts[1] else dictionary


def _check_charuco(targets) -> None:
    for i, a in enumerate(targets):
        for j, b in enumerate(targets[:i]):
            if _family(a.dictionary) != _family(b.dictionary):
                continue
            ra, rb = a.marker_ids(), b.marker_ids()
            if ra.start < rb.stop and rb.start < ra.stop:
                raise ConfigError(
                    f"boards {j} ({b.describe()}) and {i} ({a.describe()}) use the same marker "
                    f"ids ({max(ra.start, rb.start)}..{min(ra.stop, rb.stop) - 1}), so the "
                    "detector cannot tell them apart; give each board its own range with "
                    f"first_marker (e.g. first_marker: {rb.stop} for board {i})")


def _contains(big: tuple[int, int], small: tuple[int, int]) -> bool:
    """True if an `small` corner grid fits into a `big` one (either orientation)."""
    return (small[0] <= big[0] and small[1] <= big[1]) or (small[0] <= big[1]
                                                           and small[1] <= big[0])


@dataclass(frozen=True)
class BoardSet:
    """Distinct chessboards, or ChArUco boards with distinct marker ids; duck-types the parts
    of `Target` that calibration uses."""
    targets: tuple[Target, ...]

    def __post_init__(self) -> None:
        if not self.targets:
            raise ConfigError("a board set needs at least one target")
        kind = self.targets[0].type
        for t in self.targets:
            if t.type != kind:
                raise ConfigError(f"{t.source}: the boards of a set must all be chessboards "
                                  f"(told apart by their corner counts) or all ChArUco boards "
                                  f"(told apart by their marker ids); board 0 is a {kind}, "
                                  f"this one a {t.type}")
        if kind == "charuco":
            _check_charuco(self.targets)
            return
        for i, a in enumerate(self.targets):
            for j, b in enumerate(self.targets):
                if i != j and _contains(a.inner_corners, b.inner_corners):
                    raise ConfigError(
                        f"boards {j} ({b.describe()}) and {i} ({a.describe()}): the first "
                        "pattern fits inside the second, so the finder could mistake them; "
                        "use corner counts that do not fit into each other (e.g. 9x6, 7x8)")

    @property
    def type(self) -> str:
        return self.targets[0].type

    @property
    def source(self) -> str:
        return " + ".join(t.source for t in self.targets)

    @property
    def square_size(self) -> float:
        return self.targets[0].square_size

    @property
    def inner_corners(self) -> tuple[int, int]:
        return self.targets[0].inner_corners

    @property
    def num_boards(self) -> int:
        return len(self.targets)

    @property
    def offsets(self) -> np.ndarray:
        """(B+1,) first corner id of every board (and the total)."""
        return np.r_[0, np.cumsum([t.num_corners for t in self.targets])]

    @property
    def num_corners(self) -> int:
        return int(self.offsets[-1])

    @property
    def orientation_unique(self) -> bool:
        return all(t.orientation_unique for t in self.targets)

    def object_points(self) -> np.ndarray:
        """(K, 3) corners in their own board's frame (metres), by global corner id."""
        return np.concatenate([t.object_points() for t in self.targets])

    def board_of(self) -> np.ndarray:
        """(K,) board index of every global corner id."""
        return np.repeat(np.arange(self.num_boards), [t.num_corners for t in self.targets])

    def describe(self) -> str:
        return f"{self.num_boards} boards: " + "; ".join(t.describe() for t in self.targets)


def board_of(target) -> np.ndarray | None:
    """Board index per corner id for a `BoardSet`, None for a single `Target`."""
    return target.board_of() if isinstance(target, BoardSet) else None


def combine_detections(parts: list[Detections], boards: BoardSet) -> Detections:
    """Detections of each board (corner ids of that board) -> one set with global corner ids.

    `found[c, f]` is true if any board was found there; `status` keeps the first part's entry
    and appends the others' (prefixed with the board index).
    """
    off = boards.offsets
    first = parts[0]
    found = np.zeros_like(first.found)
    status: dict = {}
    for b, d in enumerate(parts):
        found |= d.found
        for k, v in d.status.items():
            status[k] = f"{status[k]}; board{b}: {v}" if k in status else f"board{b}: {v}"
    return Detections(first.camera_names, first.frame_names, first.image_sizes,
                      np.concatenate([d.camera for d in parts]),
                      np.concatenate([d.frame for d in parts]),
                      np.concatenate([d.corner_id + off[b] for b, d in enumerate(parts)]),
                      np.concatenate([d.pixel for d in parts]),
                      np.logical_or.reduce([d.images for d in parts]), found, status)


def with_extra_targets(target, extra_targets: list[str]):
    """`target` alone, or a `BoardSet` of it and the boards in `extra_targets` (file paths)."""
    if not extra_targets or isinstance(target, BoardSet):
        return target
    from mvba.calibration.target import load_target

    return BoardSet((target, *[load_target(p) for p in extra_targets]))
