"""Feature tracking: KLT per camera with bucketing, ray-based outlier rejection, stereo association.

Public: `load_tracks(path) -> Tracks` (the tracks file format is documented in `store.py`).
"""
from mvba.tracking.store import (TRACKS_VERSION, Tracks, check_tracks_match_rig, load_tracks,
                                 rig_fingerprint)

__all__ = ["TRACKS_VERSION", "Tracks", "check_tracks_match_rig", "load_tracks", "rig_fingerprint"]
