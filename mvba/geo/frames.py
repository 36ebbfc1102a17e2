"""Geographic frames: a local east-north-up (ENU) tangent frame and any EPSG CRS, via pyproj.

mvba's georeferenced results live in a local ENU frame (x east, y north, z up, metres) whose
origin is a WGS84 point; that is the frame the GNSS priors are expressed in, and any user CRS
(EPSG code) is reached from it through ECEF (EPSG:4978). The ENU rotation is the standard one
(e.g. Hofmann-Wellenhof et al., *GNSS*, 2008, eq. 10.14): rows east, north, up of
``enu_from_ecef`` at geodetic latitude phi and longitude lambda.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from mvba.errors import ConfigError, InputError

__all__ = ["GEODETIC_CRS", "ECEF_CRS", "LocalTangentFrame", "crs_transformer", "check_crs"]

GEODETIC_CRS = "EPSG:4979"      # WGS84 latitude, longitude (degrees), ellipsoidal height (m)
ECEF_CRS = "EPSG:4978"          # WGS84 geocentric x, y, z (m)


def check_crs(crs: str) -> str:
    """`crs` if pyproj knows it (``EPSG:NNNN`` or any string pyproj accepts), else ConfigError."""
    import pyproj

    try:
        pyproj.CRS.from_user_input(crs)
    except pyproj.exceptions.CRSError:
        raise ConfigError(f"{crs!r}: unknown coordinate reference system; expected an EPSG "
                          "code such as EPSG:4979 (WGS84 lat/lon/height) or EPSG:25832 "
                          "(UTM 32N)") from None
    return crs


@lru_cache(maxsize=32)
def crs_transformer(source: str, target: str):
    """A pyproj Transformer ``source -> target`` (x/y order as the axes are named: longitude
    before latitude, easting before northing; ``always_xy``)."""
    import pyproj

    return pyproj.Transformer.from_crs(check_crs(source), check_crs(target), always_xy=True)


def _enu_from_ecef_rotation(lat_deg, lon_deg) -> np.ndarray:
    """(..., 3, 3) rotation(s) whose rows are the east, north and up unit vectors in ECEF."""
    phi, lam = np.radians(lat_deg), np.radians(lon_deg)
    sp, cp, sl, cl = np.sin(phi), np.cos(phi), np.sin(lam), np.cos(lam)
    zero = np.zeros_like(sp)
    return np.stack([np.stack([-sl, cl, zero], -1),
                     np.stack([-sp * cl, -sp * sl, cp], -1),
                     np.stack([cp * cl, cp * sl, sp], -1)], -2)


@dataclass(frozen=True)
class LocalTangentFrame:
    """The ENU frame at a WGS84 origin (latitude, longitude in degrees, ellipsoidal height m)."""
    lat_deg: float
    lon_deg: float
    height_m: float

    def __post_init__(self) -> None:
        if not (np.isfinite([self.lat_deg, self.lon_deg, self.height_m]).all()
                and -90.0 <= self.lat_deg <= 90.0 and -180.0 <= self.lon_deg <= 180.0
                and -1.1e4 < self.height_m < 1e5):
            raise InputError(f"ENU origin ({self.lat_deg}, {self.lon_deg}, {self.height_m}): "
                             "expected latitude in [-90, 90] deg, longitude in [-180, 180] "
                             "deg, ellipsoidal height in metres; check the GNSS input's "
                             "columns and CRS")

    @property
    def enu_from_ecef_R(self) -> np.ndarray:
        return _enu_from_ecef_rotation(self.lat_deg, self.lon_deg)

    @property
    def origin_ecef(self) -> np.ndarray:
        x, y, z = crs_transformer(GEODETIC_CRS, ECEF_CRS).transform(
            self.lon_deg, self.lat_deg, self.height_m)
        return np.array([x, y, z], float)

    def enu_from_crs(self, xyz, crs: str = GEODETIC_CRS) -> np.ndarray:
        """(N, 3) ENU metres of points given in `crs` as (N, 3) columns in the CRS's own
        axis names: for EPSG:4979 latitude, longitude (deg), height; for a projected CRS
        easting, northing, height."""
        xyz = np.atleast_2d(np.asarray(xyz, float))
        a, b, h = _xy_order(xyz, crs)
        x, y, z = crs_transformer(crs, ECEF_CRS).transform(a, b, h)
        ecef = np.stack([x, y, z], axis=-1)
        return (ecef - self.origin_ecef) @ self.enu_from_ecef_R.T

    def crs_from_enu(self, enu, crs: str = GEODETIC_CRS) -> np.ndarray:
        """Inverse of `enu_from_crs`: (N, 3) ENU metres -> (N, 3) in `crs`'s column order."""
        enu = np.atleast_2d(np.asarray(enu, float))
        ecef = enu @ self.enu_from_ecef_R + self.origin_ecef
        a, b, h = crs_transformer(ECEF_CRS, crs).transform(ecef[:, 0], ecef[:, 1], ecef[:, 2])
        out = np.stack([a, b, h], axis=-1)
        return out[:, [1, 0, 2]] if _is_geographic(crs) else out

    def enu_from_local_enu_R(self, lat_deg, lon_deg) -> np.ndarray:
        """(N, 3, 3) rotations from the local ENU frames at WGS84 positions (N,) to this
        frame's ENU (tilt and meridian convergence, ~2.4e-4 rad at 1 km east at 48 deg lat)."""
        local = _enu_from_ecef_rotation(np.asarray(lat_deg, float), np.asarray(lon_deg, float))
        return self.enu_from_ecef_R @ np.swapaxes(local, -1, -2)

    def world_frame_name(self) -> str:
        """How outputs name a world frame that is this ENU frame."""
        return (f"local ENU at the first fix ({self.lat_deg:.9f} deg, {self.lon_deg:.9f} deg, "
                f"{self.height_m:.4f} m)")

    def to_dict(self) -> dict:
        return {"crs": GEODETIC_CRS, "lat_deg": self.lat_deg, "lon_deg": self.lon_deg,
                "height_m": self.height_m, "axes": "x east, y north, z up (m)"}


@lru_cache(maxsize=32)
def _is_geographic(crs: str) -> bool:
    import pyproj

    return bool(pyproj.CRS.from_user_input(crs).is_geographic)


def _xy_order(xyz: np.ndarray, crs: str):
    """The columns of (N, 3) `xyz` as pyproj's ``always_xy`` wants them (longitude first)."""
    if xyz.shape[-1] != 3:
        raise InputError(f"expected (N, 3) coordinates, found shape {xyz.shape}")
    if _is_geographic(crs):
        return xyz[:, 1], xyz[:, 0], xyz[:, 2]
    return xyz[:, 0], xyz[:, 1], xyz[:, 2]
