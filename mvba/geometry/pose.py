"""Rigid transformations ``b_from_a`` (``x_b = R x_a + t``) and the SE(3) exponential map.

Tangent vectors are ``xi = [omega, v]`` (6,): rotation first (rad), then translation (m), as in
GTSAM's Pose3. ``se3_exp(xi) = (exp(omega), Jl(omega) v)`` is the matrix exponential of the twist
``[[skew(omega), v], [0, 0]]``. Perturbations are on the **left** (in frame b):
``b_from_a.retract(xi) = Rigid3.exp(xi) @ b_from_a``.

In hot paths poses are plain arrays (rotations (K, 3, 3), translations (K, 3)); `se3_exp` and
`se3_log` work on those, `Rigid3` is the immutable single-pose value type.
"""
from __future__ import annotations

import numpy as np

from mvba.geometry._checks import as_array, as_vectors
from mvba.geometry.rotation import (
    matrix_to_quat, quat_conjugate, quat_exp, quat_log, quat_multiply, quat_to_matrix, so3_exp,
    so3_left_jacobian, so3_left_jacobian_inverse,
)

__all__ = ["Rigid3", "se3_exp", "se3_log"]

_QUAT_NORM_TOL = 1e-3    # accept quaternions rounded in text files; reject un-normalised ones


def se3_exp(xi) -> tuple[np.ndarray, np.ndarray]:
    """SE(3) exponential of twists xi (..., 6) = [omega, v] -> (R (..., 3, 3), t (..., 3)).

    ``R = exp(omega)``, ``t = V v`` with ``V = Jl(omega) = I + (1-cos t)/t^2 K + (t-sin t)/t^3 K^2``
    (Taylor series near zero).
    """
    xi = as_array(xi, (6,), "se3_exp(xi)")
    omega, v = xi[..., :3], xi[..., 3:]
    return so3_exp(omega), (so3_left_jacobian(omega) @ v[..., None])[..., 0]


def se3_log(R, t) -> np.ndarray:
    """SE(3) logarithm of (R (..., 3, 3), t (..., 3)) -> xi (..., 6) = [omega, v],
    ``|omega| <= pi``.

    ``v = V^-1 t`` with ``V^-1 = I - K/2 + (1/t^2 - (1+cos t)/(2 t sin t)) K^2``.
    """
    R = as_array(R, (3, 3), "se3_log(R)")
    t = as_array(t, (3,), "se3_log(t)")
    omega = quat_log(matrix_to_quat(R))
    v = (so3_left_jacobian_inverse(omega) @ t[..., None])[..., 0]
    return np.concatenate(np.broadcast_arrays(omega, v), axis=-1)


def _canonical_quat(q: np.ndarray) -> np.ndarray:
    """Sign of a unit quaternion fixed so that its first non-zero component is positive."""
    nz = np.flatnonzero(q)
    if nz.size and q[nz[0]] < 0.0:
        return -q
    return q


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


