"""GNSS position priors: the antenna's place on the rig, a robust alignment of a trajectory to
the fixes, and the prior residual of a frame pose in the Ceres problem of the batch.

The antenna of a rig pose ``rig_from_world = (R, t)`` is at
``p = R^T (antenna_in_rig - t)`` (world); a fix `g` with one-sigma `sigma` (east, north, up)
gives the residual ``w (p - g) / sigma`` (3,), w the scale that puts it in the units of the
other residuals (the reprojections' pixels: ``w = s0``, the a-priori pixel sigma).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyceres

from mvba.ba.ceres_terms import quat_matrix, quaternion_left_jacobian
from mvba.errors import EstimationError
from mvba.evaluation.alignment import Similarity
from mvba.geometry import skew, so3_exp, so3_log

__all__ = ["antenna_positions", "GnssAlignment", "align_to_gnss", "align_to_gnss_ins",
           "rotation_sigma_deg", "carry_fixes", "carry_attitudes", "combine_fixes",
           "combine_attitudes", "rotation_sigma_given_points", "rotation_information_sigma",
           "GnssEpochs", "poses_at", "carried_rotation_error", "GnssPriorCost"]

ORIENTATION_SIGMA_MAX_DEG = 0.1


def antenna_positions(rig_from_world_R, rig_from_world_t, antenna_in_rig) -> np.ndarray:
    """(K, 3) world positions of the antenna for poses (K, 3, 3), (K, 3); lever arm (3,) m."""
    R = np.asarray(rig_from_world_R, float).reshape(-1, 3, 3)
    t = np.asarray(rig_from_world_t, float).reshape(-1, 3)
    a = np.asarray(antenna_in_rig, float).reshape(3)
    return np.einsum("kba,kb->ka", R, a - t)


def carry_fixes(rig_from_world_R, rig_from_world_t, keyframe_R, keyframe_t, antenna_in_rig,
                enu_fixes) -> np.ndarray:
    """Fixes (M, 3) of frame sets at poses (M, 3, 3), (M, 3) carried to the keyframe at pose
    (3, 3), (3,): ``g_f - (antenna_f - antenna_k)``, the antenna displacement from the poses
    (a fix of the keyframe's antenna, with the fix's own sigma: the displacement's error of
    ~mm over a keyframe spacing is neglected)."""
    ant = antenna_positions(rig_from_world_R, rig_from_world_t, antenna_in_rig)
    ant_k = antenna_positions(np.asarray(keyframe_R)[None], np.asarray(keyframe_t)[None],
                              antenna_in_rig)[0]
    return np.asarray(enu_fixes, float) - (ant - ant_k)


def carry_attitudes(rig_from_world_R, keyframe_R, enu_from_rig) -> np.ndarray:
    """INS attitudes (M, 3, 3) of frame sets at rotations (M, 3, 3) carried to the keyframe
    at rotation (3, 3): ``enu_from_rig_f rig_f_from_world world_from_rig_k``."""
    return np.asarray(enu_from_rig, float) @ np.asarray(rig_from_world_R) @ keyframe_R.T


def combine_fixes(enu_fixes, sigma_enu) -> tuple[np.ndarray, np.ndarray]:
    """(mean (3,), sigma (3,)): the information-weighted mean of fixes (M, 3) of one point
    with one-sigma (M, 3), independent errors assumed."""
    w = 1.0 / np.asarray(sigma_enu, float) ** 2
    info = w.sum(axis=0)
    return (w * np.asarray(enu_fixes, float)).sum(axis=0) / info, 1.0 / np.sqrt(info)


def combine_attitudes(enu_from_rig, sigma_rad, about, common=None,
                      common_sigma_rad: float = 0.0) -> tuple[np.ndarray, float]:
    """(mean (3, 3), sigma rad): the generalised least-squares mean of attitudes (M, 3, 3) of
    one rig, on SO(3) about the rotation `about` (3, 3) (one Gauss-Newton step from there: the
    attitudes are within a few sigma of it).

    Each attitude has an error of its own of one-sigma `sigma_rad` (M,) per axis and, with
    `common` (M,), `common[m]` times an error shared by all of std `common_sigma_rad` per axis:
    an attitude carried to a keyframe through the rotation between them (`carry_attitudes`)
    has that rotation's error, the frame set's rotation error given the map (its own) minus
    the keyframe's (shared; `carry_to_keyframes`). With the covariance ``V = diag(sigma^2) +
    s^2 c c^T`` the GLS weights are ``V^-1 1 = w - w c s^2 (w.c) / (1 + s^2 (w.c^2))`` and the
    mean's variance ``1 / (1^T V^-1 1)`` (w = 1 / sigma^2; Sherman-Morrison). An infinite
    `common_sigma_rad` keeps only the attitudes with ``common == 0`` (sigma inf: none)."""
    w = 1.0 / np.asarray(sigma_rad, float) ** 2
    c = np.zeros(len(w)) if common is None else np.asarray(common, float)
    s2 = float(common_sigma_rad) ** 2
    if not np.isfinite(s2):               # the shared error unknown: those without it only
        w, s2 = np.where(c != 0, 0.0, w), 0.0
    wc = w @ c
    a = w - w * c * (s2 * wc / (1.0 + s2 * (w @ (c * c))))
    if not a.sum() > 0:
        return np.asarray(about, float), float("inf")
    e = so3_log(np.asarray(about, float).T @ np.asarray(enu_from_rig, float))   # rig axes
    return (about @ so3_exp((a[:, None] * e).sum(axis=0) / a.sum()),
            float(1.0 / np.sqrt(a.sum())))


@dataclass(frozen=True)
class GnssEpochs:
    """GNSS fixes (and INS attitudes) at their own epochs, each placed between two frame sets
    of a sequence: epoch e lies after frame set `frame[e]`, at the fraction `w[e]` of the way
    to frame set ``frame[e] + 1`` (0: at it). The frame sets' poses are interpolated to the
    epochs (`poses_at`), not the fixes to the frame sets: each fix then enters once, with
    its own error, however the camera and receiver rates relate."""
    frame: np.ndarray                   # (E,) frame set at or before the epoch
    w: np.ndarray                       # (E,) in [0, 1)
    enu: np.ndarray                     # (E, 3) antenna position, m; NaN: no fix
    sigma: np.ndarray                   # (E, 3) its one-sigma, m
    att: np.ndarray | None = None       # (E, 3, 3) INS enu_from_rig; NaN: none
    att_sigma: np.ndarray | None = None  # (E,) rad
    time: np.ndarray | None = None      # (E,) the epochs' times on the sequence's clock, s

    @classmethod
    def at_frames(cls, frames, enu, sigma, attitudes: dict | None = None) -> "GnssEpochs":
        """Values given at frame sets (`frames` (M,); `attitudes`: frame -> (enu_from_rig,
        sigma rad)) as epochs at those frame sets."""
        frames = np.asarray(frames, np.int64)
        att = att_sigma = None
        if attitudes:
            att = np.full((len(frames), 3, 3), np.nan)
            att_sigma = np.full(len(frames), np.nan)
            for i, f in enumerate(frames.tolist()):
                if f in attitudes:
                    att[i], att_sigma[i] = attitudes[f][0], attitudes[f][1]
        return cls(frames, np.zeros(len(frames)), np.asarray(enu, float).reshape(-1, 3),
                   np.asarray(sigma, float).reshape(-1, 3), att, att_sigma)

    @classmethod
    def of_track(cls, track, frame_times, time_offset_s: float = 0.0,
                 use_attitude: bool = True) -> "GnssEpochs":
        """The epochs of a `GnssTrack` within the frame sets' times `frame_times` (F,)
        (GNSS time + `time_offset_s` = sequence time); epochs before the first frame set or
        after the last, and between frame sets more than 2.5 median spacings apart (no pose
        to interpolate), are left out."""
        tol = 1e-6                            # s: an epoch this close to a frame set is at it
        t = np.asarray(frame_times, float)
        te = np.asarray(track.timestamps, float) + time_offset_s
        f = np.searchsorted(t, te + tol, side="right") - 1
        at = (f >= 0) & (np.abs(te - t[np.maximum(f, 0)]) <= tol)
        inside = (f >= 0) & ((f < len(t) - 1) | at)
        f, te, at = f[inside], te[inside], at[inside]
        nxt = np.minimum(f + 1, len(t) - 1)
        span = t[nxt] - t[f]
        gap = 2.5 * float(np.median(np.diff(t))) if len(t) > 1 else np.inf
        keep = at | (span <= gap)
        inside[np.flatnonzero(inside)[~keep]] = False
        f, te, at, span = f[keep], te[keep], at[keep], span[keep]
        w = np.where(at | ~(span > 0), 0.0,
                     np.clip((te - t[f]) / np.where(span > 0, span, 1.0), 0.0, 1.0))
        has_att = use_attitude and track.enu_from_rig_R is not None
        return cls(f, w, track.enu[inside], track.sigma_enu[inside],
                   track.enu_from_rig_R[inside] if has_att else None,
                   track.sigma_att_rad[inside] if has_att else None, te)

    def placed(self, registered: np.ndarray) -> "GnssEpochs":
        """The epochs whose poses can be interpolated (`placeable`)."""
        k = self.placeable(registered)
        return GnssEpochs(self.frame[k], self.w[k], self.enu[k], self.sigma[k],
                          None if self.att is None else self.att[k],
                          None if self.att is None else self.att_sigma[k],
                          None if self.time is None else self.time[k])

    @property
    def fixes(self) -> int:
        """Epochs with a fix."""
        return int(np.count_nonzero(np.all(np.isfinite(self.enu), axis=1)))

    @property
    def attitudes(self) -> int:
        """Epochs with an INS attitude."""
        return 0 if self.att is None else int(np.count_nonzero(np.isfinite(self.att_sigma)))

    def placeable(self, registered: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray:
        """(E,) bool (or of the epochs `idx`): those whose frame sets (both, or the one at
        w = 0) are registered (`registered` (F,) bool)."""
        reg = np.asarray(registered, bool)
        f = self.frame if idx is None else self.frame[idx]
        w = self.w if idx is None else self.w[idx]
        return reg[f] & ((w == 0) | reg[np.minimum(f + 1, len(reg) - 1)])


def carried_rotation_error(frame, w, keyframe: int) -> tuple[np.ndarray, np.ndarray]:
    """(shared (E,), own (E,)): coefficients of the rotation error of epochs carried to frame
    set `keyframe` through poses interpolated between `frame` and ``frame + 1`` at `w` (E,):
    ``(1 - w) e_f0 + w e_f1 - e_k`` is ``shared`` times the keyframe's error ``-e_k`` plus an
    error of its own of ``own`` times one frame set's (the frame sets' errors given the map
    taken independent and alike)."""
    f0, w = np.asarray(frame, np.int64), np.asarray(w, float)
    shared = np.where(f0 == keyframe, w, np.where(f0 + 1 == keyframe, 1.0 - w, 1.0))
    own = np.where(f0 == keyframe, w, np.where(f0 + 1 == keyframe, 1.0 - w,
                                                 np.hypot(1.0 - w, w)))
    return shared, own


def poses_at(rig_from_world_R, rig_from_world_t, frame, w) -> tuple[np.ndarray, np.ndarray]:
    """rig_from_world (E, 3, 3), (E, 3) at epochs between frame sets `frame` (E,) and
    ``frame + 1`` at fractions `w` (E,): the rotation along the geodesic, the centre on the
    straight line (the poses of frames (F, 3, 3), (F, 3))."""
    R = np.asarray(rig_from_world_R, float)
    t = np.asarray(rig_from_world_t, float)
    f = np.asarray(frame, np.int64)
    w = np.asarray(w, float)
    g = np.minimum(f + 1, len(R) - 1)
    moving = w > 0
    R0, R1 = R[f], R[np.where(moving, g, f)]
    Re = so3_exp(w[:, None] * so3_log(R1 @ np.swapaxes(R0, 1, 2))) @ R0
    c0 = -np.einsum("eba,eb->ea", R0, t[f])
    c1 = -np.einsum("eba,eb->ea", R1, t[np.where(moving, g, f)])
    c = (1.0 - w)[:, None] * c0 + w[:, None] * c1
    return Re, -np.einsum("eab,eb->ea", Re, c)


def rotation_sigma_given_points(X, rays, sigma, rig_from_world_R, rig_from_world_t,
                                cam_from_rig_R, cam_from_rig_t) -> float:
    """Rotation std per axis (rad, RMS over the axes) of one rig pose (3, 3), (3,) given its
    points: the resection's covariance with the points held, from its observations' points
    X (N, 4) homogeneous, rays (N, 3), angular sigma (N,) and their cameras' cam_from_rig
    (N, 3, 3), (N, 3); inf with fewer than 3 observations or a singular system."""
    from mvba.estimation.residuals import linearize_rays

    n = len(X)
    if n < 3:
        return float("inf")
    L = linearize_rays(X, np.broadcast_to(rig_from_world_R, (n, 3, 3)),
                       np.broadcast_to(rig_from_world_t, (n, 3)), cam_from_rig_R,
                       cam_from_rig_t, rays, sigma, with_point=False)
    A = L.d_pose.reshape(-1, 6)
    return float(rotation_information_sigma((A.T @ A)[None], np.array([n]))[0])


def rotation_information_sigma(H, counts) -> np.ndarray:
    """Rotation std per axis (rad, RMS over the axes; (M,)) of poses with information H
    (M, 6, 6) of [omega, v] from `counts` (M,) observations each; inf below 3 or singular."""
    H = np.asarray(H, float)
    out = np.full(len(H), np.inf)
    ok = np.asarray(counts) >= 3
    if np.any(ok):
        d = np.sqrt(np.maximum(np.einsum("mii->mi", H[ok]), 1e-300))      # unit diagonal
        Hn = H[ok] / d[:, :, None] / d[:, None, :]
        ev = np.linalg.eigvalsh(Hn)
        fine = ev[:, 0] > 1e-12 * ev[:, -1]
        C = np.full(Hn.shape, np.inf)
        C[fine] = np.linalg.inv(Hn[fine]) / d[fine][:, :, None] / d[fine][:, None, :]
        tr = np.einsum("mii->m", C[:, :3, :3])
        out[np.flatnonzero(ok)] = np.where(fine, np.sqrt(np.abs(tr) / 3.0), np.inf)
    return out


@dataclass(frozen=True)
class GnssAlignment:
    """enu_from_map and which fixes it kept."""
    enu_from_map: Similarity
    inlier: np.ndarray          # (K,) bool
    normalised: np.ndarray      # (K,) |residual / sigma| after the alignment
    rms_m: float                # RMS of the inliers' residuals (m)
    rotation_sigma_deg: float = float("nan")   # std of the worst-determined rotation axis
    attitude_inlier: np.ndarray | None = None  # (K,) bool of the INS attitudes used, or None

    @property
    def orientation_determined(self) -> bool:
        """Whether the fixes fix the map's orientation to 0.1 deg (not so for a short or
        straight path: its roll about the path is free)."""
        return bool(self.rotation_sigma_deg <= ORIENTATION_SIGMA_MAX_DEG)


def _weighted_umeyama(src, dst, w, with_scale: bool) -> Similarity:
    """Umeyama's solution (mvba.evaluation.alignment) with per-point weights w (N,) >= 0."""
    w = np.asarray(w, float) / np.sum(w)
    mu_s, mu_d = w @ src, w @ dst
    xs, xd = src - mu_s, dst - mu_d
    var_s = float(w @ np.sum(xs * xs, axis=1))
    U, D, Vt = np.linalg.svd((xd * w[:, None]).T @ xs)
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt)) or 1.0])
    if var_s <= 0 or D[1] <= 1e-9 * max(D[0], 1e-300):
        raise EstimationError("GNSS alignment: the fixes are (nearly) collinear; the rotation "
                              "about the flight line is undetermined (fly a turn or give an "
                              "attitude)")
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    return Similarity(scale, R, mu_d - scale * R @ mu_s)


