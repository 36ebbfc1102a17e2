# One forward fisheye camera, straight line at 6 m height.
kind: sequence
seed: 5
frames: 150
rig:
  preset: mono1
trajectory:
  type: line
  speed: 1.0
  size: [30.0, 1.0]          # length (m); second entry unused
  position: [-10.0, 0.0, 6.0]
  altitude: 6.0
  altitude_amplitude: 0.5
landmarks:
  count: 1000
  sample_frames: 10
