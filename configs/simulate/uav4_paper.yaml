# The benchmark sequence of the paper's set-up: the 4-camera UAV rig (two fisheye stereo pairs,
# forward and backward, 20 cm vertical baselines) flying one loop of ~100 m at 6-10 m above
# ground between buildings: 1,800 frame sets at 14 Hz and 0.8 m/s (~100 keyframes at 1 m).
#   mvba simulate uav4_paper out/uav4_paper        (about 10-15 min on 2 cores)
kind: sequence
seed: 0
frames: 1800
rate_hz: 14.0
rig:
  preset: uav4
trajectory:
  type: loop
  speed: 0.8
  size: [40.0, 24.0]        # loop extent (m); perimeter ~103 m
  altitude: 8.0
  altitude_amplitude: 2.0
world:
  n_buildings: 16
  n_objects: 14
render:
  noise_sigma: 1.0
  png_compression: 3
landmarks:
  count: 3000
  sample_frames: 40
