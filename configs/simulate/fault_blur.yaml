# Fault scenario 2 (docs/faults.md): the flight of fault_clean with motion blur of a full
# frame interval of exposure (71 ms at 14 Hz: the longest a camera can expose), every pixel
# averaged along the image path of its scene point (method reproject, 8 samples).
#   mvba simulate fault_blur out/fault_blur
kind: sequence
seed: 0
frames: 40
rate_hz: 14.0
rig:
  preset: uav4              # 752 x 480 fisheyes, two stereo pairs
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
faults:
  blur: {exposure: 1.0, samples: 8, method: reproject}
