# sample_data/uav: a short flight of the uav4 rig (4 cameras) through the building area:
# 40 frame sets at 14 Hz and 2 m/s (~5.6 m: five to six keyframes at 1 m spacing).
#   mvba simulate sample_uav sample_data/uav --overwrite
kind: sequence
seed: 0
frames: 40
rate_hz: 14.0
rig:
  preset: uav4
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
