# A calibration room for the uav4 rig (front/back fisheye pairs, docs/calibration.md): four
# distinct chessboards stand still around the rig, facing it (front and back 35 deg below the
# horizon, left and right 5 deg above: boards at different heights fix the rotations better
# than a level ring, measured in docs/calibration.md), and the
# rig is turned through them: yaw over the full circle (evenly spread over the frames), roll and
# pitch within +-20 deg, centre shifted within +-15 cm. Every camera sees a board near its image
# centre in most frames (intrinsics), and the backward pair is tied to the forward pair through
# the fixed board layout, which the calibration estimates (board0_from_board per board).
# The boards differ in their inner-corner counts (9x6, 7x8, 11x4, 5x10: none fits into
# another), which is how the detector tells them apart. Rendered as the equivalent relative
# motion: the rig stays, the room turns.
#   mvba simulate calib_uav4_room out/room
#   mvba calibrate out/room --target out/room/truth/target.yaml --config room.yaml --out rig.yaml
# with room.yaml: extra_targets: [out/room/truth/target_board1.yaml, (board2, board3)]
#                 chessboard_fallback: none     (boards near the image centres; 3x less CPU)
kind: calibration
seed: 11
frames: 60
rate_hz: 2.0
rig:
  preset: uav4
trajectory:
  type: static
  position: [0.0, 0.0, 1.8]
  yaw_deg: 0.0
world:
  clearance: 10.0
  n_objects: 6
  object_clearance: 4.0
calibration:
  target: chessboard                 # board 0: 9x6, 50 mm squares
  room_target: [0.0, -35.0, 0.75]    # azimuth, elevation (deg), distance (m) of board 0
  room_boards:                       # front and back low, the sides at eye height
    - {type: chessboard, inner_corners: [7, 8], square_size: 0.07,
       azimuth_deg: 90.0, elevation_deg: 5.0, distance: 1.0}
    - {type: chessboard, inner_corners: [11, 4], square_size: 0.07,
       azimuth_deg: 180.0, elevation_deg: -35.0, distance: 1.0}
    - {type: chessboard, inner_corners: [5, 10], square_size: 0.07,
       azimuth_deg: 270.0, elevation_deg: 5.0, distance: 1.0}
  room_tilt_deg: 20.0
  room_shift: 0.15
render:
  noise_sigma: 1.0
  png_compression: 9
landmarks:
  count: 300
  sample_frames: 4
