"""The frame in which an estimated trajectory is compared with the ground truth.

Ground truth (`groundtruth.txt`) is ``world_from_rig`` of the TRUE rig; an estimate is
``world_from_rig`` of its own rig, whose frame need not be the true rig's (the rig frame of
`mvba calibrate` is its camera 0). Both sides are mapped into one frame they share:

- ``rig``: both rigs place camera 0 alike (the same ``cam0_from_rig``), so the rig frames are
  the same frame on camera 0 and the poses are compared as they are;
- ``camera``: otherwise camera 0's trajectory, ``cam0_from_world = cam0_from_rig @
  rig_from_world``, each side with its own rig;
- ``body``: a ``body_from_rig`` transform given with the ground truth (the estimate's rig frame
  in the ground truth's body frame): ``body_from_world = body_from_rig @ rig_from_world`` for the
  estimate, the ground truth as it is.

`groundtruth_frame` finds what a ground-truth file comes with: ``body_from_rig.yaml`` beside it,
else the true rig ``rig.yaml`` beside it (a sequence folder's own rig), else nothing (the rig
frames are then assumed to be the same, as before this module).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvba.errors import ConfigError, InputError
from mvba.geometry.pose import Rigid3

__all__ = ["EvaluationFrame", "map_rig_from_world", "evaluation_frame", "groundtruth_frame",
           "load_body_from_rig", "BODY_FROM_RIG_FILE", "TRUTH_RIG_FILE"]

BODY_FROM_RIG_FILE = "body_from_rig.yaml"     # beside groundtruth.txt: the estimate's rig frame
TRUTH_RIG_FILE = "rig.yaml"                   # beside groundtruth.txt: the true rig
SAME_FRAME_ANGLE_RAD = 1e-9                   # cam0_from_rig this close: the same rig frame
SAME_FRAME_M = 1e-9


def map_rig_from_world(frame_from_rig: Rigid3, R_rw: np.ndarray, t_rw: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """``frame_from_world = frame_from_rig @ rig_from_world`` for poses (K,3,3), (K,3).

    NaN poses (frame sets without a pose) stay NaN.
    """
    A, a = frame_from_rig.rotation_matrix, frame_from_rig.translation
    R_rw = np.asarray(R_rw, float)
    t_rw = np.asarray(t_rw, float)
    return np.einsum("ab,kbc->kac", A, R_rw), t_rw @ A.T + a


@dataclass(frozen=True)
class EvaluationFrame:
    """How estimated and true ``rig_from_world`` poses are brought into one shared frame."""
    kind: str                           # "rig", "camera" or "body"
    name: str                           # "rig", the camera's name ("cam0") or "body"
    estimate_frame_from_rig: Rigid3     # shared frame from the estimate's rig frame
    truth_frame_from_rig: Rigid3        # shared frame from the true rig's frame
    description: str
    truth_source: str | None = None     # the file the true rig / body_from_rig came from

    def map_estimate(self, R_rw, t_rw) -> tuple[np.ndarray, np.ndarray]:
        """Estimated rig_from_world (K,3,3), (K,3) -> frame_from_world."""
        return map_rig_from_world(self.estimate_frame_from_rig, R_rw, t_rw)

    def map_truth(self, R_rw, t_rw) -> tuple[np.ndarray, np.ndarray]:
        """True rig_from_world (K,3,3), (K,3) -> frame_from_world."""
        return map_rig_from_world(self.truth_frame_from_rig, R_rw, t_rw)

    def truth_in_estimate_rig(self, R_rw, t_rw) -> tuple[np.ndarray, np.ndarray]:
        """True rig_from_world -> the true poses of the estimate's rig frame (through the
        shared frame), e.g. to draw the ground truth beside the estimated rig centres."""
        return map_rig_from_world(self.estimate_frame_from_rig.inverse()
                                  @ self.truth_frame_from_rig, R_rw, t_rw)

    def for_estimate_rig(self, rig) -> "EvaluationFrame":
        """The same kind of frame for another estimate of the rig (e.g. a calibrating batch
        that refined cam_from_rig): camera 0 through that rig's own cam0_from_rig."""
        if self.kind != "camera":
            return self
        cam = rig.cameras[rig.index(self.name)]
        return EvaluationFrame(self.kind, self.name, cam.cam_from_rig, self.truth_frame_from_rig,
                               self.description, self.truth_source)

    def to_dict(self) -> dict:
        return {"kind": self.kind, "name": self.name, "description": self.description,
                "truth_source": self.truth_source}


