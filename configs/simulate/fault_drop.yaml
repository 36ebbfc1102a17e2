# Fault scenario 3 (docs/faults.md): frame sets 20..27 never recorded (all cameras: the
# numbering jumps from 000019 to 000028, timestamps.txt and groundtruth.txt skip them too; the
# rig moves 1.1 m in the gap), and cam1's images of frame sets 8..9 missing (a partial drop:
# `mvba track` refuses it unless allow_missing_frames: true). 40 clock frame sets at 2 m/s.
#   mvba simulate fault_drop out/fault_drop
kind: sequence
seed: 0
frames: 40
rate_hz: 14.0
rig:
  preset: uav4              # 752 x 480 fisheyes, two stereo pairs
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
  png_compression: 1
landmarks:
  count: 300
  sample_frames: 4
faults:
  drop:
    - {start: 20, count: 8}
    - {start: 8, count: 2, cameras: [cam1]}
