"""Rig trajectories: smooth UAV flights (loop, lawnmower, line) and a static rig.

A trajectory is a path p(s) in the world (z up) parametrised by arc length s, flown at constant
speed; the rig frame (x forward, y left, z up) is yawed along the path tangent, pitched slightly
nose-down, banked into turns (coordinated turn: tan(roll) = v^2 kappa / g) and gently wobbles.

`rotate_in_place` segments (fault scenario "pure rotation", docs/faults.md) stop the rig on the
path: it decelerates over `ramp_frames` frame sets (raised-cosine speed profile), stands still for
`frames` frame sets while it yaws by `yaw_deg` about the world vertical (smoothstep profile: zero
angular rate at both ends), then accelerates again; the yaw offset is kept afterwards (the rig
flies on turned by `yaw_deg` relative to the path tangent). During the hold the rig centre is
exactly constant; pitch and bank fade with the speed (a hovering UAV is level), the wobble stays.

Poses are a function of time (`Trajectory.world_from_rig_at(times)`), so sub-frame poses (motion
blur, mvba.synthetic.faults) come from the same motion model as the frame poses.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np
from scipy.interpolate import CubicSpline

from mvba.errors import ConfigError
from mvba.geometry import Rigid3, matrix_to_quat


@dataclass
class RotateInPlace:
    """A stop on the path with a pure rotation (rig centre constant) of the rig."""
    # first frame set of the hold (rig centre constant from here)
    start: int = 0
    frames: int = 20                     # frame sets of the hold (the rotation happens inside it)
    yaw_deg: float = 90.0                # yaw turned during the hold (kept afterwards), degrees
    ramp_frames: int = 7                 # frame sets of deceleration before / acceleration after

    def validate(self) -> None:
        if self.start < 0 or self.frames < 1 or self.ramp_frames < 0:
            raise ConfigError("trajectory.rotate_in_place: start and ramp_frames must be >= 0 "
                              f"and frames >= 1, found start {self.start}, frames {self.frames},"
                              f" ramp_frames {self.ramp_frames}")
        if not abs(self.yaw_deg) <= 720:
            raise ConfigError(f"trajectory.rotate_in_place.yaw_deg must be within +-720, found "
                              f"{self.yaw_deg}")


@dataclass
class TrajectorySpec:
    """Flight path of the rig (part of the `mvba simulate` config)."""
    type: Literal["loop", "lawnmower", "line", "static"] = "loop"  # path shape
    speed: float = 0.8                   # m/s along the path
    altitude: float = 8.0                # mean height above ground (m)
    altitude_amplitude: float = 2.0      # height oscillates by +- this (m)
    altitude_period: float = 55.0        # path length (m) of one height oscillation
    size: tuple[float, float] = (40.0, 24.0)  # loop: extent x, y (m); lawnmower: lane length,
    #                                           total width (m); line: length (m), unused
    lanes: int = 3                       # lawnmower: number of lanes
    start: float = 0.0                   # arc length (m) of the first frame along the path
    pitch_deg: float = 3.0               # nose-down pitch in forward flight (degrees)
    wobble_deg: float = 1.5              # amplitude of roll/pitch/yaw oscillations (degrees)
    position: tuple[float, float, float] = (0.0, 0.0, 1.6)   # static / line start (m)
    yaw_deg: float = 0.0                 # static / line heading (degrees from +x towards +y)
    rotate_in_place: list[RotateInPlace] = field(default_factory=list)  # stops with a pure
    #                                      rotation (fault scenario; frame sets, in time order)

    def validate(self) -> None:
        if self.type != "static" and not self.speed > 0:
            raise ConfigError(f"trajectory.speed must be positive, found {self.speed}")
        if self.altitude < 0.3:
            raise ConfigError(f"trajectory.altitude must be >= 0.3 m, found {self.altitude}")
        if self.altitude_amplitude < 0 or self.altitude_amplitude >= self.altitude:
            raise ConfigError("trajectory.altitude_amplitude must be in [0, altitude), found "
                              f"{self.altitude_amplitude}")
        if self.altitude_period <= 0:
            raise ConfigError("trajectory.altitude_period must be positive")
        if min(self.size) <= 0:
            raise ConfigError(f"trajectory.size must be positive, found {list(self.size)}")
        if self.lanes < 2 and self.type == "lawnmower":
            raise ConfigError(f"trajectory.lanes must be >= 2, found {self.lanes}")
        if self.position[2] < 0.3:
            raise ConfigError("trajectory.position must be >= 0.3 m above ground")
        last_end = -math.inf
        for seg in self.rotate_in_place:
            seg.validate()
            if seg.start - seg.ramp_frames < last_end:
                raise ConfigError("trajectory.rotate_in_place segments (with their ramps) must "
                                  "not overlap and must be in time order")
            last_end = seg.start + seg.frames + seg.ramp_frames
        if self.rotate_in_place and self.type == "static":
            raise ConfigError("trajectory.rotate_in_place needs a moving trajectory (a static "
                              "rig does not rotate)")


@dataclass
class Trajectory:
    """Poses world_from_rig of every frame set plus the path the world must keep clear."""
    timestamps: np.ndarray        # (F,) seconds
    R: np.ndarray                 # (F,3,3) world_from_rig rotations
    t: np.ndarray                 # (F,3) world_from_rig translations (rig positions)
    path_xy: np.ndarray           # (P,2) horizontal path samples (obstacles keep clear)
    length: float                 # metres flown
    pose_fn: Callable | None = field(default=None, repr=False)   # times -> (R (N,3,3), t (N,3))

    def __len__(self) -> int:
        return len(self.timestamps)

    def world_from_rig_at(self, times) -> tuple[np.ndarray, np.ndarray]:
        """world_from_rig (R (N,3,3), t (N,3)) at arbitrary times (s) of the same motion."""
        times = np.atleast_1d(np.asarray(times, float))
        if self.pose_fn is None:
            raise ValueError("this trajectory has no motion model (built without make_trajectory)")
        return self.pose_fn(times)

    def world_from_rig(self, k: int) -> Rigid3:
        return Rigid3(matrix_to_quat(self.R[k]), self.t[k])

    def rig_from_world(self, k: int) -> Rigid3:
        return self.world_from_rig(k).inverse()

    def tum_text(self) -> str:
        """TUM trajectory: `timestamp tx ty tz qx qy qz qw` of world_from_rig per frame set."""
        q = matrix_to_quat(self.R)                      # (F,4) w x y z
        lines = ["# timestamp tx ty tz qx qy qz qw  (world_from_rig, metres, world z up)"]
        for k in range(len(self)):
            w, x, y, z = q[k]
            tx, ty, tz = self.t[k]
            lines.append(f"{self.timestamps[k]:.6f} {tx:.9f} {ty:.9f} {tz:.9f} "
                         f"{x:.12f} {y:.12f} {z:.12f} {w:.12f}")
        return "\n".join(lines) + "\n"


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1),
                     np.stack([z, z, o], -1)], -2)


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1),
                     np.stack([-s, z, c], -1)], -2)


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1),
                     np.stack([z, s, c], -1)], -2)


class _Path2D:
    """A C2 planar curve through waypoints, re-parametrised by arc length."""

    def __init__(self, pts: np.ndarray, closed: bool):
        if closed:
            pts = np.vstack([pts, pts[:1]])
        chord = np.r_[0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
        self.spline = CubicSpline(chord, pts, bc_type="periodic" if closed else "natural")
        u = np.linspace(0, chord[-1], 20000)
        d = self.spline(u, 1)
        seg = np.linalg.norm(d, axis=1)
        s = np.r_[0, np.cumsum(0.5 * (seg[1:] + seg[:-1]) * np.diff(u))]
        self.u_tab, self.s_tab = u, s
        self.length = float(s[-1])
        self.closed = closed

    def at(self, s: np.ndarray):
        """positions (N,2), unit tangents (N,2), signed curvature (N,) at arc lengths s."""
        if self.closed:
            s = np.mod(s, self.length)
        u = np.interp(s, self.s_tab, self.u_tab)
        p = self.spline(u)
        d1 = self.spline(u, 1)
        d2 = self.spline(u, 2)
        n1 = np.linalg.norm(d1, axis=1)
        kappa = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(n1, 1e-12) ** 3
        return p, d1 / n1[:, None], kappa


def _loop_waypoints(sx: float, sy: float) -> np.ndarray:
    a = np.linspace(0, 2 * math.pi, 16, endpoint=False)
    c, s = np.cos(a), np.sin(a)
    return np.stack([sx / 2 * np.sign(c) * np.abs(c) ** 0.5,
                     sy / 2 * np.sign(s) * np.abs(s) ** 0.5], axis=1)


def _lawnmower_waypoints(length: float, width: float, lanes: int) -> np.ndarray:
    sp = width / (lanes - 1)
    r = sp / 2
    pts = []
    for i in range(lanes):
        y = -width / 2 + i * sp
        xs = [-length / 2, -length / 4, 0, length / 4, length / 2]
        if i % 2:
            xs = xs[::-1]
        pts += [(x, y) for x in xs]
        if i < lanes - 1:                         # half-circle turn to the next lane
            sgn = 1 if i % 2 == 0 else -1
            cx = xs[-1]
            for a in np.linspace(-math.pi / 2, math.pi / 2, 5)[1:-1]:
                pts.append((cx + sgn * r * math.cos(a), y + r + r * math.sin(a)))
    return np.array(pts)


def _hold_schedule(spec: TrajectorySpec, rate_hz: float):
    """Functions of time for the rotate-in-place segments: lost(t) (s of standing time lost,
    s = start + v (t - lost)), g(t) (speed factor in [0, 1]) and psi(t) (extra yaw, rad)."""
    segs = [((seg.start) / rate_hz, seg.frames / rate_hz, seg.ramp_frames / rate_hz,
             math.radians(seg.yaw_deg)) for seg in spec.rotate_in_place]

    def schedule(ts: np.ndarray):
        lost = np.zeros_like(ts)
        g = np.ones_like(ts)
        psi = np.zeros_like(ts)
        for t0, dur, r, yaw in segs:
            t1 = t0 + dur
            if r > 0:
                u = ts - (t0 - r)                                    # deceleration ramp
                m = (u > 0) & (ts < t0)
                lost[m] += u[m] / 2 - r / (2 * math.pi) * np.sin(math.pi * u[m] / r)
                g[m] *= (1 + np.cos(math.pi * u[m] / r)) / 2
                lost[ts >= t0] += r / 2
                u = ts - t1                                          # acceleration ramp
                m = (u > 0) & (u < r)
                lost[m] += u[m] / 2 + r / (2 * math.pi) * np.sin(math.pi * u[m] / r)
                g[m] *= (1 - np.cos(math.pi * u[m] / r)) / 2
                lost[u >= r] += r / 2
            hold = (ts >= t0) & (ts <= t1)
            lost[hold] += ts[hold] - t0
            lost[ts > t1] += dur
            g[hold] = 0.0
            x = np.clip((ts - t0) / dur, 0.0, 1.0)
            psi += yaw * x * x * (3 - 2 * x)
        return lost, g, psi
    return schedule


def make_trajectory(spec: TrajectorySpec, n_frames: int, rate_hz: float) -> Trajectory:
    """Poses of `n_frames` frame sets at `rate_hz` along the path of `spec`."""
    spec.validate()
    if n_frames < 1:
        raise ConfigError(f"frames must be >= 1, found {n_frames}")
    if not rate_hz > 0:
        raise ConfigError(f"rate_hz must be positive, found {rate_hz}")
    ts = np.arange(n_frames) / rate_hz
    wob = math.radians(spec.wobble_deg)
    if spec.type == "static":
        position = np.asarray(spec.position, float)
        yaw0 = math.radians(spec.yaw_deg)

        def static_poses(times):
            times = np.asarray(times, float)
            return _rot_z(np.full(len(times), yaw0)), np.tile(position, (len(times), 1))
        R, pos = static_poses(ts)
        return Trajectory(ts, R, pos, pos[:1, :2].copy(), 0.0, static_poses)
    v = spec.speed
    schedule = _hold_schedule(spec, rate_hz) if spec.rotate_in_place else None

    def arc(times):
        if schedule is None:
            return spec.start + v * times, None, None
        lost, g, psi = schedule(times)
        return spec.start + v * (times - lost), g, psi

    s_frames, _, _ = arc(ts)
    s_last = float(s_frames[-1])
    if spec.type == "line":
        length = max(spec.size[0], s_last + 1.0)
        a = math.radians(spec.yaw_deg)
        fwd = np.array([math.cos(a), math.sin(a)])
        p0 = np.asarray(spec.position[:2], float)
        path_xy = p0 + np.linspace(0, length, max(2, int(length / 0.5)))[:, None] * fwd
        total = length

        def along(s):
            return p0 + s[:, None] * fwd, np.tile(fwd, (len(s), 1)), np.zeros(len(s))
    else:
        if spec.type == "loop":
            path = _Path2D(_loop_waypoints(*spec.size), closed=True)
        else:
            path = _Path2D(_lawnmower_waypoints(spec.size[0], spec.size[1], spec.lanes),
                           closed=False)
            if s_last > path.length:
                raise ConfigError(
                    f"trajectory: a {spec.lanes}-lane lawnmower of {spec.size[0]} m lanes is "
                    f"{path.length:.0f} m long, but {n_frames} frames at {v} m/s and "
                    f"{rate_hz} Hz need {s_last:.0f} m; add lanes or lengthen them")
        along = path.at
        path_xy, _, _ = path.at(np.linspace(0, path.length, max(8, int(path.length / 0.5))))
        total = path.length

    def poses(times):
        times = np.asarray(times, float)
        s, g, psi = arc(times)
        xy, tang, kappa = along(s)
        z = (spec.altitude
             + spec.altitude_amplitude * np.sin(2 * math.pi * s / spec.altitude_period))
        yaw = (np.arctan2(tang[:, 1], tang[:, 0])
               + 0.5 * wob * np.sin(2 * math.pi * times / 9.7 + 2.0))
        pitch0 = math.radians(spec.pitch_deg)
        roll0 = -np.arctan(v * v * kappa / 9.81)
        if g is not None:                 # hovering: level, no bank; extra yaw of the hold
            yaw = yaw + psi
            pitch0 = pitch0 * g
            roll0 = -np.arctan((v * g) ** 2 * kappa / 9.81)
        pitch = pitch0 + wob * np.sin(2 * math.pi * times / 7.3 + 0.4)
        roll = roll0 + wob * np.sin(2 * math.pi * times / 5.1 + 1.0)
        R = _rot_z(yaw) @ _rot_y(pitch) @ _rot_x(roll)
        return R, np.column_stack([xy, z])

    R, pos = poses(ts)
    return Trajectory(ts, R, pos, np.asarray(path_xy), float(min(total, s_last - s_frames[0])),
                      poses)
