"""The synthetic world: textured ground, box buildings, far mountains, sky at infinity, boards.

World frame: z up, metres. Surfaces and their public ids (`surface_id` of `World.cast`):

    0  SKY        directions only (points at infinity, Xh = 0), clouds mapped by direction
    1  GROUND     the plane z = 0 (inside the mountain ring)
    2  MOUNTAINS  a ring of radius `mountains.radius` (a few km) around the origin whose top is a
                  smooth random profile h(azimuth); finite points that are nearly at infinity
    3 + i         box i (buildings and small objects), i = 0 .. len(boxes)-1
    3 + B + j     calibration board j (a textured rectangle; its pose may change per frame)

`World.cast(origins, dirs)` is the ground truth of what a ray sees: the homogeneous hit point
`X = N([P; 1])` (spherically normalised, Xh > 0) or `X = [d; 0]` for the sky, and the surface id.
A world is fully described by `World.description()` (plain dict, written to `truth/world.yaml`);
`World.from_description(desc)` rebuilds it bit-identically (textures come from the seed).
"""
from __future__ import annotations

import copy
import json
import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable

import numpy as np

from mvba.errors import ConfigError
from mvba.synthetic import textures as tx

SKY, GROUND, MOUNTAINS, FIRST_OBJECT = 0, 1, 2, 3

# box faces (box frame): 0 +x, 1 -x, 2 +y, 3 -y, 4 top, 5 bottom; board faces: 0 front, 1 back
_BOX_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                        dtype=np.float64)


# ----------------------------------------------------------------------------- config

@dataclass
class WorldSpec:
    """Parameters of the procedural world (part of the `mvba simulate` config)."""
    ground_texel: float = 0.03            # ground texture resolution (m per texel)
    ground_size: int = 2048               # ground texture tile (texels; period = size * texel)
    n_buildings: int = 14                 # buildings placed at random (avoiding the flight path)
    building_area: float = 45.0           # buildings within this distance (m) of the path centre
    building_size: tuple[float, float] = (4.0, 12.0)    # footprint side range (m)
    building_height: tuple[float, float] = (5.0, 20.0)  # height range (m)
    n_objects: int = 12                   # small boxes (containers, kiosks) near the path
    object_size: tuple[float, float] = (0.8, 3.5)       # small-object side range (m)
    object_height: tuple[float, float] = (0.8, 2.8)     # small-object height range (m)
    clearance: float = 4.0                # min horizontal distance (m) buildings <-> path
    object_clearance: float = 2.0         # min horizontal distance (m) small objects <-> path
    facade_texel: float = 0.0125          # facade texture resolution (m per texel)
    facade_size: int = 512                # facade tile (texels): two bays x two storeys
    mountain_radius: float = 4000.0       # distance of the mountain ring (m)
    mountain_height: tuple[float, float] = (250.0, 900.0)  # ridge height range (m)
    mountain_texture_width: int = 4096    # texels around the ring
    sky_size: int = 2048                  # sky texture (texels, azimuthal-equidistant)
    cloud_cover: float = 0.35             # fraction of the sky texture covered by clouds
    sun_azimuth_deg: float = 35.0         # sun direction (shading), degrees from +x towards +y
    sun_elevation_deg: float = 50.0       # sun elevation above the horizon (degrees)
    ambient: float = 0.55                 # shading = ambient + (1 - ambient) * max(0, n . sun)

    def validate(self) -> None:
        for name in ("ground_texel", "building_area", "facade_texel", "mountain_radius",
                     "clearance", "object_clearance"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"world.{name} must be positive, found {getattr(self, name)}")
        for name in ("ground_size", "facade_size", "sky_size", "mountain_texture_width"):
            v = getattr(self, name)
            if v < 64 or v & (v - 1):
                raise ConfigError(f"world.{name} must be a power of two >= 64, found {v}")
        for name in ("n_buildings", "n_objects"):
            if getattr(self, name) < 0:
                raise ConfigError(f"world.{name} must be >= 0, found {getattr(self, name)}")
        for name in ("building_size", "building_height", "object_size", "object_height",
                     "mountain_height"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ConfigError(f"world.{name} must be [min, max] with 0 < min <= max, "
                                  f"found {[lo, hi]}")
        if not 0 <= self.cloud_cover <= 1:
            raise ConfigError(f"world.cloud_cover must be in [0, 1], found {self.cloud_cover}")
        if not 0 <= self.ambient <= 1:
            raise ConfigError(f"world.ambient must be in [0, 1], found {self.ambient}")


# ----------------------------------------------------------------------------- objects

@dataclass
class Box:
    """A box standing on the ground: footprint centre, half sizes, yaw, height (m)."""
    center: tuple[float, float]
    half_size: tuple[float, float]
    yaw_deg: float
    height: float
    kind: str = "building"          # building | object
    texture: int = 0                # facade variant (buildings) / ignored (objects)
    u_offset: float = 0.0           # texture shift along the walls (m), varies the look

    def to_dict(self) -> dict:
        return {"center": [float(v) for v in self.center],
                "half_size": [float(v) for v in self.half_size],
                "yaw_deg": float(self.yaw_deg), "height": float(self.height),
                "kind": self.kind, "texture": int(self.texture),
                "u_offset": float(self.u_offset)}


@dataclass
class Board:
    """A planar calibration target (textured rectangle) with its pose.

    Board frame = the frame of OpenCV's object points of the target (x right, y down along the
    printed pattern, z into the board); the pattern is seen from the z < 0 side. The textured
    rectangle spans [x0, x0 + width] x [y0, y0 + height] in the board frame.
    """
    spec: dict                          # target description (configs/targets/*.yaml) + margin
    x0: float
    y0: float
    width: float
    height: float
    texel: float                        # metres per texel of the pattern texture
    image: np.ndarray = field(repr=False)   # uint8 pattern texture (row 0 at y0)
    corners: np.ndarray = field(repr=False)  # (K,3) corner object points in the board frame
    corner_ids: np.ndarray = field(repr=False)  # (K,) ids (chessboard: 0..K-1, ChArUco ids)
    R: np.ndarray = field(default_factory=lambda: np.eye(3))     # world_from_board rotation
    t: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -100.0]))  # translation

    def with_pose(self, R: np.ndarray, t: np.ndarray) -> "Board":
        b = copy.copy(self)
        b.R = np.asarray(R, dtype=np.float64)
        b.t = np.asarray(t, dtype=np.float64)
        return b

    def corners_world(self) -> np.ndarray:
        return self.corners @ self.R.T + self.t