class Rigid3:
    """Immutable rigid transformation ``b_from_a``: ``x_b = R x_a + t``.

    Parameters
    ----------
    rotation_wxyz : (4,) unit quaternion [w, x, y, z] (Hamilton). Norms within 1e-3 of one are
        accepted (values rounded in text files) and normalised; the stored sign has w >= 0.
    translation : (3,) metres, the origin of frame a expressed in frame b.

    Attributes ``rotation_wxyz`` (4,), ``translation`` (3,) and ``rotation_matrix`` (3, 3) are
    read-only arrays. ``b_from_a @ a_from_x`` composes (-> ``b_from_x``). ``==`` is exact equality;
    use `allclose` to compare with tolerances.
    """

    __slots__ = ("_q", "_t", "_R")

    def __init__(self, rotation_wxyz=(1.0, 0.0, 0.0, 0.0), translation=(0.0, 0.0, 0.0)):
        q = as_array(rotation_wxyz, (4,), "Rigid3(rotation_wxyz)")
        t = as_array(translation, (3,), "Rigid3(translation)")
        if q.shape != (4,):
            raise ValueError(f"Rigid3(rotation_wxyz): expected shape (4,), got {q.shape}")
        if t.shape != (3,):
            raise ValueError(f"Rigid3(translation): expected shape (3,), got {t.shape}")
        n = float(np.linalg.norm(q))
        if abs(n - 1.0) > _QUAT_NORM_TOL:
            raise ValueError(f"Rigid3(rotation_wxyz): expected a unit quaternion [w, x, y, z], "
                             f"got norm {n:.6g}; normalise it first (quat_normalize)")
        self._set(_canonical_quat(q / n), t)

    def _set(self, q: np.ndarray, t: np.ndarray) -> None:
        object.__setattr__(self, "_q", _frozen(q))
        object.__setattr__(self, "_t", _frozen(t))
        object.__setattr__(self, "_R", _frozen(quat_to_matrix(q)))

    @classmethod
    def _raw(cls, q: np.ndarray, t: np.ndarray) -> "Rigid3":
        """Internal constructor from an already unit quaternion (no validation)."""
        obj = cls.__new__(cls)
        obj._set(_canonical_quat(q / np.linalg.norm(q)), t)
        return obj

    def __setattr__(self, name, value):
        raise AttributeError("Rigid3 is immutable; build a new one instead")

    def __delattr__(self, name):
        raise AttributeError("Rigid3 is immutable")

    def __reduce__(self):
        return (Rigid3, (self._q.copy(), self._t.copy()))

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self

    # ------------------------------------------------------------------ construction
    @classmethod
    def identity(cls) -> "Rigid3":
        """The identity transformation."""
        return cls()

    @classmethod
    def from_matrix(cls, matrix, *, atol: float = 1e-6) -> "Rigid3":
        """From a (3, 4) ``[R | t]`` or (4, 4) homogeneous matrix.

        R must be a rotation within `atol` (``|R^T R - I|_max``, det > 0); it is projected onto
        SO(3) (SVD) before conversion. A (4, 4) matrix must have the last row [0, 0, 0, 1].
        """
        M = as_vectors(matrix, "Rigid3.from_matrix(matrix)", finite=False)
        if M.shape not in ((3, 4), (4, 4)):
            raise ValueError(f"Rigid3.from_matrix: expected shape (3, 4) or (4, 4), got {M.shape}")
        if not np.isfinite(M).all():
            raise ValueError("Rigid3.from_matrix: expected finite values, found NaN or infinity")
        if M.shape == (4, 4) and np.max(np.abs(M[3] - [0.0, 0.0, 0.0, 1.0])) > 1e-9:
            raise ValueError(f"Rigid3.from_matrix: last row of a 4x4 matrix must be [0, 0, 0, 1], "
                             f"got {M[3].tolist()}")
        R = M[:3, :3]
        err = float(np.max(np.abs(R.T @ R - np.eye(3))))
        if err > atol or np.linalg.det(R) <= 0.0:
            raise ValueError(f"Rigid3.from_matrix: the 3x3 block is not a rotation "
                             f"(max |R^T R - I| = {err:.3g}, det = {np.linalg.det(R):.6g}; "
                             f"tolerance {atol:g})")
        u, _, vt = np.linalg.svd(R)
        return cls._raw(matrix_to_quat(u @ vt), M[:3, 3])

    @classmethod
    def exp(cls, xi) -> "Rigid3":
        """Pose of the twist ``xi = [omega (rad), v (m)]`` (6,): rotation exp(omega),
        t = Jl(omega) v."""
        xi = as_array(xi, (6,), "Rigid3.exp(xi)")
        if xi.shape != (6,):
            raise ValueError(f"Rigid3.exp(xi): expected shape (6,), got {xi.shape}")
        omega, v = xi[:3], xi[3:]
        return cls._raw(quat_exp(omega), so3_left_jacobian(omega) @ v)

    # ------------------------------------------------------------------ accessors
    @property
    def rotation_wxyz(self) -> np.ndarray:
        """(4,) unit quaternion [w, x, y, z], w >= 0 (read-only)."""
        return self._q

    @property
    def translation(self) -> np.ndarray:
        """(3,) translation t in metres (read-only)."""
        return self._t

    @property
    def rotation_matrix(self) -> np.ndarray:
        """(3, 3) rotation matrix R (read-only)."""
        return self._R

    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous matrix ``[[R, t], [0, 1]]`` (a new, writable array)."""
        M = np.eye(4)
        M[:3, :3] = self._R
        M[:3, 3] = self._t
        return M

    # ------------------------------------------------------------------ group operations
    def compose(self, a_from_x: "Rigid3") -> "Rigid3":
        """``b_from_a.compose(a_from_x) -> b_from_x`` (apply a_from_x first). Same as ``@``."""
        if not isinstance(a_from_x, Rigid3):
            raise ValueError(f"Rigid3.compose: expected a Rigid3, got {type(a_from_x).__name__}")
        return Rigid3._raw(quat_multiply(self._q, a_from_x._q), self._R @ a_from_x._t + self._t)

    def __matmul__(self, other):
        if isinstance(other, Rigid3):
            return self.compose(other)
        return NotImplemented

    def inverse(self) -> "Rigid3":
        """``a_from_b``: rotation R^T, translation -R^T t."""
        return Rigid3._raw(quat_conjugate(self._q), -(self._R.T @ self._t))

    # ------------------------------------------------------------------ acting on things
    def apply(self, points) -> np.ndarray:
        """Transform Euclidean points (..., 3) (m) from frame a to frame b: ``R x + t``."""
        p = as_array(points, (3,), "Rigid3.apply(points)")
        return p @ self._R.T + self._t

    def apply_homogeneous(self, X) -> np.ndarray:
        """Transform homogeneous points X (..., 4) = [X0, Xh]: ``[R X0 + t Xh, Xh]``.

        Points at infinity (Xh = 0) are only rotated. The result keeps the scale of X (it is
        not re-normalised; use `normalize_homogeneous` if a unit vector is needed).
        """
        X = as_array(X, (4,), "Rigid3.apply_homogeneous(X)")
        out = np.empty(X.shape, dtype=np.float64)
        out[..., :3] = X[..., :3] @ self._R.T + X[..., 3:] * self._t
        out[..., 3] = X[..., 3]
        return out

    def rotate(self, dirs) -> np.ndarray:
        """Rotate direction vectors (..., 3) from frame a to frame b: ``R d`` (no translation)."""
        d = as_array(dirs, (3,), "Rigid3.rotate(dirs)")
        return d @ self._R.T

    # ------------------------------------------------------------------ tangent space
    def log(self) -> np.ndarray:
        """Twist (6,) ``[omega, v]`` with ``Rigid3.exp(self.log()) == self``, ``|omega| <= pi``."""
        omega = quat_log(self._q)
        return np.concatenate([omega, so3_left_jacobian_inverse(omega) @ self._t])

    def retract(self, xi) -> "Rigid3":
        """Left perturbation in frame b: ``Rigid3.exp(xi) @ self``; xi (6,) = [omega, v]."""
        return Rigid3.exp(xi) @ self

    def local(self, other: "Rigid3") -> np.ndarray:
        """Twist (6,) from self to other: ``(other @ self.inverse()).log()``; inverse of retract."""
        if not isinstance(other, Rigid3):
            raise ValueError(f"Rigid3.local: expected a Rigid3, got {type(other).__name__}")
        return (other @ self.inverse()).log()

    def angle_to(self, other: "Rigid3") -> float:
        """Angle (rad, in [0, pi]) of the relative rotation between self and other."""
        if not isinstance(other, Rigid3):
            raise ValueError(f"Rigid3.angle_to: expected a Rigid3, got {type(other).__name__}")
        d = quat_multiply(other._q, quat_conjugate(self._q))
        return float(2.0 * np.arctan2(np.linalg.norm(d[1:]), abs(d[0])))

    def distance_to(self, other: "Rigid3") -> float:
        """Distance (m) between the origins of frame b of the two poses, measured in frame a.

        For ``rig_from_world`` poses: the distance between the rig positions in the world
        (``|C1 - C2|`` with ``C = -R^T t``); equals ``|translation of other @ self.inverse()|``,
        consistent with `local` and `angle_to`.
        """
        if not isinstance(other, Rigid3):
            raise ValueError(f"Rigid3.distance_to: expected a Rigid3, got {type(other).__name__}")
        c_self = self._R.T @ self._t
        c_other = other._R.T @ other._t
        return float(np.linalg.norm(c_self - c_other))

    # ------------------------------------------------------------------ comparison, display
    def allclose(self, other: "Rigid3", *, angle_tol: float = 1e-9, atol: float = 1e-9) -> bool:
        """True if the rotations differ by at most `angle_tol` rad and the translations by at
        most `atol` m (Euclidean norm of t_self - t_other)."""
        if not isinstance(other, Rigid3):
            raise ValueError(f"Rigid3.allclose: expected a Rigid3, got {type(other).__name__}")
        return (self.angle_to(other) <= angle_tol
                and float(np.linalg.norm(self._t - other._t)) <= atol)

    def __eq__(self, other):
        if not isinstance(other, Rigid3):
            return NotImplemented
        return bool(np.array_equal(self._q, other._q) and np.array_equal(self._t, other._t))

    def __hash__(self):
        return hash((self._q.tobytes(), self._t.tobytes()))

    def __repr__(self) -> str:
        q = ", ".join(repr(float(v)) for v in self._q)
        t = ", ".join(repr(float(v)) for v in self._t)
        return f"Rigid3(rotation_wxyz=[{q}], translation=[{t}])"
