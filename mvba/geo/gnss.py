"""GNSS positions of the rig's antenna: the ``gnss.csv`` file, its reader and interpolation.

The file (docs/georeferencing.md): comment lines start with ``#``; an optional
``# crs: EPSG:NNNN`` comment names the CRS of ``x,y,z`` columns; the first other line is the
header. Columns (comma separated, any order, extra columns ignored):

- ``timestamp``: seconds, on the clock of the sequence's ``timestamps.txt``;
- either ``lat,lon,height`` (WGS84 degrees, ellipsoidal height m, EPSG:4979) or ``x,y,z``
  in the ``crs`` (e.g. UTM easting, northing, height);
- optional ``sigma_e,sigma_n,sigma_u`` or ``sigma_h,sigma_v`` (one sigma, metres);
- optional INS attitude of the rig frame, degrees: ``roll,pitch,yaw`` of the rig (x forward,
  y left, z up) in the local ENU frame (ROS REP-103: ``R = Rz(yaw) Ry(pitch) Rx(roll)``, yaw
  counter-clockwise from east) or ``roll,pitch,heading`` in the aerospace convention (body
  x forward, y right, z down in north-east-down, heading clockwise from north); optional
  ``sigma_att`` (one sigma per axis, degrees; default 0.1).
"""
from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvba.errors import InputError
from mvba.geo.frames import GEODETIC_CRS, LocalTangentFrame, check_crs

__all__ = ["GnssTrack", "read_gnss", "format_gnss", "attitude_matrix", "attitude_angles",
           "MAX_GNSS_BYTES"]

DEFAULT_SIGMA_ATT_DEG = 0.1
_ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_FRD_FROM_FLU = np.diag([1.0, -1.0, -1.0])

MAX_GNSS_BYTES = 512 * 2**20        # 512 MiB: ~10 h at 100 Hz; larger files are refused


@dataclass
class GnssTrack:
    """GNSS fixes of the antenna in the local ENU frame `frame`."""
    timestamps: np.ndarray      # (N,) s, strictly increasing
    enu: np.ndarray             # (N, 3) antenna positions, m (x east, y north, z up)
    sigma_enu: np.ndarray       # (N, 3) one-sigma of east, north, up, m
    frame: LocalTangentFrame
    crs: str                    # the CRS the file gave the positions in
    enu_from_rig_R: np.ndarray | None = None    # (N, 3, 3) INS attitude in `frame`'s ENU
    sigma_att_rad: np.ndarray | None = None     # (N,) its one-sigma per axis (rad)

    def __len__(self) -> int:
        return len(self.timestamps)

    def attitude_at(self, timestamps, max_gap_s: float, time_offset_s: float = 0.0):
        """INS attitudes at `timestamps` (M,) s, interpolated on SO(3) between the two fixes
        around each time as `at` does for positions. Returns (enu_from_rig (M, 3, 3), sigma
        (M,) rad, valid (M,)); all invalid without attitude columns."""
        from mvba.geometry import so3_exp, so3_log

        t = np.asarray(timestamps, float).reshape(-1)
        if self.enu_from_rig_R is None:
            return np.full((len(t), 3, 3), np.nan), np.full(len(t), np.nan), np.zeros(len(t),
                                                                                      bool)
        _, _, valid = self.at(t, max_gap_s, time_offset_s)
        ts = self.timestamps + time_offset_s
        j = np.clip(np.searchsorted(ts, t, side="right"), 1, len(ts) - 1)
        i = j - 1
        w = np.clip((t - ts[i]) / (ts[j] - ts[i]), 0.0, 1.0)[:, None]
        Ri, Rj = self.enu_from_rig_R[i], self.enu_from_rig_R[j]
        R = Ri @ so3_exp(w * so3_log(np.swapaxes(Ri, 1, 2) @ Rj))
        sigma = np.maximum(self.sigma_att_rad[i], self.sigma_att_rad[j])
        R[~valid] = np.nan
        return R, np.where(valid, sigma, np.nan), valid

    def at(self, timestamps, max_gap_s: float, time_offset_s: float = 0.0):
        """Antenna positions at `timestamps` (M,) s, linearly interpolated between the two
        fixes around each time when they are at most `max_gap_s` apart (a dropout leaves no
        position). `time_offset_s` is added to the GNSS clock first (GNSS time = sequence time
        - offset). Returns (enu (M, 3), sigma (M, 3): the larger of the two fixes', valid (M,))."""
        t = np.asarray(timestamps, float).reshape(-1)
        ts = self.timestamps + time_offset_s
        j = np.clip(np.searchsorted(ts, t, side="right"), 1, len(ts) - 1)  # ts[j-1] <= t
        i = j - 1
        gap = ts[j] - ts[i]
        w = np.clip((t - ts[i]) / gap, 0.0, 1.0)
        at_fix = np.isclose(t, ts[i], rtol=0, atol=1e-9) | np.isclose(t, ts[j], rtol=0, atol=1e-9)
        valid = at_fix | ((t >= ts[i]) & (t <= ts[j]) & (gap <= max_gap_s))
        w = np.where(np.isclose(t, ts[i], rtol=0, atol=1e-9), 0.0,
                     np.where(np.isclose(t, ts[j], rtol=0, atol=1e-9), 1.0, w))[:, None]
        enu = (1.0 - w) * self.enu[i] + w * self.enu[j]
        sigma = np.where(w == 0.0, self.sigma_enu[i],
                         np.where(w == 1.0, self.sigma_enu[j],
                                  np.maximum(self.sigma_enu[i], self.sigma_enu[j])))
        nan = np.full_like(enu, np.nan)
        return np.where(valid[:, None], enu, nan), np.where(valid[:, None], sigma, nan), valid


