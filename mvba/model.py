"""`SparseModel`: the result of a reconstruction, the in-memory hand-over between stages.

`mvba reconstruct` produces it, `mvba compare-batch` / `mvba export` consume it. It is stored in
the workspace as `model.npz` (version `MODEL_VERSION`, no pickles) next to the `rig.yaml` it was
computed with; every other output (COLMAP, PLY, TUM, JSON) is derived from it.

Conventions: frames are the frame sets of the sequence (index f, 0-based); poses are
`rig_from_world` (x_rig = R x_world + t), NaN where a frame set was not registered; points are
homogeneous `(P, 4)`, spherically normalised with `Xh >= 0` (`Xh = 0`: at infinity);
observations are those used in the bundle adjustment (keyframes), one row per
(frame, camera, point).
"""
from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mvba.errors import InputError
from mvba.geometry import Rigid3
from mvba.rig import Rig
from mvba.tracking.store import check_npz_header, in_range, npz_field, read_npz

MODEL_FORMAT = "mvba-model"
MODEL_VERSION = 1


@dataclass
class SparseModel:
    """Rig poses per frame set, homogeneous points and the observations linking them."""
    rig: Rig
    frame_names: list[str]            # (F,) image stems of the frame sets
    timestamps: np.ndarray            # (F,) seconds
    rig_from_world_R: np.ndarray      # (F, 3, 3) NaN where not registered
    rig_from_world_t: np.ndarray      # (F, 3) metres, NaN where not registered
    keyframes: np.ndarray             # (K,) frame indices of the keyframes, increasing
    point_ids: np.ndarray             # (P,) track ids
    points: np.ndarray                # (P, 4) homogeneous world points, |X| = 1, Xh >= 0
    obs_frame: np.ndarray             # (O,) frame index of each observation
    obs_camera: np.ndarray            # (O,) camera index
    obs_point: np.ndarray             # (O,) row into `points`
    obs_pixel: np.ndarray             # (O, 2) measured pixel, mvba convention
    point_cov: np.ndarray | None = None   # (P, 3, 3) covariance in S^3 reduced coordinates
    pose_cov: np.ndarray | None = None    # (F, 6, 6) covariance of [omega, v] of rig_from_world
    meta: dict = field(default_factory=dict)  # config, timings, counts (JSON-serialisable)

    def __post_init__(self) -> None:
        F = len(self.frame_names)
        self.timestamps = np.asarray(self.timestamps, float).reshape(F)
        self.rig_from_world_R = np.asarray(self.rig_from_world_R, float).reshape(F, 3, 3)
        self.rig_from_world_t = np.asarray(self.rig_from_world_t, float).reshape(F, 3)
        self.keyframes = np.asarray(self.keyframes, np.int64).reshape(-1)
        self.point_ids = np.asarray(self.point_ids, np.int64).reshape(-1)
        P = len(self.point_ids)
        self.points = np.asarray(self.points, float).reshape(P, 4)
        self.obs_frame = np.asarray(self.obs_frame, np.int64).reshape(-1)
        O = len(self.obs_frame)
        self.obs_camera = np.asarray(self.obs_camera, np.int64).reshape(O)
        self.obs_point = np.asarray(self.obs_point, np.int64).reshape(O)
        self.obs_pixel = np.asarray(self.obs_pixel, float).reshape(O, 2)

    @property
    def num_frames(self) -> int:
        return len(self.frame_names)

    @property
    def registered(self) -> np.ndarray:
        """(F,) bool: frame sets with an estimated pose."""
        return np.all(np.isfinite(self.rig_from_world_t), axis=1)

    def rig_from_world(self, f: int) -> Rigid3:
        return Rigid3.from_matrix(np.hstack([self.rig_from_world_R[f],
                                             self.rig_from_world_t[f][:, None]]))

    def world_from_rig_positions(self) -> np.ndarray:
        """(F, 3) rig centres in the world (NaN where not registered)."""
        return -np.einsum("fji,fj->fi", self.rig_from_world_R, self.rig_from_world_t)

    def at_infinity(self, tol: float = 1e-9) -> np.ndarray:
        """(P,) bool: points with Xh ~ 0."""
        return np.abs(self.points[:, 3]) <= tol

    # ------------------------------------------------------------------ storage
    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        arrays = dict(
            format=np.array(MODEL_FORMAT), version=np.array(MODEL_VERSION),
            frame_names=np.array(self.frame_names, dtype=str), timestamps=self.timestamps,
            rig_from_world_R=self.rig_from_world_R, rig_from_world_t=self.rig_from_world_t,
            keyframes=self.keyframes, point_ids=self.point_ids, points=self.points,
            obs_frame=self.obs_frame, obs_camera=self.obs_camera, obs_point=self.obs_point,
            obs_pixel=self.obs_pixel, meta_json=np.array(json.dumps(self.meta)))
        if self.point_cov is not None:
            arrays["point_cov"] = np.asarray(self.point_cov, float)
        if self.pose_cov is not None:
            arrays["pose_cov"] = np.asarray(self.pose_cov, float)
        np.savez_compressed(buf, **arrays)
        return buf.getvalue()

    def save(self, folder: str | Path) -> Path:
        """Write `model.npz` and `rig.yaml` into `folder` (each atomically); returns the folder."""
        from mvba.io.atomic import atomic_write_bytes

        folder = Path(folder)
        self.rig.save(folder / "rig.yaml")
        atomic_write_bytes(folder / "model.npz", self.to_bytes())
        return folder

    @classmethod
    def load(cls, folder: str | Path) -> "SparseModel":
        """Read a workspace written by `save`; `InputError` naming what is wrong."""
        folder = Path(folder)
        path = folder / "model.npz"
        if not path.is_file():
            raise InputError(f"{folder}: no model.npz; expected an output folder of "
                             "`mvba reconstruct`")
        rerun = "re-run `mvba reconstruct`"
        d = read_npz(path, "model file", rerun)
        check_npz_header(d, path, MODEL_FORMAT, MODEL_VERSION, "model file", "mvba reconstruct",
                         "an output folder of `mvba reconstruct`", version_label="model")
        missing = [k for k in ("frame_names", "timestamps", "rig_from_world_R",
                               "rig_from_world_t", "keyframes", "point_ids", "points",
                               "obs_frame", "obs_camera", "obs_point", "obs_pixel", "meta_json")
                   if k not in d]
        if missing:
            raise InputError(f"{path}: model file lacks {', '.join(missing)}; {rerun}")
        rig = Rig.load(folder / "rig.yaml")
        frame_names = [str(s) for s in npz_field(d, "frame_names", "U", (None,), path, rerun)]
        F, C = len(frame_names), len(rig)
        P = len(npz_field(d, "point_ids", "iu", (None,), path, rerun))
        O = len(npz_field(d, "obs_frame", "iu", (None,), path, rerun))
        a = {k: npz_field(d, k, kinds, shape, path, rerun) for k, kinds, shape in [
            ("timestamps", "iuf", (F,)), ("rig_from_world_R", "iuf", (F, 3, 3)),
            ("rig_from_world_t", "iuf", (F, 3)), ("keyframes", "iu", (None,)),
            ("point_ids", "iu", (P,)), ("points", "iuf", (P, 4)), ("obs_frame", "iu", (O,)),
            ("obs_camera", "iu", (O,)), ("obs_point", "iu", (O,)), ("obs_pixel", "iuf", (O, 2)),
            ("meta_json", "U", ())]}
        for k, shape in (("point_cov", (P, 3, 3)), ("pose_cov", (F, 6, 6))):
            a[k] = npz_field(d, k, "iuf", shape, path, rerun) if k in d else None
        for k, hi, what in (("keyframes", F, "frame sets"), ("obs_frame", F, "frame sets"),
                            ("obs_camera", C, "cameras in rig.yaml"), ("obs_point", P, "points")):
            if not in_range(a[k], 0, hi):
                raise InputError(f"{path}: '{k}' holds indices outside [0, {hi}) ({hi} {what}); "
                                 f"{rerun} (or pass the rig.yaml it was made with)")
        if not (np.all(np.isfinite(a["points"])) and np.all(np.isfinite(a["obs_pixel"]))):
            raise InputError(f"{path}: non-finite points or observed pixels; {rerun}")
        from mvba.io.validate import check_model_arrays     # issue 14 hook (safety)

        check_model_arrays(a, path, rerun)
        try:
            meta = json.loads(str(a["meta_json"]))
        except ValueError as e:
            raise InputError(f"{path}: meta_json is not valid JSON ({e}); {rerun}") from None
        if not isinstance(meta, dict):
            raise InputError(f"{path}: meta_json must hold a JSON object, found "
                             f"{type(meta).__name__}; {rerun}")
        return cls(rig=rig, frame_names=frame_names, timestamps=a["timestamps"],
                   rig_from_world_R=a["rig_from_world_R"], rig_from_world_t=a["rig_from_world_t"],
                   keyframes=a["keyframes"], point_ids=a["point_ids"], points=a["points"],
                   obs_frame=a["obs_frame"], obs_camera=a["obs_camera"],
                   obs_point=a["obs_point"], obs_pixel=a["obs_pixel"],
                   point_cov=a["point_cov"], pose_cov=a["pose_cov"], meta=meta)
