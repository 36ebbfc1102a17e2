"""TUM trajectory files: one line per pose, ``timestamp tx ty tz qx qy qz qw``.

The convention of the TUM RGB-D benchmark and of evo (``evo_traj tum FILE``): space separated,
lines starting with ``#`` are comments, the pose is **world_from_rig** (the translation is the rig
centre in the world, the unit quaternion rotates rig axes into world axes), the quaternion is
written scalar-last. mvba stores ``rig_from_world`` and quaternions ``[w, x, y, z]``; both are
converted here and nowhere else.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvba.errors import InputError
from mvba.geometry import matrix_to_quat, quat_to_matrix

__all__ = ["Trajectory", "read_tum", "write_tum", "format_tum", "associate"]


@dataclass
class Trajectory:
    """world_from_rig poses with timestamps."""
    timestamps: np.ndarray      # (N,) seconds
    positions: np.ndarray       # (N, 3) rig centres in the world, metres
    quat_wxyz: np.ndarray       # (N, 4) rotation world_from_rig, [w, x, y, z]

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def world_from_rig_R(self) -> np.ndarray:
        return quat_to_matrix(self.quat_wxyz)

    def rig_from_world(self) -> tuple[np.ndarray, np.ndarray]:
        """(N,3,3), (N,3) rig_from_world rotations and translations."""
        R_wr = self.world_from_rig_R
        R_rw = np.swapaxes(R_wr, 1, 2)
        return R_rw, -np.einsum("nab,nb->na", R_rw, self.positions)

    @classmethod
    def from_rig_from_world(cls, timestamps, R_rw, t_rw) -> "Trajectory":
        R_rw = np.asarray(R_rw, float).reshape(-1, 3, 3)
        t_rw = np.asarray(t_rw, float).reshape(-1, 3)
        R_wr = np.swapaxes(R_rw, 1, 2)
        pos = -np.einsum("nab,nb->na", R_wr, t_rw)
        return cls(np.asarray(timestamps, float).reshape(-1), pos, matrix_to_quat(R_wr))


def format_tum(traj: Trajectory, header: str | None = None) -> str:
    """The TUM text of a trajectory (timestamps %.9f, translations %.9f, quaternions %.12f)."""
    lines = []
    if header:
        lines += [f"# {h}" for h in header.splitlines()]
    lines.append("# timestamp tx ty tz qx qy qz qw")
    q = traj.quat_wxyz + 0.0                    # + 0.0: no "-0.000" in the file
    for ts, p, (w, x, y, z) in zip(traj.timestamps, traj.positions + 0.0, q):
        lines.append(f"{ts:.9f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} "
                     f"{x:.12f} {y:.12f} {z:.12f} {w:.12f}")
    return "\n".join(lines) + "\n"


def write_tum(path: str | Path, traj: Trajectory, header: str | None = None) -> Path:
    """Write a TUM file atomically; returns the path."""
    from mvba.io.atomic import atomic_write_text

    if not (np.all(np.isfinite(traj.positions)) and np.all(np.isfinite(traj.quat_wxyz))):
        raise ValueError("write_tum: non-finite poses; drop unregistered frame sets first")
    return atomic_write_text(path, format_tum(traj, header))


_FIX = "fix the file or pass another TUM trajectory"


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM file (comments '#', blank lines skipped; commas accepted as separators).

    `InputError` naming the file and line for anything that is not 8 numbers or a quaternion
    far from unit norm (> 1e-3).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: trajectory file not found; expected a TUM file (lines "
                         "'timestamp tx ty tz qx qy qz qw'), e.g. the sequence's groundtruth.txt")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read trajectory ({e}); expected a UTF-8 TUM text "
                         "file") from None
    rows = []
    for no, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise InputError(f"{path}:{no}: expected 8 numbers 'timestamp tx ty tz qx qy qz qw', "
                             f"found {len(parts)}; {_FIX}")
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            raise InputError(f"{path}:{no}: not a number in {s[:80]!r}; {_FIX}") from None
        if not np.all(np.isfinite(vals)):
            raise InputError(f"{path}:{no}: non-finite value; {_FIX}")
        n = np.linalg.norm(vals[4:8])
        if abs(n - 1.0) > 1e-3:
            raise InputError(f"{path}:{no}: quaternion norm {n:.6g}, expected a unit "
                             f"quaternion; {_FIX}")
        rows.append(vals)
    if not rows:
        raise InputError(f"{path}: no poses in trajectory file; {_FIX}")
    a = np.asarray(rows)
    q = a[:, [7, 4, 5, 6]]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return Trajectory(a[:, 0], a[:, 1:4], q)


def associate(t_query, t_ref, max_dt: float = 0.02) -> np.ndarray:
    """For each query timestamp the index of the nearest reference timestamp, -1 if none is
    within `max_dt` seconds (evo's `associate_trajectories`, one-to-one not enforced)."""
    tq = np.asarray(t_query, float).reshape(-1)
    tr = np.asarray(t_ref, float).reshape(-1)
    if tr.size == 0:
        return np.full(tq.shape, -1)
    order = np.argsort(tr)
    trs = tr[order]
    k = np.clip(np.searchsorted(trs, tq), 1, max(len(trs) - 1, 1))
    lo = np.clip(k - 1, 0, len(trs) - 1)
    hi = np.clip(k, 0, len(trs) - 1)
    best = np.where(np.abs(trs[lo] - tq) <= np.abs(trs[hi] - tq), lo, hi)
    idx = order[best]
    return np.where(np.abs(tr[idx] - tq) <= max_dt, idx, -1)


MIN_GROUNDTRUTH_COVERAGE = 0.5     # fewer frame sets matched by timestamp: not this sequence


def match_groundtruth(gt: Trajectory, timestamps: np.ndarray, source: str
                      ) -> tuple[np.ndarray, dict]:
    """Match ground-truth poses to frame sets by timestamp (never by count).

    timestamps: (F,) seconds of the frame sets. The tolerance is half the median frame step
    (0.02 s for a single frame set). Returns (idx (F,) into `gt`, -1 where unmatched,
    coverage {matched, frame_sets, tolerance_s}). `InputError` when fewer than 3 or fewer than
    `MIN_GROUNDTRUTH_COVERAGE` of the frame sets match (a truth of another time span).
    """
    t = np.asarray(timestamps, float).reshape(-1)
    F = len(t)
    steps = np.diff(t)
    steps = steps[np.isfinite(steps) & (steps > 0)]
    tol = 0.5 * float(np.median(steps)) if steps.size else 0.02
    idx = associate(t, gt.timestamps, max_dt=tol)
    n = int(np.count_nonzero(idx >= 0))
    coverage = {"matched": n, "frame_sets": F, "tolerance_s": tol}
    if n < 3 or n < MIN_GROUNDTRUTH_COVERAGE * F:
        span = (f"[{gt.timestamps.min():.3f}, {gt.timestamps.max():.3f}] s" if len(gt)
                else "no poses")
        raise InputError(f"{source}: ground truth matches only {n} of {F} frame sets by "
                         f"timestamp (within {1e3 * tol:.1f} ms; truth spans {span}, the frame "
                         f"sets [{t.min():.3f}, {t.max():.3f}] s); pass the groundtruth.txt of "
                         "this sequence")
    return idx, coverage
