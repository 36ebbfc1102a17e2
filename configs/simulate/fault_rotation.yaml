# Fault scenario 5 (docs/faults.md): a stop with a pure rotation. The rig decelerates over
# frame sets 8..15, stands still from 15 to 35 (the rig centre is constant) while it yaws by
# 60 degrees (smoothstep: up to 4.5 degrees per frame set), then accelerates and flies on.
# 50 frame sets at 2 m/s.
#   mvba simulate fault_rotation out/fault_rotation
kind: sequence
seed: 0
frames: 50
rate_hz: 14.0
rig:
  preset: uav4              # 752 x 480 fisheyes, two stereo pairs
trajectory:
  type: loop
  speed: 2.0
  size: [40.0, 24.0]
  altitude: 8.0
  altitude_amplitude: 2.0
  rotate_in_place:
    - {start: 15, frames: 20, yaw_deg: 60.0, ramp_frames: 7}
world:
  n_buildings: 16
  n_objects: 14
render:
  noise_sigma: 1.0
  png_compression: 1
landmarks:
  count: 300
  sample_frames: 4
