"""Rigs from and to other tools: Kalibr camchain.yaml, Basalt calibration JSON, COLMAP rig
config (+ cameras.txt), ROS camera_info YAML. docs/formats.md describes each format.

    result = import_rig("kalibr", ["camchain.yaml"], ImportOptions())
    result.rig.save("rig.yaml"); print("\\n".join(result.lines()))
    report = export_rig(rig, "basalt", "calib.json")

Every camera's conversion is measured: the pixel distance between the source model and the
result over rays of the field of view (max, RMS), also where the mapping is exact.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from mvba.errors import ConfigError
from mvba.rig import Rig
from mvba.rig_io._common import ImportOptions, RigConversion
from mvba.rig_io.projections import Conversion, ForeignCamera, convert_camera

FORMATS = ("kalibr", "basalt", "colmap", "ros")


def import_rig(fmt: str, paths: list[str | Path], options: ImportOptions = ImportOptions(),
               colmap_cameras: str | Path | None = None) -> RigConversion:
    """Read a rig in format `fmt` from `paths` (ros: one or two files; others: one)."""
    # foreign projections are evaluated past their domains too (inf/NaN there, masked)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return _import_rig(fmt, paths, options, colmap_cameras)


def _import_rig(fmt, paths, options, colmap_cameras) -> RigConversion:
    from mvba.rig_io import basalt, colmap_rig, kalibr, ros

    if fmt not in FORMATS:
        raise ConfigError(f"unknown rig format {fmt!r}; expected one of {', '.join(FORMATS)}")
    if fmt != "ros" and len(paths) != 1:
        raise ConfigError(f"{fmt}: expected one file, found {len(paths)}")
    if fmt == "kalibr":
        return kalibr.read(paths[0], options)
    if fmt == "basalt":
        return basalt.read(paths[0], options)
    if fmt == "colmap":
        return colmap_rig.read(paths[0], colmap_cameras, options)
    return ros.read(list(paths), options)


def subset(rig: Rig, names: list[str]) -> Rig:
    """The rig restricted to cameras `names` (in that order), with their stereo pairs."""
    idx = [rig.index(n) for n in names]
    pairs = [(idx.index(a), idx.index(b)) for a, b in rig.stereo_pairs if a in idx and b in idx]
    return Rig([rig.cameras[i] for i in idx], pairs)


def render_rig(rig: Rig, fmt: str, out: str | Path) -> tuple[dict[Path, str], RigConversion]:
    """The files (path -> text) that export `rig` in format `fmt` to `out`, and the report.
    kalibr/basalt: the file `out`; colmap: `out` (rig config) and cameras.txt beside it;
    ros: `out` is a folder with <camera>.yaml per camera."""
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return _render_rig(rig, fmt, Path(out))


def _render_rig(rig: Rig, fmt: str, out: Path) -> tuple[dict[Path, str], RigConversion]:
    from mvba.rig_io import basalt, colmap_rig, kalibr, ros

    if fmt == "kalibr":
        text, rep = kalibr.write(rig, out)
        return {out: text}, rep
    if fmt == "basalt":
        text, rep = basalt.write(rig, out)
        return {out: text}, rep
    if fmt == "colmap":
        text, cams, rep = colmap_rig.write(rig, out)
        return {out: text, out.parent / "cameras.txt": cams}, rep
    if fmt == "ros":
        files, rep = ros.write(rig, out)
        return {out / name: text for name, text in files.items()}, rep
    raise ConfigError(f"unknown rig format {fmt!r}; expected one of {', '.join(FORMATS)}")


def export_rig(rig: Rig, fmt: str, out: str | Path, overwrite: bool = False) -> RigConversion:
    """Write `rig` in format `fmt` (see `render_rig`); every file atomically, none replaced
    unless `overwrite`. Everything is computed before anything is written."""
    from mvba.io.atomic import atomic_dir, atomic_write_text, check_writable

    files, report = render_rig(rig, fmt, out)
    if fmt == "ros":
        check_writable(out, overwrite)
        with atomic_dir(out, overwrite) as tmp:
            for path, text in files.items():
                (Path(tmp) / path.name).write_text(text, encoding="utf-8")
        return report
    for path in files:
        check_writable(path, overwrite)
    for path, text in files.items():
        atomic_write_text(path, text)
    return report


__all__ = ["Conversion", "FORMATS", "ForeignCamera", "ImportOptions", "RigConversion",
           "convert_camera", "export_rig", "import_rig", "render_rig", "subset"]
