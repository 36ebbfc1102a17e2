"""GNSS positions of the rig's antenna: the ``gnss.csv`` file, its reader and interpolation.

The file (docs/georeferencing.md): comment lines start with ``#``; an optional
``# crs: EPSG:NNNN`` comment names the CRS of ``x,y,z`` columns; the first other line is the
header. Columns (comma separated, any order, extra columns ignored):

- ``timestamp``: seconds, on the clock of the sequence's ``timestamps.txt``;
- either ``lat,lon,height`` (WGS84 degrees, ellipsoidal height m, EPSG:4979) or ``x,y,z``
  in the ``crs`` (e.g. UTM easting, northing, height);
- optional ``sigma_e,sigma_n,sigma_u`` or ``sigma_h,sigma_v`` (one sigma, metres).
"""
from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvba.errors import InputError
from mvba.geo.frames import GEODETIC_CRS, LocalTangentFrame, check_crs

__all__ = ["GnssTrack", "read_gnss", "format_gnss", "MAX_GNSS_BYTES"]

MAX_GNSS_BYTES = 512 * 2**20        # 512 MiB: ~10 h at 100 Hz; larger files are refused


@dataclass
class GnssTrack:
    """GNSS fixes of the antenna in the local ENU frame `frame`."""
    timestamps: np.ndarray      # (N,) s, strictly increasing
    enu: np.ndarray             # (N, 3) antenna positions, m (x east, y north, z up)
    sigma_enu: np.ndarray       # (N, 3) one-sigma of east, north, up, m
    frame: LocalTangentFrame
    crs: str                    # the CRS the file gave the positions in

    def __len__(self) -> int:
        return len(self.timestamps)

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
    if origin is None:
        lat0, lon0, h0 = (xyz[0] if geographic else _to_geodetic(xyz[:1], crs)[0])
        origin = LocalTangentFrame(float(lat0), float(lon0), float(h0))
    return GnssTrack(t, origin.enu_from_crs(xyz, crs), sigma, origin, crs)


def format_gnss(timestamps, lat_lon_height, sigma_enu) -> str:
    """The ``gnss.csv`` text of WGS84 fixes: (N,) s, (N, 3) deg/deg/m, (N, 3) m."""
    out = io.StringIO()
    out.write("# mvba GNSS fixes of the antenna; WGS84 (EPSG:4979), ellipsoidal height\n")
    out.write("timestamp,lat,lon,height,sigma_e,sigma_n,sigma_u\n")
    for ts, (la, lo, h), (se, sn, su) in zip(timestamps, lat_lon_height, sigma_enu):
        out.write(f"{ts:.9f},{la:.10f},{lo:.10f},{h:.4f},{se:.4f},{sn:.4f},{su:.4f}\n")
    return out.getvalue()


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
