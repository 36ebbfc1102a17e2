# A 9x6 chessboard (configs/targets/chessboard.yaml) moved in front of the static uav4 rig
# standing 1.8 m above ground; every camera sees it in many views over its whole field of view
# (some corners beyond 90 degrees off-axis), and every third view is seen at once by cameras of
# both stereo pairs (below the rig) to tie their cam_from_rig together. Until the ChArUco room
# replaced it this was sample_calib (sample_data/calib); the board tests start from it.
#   mvba simulate calib_chessboard OUT
kind: calibration
seed: 1
frames: 21
rate_hz: 2.0
rig:
  preset: uav4
trajectory:
  type: static
  position: [0.0, 0.0, 1.8]
  yaw_deg: 0.0
world:
  clearance: 10.0           # buildings at least 10 m away
  n_objects: 6
  object_clearance: 4.0
calibration:
  target: chessboard
  distance: [0.5, 1.3]
  shared_every: 3
render:
  noise_sigma: 1.0
  png_compression: 9
landmarks:
  count: 300
  sample_frames: 4
