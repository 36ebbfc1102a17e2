# sample_data/uav: a short flight of the uav4 rig (4 cameras) through the building area:
# 40 frame sets at 14 Hz and 2 m/s (~5.6 m: five to six keyframes at 1 m spacing).
#   mvba simulate sample_uav sample_data/uav --overwrite
kind: sequence
seed: 0
frames: 40
rate_hz: 14.0
rig:
  preset: uav4
  # rig.yaml carries the a-priori precision of a calibration room (docs/calibration.md): the
  # calibrating batch of compare-batch uses it as a prior (docs/compare_batch.md §6b)
  calibration_sigma: true
  sigma_focal_rel: 1.5e-4         # fx, fy: 0.015 %
  sigma_principal_point_px: 0.02  # cx, cy
  sigma_rotation_deg: 0.004       # cam_from_rig rotation, per component
  sigma_translation_mm: 0.25      # cam_from_rig translation, per component
trajectory:
  type: loop
  speed: 2.0
  size: [40.0, 24.0]
  altitude: 8.0
  altitude_amplitude: 2.0
world:
  n_buildings: 16
  n_objects: 14
render:
  noise_sigma: 1.0
  png_compression: 9        # smallest files (sample data is committed)
landmarks:
  count: 2000
  sample_frames: 12
