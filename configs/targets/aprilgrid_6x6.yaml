# Kalibr's AprilGrid target description, read as Kalibr reads it (docs/calibration.md "Boards"):
# 6x6 AprilTag 36h11 tags with a 2-bit black border, tag 0 at the bottom left of the print,
# black squares in the gaps at the tag corners; the size of Kalibr's example grid (its wiki).
target_type: 'aprilgrid'
tagCols: 6
tagRows: 6
tagSize: 0.088      # edge of a tag's black square, metres (Kalibr's A0 grid: 0.8 m wide)
tagSpacing: 0.3     # gap between tags / tagSize
