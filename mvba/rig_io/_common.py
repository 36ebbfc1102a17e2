"""Shared pieces of the rig readers and writers: checked values, poses, the import result."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mvba.cameras import CameraModel
from mvba.config import short_repr
from mvba.errors import ConfigError
from mvba.geometry import Rigid3
from mvba.rig import Rig
from mvba.rig_io.projections import Conversion, ForeignCamera, convert_camera


@dataclass
class RigConversion:
    """A rig read from (or written to) another tool's format and how each camera converted."""
    rig: Rig
    conversions: list[Conversion]
    notes: list[str] = field(default_factory=list)   # rig-level remarks (frames, pairs, ...)

    def lines(self) -> list[str]:
        return [c.line() for c in self.conversions] + list(self.notes)

    def max_px(self) -> float:
        return max((c.max_px for c in self.conversions), default=0.0)


@dataclass(frozen=True)
class ImportOptions:
    """What a user may add to an import: the lens's half field of view (rad, None: from the
    model and image), a forced mvba model, the stereo pairs (names), pixel_sigma."""
    max_ray_angle: float | None = None
    model: str | None = None
    stereo_pairs: tuple[tuple[str, str], ...] | None = None
    pixel_sigma: float = 0.5


def _text_number_hint(value) -> str:
    """A hint when a YAML 1.1 reader took a number such as 1e-05 (no dot) for text."""
    items = value if isinstance(value, (list, tuple)) else [value]
    for v in items:
        if isinstance(v, str):
            try:
                float(v)
            except ValueError:
                continue
            return (f" ({v!r} is text: YAML 1.1 reads exponents without a dot as strings; "
                    "write e.g. 1.0e-05)")
    return ""


def numbers(value, n: int | None, source: str, key: str) -> list[float]:
    """`value` as a list of `n` finite numbers, else a ConfigError naming file and key."""
    ok = isinstance(value, (list, tuple)) and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    if not ok or (n is not None and len(value) != n):
        want = f"{n} numbers" if n is not None else "a list of numbers"
        raise ConfigError(f"{source}: '{key}' must be {want}, found {short_repr(value)}"
                          + _text_number_hint(value))
    out = [float(v) for v in value]
    if not all(math.isfinite(v) for v in out):
        raise ConfigError(f"{source}: '{key}' contains a non-finite number: {short_repr(value)}")
    return out


def number(value, source: str, key: str) -> float:
    """`value` as one finite number, else a ConfigError naming file and key."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or \
            not math.isfinite(float(value)):
        raise ConfigError(f"{source}: '{key}' must be a finite number, found "
                          f"{short_repr(value)}" + _text_number_hint(value))
    return float(value)


def mapping(value, source: str, key: str, required=()) -> dict:
    if not isinstance(value, dict):
        raise ConfigError(f"{source}: '{key}' must be a mapping, found {short_repr(value)}")
    for k in required:
        if k not in value:
            raise ConfigError(f"{source}: '{key}.{k}' is missing" if key else
                              f"{source}: '{k}' is missing")
    return value


def image_size(value, source: str, key: str) -> tuple[int, int]:
    if (not isinstance(value, (list, tuple)) or len(value) != 2 or not all(
            isinstance(v, int) and not isinstance(v, bool) and 0 < v <= 100_000 for v in value)):
        raise ConfigError(f"{source}: '{key}' must be [width, height] in pixels, found "
                          f"{short_repr(value)}")
    return int(value[0]), int(value[1])


def pose_from_matrix(value, source: str, key: str) -> Rigid3:
    """A 4x4 (rows) rigid transformation; ConfigError if it is not one."""
    rows = value if isinstance(value, (list, tuple)) else None
    if rows is None or len(rows) != 4:
        raise ConfigError(f"{source}: '{key}' must be a 4x4 matrix (4 rows of 4 numbers), "
                          f"found {short_repr(value)}")
    M = np.array([numbers(r, 4, source, f"{key}[{i}]") for i, r in enumerate(rows)])
    if not np.allclose(M[3], [0, 0, 0, 1], atol=1e-9):
        raise ConfigError(f"{source}: '{key}' last row must be [0, 0, 0, 1], found "
                          f"{M[3].tolist()}")
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            return Rigid3.from_matrix(M, atol=1e-5)
    except ValueError as e:
        raise ConfigError(f"{source}: '{key}' is not a rigid transformation ({e})") from None


def matrix_rows(pose: Rigid3) -> list[list[float]]:
    return [[float(v) for v in row] for row in pose.matrix()]


def pose_from_quaternion(q_wxyz, t, source: str, key: str) -> Rigid3:
    q = np.asarray(q_wxyz, dtype=float)
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > 1e-3:
        raise ConfigError(f"{source}: '{key}' rotation must be a unit quaternion, found norm "
                          f"{norm:.6g}")
    return Rigid3(q / norm, np.asarray(t, dtype=float))


def convert_all(cameras: list[tuple[str, ForeignCamera]], options: ImportOptions
                ) -> tuple[list[CameraModel], list[Conversion]]:
    out, convs = [], []
    for name, fc in cameras:
        cam, conv = convert_camera(fc, name, options.max_ray_angle, options.model)
        out.append(cam)
        convs.append(conv)
    return out, convs


def pair_indices(names: list[str], pairs, source: str) -> list[tuple[int, int]]:
    out = []
    for a, b in pairs:
        for n in (a, b):
            if n not in names:
                raise ConfigError(f"{source}: stereo pair ({a}, {b}) names camera {n!r}, the "
                                  f"rig has {', '.join(names)}")
        out.append((names.index(a), names.index(b)))
    return out
