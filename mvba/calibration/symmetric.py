"""Corner labels of a chessboard that looks the same turned by 180 degrees, made consistent
between the cameras of a rig from geometry.

A chessboard with nx + ny even (e.g. 8x6 inner corners) has the same colour pattern after a
half turn about its centre, so a detector labels a view either way: corner id k or its
opposite ``nx * ny - 1 - k``. One camera does not care (each labelling is a valid board pose),
but the cameras of a rig must agree in every frame. With the half turn
``H = [Rz(pi) | (W, H, 0)]`` (W, H: board extent) a relabelled view's board pose is
``cam_from_board H``. For every pair of cameras the relative pose
``b_from_a = b_from_board H^d a_from_board^-1`` is the same in every shared frame for the right
relative labelling d (and varies with the board's pose for the wrong one): the d of each shared
frame is the one consistent with the largest set of frames. Chained from the reference camera
along the pairs with most shared frames this gives every camera's cam_from_rig; in every frame
the views are then relabelled so that their rig_from_board agree with the first camera's.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mvba.calibration.poses import robust_average_pose, shared_views
from mvba.calibration.target import Target
from mvba.errors import EstimationError

_ANGLE_TOL_DEG = 3.0          # relative poses within this angle (and 20% of the board) agree


@dataclass(frozen=True)
class HalfTurns:
    """Which views (camera, frame) were relabelled, and how well the choice is supported."""
    flipped: frozenset
    pair_support: dict        # (a, b) -> (frames consistent, frames shared)


def half_turn(target: Target) -> tuple[np.ndarray, np.ndarray]:
    """(R (3,3), t (3,)) of the board-frame map taking corner k to corner nx*ny - 1 - k."""
    nx, ny = target.inner_corners
    s = target.square_size
    return np.diag([-1.0, -1.0, 1.0]), np.array([(nx - 1) * s, (ny - 1) * s, 0.0])


def flipped_ids(target: Target, ids: np.ndarray) -> np.ndarray:
    return target.num_corners - 1 - np.asarray(ids)


def _agree(R1, t1, R2, t2, scale: float) -> bool:
    c = np.clip((np.trace(R1.T @ R2) - 1) / 2, -1, 1)
    return bool(np.degrees(np.arccos(c)) < _ANGLE_TOL_DEG
                and np.linalg.norm(t1 - t2) < 0.2 * scale)


def _pair(a, b, frames, R, t, Hr, Ht, scale):
    """Relative labelling d(f) of camera b vs a over shared `frames`, and b_from_a."""
    cand = {}
    for f in frames:
        for d in (0, 1):
            Rb = R[(b, f)] @ (Hr if d else np.eye(3))
            tb = t[(b, f)] + (R[(b, f)] @ Ht if d else 0.0)
            Rr = Rb @ R[(a, f)].T
            cand[(f, d)] = (Rr, tb - Rr @ t[(a, f)])
    best = None
    for _key, (Rc, tc) in cand.items():
        choice = {}
        for f in frames:
            ok = [d for d in (0, 1) if _agree(Rc, tc, *cand[(f, d)], scale)]
            if len(ok) == 1:
                choice[f] = ok[0]
        if best is None or len(choice) > len(best):
            best = choice
    Rs = np.stack([cand[(f, d)][0] for f, d in best.items()])
    ts = np.stack([cand[(f, d)][1] for f, d in best.items()])
    Rab, tab, _ = robust_average_pose(Rs, ts) if len(best) > 1 else (Rs[0], ts[0], None)
    return best, Rab, tab


def resolve_half_turns(cam_from_board_R: dict, cam_from_board_t: dict, target: Target,
                       num_cameras: int, reference: int) -> tuple[HalfTurns, dict, dict]:
    """Consistent labels for a half-turn symmetric board. `cam_from_board_R/t`: (camera,
    frame) -> pose of every view from single-camera calibration. Returns the relabelled views
    and the poses with those views turned (``cam_from_board H``); `EstimationError` when a
    camera shares fewer than two frames with the cameras before it (one frame cannot tell the
    labellings apart)."""
    nx, ny = target.inner_corners
    scale = target.square_size * float(np.hypot(nx - 1, ny - 1))
    by_frame: dict[int, list[int]] = {}
    for (c, f) in cam_from_board_R:
        by_frame.setdefault(f, []).append(c)
    rig_R, rig_t, support = _chain_cameras(cam_from_board_R, cam_from_board_t, by_frame,
                                           target, reference, scale)
    flipped, R_out, t_out = _relabel_frames(cam_from_board_R, cam_from_board_t, by_frame,
                                            target, rig_R, rig_t, scale)
    return HalfTurns(frozenset(flipped), support), R_out, t_out


def _chain_cameras(R: dict, t: dict, by_frame: dict, target: Target, reference: int,
                   scale: float):
    """cam_from_rig of every camera reachable from `reference` (rig frame), chained along the
    pairs with most shared frames with the half turns resolved per pair; and the support
    {(a, b): (consistent frames, shared frames)}."""
    Hr, Ht = half_turn(target)
    shared = shared_views(by_frame)
    rig_R, rig_t, support = {reference: np.eye(3)}, {reference: np.zeros(3)}, {}
    while True:
        cands = [(len(fr), a, b) for (a, b), fr in shared.items() if a in rig_R and b not in rig_R]
        if not cands:
            return rig_R, rig_t, support
        n, a, b = max(cands)
        if n < 2:
            raise EstimationError(
                f"the {target.describe()} looks the same turned by 180 degrees and camera "
                f"{b} shares only one frame with camera {a}: the corner labels cannot be made "
                "consistent; add frames where both see the board, or use a board with one even "
                "and one odd inner-corner count (e.g. 9x6) or a ChArUco board")
        choice, Rab, tab = _pair(a, b, shared[(a, b)], R, t, Hr, Ht, scale)
        support[(a, b)] = (len(choice), n)
        rig_R[b] = Rab @ rig_R[a]
        rig_t[b] = Rab @ rig_t[a] + tab


def _relabel_frames(R: dict, t: dict, by_frame: dict, target: Target, rig_R: dict, rig_t: dict,
                    scale: float):
    """In every frame, the views whose rig_from_board agrees with the first camera's only
    after a half turn: (those views, the poses with them turned)."""
    Hr, Ht = half_turn(target)
    flipped, R_out, t_out = set(), dict(R), dict(t)

    def rig_from_board(c, f, d):
        Rc = R[(c, f)] @ (Hr if d else np.eye(3))
        tc = t[(c, f)] + (R[(c, f)] @ Ht if d else 0.0)
        return rig_R[c].T @ Rc, rig_R[c].T @ (tc - rig_t[c])

    for f, cams in by_frame.items():
        cams = [c for c in sorted(cams) if c in rig_R]
        if len(cams) < 2:
            continue
        Ra, ta = rig_from_board(cams[0], f, 0)
        for c in cams[1:]:
            err = []
            for d in (0, 1):
                Rc, tc = rig_from_board(c, f, d)
                ang = np.arccos(np.clip((np.trace(Ra.T @ Rc) - 1) / 2, -1, 1))
                err.append(ang + np.linalg.norm(ta - tc) / scale)
            if err[1] < err[0]:
                flipped.add((c, f))
                R_out[(c, f)] = R[(c, f)] @ Hr
                t_out[(c, f)] = t[(c, f)] + R[(c, f)] @ Ht
    return flipped, R_out, t_out
