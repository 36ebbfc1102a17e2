# The uav4 rig with EUCM cameras (fitted to the same fisheye lens), short flight.
kind: sequence
seed: 3
frames: 200
rig:
  preset: uav4_eucm
trajectory:
  type: loop
  speed: 1.0
  size: [40.0, 24.0]
landmarks:
  count: 2000
  sample_frames: 20
