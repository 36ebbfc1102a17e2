# ChArUco target for fisheye rig calibration: 10 x 7 squares (54 inner corners, as many as the
# 9x6 chessboard), 80 mm squares (0.80 x 0.56 m), 4x4-bit markers of 0.75 x the square so that
# they decode in 752x480 fisheye images (~152 px/rad) to ~1.2 m. Measured in docs/calibration.md.
type: charuco
squares: [10, 7]            # squares per row, per column
square_size: 0.08           # metres
marker_size: 0.06           # metres (ArUco marker side)
dictionary: DICT_4X4_50     # 35 markers