def align_to_gnss(map_antenna, enu_fixes, sigma_enu, with_scale: bool = False,
                  huber_k: float = 2.0, reject_k: float = 5.0,
                  iterations: int = 20) -> GnssAlignment:
    """enu_from_map from antenna positions in the map frame (K, 3) and their fixes (K, 3)
    with one-sigma (K, 3): iteratively reweighted (Huber weights at `huber_k` sigma) weighted
    Umeyama; fixes beyond `reject_k` sigma are outliers (weight 0)."""
    src, dst = np.asarray(map_antenna, float), np.asarray(enu_fixes, float)
    sig = np.asarray(sigma_enu, float)
    w = 1.0 / np.mean(sig**2, axis=1)
    sim = _weighted_umeyama(src, dst, w, with_scale)
    for _ in range(iterations):
        r = np.linalg.norm((sim.apply(src) - dst) / sig, axis=1) / np.sqrt(3)
        huber = np.where(r <= huber_k, 1.0, huber_k / np.maximum(r, 1e-300))
        keep = r <= reject_k
        if keep.sum() < 3:
            raise EstimationError(f"GNSS alignment: {keep.sum()} of {len(r)} fixes agree with "
                                  "the trajectory; check the lever arm, the time offset and "
                                  "the CRS")
        new = _weighted_umeyama(src[keep], dst[keep], (w * huber)[keep], with_scale)
        done = (np.abs(new.t - sim.t).max() < 1e-7 and np.abs(new.R - sim.R).max() < 1e-10)
        sim = new
        if done:
            break
    res = sim.apply(src) - dst
    r = np.linalg.norm(res / sig, axis=1) / np.sqrt(3)
    keep = r <= reject_k
    rms = float(np.sqrt(np.mean(np.sum(res[keep] ** 2, axis=1))))
    return GnssAlignment(sim, keep, r, rms, rotation_sigma_deg(sim.apply(src[keep]),
                                                               sig[keep]))


