"""Keyframe selection (Schneider, Läbe & Förstner 2013, Sec. 3): a frame set becomes a keyframe
when the rig has moved far enough, turned far enough, or too few mapped tracks remain.

The decision compares the current rig pose with the last keyframe's (both ``rig_from_world``):
distance between the rig centres (m), rotation angle between them (deg), and the number of
tracks of mapped points the resection kept (inliers), absolute and relative to the last keyframe.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mvba.errors import ConfigError
from mvba.geometry import rotation_angle

__all__ = ["KeyframeConfig", "KeyframeDecision", "keyframe_decision"]


@dataclass
class KeyframeConfig:
    """When a frame set becomes a keyframe (any criterion suffices)."""
    min_distance: float = 1.0             # rig moved at least this far since the last keyframe (m)
    min_rotation_deg: float = 15.0        # or turned at least this much (degrees)
    # or fewer mapped tracks than this are still seen (inliers)
    min_mapped_tracks: int = 40
    min_mapped_fraction: float = 0.3      # or fewer than this fraction of the last keyframe's count
    max_frames: int = 0                   # or this many frame sets passed (0: no limit)

    def validate(self) -> None:
        if not self.min_distance > 0:
            raise ConfigError(f"keyframes.min_distance must be > 0, found {self.min_distance}")
        if not self.min_rotation_deg > 0:
            raise ConfigError(f"keyframes.min_rotation_deg must be > 0, found "
                              f"{self.min_rotation_deg}")
        if self.min_mapped_tracks < 0:
            raise ConfigError(f"keyframes.min_mapped_tracks must be >= 0, found "
                              f"{self.min_mapped_tracks}")
        if not 0 <= self.min_mapped_fraction < 1:
            raise ConfigError(f"keyframes.min_mapped_fraction must be in [0, 1), found "
                              f"{self.min_mapped_fraction}")
        if self.max_frames < 0:
            raise ConfigError(f"keyframes.max_frames must be >= 0, found {self.max_frames}")


@dataclass(frozen=True)
class KeyframeDecision:
    """Whether to add a keyframe, and the measured quantities behind the decision."""
    is_keyframe: bool
    reason: str                  # "distance", "rotation", "tracks", "interval" or "" (none)
    distance: float              # m between the rig centres
    rotation_deg: float          # rotation angle between the rig orientations
    mapped_tracks: int           # mapped tracks seen now


def _centre(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return -R.T @ t


def keyframe_decision(cfg: KeyframeConfig, last_R: np.ndarray, last_t: np.ndarray,
                      R: np.ndarray, t: np.ndarray, mapped_tracks: int,
                      mapped_tracks_at_last: int, frames_since_last: int = 0) -> KeyframeDecision:
    """Decide for the frame set with pose (R, t) = rig_from_world given the last keyframe's pose.

    mapped_tracks: tracks of mapped points seen now (resection inliers); mapped_tracks_at_last:
    the same count when the last keyframe was added (after adding its new points).
    """
    d = float(np.linalg.norm(_centre(R, t) - _centre(last_R, last_t)))
    dR = R @ last_R.T
    ang = math.degrees(float(rotation_angle(dR)))
    reason = ""
    if d >= cfg.min_distance:
        reason = "distance"
    elif ang >= cfg.min_rotation_deg:
        reason = "rotation"
    elif mapped_tracks < cfg.min_mapped_tracks or \
            mapped_tracks < cfg.min_mapped_fraction * mapped_tracks_at_last:
        reason = "tracks"
    elif cfg.max_frames and frames_since_last >= cfg.max_frames:
        reason = "interval"
    return KeyframeDecision(bool(reason), reason, d, ang, int(mapped_tracks))
