# Board 0 of the ChArUco calibration room (configs/simulate/calib_uav4_charuco_room.yaml): the
# 10x7 board of charuco_10x7.yaml with markers from DICT_4X4_250, so that the room's boards draw
# disjoint id ranges from one dictionary (first_marker 0 / 35 / 70 / 105).
type: charuco
squares: [10, 7]            # squares per row, per column
square_size: 0.08           # metres
marker_size: 0.06           # metres (ArUco marker side)
dictionary: DICT_4X4_250
first_marker: 0             # ids 0..34
