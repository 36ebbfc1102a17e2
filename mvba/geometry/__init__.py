"""Geometry: rotations, rigid transformations, reduced coordinates on spheres, homogeneous points.

Imports only numpy; every function vectorises over leading dimensions. Conventions:
quaternions ``[w, x, y, z]`` (Hamilton), transforms ``b_from_a`` (``x_b = R x_a + t``), SE(3)
tangent ``xi = [omega, v]`` (rotation first), left perturbation ``retract(xi) = exp(xi) @ pose``.

The sphere helpers are re-exported with a ``sphere_`` prefix (``sphere_retract`` ...) to keep
them apart from pose retraction and homogeneous normalisation; ``sphere.retract`` etc. also work.
"""
from mvba.geometry import homogeneous, pose, rotation, sphere
from mvba.geometry.homogeneous import (
    from_direction, from_euclidean, is_at_infinity, normalize_homogeneous, to_euclidean,
)
from mvba.geometry.pose import Rigid3, se3_exp, se3_log
from mvba.geometry.rotation import (
    GON_PER_RAD, matrix_to_quat, orthonormalize, quat_conjugate, quat_exp, quat_log,
    quat_multiply, quat_normalize, quat_to_matrix, rotation_angle, skew, so3_exp,
    so3_left_jacobian, so3_left_jacobian_inverse, so3_log, so3_right_jacobian,
    so3_right_jacobian_inverse,
)
from mvba.geometry.sphere import null_space
from mvba.geometry.sphere import normalize as sphere_normalize
from mvba.geometry.sphere import reduce as sphere_reduce
from mvba.geometry.sphere import retract as sphere_retract

__all__ = [
    "homogeneous", "pose", "rotation", "sphere",
    "quat_normalize", "quat_multiply", "quat_conjugate", "quat_to_matrix", "matrix_to_quat",
    "so3_exp", "so3_log", "quat_exp", "quat_log", "skew",
    "so3_right_jacobian", "so3_left_jacobian",
    "so3_right_jacobian_inverse", "so3_left_jacobian_inverse",
    "GON_PER_RAD", "rotation_angle", "orthonormalize",
    "Rigid3", "se3_exp", "se3_log",
    "null_space", "sphere_retract", "sphere_reduce", "sphere_normalize",
    "normalize_homogeneous", "from_euclidean", "to_euclidean", "from_direction", "is_at_infinity",
]
