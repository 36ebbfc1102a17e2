type: chessboard
inner_corners: [9, 6]
square_size: 0.05
