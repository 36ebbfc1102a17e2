"""GNSS position priors inside `mvba reconstruct`'s incremental bundle adjustment.

A map segment starts in the rig frame of its first keyframe (first pose held: the gauge). As
soon as `min_keyframes` keyframes have a fix and the fixes fix the map's orientation
(`max_rotation_sigma_deg`, the worst axis of a rigid alignment, `mvba.geo.priors`), the whole
problem is moved into the local ENU frame of the fixes by that robust alignment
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

        self.cfg = cfg
        self.track = read_gnss(cfg.path)
        gap = cfg.max_gap_s
        if gap is None:
            gap = 2.5 * float(np.median(np.diff(self.track.timestamps)))
        self.enu, self.sigma, self.valid = self.track.at(timestamps, gap, cfg.time_offset_s)
        self.att, self.att_sigma, self.att_valid = self.track.attitude_at(
            timestamps, gap, cfg.time_offset_s)
        if not cfg.use_attitude:
            self.att_valid[:] = False
        self.antenna = np.asarray(cfg.antenna_in_rig, float)
        self.georeferenced_at: int | None = None     # keyframe count when the map went to ENU
        self.enu_from_map = None
        self.rotation_sigma_deg = float("nan")
        self.priors = 0
        self.rejected: list[int] = []                # frame sets whose fix got no prior
        self.attitude_priors = 0
        self.attitudes_rejected: list[int] = []      # ... whose attitude got no prior

    def _prior(self, P, k: int, frames: np.ndarray) -> None:
        """Priors on keyframe `k` (solver pose index) from the fixes and attitudes of frame
        sets `frames` (the keyframe's own and, with `all_fixes`, the registered frame sets
        after it up to the next keyframe), each carried to keyframe k through its pose
        relative to the keyframe's (both as registered: ``P.R``/``P.t``). A carried fix
        beyond `reject_k` sigma of keyframe k's prediction is dropped (counted); the rest make
        one information-weighted prior of each kind (position on the antenna, attitude)."""
        from mvba.geo.priors import (antenna_positions, carry_attitudes, carry_fixes,
                                     combine_attitudes, combine_fixes)
        from mvba.geometry import so3_log

        fk = int(P.kf_frames[k])
        frames = frames[np.isfinite(P.t[frames, 0])]
        R, t = P.ba.pose_estimates()
        fp = frames[self.valid[frames]]
        if len(fp):
            g = carry_fixes(P.R[fp], P.t[fp], P.R[fk], P.t[fk], self.antenna, self.enu[fp])
            pred = antenna_positions(R[k][None], t[k][None], self.antenna)[0]
            ok = (np.linalg.norm((g - pred) / self.sigma[fp], axis=1) / np.sqrt(3)
                  <= self.cfg.reject_k)
            self.rejected += fp[~ok].tolist()
            if ok.any():
                mean, sig = combine_fixes(g[ok], self.sigma[fp[ok]])
                P.ba.add_position_priors(np.array([k]), self.antenna, mean[None],
                                         np.diag(1.0 / sig)[None], self.cfg.huber_k)
                self.priors += int(ok.sum())
        fa = frames[self.att_valid[frames]]
        if len(fa):
            obs = carry_attitudes(P.R[fa], P.R[fk], self.att[fa])
            e = np.linalg.norm(so3_log(R[k] @ obs), axis=1) / self.att_sigma[fa] / np.sqrt(3)
            ok = e <= self.cfg.reject_k
            self.attitudes_rejected += fa[~ok].tolist()
            if ok.any():
                mean, sig = combine_attitudes(obs[ok], self.att_sigma[fa[ok]], R[k].T)
                P.ba.add_attitude_priors(np.array([k]), mean[None], (np.eye(3) / sig)[None],
                                         self.cfg.huber_k)
                self.attitude_priors += int(ok.sum())

    def _frames_of(self, P, k: int, end: int) -> np.ndarray:
        """Frame sets whose fixes go to keyframe `k`: its own, and with `all_fixes` those
        after it before frame set `end` (the next keyframe's, or the segment's end)."""
        fk = int(P.kf_frames[k])
        if not self.cfg.all_fixes:
            return np.array([fk])
        return np.arange(fk, end)

    def at_keyframe(self, P, k: int, f: int) -> None:
        """Before keyframe `k`'s (frame set `f`) update, once in ENU: the priors of the frame
        sets after keyframe k - 1 (on k - 1), and k's own."""
        if self.georeferenced_at is None:
            return
        if k > 0 and self.cfg.all_fixes:
            prev = int(P.kf_frames[k - 1])
            if f > prev + 1:
                self._prior(P, k - 1, np.arange(prev + 1, f))
        self._prior(P, k, np.array([f]))

    def before_flush(self, P, end: int) -> None:
        """Before the final updates: the frame sets after the last keyframe (up to `end`)."""
        if self.georeferenced_at is None or not self.cfg.all_fixes or not len(P.kf_frames):
            return
        last = int(P.kf_frames[-1])
        if end > last + 1:
            self._prior(P, len(P.kf_frames) - 1, np.arange(last + 1, end))

    def after_update(self, P) -> bool:
        """After an update: put the map into ENU when the fixes allow it (True then)."""
        if self.georeferenced_at is not None:
            return False
        kf = np.asarray(P.kf_frames, np.int64)
        has = self.valid[kf]
        # the alignment from every registered frame set with a fix (resected poses), the
        # priors on the keyframes
        fr = np.flatnonzero(np.isfinite(P.t[:, 0]) & self.valid)
        need = (self.cfg.min_keyframes_with_attitude if self.att_valid[fr].all()
                else self.cfg.min_keyframes)
        if has.sum() < need or len(fr) < 3:
            return False
        try:
            al = self._align(P, fr)
        except EstimationError:             # too few fixes agree yet (outliers, short path)
            return False
        if not al.rotation_sigma_deg <= self.cfg.max_rotation_sigma_deg:
            return False
        e = al.enu_from_map
        P.ba.transform_world(e.R, e.t)
        P.transform_world(e.R, e.t)
        self.enu_from_map, self.rotation_sigma_deg = e, al.rotation_sigma_deg
        self.georeferenced_at = len(kf)
        bounds = np.r_[kf, kf[-1] + 1]            # the last keyframe: only its own fix yet
        for k in range(len(kf)):
            self._prior(P, k, self._frames_of(P, k, int(bounds[k + 1])))
        return True

    def _align(self, P, fr: np.ndarray):
        """enu_from_map from frame sets `fr` with a fix: the joint position + attitude
        alignment where all of them have an INS attitude, else positions only."""
        from mvba.geo.priors import align_to_gnss, align_to_gnss_ins, antenna_positions

        ant = antenna_positions(P.R[fr], P.t[fr], self.antenna)
        if self.att_valid[fr].all():
            return align_to_gnss_ins(ant, self.enu[fr], self.sigma[fr],
                                     np.swapaxes(P.R[fr], 1, 2), self.att[fr],
                                     self.att_sigma[fr])
        return align_to_gnss(ant, self.enu[fr], self.sigma[fr])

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
