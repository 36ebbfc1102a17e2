kind: calibration
seed: 1
frames: 23
rate_hz: 2.0
rig:
  preset: uav4
  file: null
  width: null
  height: null
  pixel_sigma: 0.5
world:
  ground_texel: 0.03
  ground_size: 2048
  n_buildings: 14
  building_area: 45.0
  building_size:
  - 4.0
  - 12.0
  building_height:
  - 5.0
  - 20.0
  n_objects: 6
  object_size:
  - 0.8
  - 3.5
  object_height:
  - 0.8
  - 2.8
  clearance: 10.0
  object_clearance: 4.0
  facade_texel: 0.0125
  facade_size: 512
  mountain_radius: 4000.0
  mountain_height:
  - 250.0
  - 900.0
  mountain_texture_width: 4096
  sky_size: 2048
  cloud_cover: 0.35
  sun_azimuth_deg: 35.0
  sun_elevation_deg: 50.0
  ambient: 0.55
trajectory:
  type: static
  speed: 0.8
  altitude: 8.0
  altitude_amplitude: 2.0
  altitude_period: 55.0
  size:
  - 40.0
  - 24.0
  lanes: 3
  start: 0.0
  pitch_deg: 3.0
  wobble_deg: 1.5
  position:
  - 0.0
  - 0.0
  - 1.8
  yaw_deg: 0.0
calibration:
  target: charuco_room0
  margin: 1
  distance:
  - 0.6
  - 1.6
  max_tilt_deg: 40.0
  max_off_axis_deg: 95.0
  shared_every: 3
  min_visible_fraction: 1.0
  room_boards:
  - type: charuco
    squares:
    - 10
    - 7
    square_size: 0.08
    marker_size: 0.06
    dictionary: DICT_4X4_250
    first_marker: 35
    azimuth_deg: 90.0
    elevation_deg: 5.0
    distance: 0.9
  - type: charuco
    squares:
    - 10
    - 7
    square_size: 0.08
    marker_size: 0.06
    dictionary: DICT_4X4_250
    first_marker: 70
    azimuth_deg: 180.0
    elevation_deg: -35.0
    distance: 0.8
  - type: charuco
    squares:
    - 10
    - 7
    square_size: 0.08
    marker_size: 0.06
    dictionary: DICT_4X4_250
    first_marker: 105
    azimuth_deg: 270.0
    elevation_deg: 5.0
    distance: 0.9
  room_target:
  - 0.0
  - -35.0
  - 0.8
  room_tilt_deg: 20.0
  room_shift: 0.15
render:
  noise_sigma: 1.0
  vignetting: 0.15
  supersample_edges: true
  anisotropy: 0.5
  threads: 2
  png_compression: 9
landmarks:
  count: 300
  sky_fraction: 0.1
  far_fraction: 0.05
  sample_frames: 4
  min_distance: 8