def read_gnss(path: str | Path, default_sigma_enu=(0.02, 0.02, 0.04),
              origin: LocalTangentFrame | None = None) -> GnssTrack:
    """Read a ``gnss.csv`` (module docstring) into ENU about `origin` (default: the first
    fix). Every value is checked: finite, latitudes/longitudes in range, sigmas > 0,
    timestamps strictly increasing; a bad file is an `InputError` naming the line."""
    path = Path(path)
    text = _read_text(path)
    crs, header, rows, first_line = _parse_table(path, text)
    cols = {name: k for k, name in enumerate(header)}
    geographic = {"lat", "lon", "height"} <= cols.keys()
    if not geographic and not {"x", "y", "z"} <= cols.keys():
        raise InputError(f"{path}: header {','.join(header)!r} lacks the position columns; "
                         "expected timestamp and lat,lon,height (WGS84) or x,y,z (with a "
                         "'# crs: EPSG:NNNN' line)")
    if "timestamp" not in cols:
        raise InputError(f"{path}: header lacks 'timestamp'; expected timestamp,lat,lon,height")
    crs = GEODETIC_CRS if geographic and crs is None else crs
    if crs is None:
        raise InputError(f"{path}: x,y,z columns without a '# crs: EPSG:NNNN' line; add it "
                         "(e.g. '# crs: EPSG:25832' for UTM 32N)")
    check_crs(crs)
    names = ["lat", "lon", "height"] if geographic else ["x", "y", "z"]
    t = rows[:, cols["timestamp"]]
    xyz = rows[:, [cols[n] for n in names]]
    sigma = _sigmas(path, rows, cols, default_sigma_enu)
    _check_values(path, t, xyz, sigma, geographic, first_line)
    llh = xyz if geographic else _to_geodetic(xyz, crs)
    if origin is None:
        origin = LocalTangentFrame(*map(float, llh[0]))
    att, sigma_att = _attitudes(path, rows, cols, origin, llh, first_line)
    return GnssTrack(t, origin.enu_from_crs(xyz, crs), sigma, origin, crs, att, sigma_att)


