"""Geographic exports of a georeferenced trajectory: GeoJSON, KML and a table in any CRS.

- GeoJSON (RFC 7946): one LineString of the rig centres, ``[longitude, latitude, height]``
  with the height above the WGS84 ellipsoid, as the RFC defines it; the frame set timestamps
  in the feature's properties.
- KML: the same path clamped to the ground. KML's absolute altitudes are above the EGM96 geoid;
  converting ellipsoidal heights needs a geoid grid that pyproj does not ship (it would download
  it), so the path is written without heights rather than with heights off by the geoid
  undulation (tens of metres).
- ``trajectory_<EPSG>.txt``: timestamp and x y z of the rig centre in the user's CRS.
- ``georeference.json`` beside a COLMAP export of a model in ENU (`georeference_sidecar`): the
  ENU origin and the 4x4 ``ecef_from_world`` (metres), which COLMAP's own model files cannot
  hold.
"""
from __future__ import annotations

import json
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from mvba.geo.frames import GEODETIC_CRS, LocalTangentFrame, _is_geographic, check_crs

__all__ = ["geojson_text", "kml_text", "crs_table_text", "write_flight_path",
           "georeference_sidecar", "GEOREFERENCE_SIDECAR"]

GEOREFERENCE_SIDECAR = "georeference.json"


def georeference_sidecar(meta: dict) -> dict | None:
    """What a COLMAP export of a model whose `meta` has an ``enu_origin`` (a model in the local
    ENU frame of GNSS fixes: `mvba reconstruct` with `gnss:` priors, `mvba georeference`)
    writes beside it: the origin and ``ecef_from_world`` (4x4, m; world = that ENU frame, so
    ``X_ecef = R X_world + t``); None for a model in a rig frame."""
    o = meta.get("enu_origin")
    if not isinstance(o, dict):
        return None
    frame = LocalTangentFrame(float(o["lat_deg"]), float(o["lon_deg"]), float(o["height_m"]))
    T = np.eye(4)
    T[:3, :3] = frame.enu_from_ecef_R.T
    T[:3, 3] = frame.origin_ecef
    return {"world_frame": meta.get("world_frame", "local ENU"), "enu_origin": frame.to_dict(),
            "ecef_from_world": T.tolist(), "ecef_crs": "EPSG:4978",
            "note": "COLMAP's world frame here is the local ENU frame (x east, y north, z up, "
                    "m) at enu_origin; X_ecef = ecef_from_world @ [X_world, 1]"}


def geojson_text(frame: LocalTangentFrame, enu: np.ndarray, timestamps: np.ndarray,
                 name: str = "mvba flight") -> str:
    """GeoJSON FeatureCollection of the path through `enu` (N, 3) m at `timestamps` (N,) s."""
    llh = frame.crs_from_enu(enu, GEODETIC_CRS)
    coords = [[round(lo, 10), round(la, 10), round(h, 4)] for la, lo, h in llh]
    feature = {"type": "Feature",
               "geometry": {"type": "LineString", "coordinates": coords},
               "properties": {"name": name, "timestamps": np.asarray(timestamps).tolist(),
                              "height": "above the WGS84 ellipsoid (m)",
                              "enu_origin": frame.to_dict()}}
    return json.dumps({"type": "FeatureCollection", "features": [feature]}, indent=1) + "\n"


def kml_text(frame: LocalTangentFrame, enu: np.ndarray, name: str = "mvba flight") -> str:
    """KML document with the path through `enu` (N, 3) m, clamped to the ground."""
    llh = frame.crs_from_enu(enu, GEODETIC_CRS)
    coords = " ".join(f"{lo:.10f},{la:.10f}" for la, lo, _ in llh)
    return ("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n"
            "<kml xmlns=\"http://www.opengis.net/kml/2.2\"><Document>\n"
            f"<name>{escape(name)}</name>\n<Placemark><name>{escape(name)}</name>\n"
            "<description>rig centres; heights are in the GeoJSON (ellipsoidal)</description>\n"
            "<LineString><tessellate>1</tessellate><altitudeMode>clampToGround</altitudeMode>\n"
            f"<coordinates>{coords}</coordinates></LineString></Placemark>\n"
            "</Document></kml>\n")


def crs_table_text(frame: LocalTangentFrame, enu: np.ndarray, timestamps: np.ndarray,
                   crs: str) -> str:
    """``timestamp x y z`` of the path in `crs` (axis order as the CRS names them: latitude
    first for a geographic CRS)."""
    xyz = frame.crs_from_enu(enu, check_crs(crs))
    names = "lat lon height" if _is_geographic(crs) else "x y z"
    digits = 10 if _is_geographic(crs) else 4
    lines = [f"# rig centres in {crs}; heights ellipsoidal", f"# timestamp {names}"]
    lines += [f"{t:.9f} {a:.{digits}f} {b:.{digits}f} {h:.4f}"
              for t, (a, b, h) in zip(timestamps, xyz)]
    return "\n".join(lines) + "\n"


def write_flight_path(folder: Path, frame: LocalTangentFrame, enu: np.ndarray,
                      timestamps: np.ndarray, crs: str | None = None) -> dict[str, Path]:
    """Write flight_path.geojson, flight_path.kml and (with `crs`) trajectory_<crs>.txt into
    `folder` (atomically, each)."""
    from mvba.io.atomic import atomic_write_text

    folder = Path(folder)
    out = {"geojson": atomic_write_text(folder / "flight_path.geojson",
                                        geojson_text(frame, enu, timestamps)),
           "kml": atomic_write_text(folder / "flight_path.kml", kml_text(frame, enu))}
    if crs is not None:
        tag = crs.replace(":", "").lower()
        out["crs"] = atomic_write_text(folder / f"trajectory_{tag}.txt",
                                       crs_table_text(frame, enu, timestamps, crs))
    return out
