# sample_data/calib: a ChArUco calibration room for the uav4 rig (docs/calibration.md, "The
# sample calibration set"): four 10x7 ChArUco boards (80 mm squares, 60 mm markers of
# DICT_4X4_250, disjoint ids 0/35/70/105..) stand still around the rig, facing it (front and
# back 35 deg below the horizon, the sides 5 deg above), and the rig is turned through them (yaw
# over the full circle, roll and pitch within +-20 deg, centre within +-15 cm): every camera
# sees a board near its image centre in most frames, and the backward pair is tied to the
# forward pair through the fixed board layout (board0_from_board, estimated). 23 frame sets:
# what fits the 30 MB budget of sample_data/ beside uav/ (PNG at zlib 9).
#   mvba simulate sample_calib sample_data/calib --overwrite
#   mvba calibrate sample_data/calib --target sample_data/calib/truth/target.yaml \
#       --config configs/calibrate_sample.yaml --out rig.yaml
# (configs/calibrate_sample.yaml lists the other three boards, truth/target_board1..3.yaml, as
# extra_targets; `mvba run` finds them itself.)
kind: calibration
seed: 1
frames: 23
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
  target: charuco_room0              # board 0: 10x7, markers 0..34 of DICT_4X4_250
  room_target: [0.0, -35.0, 0.8]     # azimuth, elevation (deg), distance (m) of board 0
  room_boards:                       # front and back low, the sides at eye height
    - {type: charuco, squares: [10, 7], square_size: 0.08, marker_size: 0.06,
       dictionary: DICT_4X4_250, first_marker: 35,
       azimuth_deg: 90.0, elevation_deg: 5.0, distance: 0.9}
    - {type: charuco, squares: [10, 7], square_size: 0.08, marker_size: 0.06,
       dictionary: DICT_4X4_250, first_marker: 70,
       azimuth_deg: 180.0, elevation_deg: -35.0, distance: 0.8}
    - {type: charuco, squares: [10, 7], square_size: 0.08, marker_size: 0.06,
       dictionary: DICT_4X4_250, first_marker: 105,
       azimuth_deg: 270.0, elevation_deg: 5.0, distance: 0.9}
  room_tilt_deg: 20.0
  room_shift: 0.15
render:
  noise_sigma: 1.0
  png_compression: 9
landmarks:
  count: 300
  sample_frames: 4