# ----------------------------------------------------------------------------- world

class World:
    """A static scene plus optional boards; cast rays with `cast`, render with
    `mvba.synthetic.render`.

    Build with `build_world(spec, seed, ...)`, `World.from_description(desc)` or
    `mvba.synthetic.load_world(seq_dir)`.
    """

    def __init__(self, desc: dict):
        self._desc = copy.deepcopy(desc)
        spec = desc["spec"]
        self.seed = int(desc["seed"])
        self.spec = spec
        self.boxes = [Box(center=tuple(b["center"]), half_size=tuple(b["half_size"]),
                          yaw_deg=b["yaw_deg"], height=b["height"], kind=b["kind"],
                          texture=b["texture"], u_offset=b["u_offset"]) for b in desc["boxes"]]
        from mvba.synthetic.boards import make_board
        self.boards = [make_board(b) for b in desc.get("boards", [])]
        az = math.radians(spec["sun_azimuth_deg"])
        el = math.radians(spec["sun_elevation_deg"])
        self.sun = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az),
                             math.sin(el)])
        self.ambient = float(spec["ambient"])
        res = _textures(self.seed, json.dumps(spec, sort_keys=True),
                        json.dumps([b.spec for b in self.boards], sort_keys=True))
        self.atlas = res["atlas"]
        self.tex = res["tex"]
        self.mountain_profile = res["mountain_profile"]       # (M,) ridge heights (m)
        self.mountain_texel = res["mountain_texel"]
        self.mountain_rows = res["mountain_rows"]
        self.sky_theta_max = res["sky_theta_max"]
        self._pack_boxes()

    # -------------------------------------------------------------- description
    def description(self) -> dict:
        """Plain-data description (seed, spec, explicit boxes, board specs) for world.yaml."""
        return copy.deepcopy(self._desc)

    @classmethod
    def from_description(cls, desc: dict) -> "World":
        for key in ("seed", "spec", "boxes"):
            if key not in desc:
                raise ConfigError(f"world description lacks '{key}'")
        return cls(desc)

    @property
    def n_boxes(self) -> int:
        return len(self.boxes)

    def board_surface_id(self, j: int = 0) -> int:
        return FIRST_OBJECT + len(self.boxes) + j

    def with_board_pose(self, j: int, R: np.ndarray, t: np.ndarray) -> "World":
        """A shallow copy with board j at pose world_from_board = (R, t) (textures shared)."""
        w = copy.copy(self)
        w.boards = list(self.boards)
        w.boards[j] = self.boards[j].with_pose(R, t)
        return w

    def surface_names(self) -> dict[int, str]:
        names = {SKY: "sky", GROUND: "ground", MOUNTAINS: "mountains"}
        for i, b in enumerate(self.boxes):
            names[FIRST_OBJECT + i] = f"{b.kind}{i}"
        for j in range(len(self.boards)):
            names[self.board_surface_id(j)] = f"board{j}"
        return names

    def _pack_boxes(self) -> None:
        n = len(self.boxes)
        self.box_c = np.array([[b.center[0], b.center[1]] for b in self.boxes]).reshape(n, 2)
        self.box_h = np.array([b.half_size for b in self.boxes]).reshape(n, 2)
        yaw = np.radians([b.yaw_deg for b in self.boxes]).reshape(n)
        self.box_cos = np.cos(yaw)
        self.box_sin = np.sin(yaw)
        self.box_z = np.array([b.height for b in self.boxes]).reshape(n)
        self.box_uoff = np.array([b.u_offset for b in self.boxes]).reshape(n)
        wall = [self.tex["crate"] if b.kind == "object" else self.tex["facade"][b.texture]
                for b in self.boxes]
        roof = [self.tex["crate"] if b.kind == "object" else self.tex["roof"] for b in self.boxes]
        self.box_wall_tex = np.array(wall, np.int32).reshape(n)
        self.box_roof_tex = np.array(roof, np.int32).reshape(n)
        self.box_texel = np.array([self.spec["facade_texel"] if b.kind == "building"
                                   else self.spec["facade_texel"] * 2 for b in self.boxes])
        # bounding spheres (centre, radius) for culling
        self.box_sphere_c = np.column_stack([self.box_c, self.box_z / 2]).reshape(n, 3)
        self.box_sphere_r = np.sqrt((self.box_h ** 2).sum(axis=1) + (self.box_z / 2) ** 2)

    def board_spheres(self) -> tuple[np.ndarray, np.ndarray]:
        cs, rs = [], []
        for b in self.boards:
            mid = np.array([b.x0 + b.width / 2, b.y0 + b.height / 2, 0.0])
            cs.append(b.R @ mid + b.t)
            rs.append(0.5 * math.hypot(b.width, b.height))
        return np.array(cs).reshape(-1, 3), np.array(rs)

    # -------------------------------------------------------------- ray casting
    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth of rays: `(X (N,4) homogeneous hit points, surface_id (N,) int)`.

        `origins` (N,3) or (3,), `dirs` (N,3) any non-zero norm, world frame. X is spherically
        normalised with Xh >= 0; rays that hit nothing (sky) give X = [d/|d|; 0].
        """
        o = np.asarray(origins, dtype=np.float64)
        d = np.asarray(dirs, dtype=np.float64)
        if d.ndim != 2 or d.shape[1] != 3 or o.shape[-1] != 3:
            raise ValueError(f"origins (N,3) and dirs (N,3) expected, got {o.shape}, {d.shape}")
        o = np.broadcast_to(o, d.shape)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        hit = self.trace(o, d)
        return hit_to_homogeneous(o, d, hit.t, hit.surface), hit.surface

    def cast_distance(self, origins: np.ndarray, dirs: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
        """(distance along the unit ray (inf for the sky), surface id)."""
        o = np.broadcast_to(np.asarray(origins, dtype=np.float64), np.shape(dirs))
        d = np.asarray(dirs, dtype=np.float64)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        hit = self.trace(o, d)
        return hit.t, hit.surface

    def trace(self, o: np.ndarray, d: np.ndarray,
              candidates: Callable[[np.ndarray, np.ndarray], list] | None = None) -> "Hit":
        """Nearest intersection of unit rays d (N,3) from o (N,3) or (3,) (float32 or 64).

        `candidates(centres (K,3), radii (K,))` may return, per bounding sphere, the ray indices
        that can hit it (the renderer passes a tile-cone culling); default: a per-ray test.
        """
        n = d.shape[0]
        dt = d.dtype
        single = o.ndim == 1
        t_best = np.full(n, np.inf, dt)
        surf = np.zeros(n, np.int32)
        face = np.zeros(n, np.int8)
        if n == 0:
            return Hit(t_best, surf, face)
        eps = dt.type(1e-6)
        ox, oy, oz = (o[0], o[1], o[2]) if single else (o[:, 0], o[:, 1], o[:, 2])
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        # ground z = 0 (rays going down)
        with np.errstate(divide="ignore", invalid="ignore"):
            tg = -oz / dz
        g = (dz < 0) & (tg > eps)
        t_best[g] = tg[g]
        surf[g] = GROUND
        # mountain ring (a cylinder of radius R with a ridge profile)
        R = dt.type(self.spec["mountain_radius"])
        hmax = float(self.mountain_profile.max())
        if single:
            r_o = math.hypot(float(ox), float(oy))
            # rays that can reach the ring between z = 0 and the highest ridge (rays that hit
            # the ground inside the ring never reach it)
            hxy = np.hypot(dx, dy)
            hi_slope = (hmax - float(oz)) / max(float(R) - r_o, 1.0)
            lo_slope = -max(float(oz), 0.0) / max(float(R) - r_o, 1.0)
            m_idx = np.flatnonzero((dz <= hi_slope * hxy + 1e-3) & (dz >= lo_slope * hxy - 1e-3))
        else:
            m_idx = np.arange(n)
        if m_idx.size:
            mdx, mdy, mdz = dx[m_idx], dy[m_idx], dz[m_idx]
            mox, moy, moz = (ox, oy, oz) if single else (ox[m_idx], oy[m_idx], oz[m_idx])
            a = mdx * mdx + mdy * mdy
            b = mox * mdx + moy * mdy
            c = mox * mox + moy * moy - R * R
            with np.errstate(divide="ignore", invalid="ignore"):
                tm = (-b + np.sqrt(np.maximum(b * b - a * c, 0))) / a
            zm = moz + tm * mdz
            xm = mox + tm * mdx
            ym = moy + tm * mdy
            prof = self._mountain_height(xm, ym)
            ok = (a > 1e-12) & (zm >= 0) & (zm <= prof) & (tm < t_best[m_idx]) & (tm > eps)
            sel = m_idx[ok]
            t_best[sel] = tm[ok]
            surf[sel] = MOUNTAINS
        # boxes
        if self.boxes:
            cands = (candidates(self.box_sphere_c, self.box_sphere_r) if candidates
                     else _sphere_candidates(o, d, self.box_sphere_c, self.box_sphere_r))
            for i, idx in enumerate(cands):
                if idx.size == 0:
                    continue
                self._hit_box(i, o, d, idx, t_best, surf, face, eps)
        # boards
        if self.boards:
            bc, br = self.board_spheres()
            cands = (candidates(bc, br) if candidates else _sphere_candidates(o, d, bc, br))
            for j, idx in enumerate(cands):
                if idx.size == 0:
                    continue
                self._hit_board(j, o, d, idx, t_best, surf, face, eps)
        return Hit(t_best, surf, face)

    def _mountain_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        m = self.mountain_profile.shape[0]
        phi = np.arctan2(np.nan_to_num(y), np.nan_to_num(x))
        s = np.mod(phi * (m / (2 * math.pi)), m)
        i0 = np.floor(s).astype(np.int64)
        f = (s - i0).astype(x.dtype)
        i0 %= m
        prof = self.mountain_profile.astype(x.dtype)
        return prof[i0] * (1 - f) + prof[(i0 + 1) % m] * f

    def _hit_box(self, i, o, d, idx, t_best, surf, face, eps) -> None:
        dt = d.dtype
        c, s = dt.type(self.box_cos[i]), dt.type(self.box_sin[i])
        cx, cy = dt.type(self.box_c[i, 0]), dt.type(self.box_c[i, 1])
        hx, hy = dt.type(self.box_h[i, 0]), dt.type(self.box_h[i, 1])
        hz = dt.type(self.box_z[i])
        if o.ndim == 1:
            px, py, pz = o[0] - cx, o[1] - cy, o[2]
        else:
            px, py, pz = o[idx, 0] - cx, o[idx, 1] - cy, o[idx, 2]
        qx = c * px + s * py
        qy = -s * px + c * py
        ddx, ddy, ddz = d[idx, 0], d[idx, 1], d[idx, 2]
        ex = c * ddx + s * ddy
        ey = -s * ddx + c * ddy
        with np.errstate(divide="ignore", invalid="ignore"):
            ix, iy, iz = 1 / ex, 1 / ey, 1 / ddz
            ax = (-hx - qx) * ix
            bx = (hx - qx) * ix
            ay = (-hy - qy) * iy
            by = (hy - qy) * iy
            az = (0 - pz) * iz
            bz = (hz - pz) * iz
        nx, fx = np.minimum(ax, bx), np.maximum(ax, bx)
        ny, fy = np.minimum(ay, by), np.maximum(ay, by)
        nz, fz = np.minimum(az, bz), np.maximum(az, bz)
        tnear = np.maximum(np.maximum(nx, ny), nz)
        tfar = np.minimum(np.minimum(fx, fy), fz)
        ok = (tnear <= tfar) & (tnear > eps) & (tnear < t_best[idx])
        if not np.any(ok):
            return
        sel = idx[ok]
        tn = tnear[ok]
        nx, ny, nz = nx[ok], ny[ok], nz[ok]
        f = np.where((nx >= ny) & (nx >= nz), np.where(ex[ok] < 0, 0, 1),
                     np.where(ny >= nz, np.where(ey[ok] < 0, 2, 3),
                              np.where(ddz[ok] < 0, 4, 5))).astype(np.int8)
        t_best[sel] = tn
        surf[sel] = FIRST_OBJECT + i
        face[sel] = f

    def _hit_board(self, j, o, d, idx, t_best, surf, face, eps) -> None:
        b = self.boards[j]
        dt = d.dtype
        R = b.R.astype(dt)
        n = R[:, 2]
        p0 = b.t.astype(dt)
        oo = o if o.ndim == 1 else o[idx]
        dd = d[idx]
        den = _dot(dd, n)
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = (_dot(p0 - oo, n) if oo.ndim == 2 else (p0 - oo) @ n) / den
        P = oo + tt[:, None] * dd - p0
        u = _dot(P, R[:, 0])
        v = _dot(P, R[:, 1])
        ok = ((np.abs(den) > 1e-9) & (tt > eps) & (tt < t_best[idx]) & (u >= b.x0)
              & (u <= b.x0 + b.width) & (v >= b.y0) & (v <= b.y0 + b.height))
        sel = idx[ok]
        t_best[sel] = tt[ok]
        surf[sel] = self.board_surface_id(j)
        face[sel] = np.where(den[ok] > 0, 0, 1).astype(np.int8)

    # -------------------------------------------------------------- appearance
    def shade(self, o: np.ndarray, d: np.ndarray, hit: "Hit", pixel_angle: np.ndarray,
              anisotropy: float = 0.5) -> np.ndarray:
        """Grey values (float32, 0..255) of the hit surfaces, footprint-filtered.

        `pixel_angle` (N,) is the angular size of the pixel (rad); the texture footprint is
        distance * pixel_angle / |cos(incidence)|^anisotropy (0 = isotropic, 1 = the long axis).
        """
        tx = _Texels(o, d, hit, pixel_angle, anisotropy)
        surf = hit.surface
        for idx, shade_kind in ((np.flatnonzero(surf == SKY), self._shade_sky),
                                (np.flatnonzero(surf == GROUND), self._shade_ground),
                                (np.flatnonzero(surf == MOUNTAINS), self._shade_mountains),
                                (np.flatnonzero((surf >= FIRST_OBJECT)
                                                & (surf < FIRST_OBJECT + len(self.boxes))),
                                 self._shade_boxes)):
            if idx.size:
                shade_kind(tx, idx)
        for j in range(len(self.boards)):
            idx = np.flatnonzero(surf == self.board_surface_id(j))
            if idx.size:
                self._shade_board(tx, idx, j)
        vals = self.atlas.sample(tx.tex, tx.u, tx.v, tx.lod)
        return vals * tx.shade

    def _shade_sky(self, tx: "_Texels", idx: np.ndarray) -> None:
        f32 = np.float32
        dd = tx.d[idx].astype(f32)
        th = np.arccos(np.clip(dd[:, 2], -1, 1))
        rxy = np.maximum(np.hypot(dd[:, 0], dd[:, 1]), f32(1e-9))
        w, _ = self.atlas.size(self.tex["sky"])
        k = f32(w / 2) / f32(self.sky_theta_max)
        s = k * th / rxy
        tx.tex[idx] = self.tex["sky"]
        tx.u[idx] = f32(w / 2) + s * dd[:, 0]
        tx.v[idx] = f32(w / 2) + s * dd[:, 1]
        tx.lod[idx] = np.log2(np.maximum(tx.pixel_angle[idx] * k, f32(1e-6)))

    def _shade_ground(self, tx: "_Texels", idx: np.ndarray) -> None:
        f32 = np.float32
        amb = f32(self.ambient)
        P = tx.points(idx)
        texel = self.spec["ground_texel"]
        tx.tex[idx] = self.tex["ground"]
        tx.u[idx] = P[:, 0] / f32(texel)
        tx.v[idx] = -P[:, 1] / f32(texel)
        tx.lod[idx] = tx.footprint(idx, tx.d[idx, 2].astype(f32), texel)
        macro = (f32(1) + f32(0.10) * np.sin(P[:, 0] * f32(0.173) + f32(0.5))
                 * np.sin(P[:, 1] * f32(0.131) + f32(1.3))
                 + f32(0.06) * np.sin((P[:, 0] + P[:, 1]) * f32(0.061)))
        sun = self.sun.astype(f32)
        tx.shade[idx] = (amb + (1 - amb) * max(float(sun[2]), 0.0)) * macro

    def _shade_mountains(self, tx: "_Texels", idx: np.ndarray) -> None:
        f32 = np.float32
        d = tx.d
        P = tx.points(idx)
        w, h = self.atlas.size(self.tex["mountain"])
        phi = np.arctan2(P[:, 1], P[:, 0])
        tx.tex[idx] = self.tex["mountain"]
        tx.u[idx] = np.mod(phi * f32(w / (2 * math.pi)), f32(w))
        tx.v[idx] = f32(self.mountain_rows) - P[:, 2] / f32(self.mountain_texel)
        cosang = (P[:, 0] * d[idx, 0] + P[:, 1] * d[idx, 1]) / np.hypot(P[:, 0], P[:, 1])
        tx.lod[idx] = tx.footprint(idx, cosang.astype(f32), self.mountain_texel)
        tx.shade[idx] = 1.0

    def _shade_boxes(self, tx: "_Texels", idx: np.ndarray) -> None:
        f32 = np.float32
        amb = f32(self.ambient)
        surf = tx.hit.surface
        bi = surf[idx] - FIRST_OBJECT
        fc = tx.hit.face[idx].astype(np.int64)
        P = tx.points(idx)
        c = self.box_cos[bi].astype(f32)
        s = self.box_sin[bi].astype(f32)
        px = P[:, 0] - self.box_c[bi, 0].astype(f32)
        py = P[:, 1] - self.box_c[bi, 1].astype(f32)
        qx = c * px + s * py
        qy = -s * px + c * py
        texel = self.box_texel[bi].astype(f32)
        uoff = self.box_uoff[bi].astype(f32)
        hx = self.box_h[bi, 0].astype(f32)
        hy = self.box_h[bi, 1].astype(f32)
        # walls: u runs around the box, v = -z
        uu = np.select([fc == 0, fc == 2, fc == 1, fc == 3],
                       [qy, hx - qx + 2 * hy, hy - qy + 2 * hy + 2 * hx,
                        qx + 4 * hy + 2 * hx], qx)
        wall = fc < 4
        tx.u[idx] = np.where(wall, uu + uoff, qx) / texel
        tx.v[idx] = np.where(wall, -P[:, 2], qy) / texel
        tx.tex[idx] = np.where(wall, self.box_wall_tex[bi], self.box_roof_tex[bi])
        nl = _BOX_NORMALS[fc].astype(f32)
        nw = np.stack([c * nl[:, 0] - s * nl[:, 1], s * nl[:, 0] + c * nl[:, 1], nl[:, 2]],
                      axis=1)
        cosang = (nw * tx.d[idx].astype(f32)).sum(axis=1)
        tx.lod[idx] = np.log2(np.maximum(
            tx.hit.t[idx].astype(f32) * tx.pixel_angle[idx]
            / np.maximum(np.abs(cosang), f32(0.03)) ** f32(tx.anisotropy) / texel, f32(1e-6)))
        sun = self.sun.astype(f32)
        tx.shade[idx] = amb + (1 - amb) * np.maximum(_dot(nw, sun), 0)

    def _shade_board(self, tx: "_Texels", idx: np.ndarray, j: int) -> None:
        f32 = np.float32
        b = self.boards[j]
        P = tx.points(idx) - b.t.astype(f32)
        R = b.R.astype(f32)
        bu = _dot(P, R[:, 0])
        bv = _dot(P, R[:, 1])
        front = tx.hit.face[idx] == 0
        tx.tex[idx] = np.where(front, self.tex["board"][j], self.tex["board_back"])
        tx.u[idx] = (bu - f32(b.x0)) / f32(b.texel)
        tx.v[idx] = (bv - f32(b.y0)) / f32(b.texel)
        cosang = _dot(tx.d[idx].astype(f32), R[:, 2])
        tx.lod[idx] = tx.footprint(idx, cosang, b.texel)
        nrm = np.where(front[:, None], -R[:, 2], R[:, 2])
        sun = self.sun.astype(f32)
        tx.shade[idx] = f32(0.8) + f32(0.2) * np.maximum(_dot(nrm, sun), 0)


class _Texels:
    """Per ray of `World.shade`: the texture, its coordinates (u, v), the level of detail and
    the shading factor, filled surface kind by surface kind."""

    def __init__(self, o: np.ndarray, d: np.ndarray, hit: "Hit", pixel_angle: np.ndarray,
                 anisotropy: float):
        n = d.shape[0]
        f32 = np.float32
        self.o, self.d, self.hit, self.pixel_angle = o, d, hit, pixel_angle
        self.anisotropy = anisotropy
        self.single = o.ndim == 1
        self.tex = np.zeros(n, np.int32)
        self.u = np.zeros(n, f32)
        self.v = np.zeros(n, f32)
        self.lod = np.zeros(n, f32)
        self.shade = np.ones(n, f32)

    def points(self, idx: np.ndarray) -> np.ndarray:
        """World hit points (n, 3) float32 of rays idx."""
        oo = self.o if self.single else self.o[idx]
        return (oo + self.hit.t[idx, None] * self.d[idx]).astype(np.float32)

    def footprint(self, idx: np.ndarray, cosang: np.ndarray, texel) -> np.ndarray:
        """log2 of the texture footprint of rays idx in texels."""
        f32 = np.float32
        cosang = np.maximum(np.abs(cosang), f32(0.03)) ** f32(self.anisotropy)
        fp = self.hit.t[idx].astype(f32) * self.pixel_angle[idx] / cosang
        return np.log2(np.maximum(fp / f32(texel), f32(1e-6)))


@dataclass
class Hit:
    """Nearest hits: distance t along the unit ray (inf: sky), public surface id, face code."""
    t: np.ndarray
    surface: np.ndarray
    face: np.ndarray

    def face_code(self) -> np.ndarray:
        """A per-ray id that differs between any two distinct planar faces (for edge AA)."""
        return self.surface.astype(np.int32) * 8 + self.face


def hit_to_homogeneous(o: np.ndarray, d: np.ndarray, t: np.ndarray,
                       surface: np.ndarray) -> np.ndarray:
    """Homogeneous, spherically normalised points (Xh >= 0) of hits; sky -> [d; 0]."""
    n = d.shape[0]
    X = np.empty((n, 4), np.float64)
    sky = surface == SKY
    fin = ~sky
    P = np.broadcast_to(o, d.shape)[fin] + t[fin, None] * d[fin]
    X[fin, :3] = P
    X[fin, 3] = 1.0
    X[sky, :3] = d[sky]
    X[sky, 3] = 0.0
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    return X


def _dot(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Row-wise A (N,3) . v (3,) without BLAS (BLAS threads contend with OpenCV's here)."""
    v = np.asarray(v, dtype=A.dtype)
    return A[:, 0] * v[0] + A[:, 1] * v[1] + A[:, 2] * v[2]


