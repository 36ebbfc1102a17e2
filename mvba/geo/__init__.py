"""Georeferencing: GNSS input, the local ENU frame and geographic exports (issue 18)."""
from mvba.geo.frames import ECEF_CRS, GEODETIC_CRS, LocalTangentFrame
from mvba.geo.gnss import GnssTrack, format_gnss, read_gnss

__all__ = ["ECEF_CRS", "GEODETIC_CRS", "LocalTangentFrame", "GnssTrack", "format_gnss",
           "read_gnss"]
