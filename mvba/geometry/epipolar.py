"""Essential matrices of a relative pose ``cam2_from_cam1 = (R, t)``: ``E = [t]x R``."""
from __future__ import annotations

import numpy as np

from mvba.geometry.rotation import skew

__all__ = ["essential_from_pose", "decompose_essential"]


def essential_from_pose(R, t) -> np.ndarray:
    """E = [t]x R (..., 3, 3)."""
    return skew(np.asarray(t, dtype=np.float64)) @ np.asarray(R, dtype=np.float64)


def decompose_essential(E):
    """The four (R, t) of essential matrices E (K, 3, 3) -> R (K, 4, 3, 3), t (K, 4, 3), |t| = 1."""
    U, _, Vt = np.linalg.svd(E)
    U = U * np.sign(np.linalg.det(U))[:, None, None]
    Vt = Vt * np.sign(np.linalg.det(Vt))[:, None, None]
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    R1, R2 = U @ W @ Vt, U @ W.T @ Vt
    u3 = U[:, :, 2]
    R = np.stack([R1, R1, R2, R2], axis=1)
    t = np.stack([u3, -u3, u3, -u3], axis=1)
    return R, t
