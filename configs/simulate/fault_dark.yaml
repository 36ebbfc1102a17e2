# Fault scenario 1 (docs/faults.md): camera cam2 (backward-looking, upper) dark for 50 frame
# sets (covered lens: only sensor noise), 10..59, in a 70-frame-set flight of fault_clean.
#   mvba simulate fault_dark out/fault_dark
kind: sequence
seed: 0
frames: 70
rate_hz: 14.0
rig:
  preset: uav4              # 752 x 480 fisheyes, two stereo pairs
trajectory:
  type: loop
  speed: 2.0
  size: [40.0, 24.0]
  altitude: 8.0
  altitude_amplitude: 2.0
world:
  n_buildings: 16
  n_objects: 14
render:
  noise_sigma: 1.0
  png_compression: 1
landmarks:
  count: 300
  sample_frames: 4
faults:
  dark:
    - {camera: cam2, start: 10, count: 50, level: 0.0}
