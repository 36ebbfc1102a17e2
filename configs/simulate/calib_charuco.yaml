# A ChArUco calibration set for the uav4 rig with the 10x7 board (configs/targets/charuco_10x7.yaml,
# 54 corners, 80 mm squares; the older 6x4 board, configs/targets/charuco.yaml, has only 15 and
# does not reach 0.05 % focal, docs/calibration.md); partial views are allowed (ChArUco corners
# are identified individually), so boards also straddle the FOV edge. For the backward pair's
# cam_from_rig to 0.01 deg use the ChArUco room (calib_uav4_charuco_room.yaml).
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
  target: charuco_10x7
  distance: [0.5, 1.2]
  shared_every: 3
  min_visible_fraction: 0.6
render:
  noise_sigma: 1.0
landmarks:
  count: 300
  sample_frames: 4
