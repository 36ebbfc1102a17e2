"""Simulated GNSS fixes of a rendered or geometric flight: noise, a bias, dropouts, outliers.

The simulated world frame is taken as the local ENU frame (x east, y north, z up) at
`GnssSpec.origin`; the fixes are of the antenna at ``antenna_in_rig`` (the lever arm),
``p = t_world_from_rig + R_world_from_rig @ antenna_in_rig``, sampled at `rate_hz` on the
GNSS clock (its own epochs, not the frame sets'), plus white noise of (sigma_h, sigma_h,
sigma_v), a constant `bias` and, for a fraction of the fixes, an outlier of `outlier_m`
metres in a random direction. Fixes inside a `dropouts` interval are missing. With
`attitude`, each fix also carries the INS attitude of the rig (world_from_rig rotated by white
noise of `sigma_attitude_deg` per axis; outliers of `attitude_outlier_deg` for the same share).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mvba.errors import ConfigError

__all__ = ["GnssSpec", "GnssFixes", "simulate_gnss", "gnss_csv"]


@dataclass
class GnssSpec:
    """GNSS of a simulated flight (off unless `enabled`)."""
    enabled: bool = False
    origin: list = field(default_factory=lambda: [48.137, 11.575, 520.0])  # lat, lon (deg), h
    rate_hz: float = 10.0                # fixes per second
    sigma_h: float = 0.02                # horizontal std of a fix (m)
    sigma_v: float = 0.04                # vertical std of a fix (m)
    antenna_in_rig: list = field(default_factory=lambda: [0.0, 0.0, 0.10])  # lever arm (m)
    bias: list = field(default_factory=lambda: [0.0, 0.0, 0.0])   # constant ENU offset (m)
    outlier_fraction: float = 0.0        # share of fixes with a gross error
    outlier_m: list = field(default_factory=lambda: [1.0, 5.0])  # its size range (m)
    # [start, end] seconds from the first frame set: no fixes inside (fog, a tunnel)
    dropouts: list = field(default_factory=list)
    attitude: bool = False               # also write INS attitudes (roll, pitch, yaw)
    sigma_attitude_deg: float = 0.05     # their std per axis (deg)
    attitude_outlier_deg: list = field(default_factory=lambda: [2.0, 10.0])  # outlier sizes

    def validate(self) -> None:
        def bad(what: str) -> ConfigError:
            return ConfigError(f"gnss: {what}")

        def numbers(name: str, values, n: int, what: str) -> list[float]:
            try:
                out = [float(v) for v in values]
            except (TypeError, ValueError):
                out = []
            if len(out) != n or any(isinstance(v, (bool, str)) for v in values) or \
                    not all(np.isfinite(out)):
                raise bad(f"{name} {values!r}: expected {what}")
            return out

        lat, lon, _ = numbers("origin", self.origin, 3, "[lat deg, lon deg, height m]")
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise bad(f"origin {self.origin}: expected [lat deg, lon deg, height m]")
        if not 0.01 <= self.rate_hz <= 1000:
            raise bad(f"rate_hz {self.rate_hz}: expected 0.01..1000")
        if not (self.sigma_h > 0 and self.sigma_v > 0):
            raise bad("sigma_h and sigma_v must be > 0 (m)")
        for name in ("antenna_in_rig", "bias"):
            numbers(name, getattr(self, name), 3, "3 values (m)")
        if not 0 <= self.outlier_fraction < 0.5:
            raise bad(f"outlier_fraction {self.outlier_fraction}: expected 0..0.5")
        lo, hi = numbers("outlier_m", self.outlier_m, 2, "[min, max] metres, 0 < min <= max")
        if not 0 < lo <= hi:
            raise bad(f"outlier_m {self.outlier_m}: expected [min, max] metres, 0 < min <= max")
        if not self.sigma_attitude_deg > 0:
            raise bad("sigma_attitude_deg must be > 0 (deg)")
        lo, hi = numbers("attitude_outlier_deg", self.attitude_outlier_deg, 2,
                         "[min, max] degrees, 0 < min <= max")
        if not 0 < lo <= hi:
            raise bad(f"attitude_outlier_deg {self.attitude_outlier_deg}: expected [min, max] "
                      "degrees, 0 < min <= max")
        for d in self.dropouts:
            a, b = numbers("dropouts", d if isinstance(d, (list, tuple)) else [d], 2,
                           "[[start, end], ...] seconds")
            if not a < b:
                raise bad(f"dropouts {self.dropouts}: expected [[start, end], ...] seconds")


@dataclass
class GnssFixes:
    """The simulated fixes and their truth."""
    timestamps: np.ndarray          # (N,) s
    enu: np.ndarray                 # (N, 3) measured antenna positions (m, the world frame)
    enu_true: np.ndarray            # (N, 3) true antenna positions
    sigma_enu: np.ndarray           # (N, 3) the std the file states
    outlier: np.ndarray             # (N,) bool: a gross error was added
    world_from_rig_R: np.ndarray | None = None       # (N, 3, 3) measured INS attitude
    world_from_rig_R_true: np.ndarray | None = None  # (N, 3, 3)


def simulate_gnss(spec: GnssSpec, world_from_rig_at, t_start: float, t_end: float,
                  rng: np.random.Generator) -> GnssFixes:
    """Fixes between `t_start` and `t_end` (s) of the motion `world_from_rig_at(times) ->
    (R (N,3,3), t (N,3))`; the first epoch is a random phase within one GNSS period."""
    spec.validate()
    period = 1.0 / spec.rate_hz
    ts = t_start + rng.uniform(0.0, period) + np.arange(0.0, t_end - t_start, period)
    ts = ts[ts <= t_end]
    for a, b in spec.dropouts:
        ts = ts[(ts < t_start + a) | (ts > t_start + b)]
    R, t = world_from_rig_at(ts)
    true = t + np.einsum("nab,b->na", R, np.asarray(spec.antenna_in_rig, float))
    sigma = np.tile([spec.sigma_h, spec.sigma_h, spec.sigma_v], (len(ts), 1))
    meas = true + rng.normal(size=true.shape) * sigma + np.asarray(spec.bias, float)
    outlier = rng.random(len(ts)) < spec.outlier_fraction
    d = rng.normal(size=(int(outlier.sum()), 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    meas[outlier] += d * rng.uniform(*spec.outlier_m, size=(len(d), 1))
    if not spec.attitude:
        return GnssFixes(ts, meas, true, sigma, outlier)
    from mvba.geometry import so3_exp

    noise = rng.normal(size=(len(ts), 3)) * np.radians(spec.sigma_attitude_deg)
    d = rng.normal(size=(int(outlier.sum()), 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    noise[outlier] = d * np.radians(rng.uniform(*spec.attitude_outlier_deg, size=(len(d), 1)))
    return GnssFixes(ts, meas, true, sigma, outlier, so3_exp(noise) @ R, R)


def gnss_csv(spec: GnssSpec, fixes: GnssFixes) -> str:
    """The ``gnss.csv`` text of simulated `fixes` whose world is the ENU frame at
    ``spec.origin``: WGS84 positions and, where simulated, the INS roll / pitch / yaw in each
    fix's own local ENU frame with ``spec.sigma_attitude_deg``."""
    from mvba.geo import LocalTangentFrame, format_gnss
    from mvba.geo.gnss import attitude_angles

    frame = LocalTangentFrame(*map(float, spec.origin))
    llh = frame.crs_from_enu(fixes.enu)
    rpy = sig_att = None
    if fixes.world_from_rig_R is not None:          # the world is ENU at the origin: to the
        local = np.swapaxes(frame.enu_from_local_enu_R(llh[:, 0], llh[:, 1]), 1, 2)
        rpy = attitude_angles(local @ fixes.world_from_rig_R)       # fix's own local ENU
        sig_att = np.full(len(rpy), spec.sigma_attitude_deg)
    return format_gnss(fixes.timestamps, llh, fixes.sigma_enu, rpy, sig_att)
