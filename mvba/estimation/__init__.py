"""Estimation: ray residuals, robust weights, forward intersection, rig resection, relative pose.

Pure library (numpy, vectorised over observations); every estimator works on unit rays in the
camera frame and homogeneous points ``X = [X0, Xh]`` (points at infinity allowed), never on
x/z image coordinates. See docs/estimation.md for the choices made.
"""
from mvba.estimation.gp3p import kabsch, solve_gp3p
from mvba.estimation.intersection import (
    AT_INFINITY, FINITE, REJECT_BEHIND, REJECT_DEGENERATE, REJECT_FEW_RAYS, REJECT_NONE,
    REJECT_REASONS, REJECT_RESIDUAL, REJECTED, IntersectionResult, intersect_rays, rays_in_world,
)
from mvba.estimation.relative_pose import (
    RelativePoseResult, decompose_essential, essential_from_pose, relative_pose, sampson_errors,
)
from mvba.estimation.resection import (
    ResectionResult, ransac_rig_pose, refine_rig_pose, resect_rig,
)
from mvba.estimation.residuals import (
    RayLinearization, angular_error, linearize_rays, predict_directions, ray_residuals,
)
from mvba.estimation.robust import (
    KERNELS, cauchy_rho, cauchy_weight, huber_rho, huber_weight, inlier_mask, mad_sigma,
    msac_cost, ransac_iterations, robust_rho, robust_weight, squared_loss, tukey_rho, tukey_weight,
)

__all__ = [
    # residuals
    "ray_residuals", "linearize_rays", "RayLinearization", "predict_directions", "angular_error",
    # robust
    "huber_weight", "cauchy_weight", "tukey_weight", "huber_rho", "cauchy_rho", "tukey_rho",
    "robust_weight", "robust_rho", "KERNELS", "msac_cost", "inlier_mask", "ransac_iterations",
    "mad_sigma", "squared_loss",
    # intersection
    "intersect_rays", "IntersectionResult", "rays_in_world", "FINITE", "AT_INFINITY", "REJECTED",
    "REJECT_REASONS", "REJECT_NONE", "REJECT_FEW_RAYS", "REJECT_DEGENERATE", "REJECT_BEHIND",
    "REJECT_RESIDUAL",
    # resection
    "resect_rig", "refine_rig_pose", "ransac_rig_pose", "ResectionResult", "solve_gp3p", "kabsch",
    # relative pose
    "relative_pose", "RelativePoseResult", "sampson_errors", "decompose_essential",
    "essential_from_pose",
]