def attitude_matrix(roll_deg, pitch_deg, yaw_deg, aerospace: bool = False) -> np.ndarray:
    """(N, 3, 3) local_enu_from_rig of INS angles (N,) in degrees: REP-103 (ENU, rig x
    forward y left z up: ``Rz(yaw) Ry(pitch) Rx(roll)``) or, `aerospace`, roll/pitch/heading
    of a forward-right-down body in north-east-down, converted to the rig frame."""
    r, p, y = (np.radians(np.asarray(a, float)).reshape(-1) for a in (roll_deg, pitch_deg,
                                                                     yaw_deg))

    def axis(a, k):
        c, s = np.cos(a), np.sin(a)
        R = np.zeros((len(a), 3, 3))
        i, j = [(1, 2), (2, 0), (0, 1)][k]
        R[:, k, k] = 1.0
        R[:, i, i], R[:, j, j], R[:, i, j], R[:, j, i] = c, c, -s, s
        return R

    R = axis(y, 2) @ axis(p, 1) @ axis(r, 0)
    return _ENU_FROM_NED @ R @ _FRD_FROM_FLU if aerospace else R


def _attitudes(path: Path, rows: np.ndarray, cols: dict, origin: LocalTangentFrame,
               llh: np.ndarray, first_line: int):
    """(enu_from_rig (N, 3, 3) in `origin`'s ENU, sigma (N,) rad) or (None, None)."""
    aero = {"roll", "pitch", "heading"} <= cols.keys()
    if not aero and not {"roll", "pitch", "yaw"} <= cols.keys():
        if {"roll", "pitch", "yaw", "heading"} & cols.keys():
            raise InputError(f"{path}: attitude columns need roll,pitch,yaw (ENU, REP-103) or "
                             "roll,pitch,heading (NED, aerospace); found "
                             f"{sorted({'roll', 'pitch', 'yaw', 'heading'} & cols.keys())}")
        return None, None
    ang = rows[:, [cols["roll"], cols["pitch"], cols["heading" if aero else "yaw"]]]
    sig = (rows[:, cols["sigma_att"]] if "sigma_att" in cols
           else np.full(len(rows), DEFAULT_SIGMA_ATT_DEG))
    bad = ~(np.isfinite(ang).all(axis=1) & np.isfinite(sig) & (sig > 0)
            & (np.abs(ang[:, 1]) <= 90))
    for k in np.flatnonzero(bad)[:1]:
        raise InputError(f"{path}: fix {k + 1} (from line {first_line}): attitude "
                         f"{ang[k].tolist()} deg, sigma_att {sig[k]!r}: expected finite angles, "
                         "|pitch| <= 90 and sigma_att > 0 (deg); fix or remove the line")
    local = attitude_matrix(ang[:, 0], ang[:, 1], ang[:, 2], aerospace=aero)
    return origin.enu_from_local_enu_R(llh[:, 0], llh[:, 1]) @ local, np.radians(sig)


def format_gnss(timestamps, lat_lon_height, sigma_enu, attitude_rpy_deg=None,
                sigma_att_deg=None) -> str:
    """The ``gnss.csv`` text of WGS84 fixes: (N,) s, (N, 3) deg/deg/m, (N, 3) m; with INS
    attitudes (N, 3) roll, pitch, yaw (deg, REP-103) and their sigma (N,) deg."""
    out = io.StringIO()
    out.write("# mvba GNSS fixes of the antenna; WGS84 (EPSG:4979), ellipsoidal height\n")
    att = attitude_rpy_deg is not None
    if att:
        out.write("# attitude: roll,pitch,yaw of the rig in the local ENU frame (deg, REP-103)\n")
    out.write("timestamp,lat,lon,height,sigma_e,sigma_n,sigma_u"
              + (",roll,pitch,yaw,sigma_att" if att else "") + "\n")
    for k, (ts, (la, lo, h), (se, sn, su)) in enumerate(zip(timestamps, lat_lon_height,
                                                             sigma_enu)):
        out.write(f"{ts:.9f},{la:.10f},{lo:.10f},{h:.4f},{se:.4f},{sn:.4f},{su:.4f}")
        if att:
            r, p, y = attitude_rpy_deg[k]
            out.write(f",{r:.6f},{p:.6f},{y:.6f},{sigma_att_deg[k]:.6f}")
        out.write("\n")
    return out.getvalue()