def rotate_rows(A: np.ndarray, M: np.ndarray) -> np.ndarray:
    """A (N,3) @ M (3,3) without BLAS."""
    M = np.asarray(M, dtype=A.dtype)
    return np.einsum("ij,jk->ik", A, M)


def _sphere_candidates(o, d, centres, radii) -> list[np.ndarray]:
    """Per sphere, indices of rays whose line passes within its radius (in front of o)."""
    out = []
    for c, r in zip(centres, radii):
        w = c - o
        proj = (w * d).sum(axis=-1) if o.ndim == 2 else _dot(d, w)
        ww = (w * w).sum(axis=-1)
        dist2 = ww - proj * proj
        near = dist2 <= (r * 1.001 + 1e-6) ** 2
        out.append(np.flatnonzero(near & ((proj > -r) | (ww <= r * r))))
    return out


# ----------------------------------------------------------------------------- generation

@lru_cache(maxsize=4)
def _textures(seed: int, spec_json: str, boards_json: str) -> dict:
    """Generate (and cache per process) all textures of a world; deterministic in the seed."""
    spec = json.loads(spec_json)
    boards = json.loads(boards_json)

    def rng(k: int) -> np.random.Generator:
        return np.random.default_rng([int(seed), 1000 + k])

    atlas = tx.MipAtlas()
    tex: dict = {}
    tex["ground"] = atlas.add(tx.ground_texture(rng(1), spec["ground_size"],
                                                spec["ground_texel"]))
    fsz, ftx = spec["facade_size"], spec["facade_texel"]
    tex["facade"] = [atlas.add(tx.facade_texture(rng(10 + k), fsz, ftx, k)) for k in range(4)]
    tex["roof"] = atlas.add(tx.roof_texture(rng(20), fsz, ftx))
    tex["crate"] = atlas.add(tx.crate_texture(rng(21), fsz // 2, ftx * 2))
    # mountains: ridge profile from random harmonics, square texels
    r = rng(30)
    w = spec["mountain_texture_width"]
    texel = 2 * math.pi * spec["mountain_radius"] / w
    phi = np.arange(w) * (2 * math.pi / w)
    prof = np.zeros(w)
    for k in range(1, 40):
        prof += r.normal() / k ** 1.3 * np.cos(k * phi + r.uniform(0, 2 * math.pi))
    prof = (prof - prof.min()) / (prof.max() - prof.min())
    lo, hi = spec["mountain_height"]
    prof = lo + (hi - lo) * prof
    rows = int(math.ceil(hi / texel / 32.0 + 1) * 32)
    ridge_rows = rows - prof / texel
    tex["mountain"] = atlas.add(tx.mountain_texture(r, w, rows, ridge_rows),
                                wrap_u=True, wrap_v=False)
    theta_max = math.radians(100.0)
    tex["sky"] = atlas.add(tx.sky_texture(rng(40), spec["sky_size"], theta_max,
                                          spec["cloud_cover"]), wrap_u=False, wrap_v=False)
    tex["board_back"] = atlas.add(tx.plain_texture(rng(50), 256, 110.0))
    from mvba.synthetic.boards import make_board
    tex["board"] = [atlas.add(make_board(b).image, wrap_u=False, wrap_v=False) for b in boards]
    atlas.build()
    return {"atlas": atlas, "tex": tex, "mountain_profile": prof, "mountain_texel": texel,
            "mountain_rows": rows, "sky_theta_max": theta_max}


def distance_path_to_box(path_xy: np.ndarray, c, half, yaw) -> float:
    cs, sn = math.cos(yaw), math.sin(yaw)
    p = path_xy - np.asarray(c)
    qx = cs * p[:, 0] + sn * p[:, 1]
    qy = -sn * p[:, 0] + cs * p[:, 1]
    dx = np.maximum(np.abs(qx) - half[0], 0)
    dy = np.maximum(np.abs(qy) - half[1], 0)
    return float(np.min(np.hypot(dx, dy))) if len(p) else math.inf


def generate_boxes(spec: WorldSpec, seed: int, path_xy: np.ndarray | None) -> list[Box]:
    """Random buildings and small objects that keep `clearance` from the path (xy samples)."""
    rng = np.random.default_rng([int(seed), 2])
    path_xy = np.zeros((1, 2)) if path_xy is None or len(path_xy) == 0 else np.asarray(path_xy)
    centre = path_xy.mean(axis=0)
    extent = float(np.max(np.linalg.norm(path_xy - centre, axis=1)))
    radius = extent + spec.building_area
    boxes: list[Box] = []
    circles: list[tuple[np.ndarray, float]] = []

    def place(n, size, height, clearance, kind, max_dist):
        placed = 0
        for _ in range(400 * max(n, 1)):
            if placed >= n:
                break
            # sample near the path: pick a path point and an offset
            p = path_xy[rng.integers(len(path_xy))]
            ang = rng.uniform(0, 2 * math.pi)
            dist = rng.uniform(0, max_dist)
            c = p + dist * np.array([math.cos(ang), math.sin(ang)])
            if np.linalg.norm(c - centre) > radius:
                continue
            half = rng.uniform(size[0], size[1], 2) / 2
            yaw = float(rng.choice([0.0, 90.0]) + rng.normal(0, 12.0))
            if distance_path_to_box(path_xy, c, half, math.radians(yaw)) < clearance:
                continue
            rc = float(np.hypot(*half))
            if any(np.linalg.norm(c - cc) < rc + rr + 1.0 for cc, rr in circles):
                continue
            h = float(rng.uniform(height[0], height[1]))
            boxes.append(Box(center=(float(c[0]), float(c[1])),
                             half_size=(float(half[0]), float(half[1])), yaw_deg=yaw, height=h,
                             kind=kind, texture=int(rng.integers(4)),
                             u_offset=float(rng.uniform(0, 10))))
            circles.append((c, rc))
            placed += 1

    place(spec.n_buildings, spec.building_size, spec.building_height, spec.clearance,
          "building", spec.clearance + 18.0)
    place(spec.n_objects, spec.object_size, spec.object_height, spec.object_clearance,
          "object", spec.object_clearance + 8.0)
    return boxes


def build_world(spec: WorldSpec, seed: int, path_xy: np.ndarray | None = None,
                boards: list[dict] | None = None) -> World:
    """A procedural world from `spec` and `seed`, with buildings kept clear of `path_xy`."""
    from mvba.config import to_dict
    spec.validate()
    boxes = generate_boxes(spec, seed, path_xy)
    desc = {"seed": int(seed), "spec": to_dict(spec), "boxes": [b.to_dict() for b in boxes],
            "boards": [dict(b) for b in (boards or [])]}
    return World(desc)