def align_to_gnss_ins(map_antenna, enu_fixes, sigma_enu, map_from_rig_R, enu_from_rig_R,
                      sigma_att_rad, huber_k: float = 2.0, reject_k: float = 5.0,
                      iterations: int = 30) -> GnssAlignment:
    """Rigid enu_from_map from antenna positions and fixes (K, 3) as `align_to_gnss`, plus
    INS attitudes: the rig's map_from_rig (K, 3, 3) and the INS's enu_from_rig (K, 3, 3) with
    one-sigma per axis (K,) rad; residuals ``log(R_e map_from_rig enu_from_rig^T) / sigma``.
    Gauss-Newton from the attitudes' medoid (of up to 200), Huber weights and `reject_k`
    rejection on both kinds of residual (normalised by sqrt(3)). The attitudes fix the
    rotation where the path does not (a short or straight segment)."""
    p, g = np.asarray(map_antenna, float), np.asarray(enu_fixes, float)
    sig, Rm = np.asarray(sigma_enu, float), np.asarray(map_from_rig_R, float)
    Ro, sa = np.asarray(enu_from_rig_R, float), np.asarray(sigma_att_rad, float)
    R = _rotation_medoid(Ro @ np.swapaxes(Rm, 1, 2))              # robust start: outliers
    wp, wa = 1.0 / sig**2, 1.0 / sa**2
    t = np.sum(wp * (g - p @ R.T), axis=0) / np.sum(wp, axis=0)
    for _ in range(iterations):
        r_p, r_a = p @ R.T + t - g, so3_log(R @ Rm @ np.swapaxes(Ro, 1, 2))
        n_p = np.linalg.norm(r_p / sig, axis=1) / np.sqrt(3)
        n_a = np.linalg.norm(r_a, axis=1) / sa / np.sqrt(3)
        hp, ha = (np.where(n <= huber_k, 1.0, huber_k / np.maximum(n, 1e-300)) * (n <= reject_k)
                  for n in (n_p, n_a))
        J = np.concatenate([-skew(p @ R.T), np.broadcast_to(np.eye(3), (len(p), 3, 3))], 2)
        W = (hp[:, None] * wp)                                        # (K, 3)
        H = np.einsum("kai,ka,kaj->ij", J, W, J)
        H[:3, :3] += np.sum(ha * wa) * np.eye(3)
        b = np.einsum("kai,ka,ka->i", J, W, r_p)
        b[:3] += np.sum((ha * wa)[:, None] * r_a, axis=0)
        x = -np.linalg.solve(H, b)
        R, t = so3_exp(x[:3]) @ R, t + x[3:]
        if np.abs(x[:3]).max() < 1e-12 and np.abs(x[3:]).max() < 1e-9:
            break
    res = p @ R.T + t - g
    r = np.linalg.norm(res / sig, axis=1) / np.sqrt(3)
    keep, keep_a = r <= reject_k, n_a <= reject_k
    rms = float(np.sqrt(np.mean(np.sum(res[keep] ** 2, axis=1))))
    info_att = float(np.sum(wa[keep_a]))
    return GnssAlignment(Similarity(1.0, R, t), keep, r, rms,
                         rotation_sigma_deg(p[keep] @ R.T + t, sig[keep], info_att), keep_a)