def _identity_frame(description: str, source: str | None = None) -> EvaluationFrame:
    return EvaluationFrame("rig", "rig", Rigid3.identity(), Rigid3.identity(), description,
                           source)


def evaluation_frame(estimate_rig, truth_rig=None, body_from_rig: Rigid3 | None = None,
                     truth_source: str | None = None) -> EvaluationFrame:
    """The shared frame of an estimate with rig `estimate_rig` and ground truth of `truth_rig`.

    `body_from_rig` (the estimate's rig frame in the ground truth's body frame) wins over
    `truth_rig`; with neither, the rig frames are assumed to be the same.
    """
    if body_from_rig is not None:
        return EvaluationFrame("body", "body", body_from_rig, Rigid3.identity(),
                               "the ground truth's body frame (estimate mapped by the "
                               "body_from_rig given with the ground truth)", truth_source)
    if truth_rig is None:
        return _identity_frame("rig (assumed to be the ground truth's: no true rig given)")
    cam = estimate_rig.cameras[0]
    if cam.name not in truth_rig.names:
        raise InputError(f"{truth_source or 'true rig'}: has no camera {cam.name!r} (the "
                         f"estimate's camera 0; it has {truth_rig.names}); the ground truth "
                         "must come with the rig of the same cameras")
    true_cam = truth_rig.cameras[truth_rig.index(cam.name)]
    if cam.cam_from_rig.allclose(true_cam.cam_from_rig, angle_tol=SAME_FRAME_ANGLE_RAD,
                                 atol=SAME_FRAME_M):
        return _identity_frame(f"rig (the same frame in both rigs: {cam.name}_from_rig "
                               "equal)", truth_source)
    return EvaluationFrame("camera", cam.name, cam.cam_from_rig, true_cam.cam_from_rig,
                           f"camera {cam.name} ({cam.name}_from_world = {cam.name}_from_rig @ "
                           "rig_from_world, each side with its own rig): the rig frames "
                           "differ", truth_source)


def load_body_from_rig(path: str | Path) -> Rigid3:
    """``body_from_rig`` from a YAML file ``body_from_rig: {rotation_wxyz: [w,x,y,z],
    translation: [x,y,z] (m)}``; a one-line `InputError` for anything else."""
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise InputError(f"{path}: cannot read ({type(e).__name__}); expected YAML "
                         "'body_from_rig: {rotation_wxyz: [w, x, y, z], translation: "
                         "[x, y, z]}'") from None
    pose = data.get("body_from_rig") if isinstance(data, dict) else None
    if not isinstance(pose, dict) or set(pose) != {"rotation_wxyz", "translation"}:
        raise InputError(f"{path}: expected 'body_from_rig' with exactly rotation_wxyz "
                         f"(4 numbers) and translation (3 numbers, m), found {data!r:.80}")
    try:
        return Rigid3(np.asarray(pose["rotation_wxyz"], float),
                      np.asarray(pose["translation"], float))
    except (TypeError, ValueError) as e:
        raise InputError(f"{path}: body_from_rig: {e}") from None


def groundtruth_frame(groundtruth_path: str | Path, estimate_rig) -> EvaluationFrame:
    """The shared frame for ground truth read from `groundtruth_path` (see the module text)."""
    from mvba.rig import Rig

    folder = Path(groundtruth_path).parent
    body = folder / BODY_FROM_RIG_FILE
    if body.is_file():
        return evaluation_frame(estimate_rig, body_from_rig=load_body_from_rig(body),
                                truth_source=str(body))
    rig_path = folder / TRUTH_RIG_FILE
    if not rig_path.is_file():
        return evaluation_frame(estimate_rig)
    try:
        truth_rig = Rig.load(rig_path)
    except ConfigError as e:
        raise InputError(f"{rig_path}: the true rig of {groundtruth_path} is unreadable: "
                         f"{e}") from None
    return evaluation_frame(estimate_rig, truth_rig, truth_source=str(rig_path))
