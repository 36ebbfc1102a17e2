"""Rendered rig sequences with ground truth (`mvba simulate`).

- `world`: `World` (ground, box buildings, far mountains, sky at infinity, boards) with
  `World.cast(origins, dirs) -> (X (N,4), surface_id (N,))`, `build_world(spec, seed, path_xy)`.
- `textures`: procedural textures, `MipAtlas` (trilinear, footprint-filtered look-ups).
- `render`: `Renderer(world, rig, ...)`, `render_frame_set(world, rig, rig_from_world)`;
  `Renderer.render_radiance` + `Renderer.finish` split image formation around the faults.
- `rigs`: presets `uav4`, `uav4_eucm`, `stereo2`, `mono1` (`rig_preset(name)`).
- `trajectories`: `TrajectorySpec` (with `rotate_in_place` segments), `make_trajectory(spec,
  n_frames, rate_hz)`, `Trajectory.world_from_rig_at(times)` (sub-frame poses).
- `faults`: the `faults:` section (dark camera, dropped frame sets, fog, motion blur) and input
  faults `corrupt_tracks`, `perturb_rig` (docs/faults.md).
- `boards`, `calibration`: target descriptions, board textures, board poses, corner truth.
- `landmarks`: true landmarks with visibility, `observations(...)`.
- `stage`: `SimulateConfig`, `load_simulate_config(path)`, `simulate(config, out_dir)`,
  `load_world(seq_dir)`, `load_landmarks(seq_dir)`, `read_tum(path)`.
Conventions and design: docs/synthetic.md.
"""
from mvba.synthetic.render import Renderer, render_frame_set
from mvba.synthetic.rigs import PRESETS, rig_preset
from mvba.synthetic.stage import (SimulateConfig, build_scene, load_landmarks,
                                  load_simulate_config, load_world, read_tum, simulate)
from mvba.synthetic.trajectories import Trajectory, TrajectorySpec, make_trajectory
from mvba.synthetic.world import (GROUND, MOUNTAINS, SKY, World, WorldSpec, build_world)

__all__ = [
    "Renderer", "render_frame_set", "PRESETS", "rig_preset", "SimulateConfig", "build_scene",
    "load_landmarks", "load_simulate_config", "load_world", "read_tum", "simulate",
    "Trajectory", "TrajectorySpec", "make_trajectory", "GROUND", "MOUNTAINS", "SKY", "World",
    "WorldSpec", "build_world",
]
