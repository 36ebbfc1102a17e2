"""Checks of arrays read from mvba's files (tracks.npz, model.npz) and of the archives
themselves: what a reader must refuse before the arrays reach an estimator or an export.

Every check raises `InputError` naming the file, what was expected, what was found and what
to do (`rerun`, e.g. "re-run `mvba track`"). docs/bad_inputs.md lists the messages.
"""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from mvba.errors import InputError

MAX_NPZ_MEMBERS = 1000
NPZ_SMALL_BYTES = 64 << 20      # archives expanding to less than this are never "bombs"
NPZ_MAX_RATIO = 200             # uncompressed / file size beyond this (and above 64 MiB): bomb


def check_npz_sizes(path: Path, what: str, rerun: str) -> None:
    """Bound the work of loading an .npz before any member is decompressed.

    From the zip directory: at most `MAX_NPZ_MEMBERS` members, and a total uncompressed size
    at most `NPZ_MAX_RATIO` x the file size (above 64 MiB; mvba's files compress 2-5x). From
    each member's .npy header (its first bytes only): the declared shape x item size must be
    the member's uncompressed size (numpy allocates the declared shape before reading).
    """
    try:
        with zipfile.ZipFile(path) as z:
            infos = z.infolist()
            if len(infos) > MAX_NPZ_MEMBERS:
                raise InputError(f"{path}: {what} with {len(infos)} members (expected at most "
                                 f"{MAX_NPZ_MEMBERS}); {rerun}")
            total = sum(i.file_size for i in infos)
            size = max(path.stat().st_size, 1)
            if total > NPZ_SMALL_BYTES and total > NPZ_MAX_RATIO * size:
                raise InputError(f"{path}: {what} of {size / 1e6:.1f} MB would expand to "
                                 f"{total / 1e9:.1f} GB (compression {total / size:.0f}:1, "
                                 f"expected at most {NPZ_MAX_RATIO}:1); not a file mvba "
                                 f"wrote: {rerun}")
            for info in infos:
                if info.filename.endswith(".npy"):
                    _check_member_header(z, info, path, what, rerun)
    except InputError:
        raise
    except Exception as e:  # noqa: BLE001 - only the archive is read here: any failure
        # (truncation, zlib/CRC errors, bad zip or .npy headers) means damage
        brief = (str(e).splitlines() or [""])[0][:120] or "no details"
        raise InputError(f"{path}: damaged {what} ({type(e).__name__}: {brief}); {rerun}") \
            from None


def _check_member_header(z: zipfile.ZipFile, info: zipfile.ZipInfo, path: Path, what: str,
                         rerun: str) -> None:
    """The .npy header of `info` declares exactly the member's data size."""
    with z.open(info) as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        elif version in ((2, 0), (3, 0)):
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            return                  # np.load reports it with its own reason
        header_len = f.tell()
    if dtype.hasobject:
        return                      # np.load(allow_pickle=False) refuses it with its reason
    count = 1
    for n in shape:
        count *= int(n)
    declared = count * dtype.itemsize
    if header_len + declared != info.file_size:
        raise InputError(f"{path}: member {info.filename} declares {shape} {dtype} "
                         f"({declared} bytes) but holds {info.file_size - header_len} bytes; "
                         f"damaged {what}: {rerun}")


def check_timestamps(t: np.ndarray, path: Path, what: str, rerun: str) -> None:
    """Finite and strictly increasing (frame sets in recording order)."""
    if not np.all(np.isfinite(t)):
        bad = int(np.flatnonzero(~np.isfinite(t))[0])
        raise InputError(f"{path}: {what} timestamps must be finite, found {t[bad]} at frame "
                         f"set {bad}; {rerun}")
    steps = np.diff(t)
    if steps.size and not np.all(steps > 0):
        k = int(np.flatnonzero(steps <= 0)[0])
        raise InputError(f"{path}: {what} timestamps must increase, found {float(t[k])} "
                         f"then {float(t[k + 1])} at frame sets {k}, {k + 1}; {rerun}")


def check_unit_rays(ray: np.ndarray, path: Path, rerun: str, tol: float = 1e-3) -> None:
    """Every ray a unit vector (float32 round-off allowed)."""
    if len(ray) == 0:
        return
    norm = np.linalg.norm(np.asarray(ray, np.float64), axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > tol)
    if bad.size:
        raise InputError(f"{path}: rays must be unit vectors, found {bad.size} of length "
                         f"{norm[bad[0]]:.3g} (row {int(bad[0])}, ...); {rerun}")


