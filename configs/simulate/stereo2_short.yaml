# Two fisheye cameras (the forward pair of uav4, 20 cm vertical baseline), lawnmower flight.
kind: sequence
seed: 4
frames: 300
rig:
  preset: stereo2
trajectory:
  type: lawnmower
  speed: 1.2
  size: [30.0, 16.0]        # lane length, total width (m)
  lanes: 3
  altitude: 7.0
landmarks:
  count: 1500
  sample_frames: 20
