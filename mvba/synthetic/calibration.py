"""Calibration sequences: a board moved in front of a static rig, with exact corner truth.

Board poses are drawn (deterministically from a seed) so that every camera sees the board in
many views spread over its whole field of view -- including views whose corners lie more than
90 degrees off the optical axis -- and so that cameras of *different* stereo pairs see it at the
same time (views in the overlap of their fields of view), which ties their `cam_from_rig`
together. Views are cycled: one camera after the other, and every `shared_every`-th view a view
seen completely by two cameras of different pairs (or of the same pair when the rig has one pair).

A *calibration room* (`room_boards` non-empty) is the procedure for rigs whose cameras look in
opposite directions: several distinct boards stand still around the rig (facing its centre) and
the rig is turned through them (random yaw over the full circle, tilt and shift per frame). Every
camera then sees a board near the middle of its image in most frames, and cameras that never see
the same board at once are tied through the fixed board layout (which the calibration
estimates). The set is rendered as the equivalent relative motion: the rig stays put and the
whole room (all boards together) moves; board 0 is `target`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mvba.errors import ConfigError
from mvba.geometry import so3_exp
from mvba.rig import Rig


@dataclass
class CalibrationSpec:
    """Board motion of a calibration sequence (part of the `mvba simulate` config)."""
    target: str = "chessboard"           # configs/targets/<name>.yaml or a path to a target file
    margin: int = 1                      # white border around the pattern (squares)
    distance: tuple[float, float] = (0.6, 1.6)   # board centre distance from the camera (m)
    max_tilt_deg: float = 40.0           # board normal vs viewing direction (degrees)
    max_off_axis_deg: float = 95.0       # how far off-axis board centres may go (degrees)
    shared_every: int = 3                # every n-th view is seen fully by two cameras at once
    min_visible_fraction: float = 1.0    # corners that must be visible in the target camera(s)
    #                                      (1.0: the whole board, needed by chessboard detectors)
    # calibration room: the boards besides `target`, each a target description plus its place,
    # {type, inner_corners, square_size, azimuth_deg, elevation_deg, distance} (rig frame at
    # yaw 0: azimuth about the rig's up axis from its x axis, elevation above the horizon,
    # distance of the board centre from the rig centre, metres); `target` is placed by
    # room_target (azimuth_deg, elevation_deg, distance)
    room_boards: list = field(default_factory=list)
    room_target: tuple[float, float, float] = (0.0, -10.0, 1.1)
    room_tilt_deg: float = 20.0          # rig roll and pitch per frame: uniform in +-this
    room_shift: float = 0.15             # rig centre per frame: uniform in +-this (metres)

    def validate(self) -> None:
        lo, hi = self.distance
        if not 0.2 <= lo <= hi:
            raise ConfigError(f"calibration.distance must be [min, max] with 0.2 <= min <= max, "
                              f"found {[lo, hi]}")
        if not 0 <= self.max_tilt_deg < 80:
            raise ConfigError("calibration.max_tilt_deg must be in [0, 80)")
        if not 0 < self.max_off_axis_deg <= 180:
            raise ConfigError("calibration.max_off_axis_deg must be in (0, 180]")
        if self.shared_every < 0:
            raise ConfigError("calibration.shared_every must be >= 0 (0: no shared views)")
        if not 0 < self.min_visible_fraction <= 1:
            raise ConfigError("calibration.min_visible_fraction must be in (0, 1]")
        if self.margin < 0:
            raise ConfigError("calibration.margin must be >= 0")
        for i, b in enumerate(self.room_boards):
            if not isinstance(b, dict) or not {"azimuth_deg", "elevation_deg",
                                               "distance"} <= set(b):
                raise ConfigError(f"calibration.room_boards[{i}] must be a target description "
                                  "with azimuth_deg, elevation_deg and distance")
            if not 0.4 <= float(b["distance"]) <= 10:
                raise ConfigError(f"calibration.room_boards[{i}].distance must be in "
                                  f"[0.4, 10] m, found {b['distance']}")
        if not 0 <= self.room_tilt_deg <= 60 or not 0 <= self.room_shift <= 0.5:
            raise ConfigError("calibration.room_tilt_deg must be in [0, 60] and room_shift in "
                              "[0, 0.5] m")

    @property
    def is_room(self) -> bool:
        return bool(self.room_boards)

    def room_board_targets(self) -> list[dict]:
        """Target descriptions of the boards besides board 0 (placement keys removed)."""
        drop = {"azimuth_deg", "elevation_deg", "distance"}
        return [{k: v for k, v in b.items() if k not in drop} for b in self.room_boards]


def _orthonormal(z: np.ndarray) -> np.ndarray:
    a = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def corner_truth(world, rig: Rig, R_wr: np.ndarray, t_wr: np.ndarray, board_index: int = 0):
    """Exact corner pixels of board `board_index` in every camera for rig pose world_from_rig.

    Returns (pixels (C,K,2), visible (C,K) bool): visible = within the camera's field of view,
    on the image, the board's front side facing the camera and the ray not blocked.
    """
    board = world.boards[board_index]
    Xw = board.corners_world()                           # (K,3)
    normal_front = -board.R[:, 2]                        # pattern faces -z of the board frame
    C = len(rig)
    K = len(Xw)
    pix = np.zeros((C, K, 2))
    vis = np.zeros((C, K), bool)
    sid = world.board_surface_id(board_index)
    for c, rc in enumerate(rig.cameras):
        R_cr = rc.cam_from_rig.rotation_matrix
        t_cr = rc.cam_from_rig.translation
        R_cw = R_cr @ R_wr.T
        t_cw = t_cr - R_cw @ t_wr
        centre = -R_cw.T @ t_cw
        Xc = Xw @ R_cw.T + t_cw
        p, ok = rc.camera.project(Xc)
        ok &= rc.camera.in_image(np.where(np.isfinite(p), p, -1e9))
        facing = (centre - board.t) @ normal_front > 0
        ok &= facing
        if np.any(ok):
            d = Xw[ok] - centre
            dist = np.linalg.norm(d, axis=1)
            t_hit, surf = world.cast_distance(centre, d)
            ok_idx = np.flatnonzero(ok)
            blocked = (surf != sid) | (np.abs(t_hit - dist) > 1e-6 + 1e-6 * dist)
            ok[ok_idx[blocked]] = False
        pix[c] = p
        vis[c] = ok
    return pix, vis


def _cam_centres(rig: Rig, R_wr, t_wr):
    out = []
    for rc in rig.cameras:
        R_cr = rc.cam_from_rig.rotation_matrix
        t_cr = rc.cam_from_rig.translation
        c_rig = -R_cr.T @ t_cr
        axis_rig = R_cr.T @ np.array([0.0, 0.0, 1.0])
        out.append((R_wr @ c_rig + t_wr, R_wr @ axis_rig))
    return out


def board_poses(world, rig: Rig, R_wr: np.ndarray, t_wr: np.ndarray, n_views: int,
                spec: CalibrationSpec, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """world_from_board poses (R (F,3,3), t (F,3)) of `n_views` views and the camera(s) each
    view was aimed at ((F,2) int, -1 = none).

    Rejection sampling (deterministic in `seed`): the board centre is placed in the chosen
    camera's field of view at a random off-axis angle and distance, the board faces the camera
    (tilted by up to `max_tilt_deg`, random in-plane rotation), stays above the ground and clear
    of the rig; the required fraction of corners must be visible in the aimed camera(s).
    """
    spec.validate()
    rng = np.random.default_rng([int(seed), 77])
    centres = _cam_centres(rig, R_wr, t_wr)
    C = len(rig)
    cross = _overlapping_camera_pairs(rig, centres)
    R_out = np.zeros((n_views, 3, 3))
    t_out = np.zeros((n_views, 3))
    aimed = np.full((n_views, 2), -1, np.int64)
    cam_cycle = 0
    cross_cycle = 0
    for v in range(n_views):
        shared = bool(cross) and spec.shared_every > 0 and v % spec.shared_every == \
            spec.shared_every - 1
        if shared:
            targets = cross[cross_cycle % len(cross)]
            cross_cycle += 1
        else:
            targets = (cam_cycle % C,)
            cam_cycle += 1
        placed = _place_board(world, rig, R_wr, t_wr, centres, targets, shared, spec, rng)
        if placed is None:
            raise ConfigError(f"calibration: could not place the board for view {v} (cameras "
                              f"{list(targets)}); widen calibration.distance or lower "
                              "min_visible_fraction")
        R_out[v], t_out[v] = placed
        aimed[v, :len(targets)] = targets
    return R_out, t_out, aimed


def _overlapping_camera_pairs(rig: Rig, centres) -> list[tuple[int, int]]:
    """Camera pairs (a, b) from different stereo pairs whose fields of view overlap."""
    C = len(rig)
    pair_of = {}
    for p, (a, b) in enumerate(rig.stereo_pairs):
        pair_of[a] = pair_of[b] = p
    cross = []
    for a in range(C):
        for b in range(a + 1, C):
            if len(rig.stereo_pairs) > 1 and pair_of.get(a, -a - 1) == pair_of.get(b, -b - 1):
                continue
            ang = math.acos(np.clip(centres[a][1] @ centres[b][1], -1, 1))
            fa = rig.cameras[a].camera.max_ray_angle
            fb = rig.cameras[b].camera.max_ray_angle
            if ang < fa + fb - math.radians(10):
                cross.append((a, b))
    return cross


def _place_board(world, rig: Rig, R_wr, t_wr, centres, targets, shared: bool,
                 spec: CalibrationSpec, rng):
    """Board 0's world_from_board (Rb, tb) seen by the `targets` cameras with the required
    fraction of corners, above the ground and clear of the rig; None after 4000 attempts."""
    board = world.boards[0]
    mid = np.array([board.x0 + board.width / 2, board.y0 + board.height / 2, 0.0])
    outline = np.array([[board.x0, board.y0, 0], [board.x0 + board.width, board.y0, 0],
                        [board.x0, board.y0 + board.height, 0],
                        [board.x0 + board.width, board.y0 + board.height, 0]])
    tilt_max = math.radians(spec.max_tilt_deg)
    lo, hi = spec.distance
    for _attempt in range(4000):
        origin, dirn = _view_direction(rig, centres, targets, shared, spec, rng)
        dist = rng.uniform(lo, hi)
        centre = origin + dist * dirn
        # board z (into the board) points away from the viewer: z ~ dirn, then tilt
        Rb = _orthonormal(dirn)
        Rb = Rb @ _rot_z(rng.uniform(-math.pi, math.pi))
        tilt_axis = rng.normal(size=2)
        tilt_axis = np.r_[tilt_axis / np.linalg.norm(tilt_axis), 0.0]
        Rb = Rb @ so3_exp(tilt_axis * rng.uniform(0, tilt_max))
        tb = centre - Rb @ mid
        corners_w = outline @ Rb.T + tb
        if corners_w[:, 2].min() < 0.05:
            continue
        if np.min(np.linalg.norm(corners_w - t_wr, axis=1)) < 0.35 or \
                np.linalg.norm(centre - t_wr) < 0.45:
            continue
        w = world.with_board_pose(0, Rb, tb)
        _, vis = corner_truth(w, rig, R_wr, t_wr)
        frac = vis[list(targets)].mean(axis=1)
        if np.all(frac >= spec.min_visible_fraction - 1e-9):
            return Rb, tb
    return None


def _view_direction(rig: Rig, centres, targets, shared: bool, spec: CalibrationSpec, rng):
    """(origin, unit direction) in the world towards which the board centre is placed: between
    the two cameras' axes (jittered) for a shared view, else at a random off-axis angle within
    the camera's field of view."""
    if shared:
        a, b = targets
        # a direction between the two axes, jittered
        dirn = centres[a][1] + centres[b][1]
        if np.linalg.norm(dirn) < 1e-6:
            dirn = np.cross(centres[a][1], rng.normal(size=3))
        dirn /= np.linalg.norm(dirn)
        dirn = so3_exp(rng.normal(scale=0.35, size=3)) @ dirn
        return 0.5 * (centres[a][0] + centres[b][0]), dirn
    c = targets[0]
    origin, axis = centres[c]
    fov = min(rig.cameras[c].camera.max_ray_angle, math.radians(spec.max_off_axis_deg))
    # off-axis angle: uniform in solid angle-ish, biased to use the whole FOV
    th = fov * math.sqrt(rng.uniform(0, 1))
    ph = rng.uniform(0, 2 * math.pi)
    basis = _orthonormal(axis)
    dirn = basis @ np.array([math.sin(th) * math.cos(ph),
                             math.sin(th) * math.sin(ph), math.cos(th)])
    return origin, dirn


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def room_layout(world, spec: CalibrationSpec) -> tuple[np.ndarray, np.ndarray]:
    """room_from_board poses (R (B,3,3), t (B,3)) of every board of the room (board 0 first).

    The room frame is the world frame at the rig (z up). Each board faces the rig centre
    (its z axis, into the board, points away from it), upright (board y along -z) and centred
    at (azimuth, elevation, distance).
    """
    places = [spec.room_target] + [(b["azimuth_deg"], b["elevation_deg"], b["distance"])
                                   for b in spec.room_boards]
    Rs, ts = [], []
    for j, (az, el, dist) in enumerate(places):
        b = world.boards[j]
        a, e = math.radians(az), math.radians(el)
        z = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
        x = np.cross(np.array([0.0, 0.0, 1.0]), z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.column_stack([-x, y, z]) if y[2] > 0 else np.column_stack([x, y, z])
        if np.linalg.det(R) < 0:
            R[:, 0] = -R[:, 0]
        mid = np.array([b.x0 + b.width / 2, b.y0 + b.height / 2, 0.0])
        Rs.append(R)
        ts.append(float(dist) * z - R @ mid)
    return np.stack(Rs), np.stack(ts)


def room_poses(world, rig: Rig, R_wr: np.ndarray, t_wr: np.ndarray, n_views: int,
               spec: CalibrationSpec, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """world_from_board poses (R (F,B,3,3), t (F,B,3)) of every board in every frame when the
    rig (world_from_rig = R_wr, t_wr, held fixed) is turned inside the room.

    Frame f turns the rig by yaw f * 360 / F plus a random offset (so that every direction is
    covered evenly), a random roll and pitch in +-room_tilt_deg and shifts it by +-room_shift;
    rendering keeps the rig fixed and applies the inverse motion to the whole room.
    """
    spec.validate()
    rng = np.random.default_rng([int(seed), 78])
    Rr, tr = room_layout(world, spec)                    # room_from_board
    B = len(Rr)
    R_out = np.zeros((n_views, B, 3, 3))
    t_out = np.zeros((n_views, B, 3))
    tilt = math.radians(spec.room_tilt_deg)
    for f in range(n_views):
        yaw = 2 * math.pi * (f + rng.uniform(0, 1)) / n_views
        rp = rng.uniform(-tilt, tilt, size=2)
        R_room_rig = _rot_z(yaw) @ so3_exp(np.array([rp[0], rp[1], 0.0]))   # rig in the room
        t_room_rig = rng.uniform(-spec.room_shift, spec.room_shift, size=3)
        # the room has the world's axes with its origin at the rig centre; in frame f the rig
        # stands in it at room_from_rig = (R_room_rig R_wr, t_room_rig), so
        # world_from_room = world_from_rig * rig_from_room = (R_room_rig^T, t_wr - R^T t)
        M_R = R_room_rig.T
        M_t = t_wr - M_R @ t_room_rig
        R_out[f] = M_R[None] @ Rr
        t_out[f] = tr @ M_R.T + M_t
    return R_out, t_out


def exact_corner_detections(config, noise_px: float = 0.0, seed: int = 0,
                            min_corners: int = 8):
    """The corners a calibration config (`mvba simulate`, kind: calibration) would show, from
    the truth instead of images: exact pixels plus Gaussian noise of `noise_px` (px, per
    coordinate), for judging a calibration design in seconds (docs/calibration.md).

    A chessboard view counts when the whole board is visible (as the chessboard finders need);
    a ChArUco view (corners identified one by one) with its visible corners when at least
    `min_corners` are visible (an upper bound: every visible corner decoded). Returns
    (detections (`mvba.calibration.detect.Detections`, global corner ids), the target (a
    `Target`, or a `BoardSet` for a room), the true rig).
    """
    from mvba.calibration.detect import Detections
    from mvba.calibration.multiboard import BoardSet
    from mvba.calibration.target import target_from_dict
    from mvba.synthetic.stage import build_scene

    rig, traj, world, target = build_scene(config)
    F, C, B = config.frames, len(rig), len(world.boards)
    spec = config.calibration
    if spec.is_room:
        R_wb, t_wb = room_poses(world, rig, traj.R[0], traj.t[0], F, spec, config.seed)
    else:
        R_wb, t_wb, _ = board_poses(world, rig, traj.R[0], traj.t[0], F, spec, config.seed)
        R_wb, t_wb = R_wb[:, None], t_wb[:, None]
    drop = ("margin", "px_per_square")
    targets = [target_from_dict({k: v for k, v in d.items() if k not in drop}, f"board{j}")
               for j, d in enumerate([target] + spec.room_board_targets())]
    tg = BoardSet(tuple(targets)) if B > 1 else targets[0]
    offsets = np.r_[0, np.cumsum([t.num_corners for t in targets])]
    rng = np.random.default_rng(seed)
    parts = []
    found = np.zeros((C, F), bool)
    for f in range(F):
        w = world
        for j in range(B):
            w = w.with_board_pose(j, R_wb[f, j], t_wb[f, j])
        for j in range(B):
            px, vis = corner_truth(w, rig, traj.R[0], traj.t[0], j)
            if targets[j].type in ("charuco", "aprilgrid"):
                seen = vis.sum(axis=1) >= min_corners
            else:
                seen = vis.all(axis=1)
            for c in np.flatnonzero(seen):
                k = np.flatnonzero(vis[c])
                parts.append((np.full(len(k), c), np.full(len(k), f), offsets[j] + k,
                              px[c, k] + rng.normal(scale=noise_px, size=(len(k), 2))))
                found[c, f] = True
    cam, frm, cid, pix = (np.concatenate(a) for a in zip(*parts))
    det = Detections(rig.names, [f"{f:06d}" for f in range(F)],
                     [(r.camera.width, r.camera.height) for r in rig.cameras], cam, frm, cid,
                     pix, np.ones((C, F), bool), found)
    return det, tg, rig
