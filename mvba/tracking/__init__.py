"""Feature tracking: KLT per camera with bucketing, ray-based outlier rejection, stereo association.

Public: `track(config, sequence_dir, rig_path, out_dir, overwrite=False, progress=None) -> Path`
(the `mvba track` stage), `TrackConfig`, and `load_tracks(path) -> Tracks` (the tracks file
format is documented in `store.py`). docs/tracking.md describes the method.

The names are imported on first use (PEP 562), so that a tracking worker process, which imports
`mvba.tracking.parallel` and `mvba.tracking.tracker` only, does not load the stage's writers.
"""
from __future__ import annotations

import importlib

_EXPORTS = {"TrackConfig": "mvba.tracking.config", "track": "mvba.tracking.stage",
            "TRACKS_VERSION": "mvba.tracking.store", "Tracks": "mvba.tracking.store",
            "check_tracks_match_rig": "mvba.tracking.store",
            "load_tracks": "mvba.tracking.store", "rig_fingerprint": "mvba.tracking.store",
            "write_tracks_streaming": "mvba.tracking.store"}

__all__ = ["TRACKS_VERSION", "TrackConfig", "Tracks", "check_tracks_match_rig", "load_tracks",
           "rig_fingerprint", "track", "write_tracks_streaming"]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'mvba.tracking' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
