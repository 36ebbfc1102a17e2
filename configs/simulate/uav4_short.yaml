# A short uav4 flight: 200 frame sets at 14 Hz, 1 m/s (~14 m).
kind: sequence
seed: 3
frames: 200
rig:
  preset: uav4
trajectory:
  type: loop
  speed: 1.0
  size: [40.0, 24.0]
landmarks:
  count: 2000
  sample_frames: 20
