# ChArUco target (cv2.aruco.CharucoBoard, docs/formats.md §4). Markers are large
# (4x4 bits, 10.5 cm) so that they decode in 752x480 fisheye images (~150 px/rad) up to ~1.3 m.
type: charuco
squares: [6, 4]             # squares per row, per column
square_size: 0.14           # metres
marker_size: 0.105          # metres (ArUco marker side)
dictionary: DICT_4X4_50