def _rotation_medoid(E: np.ndarray, max_samples: int = 200) -> np.ndarray:
    """The rotation of E (K, 3, 3) (of an even subsample of at most `max_samples`) with the
    least summed angle to the others: a start that gross attitude errors do not move."""
    E = E[np.linspace(0, len(E) - 1, min(len(E), max_samples)).astype(int)]
    cos = (np.einsum("iab,jab->ij", E, E) - 1.0) / 2.0               # trace(E_i^T E_j)
    return E[int(np.argmin(np.arccos(np.clip(cos, -1.0, 1.0)).sum(axis=1)))]


def rotation_sigma_deg(enu_antenna: np.ndarray, sigma_enu: np.ndarray,
                       attitude_information: float = 0.0) -> float:
    """Std (deg) of the worst-determined axis of a rigid alignment's rotation to fixes at
    `enu_antenna` (K, 3) with one-sigma (K, 3): the largest eigenvalue of the inverse of the
    rotation's information ``sum_k [q_k]x^T S_k^-1 [q_k]x`` with the translation eliminated
    (Schur complement), plus `attitude_information` x I (sum of 1 / sigma_att^2, rad^-2, of
    INS attitudes). inf when an axis is not determined at all (collinear fixes)."""
    q = np.asarray(enu_antenna, float)
    w = 1.0 / np.asarray(sigma_enu, float) ** 2                     # (K, 3) diagonal S^-1
    J = -skew(q)                                                     # d residual / d omega
    H_ww = np.einsum("kji,kj,kjl->il", J, w, J)
    H_tw = np.einsum("kj,kjl->jl", w, J)                             # translation x rotation
    info = H_ww - H_tw.T @ (H_tw / np.sum(w, axis=0)[:, None]) + attitude_information * np.eye(3)
    ev = np.linalg.eigvalsh(0.5 * (info + info.T))
    if ev[0] <= 1e-12 * max(ev[-1], 1e-300):
        return float("inf")
    return float(np.degrees(np.sqrt(1.0 / ev[0])))


