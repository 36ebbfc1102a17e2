"""Alignment of trajectories: Umeyama's closed-form least-squares SE(3) / Sim(3).

Umeyama, *Least-squares estimation of transformation parameters between two point patterns*,
IEEE PAMI 13(4), 1991: for corresponding points ``src`` and ``dst`` (N, 3) find ``s, R, t``
minimising ``sum |dst_i - (s R src_i + t)|^2`` (eq. 40-42), with ``s = 1`` for SE(3).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mvba.errors import EstimationError

__all__ = ["Similarity", "umeyama", "align_positions"]


@dataclass(frozen=True)
class Similarity:
    """``dst_from_src``: ``x_dst = scale * R x_src + t``."""
    scale: float
    R: np.ndarray          # (3, 3)
    t: np.ndarray          # (3,) metres (of dst)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map points (..., 3) from src to dst."""
        return self.scale * (np.asarray(points, float) @ self.R.T) + self.t

    def apply_world_from_rig(self, R_wr: np.ndarray, t_wr: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray]:
        """Map poses world_from_rig (K,3,3), (K,3) given in src to dst (rotation R @ R_wr)."""
        return self.R @ R_wr, self.apply(t_wr)

    def to_dict(self) -> dict:
        return {"scale": float(self.scale), "R": self.R.tolist(), "t": self.t.tolist()}

    @classmethod
    def identity(cls) -> "Similarity":
        return cls(1.0, np.eye(3), np.zeros(3))


def umeyama(src, dst, with_scale: bool) -> Similarity:
    """Least-squares ``dst ~ s R src + t`` over corresponding rows of src, dst (N, 3).

    Needs N >= 3 non-collinear points for a unique rotation (N >= 2 suffices for a translation
    plus scale along a line, but the rotation about that line is then arbitrary):
    `EstimationError` otherwise, or when any input is non-finite.
    """
    src = np.asarray(src, float).reshape(-1, 3)
    dst = np.asarray(dst, float).reshape(-1, 3)
    if src.shape != dst.shape:
        raise EstimationError(f"alignment: {len(src)} source vs {len(dst)} target points")
    if len(src) < 3:
        raise EstimationError(f"alignment needs at least 3 corresponding positions, got {len(src)}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise EstimationError("alignment: non-finite positions")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = float(np.mean(np.sum(xs * xs, axis=1)))
    cov = xd.T @ xs / len(src)                       # eq. 38
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:     # eq. 39: reflection -> rotation
        S[2, 2] = -1.0
    if var_s <= 0 or D[1] <= 1e-12 * max(D[0], 1e-300):
        raise EstimationError("alignment: positions are (nearly) collinear or coincident; "
                              "the rotation is undetermined")
    R = U @ S @ Vt                                   # eq. 40
    scale = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0   # eq. 42
    t = mu_d - scale * R @ mu_s                      # eq. 41
    return Similarity(scale, R, t)


def align_positions(est, ref, mode: str) -> Similarity:
    """Transformation ref_from_est: mode 'se3', 'sim3' or 'none' (identity)."""
    if mode == "none":
        return Similarity.identity()
    if mode not in ("se3", "sim3"):
        raise ValueError(f"alignment mode must be 'se3', 'sim3' or 'none', got {mode!r}")
    return umeyama(est, ref, with_scale=(mode == "sim3"))
