# Fault scenario 6 (docs/faults.md): textureless segments. A white-out (visibility 0: every
# camera sees flat grey fog plus sensor noise) for frame sets 12..13 (two: shorter than the
# tracker's max_gap_frames) and a fog bank for 36..43 with two frame sets of thickening before
# and of clearing after (visibility 20 km -> 0 -> 20 km). 54 frame sets at 2 m/s.
#   mvba simulate fault_fog out/fault_fog
kind: sequence
seed: 0
frames: 54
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
  fog:
    - {start: 12, count: 2, visibility_m: 0.0}
    - {start: 36, count: 8, visibility_m: 0.0, ramp: 2}
