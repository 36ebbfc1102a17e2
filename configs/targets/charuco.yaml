# ChArUco target (cv2.aruco.CharucoBoard, DESIGN.md §4 "Target description").
type: charuco
squares: [7, 5]             # squares per row, per column
square_size: 0.08           # metres
marker_size: 0.06           # metres (ArUco marker side)
dictionary: DICT_5X5_100
