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
    max_rotation_sigma_deg: float = 0.5     # ... and the fixes fix its orientation to this
    huber_k: float = 3.0                    # the priors' Huber kernel (sigma)
    reject_k: float = 5.0                   # a fix this far (sigma) from its pose: no prior

    def validate(self) -> None:
        a = self.antenna_in_rig
        if len(a) != 3 or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                  and np.isfinite(v) for v in a):
            raise ConfigError(f"gnss.antenna_in_rig: expected [x, y, z] (m), found {a!r}")
        if self.min_keyframes < 3:
            raise ConfigError(f"gnss.min_keyframes must be >= 3, found {self.min_keyframes}")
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
        self.antenna = np.asarray(cfg.antenna_in_rig, float)
        self.georeferenced_at: int | None = None     # keyframe count when the map went to ENU
        self.enu_from_map = None
        self.rotation_sigma_deg = float("nan")
        self.priors = 0
        self.rejected: list[int] = []                # frame sets whose fix got no prior

    def _prior(self, P, ks: np.ndarray, frames: np.ndarray) -> None:
        """Priors for keyframes `ks` at frame sets `frames` (those within reject_k sigma)."""
        from mvba.geo.priors import antenna_positions

        R, t = P.ba.pose_estimates()
        ant = antenna_positions(R[ks], t[ks], self.antenna)
        z = np.linalg.norm((ant - self.enu[frames]) / self.sigma[frames], axis=1) / np.sqrt(3)
        ok = z <= self.cfg.reject_k
        self.rejected += frames[~ok].tolist()
        if ok.any():
            W = np.zeros((int(ok.sum()), 3, 3))
            W[:, [0, 1, 2], [0, 1, 2]] = 1.0 / self.sigma[frames[ok]]
            P.ba.add_position_priors(ks[ok], self.antenna, self.enu[frames[ok]], W,
                                     self.cfg.huber_k)
            self.priors += int(ok.sum())

    def at_keyframe(self, P, k: int, f: int) -> None:
        """Before keyframe `k`'s (frame set `f`) update: its prior, once in ENU."""
        if self.georeferenced_at is not None and self.valid[f]:
            self._prior(P, np.array([k]), np.array([f]))

    def after_update(self, P) -> bool:
        """After an update: put the map into ENU when the fixes allow it (True then)."""
        from mvba.geo.priors import align_to_gnss, antenna_positions

        if self.georeferenced_at is not None:
            return False
        kf = np.asarray(P.kf_frames, np.int64)
        has = self.valid[kf]
        if has.sum() < self.cfg.min_keyframes:
            return False
        # the alignment from every registered frame set with a fix (resected poses), the
        # priors on the keyframes
        fr = np.flatnonzero(np.isfinite(P.t[:, 0]) & self.valid)
        try:
            al = align_to_gnss(antenna_positions(P.R[fr], P.t[fr], self.antenna),
                               self.enu[fr], self.sigma[fr])
        except EstimationError:             # too few fixes agree yet (outliers, short path)
            return False
        if not al.rotation_sigma_deg <= self.cfg.max_rotation_sigma_deg:
            return False
        ks = np.flatnonzero(has)
        e = al.enu_from_map
        P.ba.transform_world(e.R, e.t)
        P.transform_world(e.R, e.t)
        self.enu_from_map, self.rotation_sigma_deg = e, al.rotation_sigma_deg
        self.georeferenced_at = len(kf)
        self._prior(P, ks, kf[ks])
        return True

    def report(self) -> dict:
        """report.json's ``gnss_priors`` entry of one segment."""
        return {"georeferenced": self.georeferenced_at is not None,
                "world_frame": (f"local ENU at the first fix "
                                f"({self.track.frame.lat_deg:.9f} deg, "
                                f"{self.track.frame.lon_deg:.9f} deg, "
                                f"{self.track.frame.height_m:.4f} m)")
                if self.georeferenced_at is not None else "rig frame of the first keyframe",
                "enu_origin": self.track.frame.to_dict(),
                "georeferenced_after_keyframes": self.georeferenced_at,
                "alignment_rotation_sigma_deg": self.rotation_sigma_deg,
                "enu_from_first_keyframe_frame": (None if self.enu_from_map is None
                                                  else self.enu_from_map.to_dict()),
                "priors": self.priors, "fixes_rejected": len(self.rejected),
                "fixes_rejected_frames": self.rejected[:1000],
                "antenna_in_rig_m": self.antenna.tolist(), "path": self.cfg.path}
