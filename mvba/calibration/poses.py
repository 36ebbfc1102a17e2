"""Pose estimation on rays: planar-board resection, batched Gauss-Newton refinement, rotation
averaging and the initial rig (cam_from_rig) from views that two cameras share.

Everything works on unit rays in the camera frame, so board corners more than 90 degrees off the
optical axis are used like any other (no x/z step).
"""
from __future__ import annotations

import logging
from collections import deque

import numpy as np

from mvba.errors import EstimationError
from mvba.geometry import matrix_to_quat, quat_to_matrix, so3_exp, so3_log

logger = logging.getLogger(__name__)


# ---------------------------------------------------------------------------- tangent basis
def tangent_basis(u: np.ndarray) -> np.ndarray:
    """Orthonormal basis (N, 3, 2) of the tangent plane at unit rays u (N, 3).

    The Householder basis of `mvba.geometry.null_space`: J = [[I - u0 u0^T / (1 + s u_z)],
    [-s u0^T]], s = +1 for u_z >= -1/2, else -1. Any orthonormal basis gives the same cost.
    """
    s = np.where(u[:, 2] >= -0.5, 1.0, -1.0)
    u0 = u[:, :2]
    den = 1.0 + s * u[:, 2]
    J = np.empty((len(u), 3, 2))
    J[:, :2, :] = np.eye(2) - u0[:, :, None] * u0[:, None, :] / den[:, None, None]
    J[:, 2, :] = -s[:, None] * u0
    return J


def reduced_residual(u: np.ndarray, d: np.ndarray, jacobians: bool = True):
    """Ray residual of docs/formats.md §1: the predicted direction N(d) in the tangent plane of the
    observed unit ray u, r = J(u)^T N(d) (N, 2).

    Returns r, and with `jacobians` dr/dd (N, 2, 3) and dr/du (N, 2, 3) (u varying on the sphere;
    only its tangent components matter).
    """
    dn = np.linalg.norm(d, axis=1)
    n = d / dn[:, None]
    s = np.where(u[:, 2] >= -0.5, 1.0, -1.0)
    u0, n0 = u[:, :2], n[:, :2]
    den = 1.0 + s * u[:, 2]
    un = np.einsum("ij,ij->i", u0, n0)
    g = un / den + s * n[:, 2]
    r = n0 - u0 * g[:, None]
    if not jacobians:
        return r, None, None
    J = tangent_basis(u)
    Jt = np.swapaxes(J, 1, 2)                                   # (N, 2, 3) = dr/dn
    dr_dd = (Jt - r[:, :, None] * n[:, None, :]) / dn[:, None, None]
    dr_du = np.empty((len(u), 2, 3))
    dr_du[:, :, :2] = -g[:, None, None] * np.eye(2) - u0[:, :, None] * n0[:, None, :] \
        / den[:, None, None]
    dr_du[:, :, 2] = s[:, None] * u0 * (un / den ** 2)[:, None]
    return r, dr_dd, dr_du


