# A ChArUco calibration set (configs/targets/charuco.yaml) for the uav4 rig; partial views are
# allowed (ChArUco corners are identified individually), so boards also straddle the FOV edge.
#   mvba simulate calib_charuco out/calib_charuco
kind: calibration
seed: 2
frames: 60
rate_hz: 2.0
rig:
  preset: uav4
trajectory:
  type: static
  position: [0.0, 0.0, 1.8]
world:
  clearance: 10.0
  n_objects: 6
  object_clearance: 4.0
calibration:
  target: charuco
  distance: [0.5, 1.2]
  shared_every: 3
  min_visible_fraction: 0.6
render:
  noise_sigma: 1.0
landmarks:
  count: 300
  sample_frames: 4