def check_quality(q: np.ndarray, path: Path, rerun: str) -> None:
    """Track qualities finite and in [0, 1]."""
    ok = np.isfinite(q) & (q >= 0) & (q <= 1)
    if not np.all(ok):
        k = int(np.flatnonzero(~ok)[0])
        raise InputError(f"{path}: 'quality' must be in [0, 1], found {q[k]} (row {k}); "
                         f"{rerun}")


def check_unique_observations(frame: np.ndarray, camera: np.ndarray, track_id: np.ndarray,
                              path: Path, rerun: str) -> None:
    """No (frame, camera, track_id) twice: one observation per track per image."""
    if len(frame) < 2:
        return
    order = np.lexsort((track_id, camera, frame))
    f, c, i = frame[order], camera[order], track_id[order]
    same = (f[1:] == f[:-1]) & (c[1:] == c[:-1]) & (i[1:] == i[:-1])
    if np.any(same):
        k = int(np.flatnonzero(same)[0])
        raise InputError(f"{path}: track {int(i[k])} is observed twice in frame set {int(f[k])}"
                         f", camera {int(c[k])} ({int(same.sum())} duplicate row"
                         f"{'s' if same.sum() > 1 else ''}); {rerun}")


def check_rotations(R: np.ndarray, mask: np.ndarray, path: Path, rerun: str,
                    tol: float = 1e-6) -> None:
    """R[mask] (n, 3, 3) finite rotation matrices (R^T R = I, det +1 within `tol`)."""
    Rm = R[mask]
    if not np.all(np.isfinite(Rm)):
        f = int(np.flatnonzero(mask)[np.flatnonzero(~np.isfinite(Rm).all(axis=(1, 2)))[0]])
        raise InputError(f"{path}: the pose of frame set {f} has a finite position but a "
                         f"non-finite rotation; {rerun}")
    err = np.abs(np.einsum("nji,njk->nik", Rm, Rm) - np.eye(3)).max(axis=(1, 2)) \
        if len(Rm) else np.zeros(0)
    det = np.linalg.det(Rm) if len(Rm) else np.zeros(0)
    bad = np.flatnonzero((err > tol) | (np.abs(det - 1) > tol))
    if bad.size:
        f = int(np.flatnonzero(mask)[bad[0]])
        raise InputError(f"{path}: the pose of frame set {f} is not a rotation (|R^T R - I| "
                         f"{err[bad[0]]:.2g}, det {det[bad[0]]:.3g}); {rerun}")


def check_homogeneous_points(points: np.ndarray, path: Path, rerun: str) -> None:
    """(P, 4) homogeneous points: none all zero (a point at infinity still has a direction)."""
    norm = np.linalg.norm(points, axis=1) if len(points) else np.zeros(0)
    bad = np.flatnonzero(norm < 1e-12)
    if bad.size:
        raise InputError(f"{path}: point {int(bad[0])} is [0, 0, 0, 0] (a homogeneous point "
                         f"needs a direction; {bad.size} such); {rerun}")


def check_positions(t: np.ndarray, keyframes: np.ndarray, path: Path, rerun: str) -> np.ndarray:
    """(F, 3) positions: each finite (registered) or all NaN (not registered), every keyframe
    registered; returns the (F,) registered mask."""
    finite = np.isfinite(t)
    registered = finite.all(axis=1)
    partly = np.flatnonzero(finite.any(axis=1) & ~registered)
    if partly.size:
        f = int(partly[0])
        raise InputError(f"{path}: the pose of frame set {f} has a partly non-finite position "
                         f"{np.round(t[f], 6).tolist()} (expected 3 numbers, or NaN for a frame "
                         f"set not registered; {partly.size} such); {rerun}")
    lost = [int(k) for k in keyframes.reshape(-1) if not registered[int(k)]]
    if lost:
        raise InputError(f"{path}: keyframe {lost[0]} has no pose (NaN position; {len(lost)} "
                         f"such); {rerun}")
    return registered


def check_model_arrays(a: dict, path: Path, rerun: str) -> None:
    """The checks of model.npz beyond shapes and index ranges: timestamps, rotations of the
    registered frame sets (finite positions), homogeneous points."""
    check_timestamps(np.asarray(a["timestamps"], float), path, "model", rerun)
    t = np.asarray(a["rig_from_world_t"], float)
    registered = check_positions(t, np.asarray(a["keyframes"]), path, rerun)
    check_rotations(np.asarray(a["rig_from_world_R"], float), registered, path, rerun)
    check_homogeneous_points(np.asarray(a["points"], float), path, rerun)
