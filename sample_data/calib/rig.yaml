cameras:
- name: cam0
  model: OPENCV_FISHEYE
  width: 752
  height: 480
  params: [152.0, 152.0, 376.3, 238.9, -0.015, 0.002, -0.0006, 5.0e-05]
  max_ray_angle_deg: 95.0
  cam_from_rig:
    rotation_wxyz: [0.45610012913056397, 0.5416306946423891, -0.5408088119092246, 0.45402058520470057]
    translation: [-0.00012793063426720248, 0.11568319359153524, -0.08134729469512923]
  pixel_sigma: 0.5
- name: cam1
  model: OPENCV_FISHEYE
  width: 752
  height: 480
  params: [151.088, 151.088, 374.4, 240.4, -0.015, 0.002, -0.0006, 5.0e-05]
  max_ray_angle_deg: 95.0
  cam_from_rig:
    rotation_wxyz: [0.452709805570942, 0.5424430037748598, -0.542268692412835, 0.4547021935558499]
    translation: [0.0003938177963313792, -0.08076766279617578, -0.11608802502405893]
  pixel_sigma: 0.5
- name: cam2
  model: OPENCV_FISHEYE
  width: 752
  height: 480
  params: [152.608, 152.608, 376.9, 239.9, -0.015, 0.002, -0.0006, 5.0e-05]
  max_ray_angle_deg: 95.0
  cam_from_rig:
    rotation_wxyz: [0.4554179523451042, 0.5428972518892757, 0.5399958260764973, -0.4541602915192233]
    translation: [0.0005563036446985206, 0.11576386331754669, -0.08123064985614273]
  pixel_sigma: 0.5
- name: cam3
  model: OPENCV_FISHEYE
  width: 752
  height: 480
  params: [151.544, 151.544, 375.0, 238.3, -0.015, 0.002, -0.0006, 5.0e-05]
  max_ray_angle_deg: 95.0
  cam_from_rig:
    rotation_wxyz: [0.4543879487253295, 0.5410890197379467, 0.54316856366381, -0.4535660659921648]
    translation: [0.00012707332979391514, -0.08088391340408237, -0.11600765666459162]
  pixel_sigma: 0.5
stereo_pairs:
- [cam0, cam1]
- [cam2, cam3]