class GnssPriorCost(pyceres.CostFunction):
    """The prior ``w (p - g) / sigma`` (3,) on one frame pose block of pycolmap,
    ``rig_from_world = [qx qy qz qw tx ty tz]`` (7) of COLMAP's rig, whose frame is camera
    0's: `antenna_in_frame` is the lever arm in that frame (``cam0_from_rig`` applied to
    mvba's ``antenna_in_rig``). Jacobians w.r.t. the ambient parameters, the quaternion through
    its left increment: ``d(R^T v) = R^T [v]x omega`` (`quaternion_left_jacobian`)."""

    def __init__(self, antenna_in_frame, fix, sigma, weight: float = 1.0):
        pyceres.CostFunction.__init__(self)
        self.a = np.asarray(antenna_in_frame, float).reshape(3)
        self.g = np.asarray(fix, float).reshape(3)
        self.w = float(weight) / np.asarray(sigma, float).reshape(3)
        self.set_num_residuals(3)
        self.set_parameter_block_sizes([7])

    def Evaluate(self, parameters, residuals, jacobians):
        q, t = parameters[0][:4], parameters[0][4:]
        R = quat_matrix(q)
        v = self.a - t
        residuals[:] = self.w * (R.T @ v - self.g)
        if jacobians is not None:
            J = np.empty((3, 7))
            J[:, :4] = self.w[:, None] * (R.T @ skew(v) @ quaternion_left_jacobian(q))
            J[:, 4:] = -self.w[:, None] * R.T
            jacobians[0][:] = J.ravel()
        return True


