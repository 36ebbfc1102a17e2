# `mvba calibrate` of the bundled calibration room sample_data/calib (four ChArUco boards,
# configs/simulate/sample_calib.yaml): the three boards besides --target. Paths are relative
# to the repository root (run from there):
#   mvba calibrate sample_data/calib --target sample_data/calib/truth/target.yaml \
#       --config configs/calibrate_sample.yaml --out rig.yaml
# (`mvba run` finds these boards itself: truth/target_board<j>.yaml beside the target.)
extra_targets:
  - sample_data/calib/truth/target_board1.yaml
  - sample_data/calib/truth/target_board2.yaml
  - sample_data/calib/truth/target_board3.yaml
