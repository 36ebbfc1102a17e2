"""The error of writing one mvba camera in another tool's model."""
from __future__ import annotations

import math

from mvba.rig import RigCamera
from mvba.rig_io import projections as pj


def export_camera(rc: RigCamera, written: pj.ForeignCamera, fmt: str,
                  exact: bool = True) -> pj.Conversion:
    """Conversion of camera `rc` to `written` (the format's camera read back from what is
    written): pixel error over the camera's field of view, as far as the format's model is
    defined there. `exact`: False when the written model was fitted to rc's."""
    cam = rc.camera
    fov = cam.max_ray_angle
    domain = pj.one_to_one_limit(written)
    notes = []
    if fov > domain + 1e-9:
        notes.append(f"{fmt}'s {written.label.split(' ', 1)[-1]} is defined to "
                     f"{math.degrees(domain):.1f} deg only; the camera sees "
                     f"{math.degrees(fov):.1f} deg")
    origin = pj.ForeignCamera(f"mvba {cam.model_name}", cam.width, cam.height,
                              tuple(float(v) for v in cam.params[:4]), pj.mvba_projector(cam),
                              cam.model_angle_limit)
    mx, rms, n = pj.conversion_error(origin, written.project, min(fov, domain), cam)
    return pj.Conversion(rc.name, f"mvba {rc.camera.model_name}", written.label,
                         exact, mx, rms, math.degrees(min(fov, domain)), n, tuple(notes))
