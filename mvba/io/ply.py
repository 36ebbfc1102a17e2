"""PLY point clouds of a sparse map (written with numpy, read with open3d).

Finite points are written at their position; points at infinity cannot be drawn where they are,
so they are placed on a sphere of radius `far_radius` around the centre of the registered rig
positions, in their direction (with `far_distance` given, finite points farther than that from
the centre go on the sphere too)
(default: twice the 98th-percentile distance of the finite points from that centre, at least
10 m, so the sphere frames the map in a viewer; the radius used is returned and reported).
Every vertex carries ``red green blue`` (uchar; far points light blue, finite points grey by
height, or their images' colour when `write_ply` is given the sequence) and a ``far`` flag
(uchar, 1 on the sphere), so a viewer can hide or colour them.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from mvba.errors import InputError

__all__ = ["point_cloud_arrays", "encode_ply", "write_ply", "read_ply", "auto_far_radius",
           "FAR_COLOUR"]

FAR_COLOUR = (110, 170, 255)


def auto_far_radius(model) -> float:
    """Twice the 98th-percentile distance of finite points from the rig centroid (>= 10 m)."""
    X = np.asarray(model.points, float)
    reg = model.registered
    centre = model.world_from_rig_positions()[reg].mean(axis=0) if np.any(reg) else np.zeros(3)
    fin = np.all(np.isfinite(X), axis=1) & ~model.at_infinity()
    if not np.any(fin):
        return 10.0
    d = np.linalg.norm(X[fin, :3] / X[fin, 3:4] - centre, axis=1)
    return float(max(10.0, 2.0 * np.percentile(d, 98)))


def point_cloud_arrays(model, far_radius: float | None = None,
                       far_distance: float | None = None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(positions (N,3), colours (N,3) uint8, far flags (N,) uint8, rows (N,) into model.points)
    of every point with finite coordinates; far points on the sphere (see the module doc)."""
    if far_radius is None:
        far_radius = auto_far_radius(model)
    X = np.asarray(model.points, float)
    ok = np.all(np.isfinite(X), axis=1) & (np.linalg.norm(X, axis=1) > 0)
    rows = np.flatnonzero(ok)
    X = X[rows]
    reg = model.registered
    centre = model.world_from_rig_positions()[reg].mean(axis=0) if np.any(reg) else np.zeros(3)
    inf = model.at_infinity()[rows]
    with np.errstate(divide="ignore", invalid="ignore"):
        Y = X[:, :3] / X[:, 3:4]
    rel = np.where(inf[:, None], X[:, :3], Y - centre)
    dist = np.linalg.norm(rel, axis=1)
    far = inf | (dist > far_distance) if far_distance is not None else inf.copy()
    unit = rel / np.where(dist > 0, dist, 1.0)[:, None]
    pos = np.where(far[:, None], centre + far_radius * unit, Y)
    col = np.empty((len(pos), 3), np.uint8)
    z = pos[~far, 2]
    if z.size:
        lo, hi = np.percentile(z, [2, 98])
        g = np.clip((z - lo) / max(hi - lo, 1e-9), 0, 1)
        col[~far] = (60 + 160 * g)[:, None].astype(np.uint8)
    col[far] = FAR_COLOUR
    return pos, col, far.astype(np.uint8), rows


def encode_ply(pos: np.ndarray, col: np.ndarray, far: np.ndarray, binary: bool = True) -> bytes:
    """PLY bytes of vertices `pos` (N,3) float64, `col` (N,3) uint8, `far` (N,) uint8.

    Properties ``x y z`` (double), ``red green blue far`` (uchar), as open3d writes them (its
    readers load the file); binary little-endian or ASCII.
    """
    n = len(pos)
    header = ("ply\nformat " + ("binary_little_endian" if binary else "ascii") + " 1.0\n"
              "comment Created by mvba\n"
              f"element vertex {n}\n"
              "property double x\nproperty double y\nproperty double z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              "property uchar far\nend_header\n").encode("ascii")
    if binary:
        rec = np.empty(n, dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"),
                                 ("green", "u1"), ("blue", "u1"), ("far", "u1")])
        rec["x"], rec["y"], rec["z"] = pos[:, 0], pos[:, 1], pos[:, 2]
        rec["red"], rec["green"], rec["blue"] = col[:, 0], col[:, 1], col[:, 2]
        rec["far"] = far
        return header + rec.tobytes()
    import io

    buf = io.StringIO()
    np.savetxt(buf, np.column_stack([pos, col, far]), fmt=["%.17g"] * 3 + ["%d"] * 4)
    return header + buf.getvalue().encode("ascii")


def write_ply(model, path: str | Path, far_radius: float | None = None,
              far_distance: float | None = None, binary: bool = True,
              images: str | Path | None = None, bag_topics: dict | None = None) -> dict:
    """Write the sparse map as PLY atomically (through `mvba.io.atomic`, so a full disk is a
    one-line `DiskFullError`); returns counts (finite, far, radius). With `images` (the
    sequence) the points off the sphere take their colour from the images
    (`mvba.io.colmap.image_point_colours`: median over their keyframe observations); images
    that cannot be read leave the grey colours (a warning, and ``info["colours_not_from_images"]``
    says why: colours are not worth failing the output)."""
    from mvba.io.atomic import atomic_write_bytes

    if far_radius is None:
        far_radius = auto_far_radius(model)
    pos, col, far, rows = point_cloud_arrays(model, far_radius, far_distance)
    info = {"points": int(len(pos)), "finite": int(len(pos) - far.sum()),
            "far_on_sphere": int(far.sum()), "far_radius_m": float(far_radius),
            "far_distance_m": None if far_distance is None else float(far_distance)}
    if images is not None:
        info.update(_colour_from_images(model, col, far, rows, images, bag_topics))
    atomic_write_bytes(path, encode_ply(pos.astype(np.float64), col, far, binary=binary))
    return info


def _colour_from_images(model, col: np.ndarray, far: np.ndarray, rows: np.ndarray, images,
                        bag_topics: dict | None) -> dict:
    """Set `col` (N, 3) of the vertices off the sphere (rows into model.points) that the
    sequence's images colour; returns the PLY info's colour entries."""
    import logging

    from mvba.errors import MvbaError
    from mvba.io.colmap import image_point_colours

    try:
        rgb, seen = image_point_colours(model, images, bag_topics)
    except MvbaError as e:
        logging.getLogger(__name__).warning("points.ply not coloured from the images: %s", e)
        return {"coloured_from_images": 0, "colours_not_from_images": str(e)}
    use = seen[rows] & (far == 0)
    col[use] = rgb[rows[use]]
    return {"coloured_from_images": int(use.sum()), "images": str(images)}


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(positions, colours or None, far flags or None) of a PLY written by `write_ply`."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: PLY file not found")
    pc = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pc.point:
        raise InputError(f"{path}: no vertices in PLY file")
    pos = pc.point.positions.numpy().astype(float)
    col = pc.point.colors.numpy() if "colors" in pc.point else None
    far = pc.point.far.numpy().reshape(-1) if "far" in pc.point else None
    return pos, col, far
