"""Rendered rig sequences with ground truth: worlds, textures, trajectories, rigs, renderer."""
from mvba.synthetic.render import Renderer, render_frame_set
from mvba.synthetic.rigs import PRESETS, rig_preset
from mvba.synthetic.world import World, WorldSpec, build_world

__all__ = ["Renderer", "render_frame_set", "PRESETS", "rig_preset", "World", "WorldSpec",
           "build_world"]
