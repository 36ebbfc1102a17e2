# An 8x6 inner-corner chessboard (ROS camera_calibration's default pattern): it looks the same
# turned by 180 degrees; `mvba calibrate` makes the corner labels of a rig's cameras consistent
# from geometry (docs/calibration.md "Boards"). Rendered by configs/simulate/calib_stereo2_8x6.yaml.
type: chessboard
inner_corners: [8, 6]       # corners per row, per column (cv2.findChessboardCorners patternSize)
square_size: 0.05           # metres (the unit of every calibrated translation)
