# Fault scenarios (docs/faults.md): the clean reference flight. The uav4 rig (752 x 480 px,
# 190 deg fisheyes, two stereo pairs), 40 frame sets at 14 Hz and 6 m/s (16.7 m,
# ~17 keyframes at 1 m) through the building area. Scenarios 2 (blur), 4 (outlier tracks) and
# 7 (rig off by 1 deg) are compared with this run.
#   mvba simulate fault_clean out/fault_clean
kind: sequence
seed: 0
frames: 40
rate_hz: 14.0
rig:
  preset: uav4              # 752 x 480 fisheyes, two stereo pairs
  # rig.yaml gets the a-priori sigma of a realistic calibration (the measured accuracy of the
  # uav4 room calibration, docs/calibration.md): compare-batch uses it as the calibration prior
  calibration_sigma: true
  sigma_focal_rel: 1.5e-4         # fx, fy: 0.015 %
  sigma_principal_point_px: 0.02  # cx, cy
  sigma_rotation_deg: 0.004       # cam_from_rig rotation, per component
  sigma_translation_mm: 0.25      # cam_from_rig translation, per component
trajectory:
  type: loop
  speed: 6.0
  size: [40.0, 24.0]
  altitude: 8.0
  altitude_amplitude: 2.0
world:
  n_buildings: 16
  n_objects: 14
render:
  noise_sigma: 1.0
  png_compression: 1
landmarks:
  count: 300
  sample_frames: 4