class AttitudePriorCost(pyceres.CostFunction):
    """The INS attitude prior ``w log(enu_from_rig_obs^T world_from_rig) / sigma`` (3,) on one
    frame pose block of pycolmap (``[qx qy qz qw tx ty tz]``, camera 0's frame:
    ``world_from_rig = R^T cam0_from_rig``, R the block's rotation). With ``R' = exp(omega) R``
    the residual moves by ``-Jr^-1(r) cam0_from_rig_R^T omega`` (the right Jacobian's inverse)."""

    def __init__(self, cam0_from_rig_R, enu_from_rig, sigma_rad: float, weight: float = 1.0):
        pyceres.CostFunction.__init__(self)
        self.A = np.asarray(cam0_from_rig_R, float).reshape(3, 3)
        self.obs_T = np.asarray(enu_from_rig, float).reshape(3, 3).T
        self.w = float(weight) / float(sigma_rad)
        self.set_num_residuals(3)
        self.set_parameter_block_sizes([7])

    def Evaluate(self, parameters, residuals, jacobians):
        from mvba.geometry import so3_log, so3_right_jacobian_inverse

        q = parameters[0][:4]
        r = so3_log(self.obs_T @ quat_matrix(q).T @ self.A)
        residuals[:] = self.w * r
        if jacobians is not None:
            J = np.zeros((3, 7))
            J[:, :4] = -self.w * (so3_right_jacobian_inverse(r) @ self.A.T
                                  @ quaternion_left_jacobian(q))
            jacobians[0][:] = J.ravel()
        return True
