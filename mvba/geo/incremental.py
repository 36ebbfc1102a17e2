"""GNSS position priors inside `mvba reconstruct`'s incremental bundle adjustment.

A map segment starts in the rig frame of its first keyframe (first pose held: the gauge). As
soon as `min_keyframes` keyframes have a fix and the fixes fix the map's orientation
(`max_rotation_sigma_deg`, the worst axis of a rigid alignment, `mvba.geo.priors`), the whole
problem is moved into the local ENU frame of the fixes by that robust alignment (of the
registered poses interpolated to every GNSS epoch between them: each fix once, at its own
epoch, `mvba.geo.segments.epoch_poses`)
(`RayBundleAdjuster.transform_world`, once: O(map)), the first pose is freed, and every
keyframe with a fix gets a position prior on its antenna (`add_position_priors`: Huber at
`huber_k` sigma; a fix beyond `reject_k` sigma of the pose's prediction gets none and is
counted). From then on the datum comes from the fixes, the scale from the stereo baselines and
the fixes together; each later keyframe's prior costs what its own pose row costs. Segments
of a flight that lost its tracks are georeferenced each on its own, into the same ENU frame.

Where gnss.csv has INS attitude columns (and `use_attitude`), the alignment is the joint one of
positions and attitudes (`align_to_gnss_ins`: the attitudes fix the roll about a straight path,
so short straight segments reach ENU too) and every keyframe with an attitude also gets an
attitude prior (`add_attitude_priors`, same Huber kernel and rejection).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mvba.errors import ConfigError, EstimationError

__all__ = ["GnssPriorConfig", "GnssPriors"]


@dataclass
class GnssPriorConfig:
    """`gnss:` of the reconstruct config (docs/georeferencing.md)."""
    path: str = ""                          # gnss.csv of the flight; "": no GNSS priors
    antenna_in_rig: list = field(default_factory=lambda: [0.0, 0.0, 0.0])  # lever arm (m)
    time_offset_s: float = 0.0              # added to the GNSS clock to reach the sequence's
    max_gap_s: float | None = None          # longest fix spacing interpolated (None: 2.5x median)
    min_keyframes: int = 5                  # keyframes with a fix before the map goes to ENU
    min_keyframes_with_attitude: int = 2    # ... where every fix has an INS attitude
    max_rotation_sigma_deg: float = 0.5     # ... and the fixes fix its orientation to this
    huber_k: float = 3.0                    # the priors' Huber kernel (sigma)
    reject_k: float = 5.0                   # a fix this far (sigma) from its pose: no prior
    use_attitude: bool = True               # INS attitude columns of gnss.csv as priors too
    all_fixes: bool = True                  # every registered frame set's fix (carried to its
    #                                         keyframe), not only the keyframes' own

    def validate(self) -> None:
        a = self.antenna_in_rig
        if len(a) != 3 or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                  and np.isfinite(v) for v in a):
            raise ConfigError(f"gnss.antenna_in_rig: expected [x, y, z] (m), found {a!r}")
        if self.min_keyframes < 3:
            raise ConfigError(f"gnss.min_keyframes must be >= 3, found {self.min_keyframes}")
        if self.min_keyframes_with_attitude < 1:
            raise ConfigError(f"gnss.min_keyframes_with_attitude must be >= 1, found "
                              f"{self.min_keyframes_with_attitude}")
        for name in ("max_rotation_sigma_deg", "huber_k", "reject_k"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"gnss.{name} must be > 0, found {getattr(self, name)}")


class GnssPriors:
    """The fixes at a pipeline's frame sets and what was done with them."""

    def __init__(self, cfg: GnssPriorConfig, timestamps: np.ndarray):
        from mvba.geo.gnss import read_gnss
        from mvba.geo.priors import GnssEpochs

        self.cfg = cfg
        self.track = read_gnss(cfg.path)
        self.timestamps = np.asarray(timestamps, float)
        gap = cfg.max_gap_s
        if gap is None:
            gap = 2.5 * float(np.median(np.diff(self.track.timestamps)))
        self.enu, self.sigma, self.valid = self.track.at(timestamps, gap, cfg.time_offset_s)
        self.att, self.att_sigma, self.att_valid = self.track.attitude_at(
            timestamps, gap, cfg.time_offset_s)
        if not cfg.use_attitude:
            self.att_valid[:] = False
        # where priors come from: every GNSS epoch (all_fixes), else the fixes interpolated
        # at the frame sets (the keyframes' own are used)
        if cfg.all_fixes:
            self.epochs = GnssEpochs.of_track(self.track, timestamps, cfg.time_offset_s,
                                              cfg.use_attitude)
        else:
            F = len(self.valid)
            self.epochs = GnssEpochs(np.arange(F), np.zeros(F), self.enu, self.sigma,
                                     np.where(self.att_valid[:, None, None], self.att, np.nan),
                                     np.where(self.att_valid, self.att_sigma, np.nan))
        self.antenna = np.asarray(cfg.antenna_in_rig, float)
        self.georeferenced_at: int | None = None     # keyframe count when the map went to ENU
        self.enu_from_map = None
        self.rotation_sigma_deg = float("nan")
        self.priors = 0
        self.rejected: list[int] = []                # frame sets whose fix got no prior
        self.attitude_priors = 0
        self.attitudes_rejected: list[int] = []      # ... whose attitude got no prior

    def _prior(self, P, k: int, lo: int, hi: int) -> None:
        """Priors on keyframe `k` (solver pose index) from the epochs after frame set `lo` up to
        before `hi` (`GnssEpochs.frame` in [lo, hi); without `all_fixes` the keyframe's own
        fix only), each carried to keyframe k through the registered poses (``P.R``/``P.t``)
        interpolated to the epoch relative to the keyframe's. A carried fix beyond `reject_k`
        sigma of keyframe k's prediction is dropped (counted); the rest make one
        information-weighted prior of each kind (position on the antenna, attitude; the
        carried attitudes with the error of the rotation they were carried through, whose
        sigma is the keyframe's rotation sigma given the map: `combine_attitudes`)."""
        from mvba.geo.priors import (antenna_positions, carried_rotation_error, carry_attitudes,
                                     carry_fixes, combine_attitudes, combine_fixes, poses_at)
        from mvba.geometry import so3_log

        ep, fk = self.epochs, int(P.kf_frames[k])
        if not self.cfg.all_fixes:
            lo, hi = fk, fk + 1
        i0, i1 = np.searchsorted(ep.frame, [lo, hi])
        idx = np.arange(i0, i1)
        idx = idx[ep.placeable(np.isfinite(P.t[:, 0]), idx)]
        if not len(idx):
            return
        Re, te = poses_at(P.R, P.t, ep.frame[idx], ep.w[idx])
        R, t = P.ba.pose_estimates()
        fp = np.flatnonzero(np.all(np.isfinite(ep.enu[idx]), axis=1))
        if len(fp):
            g = carry_fixes(Re[fp], te[fp], P.R[fk], P.t[fk], self.antenna, ep.enu[idx[fp]])
            sig = ep.sigma[idx[fp]]
            pred = antenna_positions(R[k][None], t[k][None], self.antenna)[0]
            ok = np.linalg.norm((g - pred) / sig, axis=1) / np.sqrt(3) <= self.cfg.reject_k
            self.rejected += ep.frame[idx[fp[~ok]]].tolist()
            if ok.any():
                mean, s = combine_fixes(g[ok], sig[ok])
                P.ba.add_position_priors(np.array([k]), self.antenna, mean[None],
                                         np.diag(1.0 / s)[None], self.cfg.huber_k)
                self.priors += int(ok.sum())
        if ep.att is None:
            return
        fa = np.flatnonzero(np.isfinite(ep.att_sigma[idx]))
        if not len(fa):
            return
        obs = carry_attitudes(Re[fa], P.R[fk], ep.att[idx[fa]])
        sa = ep.att_sigma[idx[fa]]
        e = np.linalg.norm(so3_log(R[k] @ obs), axis=1) / sa / np.sqrt(3)
        ok = e <= self.cfg.reject_k
        self.attitudes_rejected += ep.frame[idx[fa[~ok]]].tolist()
        if not ok.any():
            return
        rel = _rotation_sigma_given_map(P, fk)
        shared, own = carried_rotation_error(ep.frame[idx[fa]], ep.w[idx[fa]], fk)
        own_sigma = np.where(own > 0, own * rel, 0.0)
        mean, s = combine_attitudes(obs[ok], np.hypot(sa, own_sigma)[ok], R[k].T, shared[ok],
                                    rel)
        if np.isfinite(s):
            P.ba.add_attitude_priors(np.array([k]), mean[None], (np.eye(3) / s)[None],
                                     self.cfg.huber_k)
            self.attitude_priors += int(ok.sum())

    def at_keyframe(self, P, k: int, f: int) -> None:
        """Before keyframe `k`'s (frame set `f`) update, once in ENU: the priors of the epochs
        after keyframe k - 1 up to the frame set before f (on k - 1), and k's of the epochs
        since that frame set (its own fix without `all_fixes`)."""
        if self.georeferenced_at is None:
            return
        if k > 0 and self.cfg.all_fixes:
            prev = int(P.kf_frames[k - 1])
            self._prior(P, k - 1, prev, f - 1)
        self._prior(P, k, f - 1, f)

    def before_flush(self, P, end: int) -> None:
        """Before the final updates: the epochs after the last keyframe (up to frame set
        `end`)."""
        if self.georeferenced_at is None or not self.cfg.all_fixes or not len(P.kf_frames):
            return
        self._prior(P, len(P.kf_frames) - 1, int(P.kf_frames[-1]), end)

    def after_update(self, P) -> bool:
        """After an update: put the map into ENU when the fixes allow it (True then)."""
        if self.georeferenced_at is not None:
            return False
        kf = np.asarray(P.kf_frames, np.int64)
        has = self.valid[kf]                # keyframes within the fixes' coverage
        # the alignment from every GNSS epoch between the registered frame sets (resected
        # poses interpolated to it), the priors on the keyframes
        pe = self._epoch_poses(P)
        need = (self.cfg.min_keyframes_with_attitude if pe.with_attitude
                else self.cfg.min_keyframes)
        if has.sum() < need or len(pe) < 3:
            return False
        try:
            al = self._align(pe)
        except EstimationError:             # too few fixes agree yet (outliers, short path)
            return False
        if not al.rotation_sigma_deg <= self.cfg.max_rotation_sigma_deg:
            return False
        e = al.enu_from_map
        P.ba.transform_world(e.R, e.t)
        P.transform_world(e.R, e.t)
        self.enu_from_map, self.rotation_sigma_deg = e, al.rotation_sigma_deg
        self.georeferenced_at = len(kf)
        # keyframe k: the epochs from the frame set before it to the one before the next
        # keyframe's (the last keyframe: since the frame set before it, as at_keyframe)
        for k in range(len(kf)):
            self._prior(P, k, int(kf[k]) - 1, int(kf[k + 1]) - 1 if k + 1 < len(kf)
                        else int(kf[k]))
        return True

    def _epoch_poses(self, P):
        """The GNSS epochs between the registered frame sets of `P` with their poses
        interpolated to each (`mvba.geo.segments.epoch_poses`: every fix once, at its own
        epoch; the 2.5-median-spacing gap rule on the registered frame sets)."""
        from mvba.geo.segments import epoch_poses

        reg = np.flatnonzero(np.isfinite(P.t[:, 0]))
        return epoch_poses(P.R[reg], P.t[reg], self.timestamps[reg], self.track,
                           self.cfg.time_offset_s, self.cfg.use_attitude)

    def _align(self, pe):
        """enu_from_map from the epochs `pe`: the joint position + attitude alignment where
        all of them have an INS attitude, else positions only (`align_poses`)."""
        from mvba.geo.segments import align_poses

        return align_poses(pe, self.antenna)

    def report(self) -> dict:
        """report.json's ``gnss_priors`` entry of one segment."""
        return {"georeferenced": self.georeferenced_at is not None,
                "world_frame": (self.track.frame.world_frame_name()
                                if self.georeferenced_at is not None
                                else "rig frame of the first keyframe"),
                "enu_origin": self.track.frame.to_dict(),
                "georeferenced_after_keyframes": self.georeferenced_at,
                "alignment_rotation_sigma_deg": self.rotation_sigma_deg,
                "enu_from_first_keyframe_frame": (None if self.enu_from_map is None
                                                  else self.enu_from_map.to_dict()),
                "priors": self.priors, "fixes_rejected": len(self.rejected),
                "fixes_rejected_frames": self.rejected[:1000],
                "attitude_priors": self.attitude_priors,
                "attitudes_rejected": len(self.attitudes_rejected),
                "attitudes_rejected_frames": self.attitudes_rejected[:1000],
                "antenna_in_rig_m": self.antenna.tolist(), "path": self.cfg.path}


def _rotation_sigma_given_map(P, f: int) -> float:
    """Rotation std per axis (rad) of frame set `f` as registered in the reconstruction `P`,
    given the map points its tracks observe (their current estimates, held): the resection's
    covariance (`mvba.geo.priors.rotation_sigma_given_points`); inf with fewer than 3."""
    from mvba.geo.priors import rotation_sigma_given_points

    rows, pts = P.mapped_rows(f)
    cam = P.cam[rows]
    return rotation_sigma_given_points(P.Xw[pts], P.ray[rows], P.sigma[rows], P.R[f], P.t[f],
                                       P.Rc[cam], P.tc[cam])
