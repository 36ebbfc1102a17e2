type: charuco
squares: [10, 7]
square_size: 0.08
marker_size: 0.06
dictionary: DICT_4X4_250
first_marker: 105
