"""Feature tracking: KLT per camera with bucketing, ray-based outlier rejection, stereo association.

Public: `track(config, sequence_dir, rig_path, out_dir, overwrite=False, progress=None) -> Path`
(the `mvba track` stage), `TrackConfig`, and `load_tracks(path) -> Tracks` (the tracks file
format is documented in `store.py`). docs/tracking.md describes the method.
"""
from mvba.tracking.config import TrackConfig
from mvba.tracking.stage import track
from mvba.tracking.store import (TRACKS_VERSION, Tracks, check_tracks_match_rig, load_tracks,
                                 rig_fingerprint, write_tracks_streaming)

__all__ = ["TRACKS_VERSION", "TrackConfig", "Tracks", "check_tracks_match_rig", "load_tracks",
           "rig_fingerprint", "track", "write_tracks_streaming"]