def skew_batch(v: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3, 3) cross-product matrices."""
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def project_rotation(M: np.ndarray) -> np.ndarray:
    """Nearest rotation(s) (..., 3, 3) to M (..., 3, 3) in the Frobenius norm."""
    U, _, Vt = np.linalg.svd(M)
    D = np.ones(M.shape[:-1])
    D[..., 2] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


# ---------------------------------------------------------------------------- resection
def planar_pose_from_rays(rays: np.ndarray, obj: np.ndarray):
    """cam_from_board (R (3,3), t (3,)) of a planar board (obj z = 0) from unit rays (K, 3).

    Linear "spherical homography": u x (H [X, Y, 1]^T) = 0 (a DLT on rays, valid for any ray
    direction), the sign of H fixed so that the points lie along +u (rays, not lines), then
    H = lambda [r1 r2 t] and R the nearest rotation to [r1, r2, r1 x r2]. None if degenerate.
    """
    if len(rays) < 4:
        return None
    xy = obj[:, :2]
    m = xy.mean(axis=0)
    sc = np.sqrt(np.mean(np.sum((xy - m) ** 2, axis=1)))
    if not sc > 0:
        return None
    N = np.array([[1 / sc, 0, -m[0] / sc], [0, 1 / sc, -m[1] / sc], [0, 0, 1]])
    p = np.c_[(xy - m) / sc, np.ones(len(xy))]
    S = skew_batch(rays)                                         # (K, 3, 3)
    A = (S[:, :, :, None] * p[:, None, None, :]).reshape(-1, 9)  # rows k: [S[k,m] p]_m
    _, sv, Vt = np.linalg.svd(A, full_matrices=False)
    if sv[-2] < 1e-9 * sv[0]:
        return None
    H = Vt[-1].reshape(3, 3) @ N
    proj = (H @ np.c_[xy, np.ones(len(xy))].T).T
    if np.sum(np.einsum("ij,ij->i", proj, rays)) < 0:
        H = -H
    lam = 0.5 * (np.linalg.norm(H[:, 0]) + np.linalg.norm(H[:, 1]))
    if not lam > 0:
        return None
    r1, r2, t = H[:, 0] / lam, H[:, 1] / lam, H[:, 2] / lam
    R = project_rotation(np.stack([r1, r2, np.cross(r1, r2)], axis=1))
    return R, t


def refine_poses(rays: np.ndarray, obj: np.ndarray, view: np.ndarray, R: np.ndarray,
                 t: np.ndarray, iterations: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched Gauss-Newton for cam_from_board poses (V, 3, 3)/(V, 3) on the ray residual.

    rays (N, 3) unit observed rays, obj (N, 3) board points, view (N,) pose index. Returns the
    refined R, t and the per-view RMS of the residual (rad).
    """
    R, t = R.copy(), t.copy()
    V = len(R)
    lam = 1e-6
    for _ in range(iterations):
        pb = np.einsum("nij,nj->ni", R[view], obj)
        d = pb + t[view]
        r, dr_dd, _ = reduced_residual(rays, d)
        Jw = -dr_dd @ skew_batch(pb)                            # left perturbation of R
        Jn = np.concatenate([Jw, dr_dd], axis=2)                 # (N, 2, 6)
        H = np.zeros((V, 6, 6))
        g = np.zeros((V, 6))
        np.add.at(H, view, np.einsum("nki,nkj->nij", Jn, Jn))
        np.add.at(g, view, np.einsum("nki,nk->ni", Jn, r))
        H += lam * (np.eye(6) * (np.trace(H, axis1=1, axis2=2)[:, None, None] / 6 + 1e-12))
        try:
            dx = -np.linalg.solve(H, g[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            break
        R = so3_exp(dx[:, :3]) @ R
        t = t + dx[:, 3:]
        if np.max(np.abs(dx)) < 1e-12:
            break
    pb = np.einsum("nij,nj->ni", R[view], obj)
    r, _, _ = reduced_residual(rays, pb + t[view], jacobians=False)
    ss = np.bincount(view, np.sum(r * r, axis=1), minlength=V)
    cnt = np.bincount(view, minlength=V)
    rms = np.sqrt(ss / np.maximum(cnt, 1))
    return R, t, rms


# ---------------------------------------------------------------------------- averaging
def average_rotations(Rs: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Chordal L2 mean of rotations (K, 3, 3) via quaternions: the dominant eigenvector of
    sum w q q^T (sign-invariant)."""
    q = matrix_to_quat(Rs)
    w = np.ones(len(q)) if weights is None else weights
    M = np.einsum("k,ki,kj->ij", w, q, q)
    _, vecs = np.linalg.eigh(M)
    return quat_to_matrix(vecs[:, -1])


def robust_average_pose(Rs: np.ndarray, ts: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust mean of poses (K, 3, 3)/(K, 3): chordal quaternion mean, samples further than
    max(3 x median, 0.5 deg) from it dropped and the mean recomputed; translation: the
    component-wise median of the inliers. Returns (R, t, inlier mask)."""
    inl = np.ones(len(Rs), bool)
    R = average_rotations(Rs)
    for _ in range(3):
        ang = np.linalg.norm(so3_log(Rs @ R.T), axis=1)
        tang = np.linalg.norm(ts - np.median(ts[inl], axis=0), axis=1)
        new = (ang <= max(3 * np.median(ang), np.radians(0.5))) & \
              (tang <= max(3 * np.median(tang), 1e-3))
        if not new.any():
            break
        inl = new
        R = average_rotations(Rs[inl])
    t = np.median(ts[inl], axis=0)
    return R, t, inl


def shared_views(by_frame: dict[int, list[int]]) -> dict[tuple[int, int], list[int]]:
    """{(a, b): frames where cameras a and b both see the board} (both orders) from
    {frame: cameras seeing it}."""
    shared: dict[tuple[int, int], list[int]] = {}
    for f, cams in by_frame.items():
        for a in cams:
            for b in cams:
                if a != b:
                    shared.setdefault((a, b), []).append(f)
    return shared

def initial_rig(cam_from_board_R: dict, cam_from_board_t: dict, num_cameras: int,
                reference: int, camera_names: list[str]):
    """cam_from_rig (rig frame = reference camera) from views that pairs of cameras share.

    cam_from_board_R/t map (camera, frame) -> pose. For every pair (a, b) seen together, the
    relative poses b_from_a = b_from_board * (a_from_board)^-1 are robustly averaged; cameras
    are chained to the reference along a spanning tree that prefers pairs with many shared
    views (breadth-first over the camera graph, strongest edge first). A camera that is not
    connected to the reference is an `EstimationError` naming it.
    Returns (R (C,3,3), t (C,3), edges used [(parent, child, shared views)]).
    """
    by_frame: dict[int, list[int]] = {}
    for (c, f) in cam_from_board_R:
        by_frame.setdefault(f, []).append(c)
    shared = shared_views(by_frame)
    R_out = np.zeros((num_cameras, 3, 3))
    t_out = np.zeros((num_cameras, 3))
    R_out[reference] = np.eye(3)
    done = {reference}
    edges = []
    queue = deque([reference])
    while queue:
        # expand the strongest edge from the connected set first
        cands = [(len(fr), a, b) for (a, b), fr in shared.items() if a in done and b not in done]
        if not cands:
            break
        n, a, b = max(cands)
        frames = shared[(a, b)]
        Rb = np.stack([cam_from_board_R[(b, f)] @ cam_from_board_R[(a, f)].T for f in frames])
        tb = np.stack([cam_from_board_t[(b, f)] - Rb[i] @ cam_from_board_t[(a, f)]
                       for i, f in enumerate(frames)])
        Rab, tab, inl = robust_average_pose(Rb, tb)               # b_from_a
        R_out[b] = Rab @ R_out[a]
        t_out[b] = Rab @ t_out[a] + tab
        done.add(b)
        edges.append((a, b, n, int(inl.sum())))
        queue.append(b)
    missing = [camera_names[c] for c in range(num_cameras) if c not in done]
    if missing:
        raise EstimationError(
            f"camera{'s' if len(missing) > 1 else ''} {', '.join(missing)} never "
            f"see{'' if len(missing) > 1 else 's'} the board at the same time as "
            f"{camera_names[reference]} or a camera connected to it, so "
            f"{'their' if len(missing) > 1 else 'its'} cam_from_rig is undetermined; "
            "add frames in which it and another camera see the board together")
    return R_out, t_out, edges
