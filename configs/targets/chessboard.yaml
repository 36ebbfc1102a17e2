# Chessboard target (docs/formats.md §4); rendered by `mvba simulate`
# (configs/simulate/*calib*.yaml) and read by `mvba calibrate --target`.
type: chessboard
inner_corners: [9, 6]       # corners per row, per column (cv2.findChessboardCorners patternSize)
square_size: 0.05           # metres (the unit of every calibrated translation)