def attitude_angles(local_enu_from_rig: np.ndarray) -> np.ndarray:
    """(N, 3) roll, pitch, yaw (deg, REP-103) of rotations (N, 3, 3): the inverse of
    `attitude_matrix` (pitch within +-90 deg)."""
    R = np.asarray(local_enu_from_rig, float).reshape(-1, 3, 3)
    roll = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    pitch = -np.arcsin(np.clip(R[:, 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    return np.degrees(np.stack([roll, pitch, yaw], axis=1))


def _read_text(path: Path) -> str:
    try:
        size = path.stat().st_size
    except OSError as e:
        raise InputError(f"{path}: cannot read the GNSS file ({e.strerror}); pass the path "
                         "of gnss.csv") from None
    if size > MAX_GNSS_BYTES:
        raise InputError(f"{path}: {size / 2**20:.0f} MiB, more than a GNSS file of "
                         f"{MAX_GNSS_BYTES // 2**20} MiB; pass the fixes of this flight only")
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read the GNSS file as UTF-8 text ({e}); expected "
                         "a CSV of timestamp,lat,lon,height") from None


def _parse_table(path: Path, text: str):
    """(crs or None, header names, (N, C) float rows, line number of the first row)."""
    crs, header, rows, first = None, None, [], 0
    for n, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            key, _, value = s[1:].partition(":")
            if key.strip().lower() == "crs" and value.strip():
                crs = value.strip()
            continue
        fields = [f.strip() for f in s.split(",")]
        if header is None:
            header = [f.lower() for f in fields]
            continue
        if len(fields) != len(header):
            raise InputError(f"{path}:{n}: {len(fields)} fields, the header has "
                             f"{len(header)}; fix the line")
        try:
            rows.append([float(f) for f in fields])
        except ValueError:
            raise InputError(f"{path}:{n}: expected numbers, found {s[:80]!r}; fix the "
                             "line") from None
        first = first or n
    if header is None or len(rows) < 2:
        raise InputError(f"{path}: expected a header and at least two fixes, found "
                         f"{len(rows)}; check the file")
    return crs, header, np.asarray(rows, float), first


def _sigmas(path: Path, rows: np.ndarray, cols: dict, default) -> np.ndarray:
    if {"sigma_e", "sigma_n", "sigma_u"} <= cols.keys():
        return rows[:, [cols["sigma_e"], cols["sigma_n"], cols["sigma_u"]]]
    if {"sigma_h", "sigma_v"} <= cols.keys():
        return rows[:, [cols["sigma_h"], cols["sigma_h"], cols["sigma_v"]]]
    return np.broadcast_to(np.asarray(default, float), (len(rows), 3)).copy()


def _check_values(path, t, xyz, sigma, geographic: bool, first_line: int) -> None:
    def fail(k: int, what: str) -> None:
        raise InputError(f"{path}: fix {k + 1} (from line {first_line}): {what}; fix or "
                         "remove the line")

    for k in np.flatnonzero(~np.isfinite(np.c_[t, xyz, sigma]).all(axis=1))[:1]:
        fail(k, "a value is not finite")
    for k in np.flatnonzero(~(sigma > 0).all(axis=1))[:1]:
        fail(k, f"sigma {sigma[k].tolist()} m, expected > 0")
    for k in np.flatnonzero(np.diff(t) <= 0)[:1]:
        fail(k + 1, f"timestamp {t[k + 1]!r} not after {t[k]!r} (expected strictly "
                    "increasing)")
    if geographic:
        bad = (np.abs(xyz[:, 0]) > 90) | (np.abs(xyz[:, 1]) > 180)
        for k in np.flatnonzero(bad)[:1]:
            fail(k, f"lat {xyz[k, 0]!r}, lon {xyz[k, 1]!r}: out of range (lat and lon "
                    "swapped?)")


def _to_geodetic(xyz: np.ndarray, crs: str) -> np.ndarray:
    from mvba.geo.frames import crs_transformer

    lon, lat, h = crs_transformer(crs, GEODETIC_CRS).transform(xyz[:, 0], xyz[:, 1], xyz[:, 2])
    return np.stack([lat, lon, h], axis=-1)
