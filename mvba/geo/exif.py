"""GNSS fixes from the EXIF GPS tags of a camera's images (drone and phone JPEGs).

EXIF GPS IFD tags (EXIF 2.32, section 4.6.6): 1/2 GPSLatitudeRef/GPSLatitude, 3/4 the
longitude, 5/6 GPSAltitudeRef/GPSAltitude (metres above *sea level*), 31
GPSHPositioningError (m). The heights are orthometric: the ENU frame built from them is
offset vertically by the local geoid undulation (constant over a flight, so the geometry is
unaffected; absolute heights are not ellipsoidal). Without GPSHPositioningError a fix gets
`default_sigma_enu` (consumer receivers: metres).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from mvba.errors import InputError
from mvba.geo.frames import GEODETIC_CRS, LocalTangentFrame
from mvba.geo.gnss import GnssTrack

__all__ = ["exif_fix", "gnss_from_images"]

_GPS_IFD = 0x8825
_SUFFIXES = (".jpg", ".jpeg", ".JPG", ".JPEG", ".tif", ".tiff", ".TIF", ".TIFF")


def _degrees(dms, ref) -> float:
    d, m, s = (float(v) for v in dms)
    value = d + m / 60.0 + s / 3600.0
    return -value if str(ref).strip().upper() in ("S", "W") else value


def exif_fix(path: str | Path) -> tuple[np.ndarray, float | None] | None:
    """([lat, lon, height above sea level] (3,), horizontal error (m) or None) of one image,
    None when it has no GPS position."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            gps = im.getexif().get_ifd(_GPS_IFD)
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError):
        return None
    if not gps or 2 not in gps or 4 not in gps:
        return None
    try:
        lat = _degrees(gps[2], gps.get(1, "N"))
        lon = _degrees(gps[4], gps.get(3, "E"))
        ref = gps.get(5, 0)
        below = (ref[:1] == b"\x01") if isinstance(ref, (bytes, bytearray)) else int(ref) == 1
        h = float(gps.get(6, 0.0)) * (-1.0 if below else 1.0)
        err = float(gps[31]) if 31 in gps else None
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return np.array([lat, lon, h]), err


def gnss_from_images(folder: str | Path, frame_names: list[str], timestamps: np.ndarray,
                     default_sigma_enu=(3.0, 3.0, 6.0)) -> GnssTrack:
    """Fixes of the frame sets whose image ``folder/<frame name>.<jpg|tif>`` carries EXIF GPS,
    at the frame sets' `timestamps` (F,); ENU about the first fix. `InputError` when fewer than
    three images have a position."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: image folder not found; pass a camera folder of the "
                         "sequence (images with EXIF GPS)")
    ts, llh, sig = [], [], []
    for name, t in zip(frame_names, np.asarray(timestamps, float)):
        path = next((folder / f"{name}{s}" for s in _SUFFIXES
                     if (folder / f"{name}{s}").is_file()), None)
        fix = exif_fix(path) if path is not None else None
        if fix is None:
            continue
        ts.append(t)
        llh.append(fix[0])
        h_err = fix[1]
        sig.append(default_sigma_enu if h_err is None or not h_err > 0
                   else (h_err, h_err, 2.0 * h_err))
    if len(ts) < 3:
        raise InputError(f"{folder}: {len(ts)} of {len(frame_names)} frame sets' images carry "
                         "an EXIF GPS position (JPEG/TIFF named as the frame sets); expected "
                         "at least 3, or pass --gnss gnss.csv")
    llh = np.asarray(llh, float)
    order = np.argsort(ts, kind="stable")
    ts, llh, sig = np.asarray(ts)[order], llh[order], np.asarray(sig, float)[order]
    frame = LocalTangentFrame(*map(float, llh[0]))
    return GnssTrack(ts, frame.enu_from_crs(llh, GEODETIC_CRS), sig, frame,
                     GEODETIC_CRS + " (EXIF: heights above sea level)")
