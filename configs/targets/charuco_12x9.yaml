# ChArUco target: 12 x 9 squares (88 inner corners), 65 mm squares (0.78 x 0.585 m), 4x4-bit
# markers of 0.74 x the square (docs/calibration.md compares it with charuco_10x7).
type: charuco
squares: [12, 9]            # squares per row, per column
square_size: 0.065          # metres
marker_size: 0.048          # metres (ArUco marker side)
dictionary: DICT_4X4_100    # 54 markers
