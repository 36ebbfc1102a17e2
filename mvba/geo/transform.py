"""A `SparseModel` expressed in another world frame: ``new_from_map`` a rigid transform (the
model is metric, so no scale).

Poses: ``rig_from_new = rig_from_map @ map_from_new``; their covariances are of the left
increment ``exp(xi) @ rig_from_world`` (rig axes) and do not change. Points: ``Y = H X``
with ``H = [[R, t], [0, 1]]`` and renormalised (Xh keeps its sign); the covariance in the
reduced coordinates of `mvba.geometry.sphere` maps through ``A = J(Y)^T H J(X) / |H X|``
(the derivative of ``dx -> reduce(Y, H retract(X, dx))`` at 0).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from mvba.evaluation.alignment import Similarity
from mvba.geometry.sphere import null_space

__all__ = ["model_in_frame", "point_covariance_map"]


def _homogeneous_matrix(new_from_map: Similarity) -> np.ndarray:
    if abs(new_from_map.scale - 1.0) > 1e-12:
        raise ValueError("model_in_frame: a metric model takes a rigid transform (scale 1), "
                         f"got scale {new_from_map.scale!r}")
    H = np.eye(4)
    H[:3, :3], H[:3, 3] = new_from_map.R, new_from_map.t
    return H


def point_covariance_map(points: np.ndarray, H: np.ndarray) -> np.ndarray:
    """(P, 3, 3) ``A`` of the module docstring for homogeneous unit points (P, 4)."""
    X = np.asarray(points, float)
    HX = X @ H.T
    norm = np.linalg.norm(HX, axis=1)
    Y = HX / norm[:, None]
    return np.einsum("pai,ab,pbj->pij", null_space(Y), H, null_space(X)) / norm[:, None, None]


def model_in_frame(model, new_from_map: Similarity):
    """A copy of `model` (a `SparseModel`) with poses, points and covariances in the frame
    ``new`` (e.g. the local ENU frame of the GNSS fixes)."""
    H = _homogeneous_matrix(new_from_map)
    R_s, t_s = new_from_map.R, new_from_map.t
    R = model.rig_from_world_R @ R_s.T                      # rig_from_new
    t = model.rig_from_world_t - np.einsum("fab,b->fa", R, t_s)
    HX = model.points @ H.T
    points = HX / np.linalg.norm(HX, axis=1, keepdims=True)
    point_cov = None
    if model.point_cov is not None:
        A = point_covariance_map(model.points, H)
        point_cov = A @ model.point_cov @ np.swapaxes(A, 1, 2)
    return dataclasses.replace(model, rig_from_world_R=R, rig_from_world_t=t, points=points,
                               point_cov=point_cov, meta=dict(model.meta))
