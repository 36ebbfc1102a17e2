cameras:
- name: cam0
  model: OPENCV_FISHEYE
  width: 752
  height: 480
  params: [152.0, 152.0, 376.3, 238.9, -0.015, 0.002, -0.0006, 5.0e-05]
  max_ray_angle_deg: 95.0
  cam_from_rig:
    rotation_wxyz: [0.456100129130564, 0.5416306946423892, -0.5408088119092247, 0.4540205852047006]
    translation: [-0.00012793063426720248, 0.11568319359153523, -0.08134729469512923]
  pixel_sigma: 0.5
  sigma:
    params: [0.022799999999999997, 0.022799999999999997, 0.02, 0.02, null, null, null, null]
    cam_from_rig:
      rotation: [6.981317007977319e-05, 6.981317007977319e-05, 6.981317007977319e-05]
      translation: [0.00025, 0.00025, 0.00025]
- name: cam1
  model: OPENCV_FISHEYE
  width: 752
  height: 480
  params: [151.088, 151.088, 374.4, 240.4, -0.015, 0.002, -0.0006, 5.0e-05]
  max_ray_angle_deg: 95.0
  cam_from_rig:
    rotation_wxyz: [0.452709805570942, 0.5424430037748598, -0.542268692412835, 0.4547021935558499]
    translation: [0.00039381779633137923, -0.08076766279617578, -0.11608802502405893]
  pixel_sigma: 0.5
  sigma:
    params: [0.022663199999999998, 0.022663199999999998, 0.02, 0.02, null, null, null, null]
    cam_from_rig:
      rotation: [6.981317007977319e-05, 6.981317007977319e-05, 6.981317007977319e-05]
      translation: [0.00025, 0.00025, 0.00025]
- name: cam2
  model: OPENCV_FISHEYE
  width: 752
  height: 480
  params: [152.608, 152.608, 376.9, 239.9, -0.015, 0.002, -0.0006, 5.0e-05]
  max_ray_angle_deg: 95.0
  cam_from_rig:
    rotation_wxyz: [0.4554179523451042, 0.5428972518892757, 0.5399958260764973, -0.4541602915192233]
    translation: [0.0005563036446985206, 0.11576386331754669, -0.08123064985614274]
  pixel_sigma: 0.5
  sigma:
    params: [0.022891199999999997, 0.022891199999999997, 0.02, 0.02, null, null, null, null]
    cam_from_rig:
      rotation: [6.981317007977319e-05, 6.981317007977319e-05, 6.981317007977319e-05]
      translation: [0.00025, 0.00025, 0.00025]
- name: cam3
  model: OPENCV_FISHEYE
  width: 752
  height: 480
  params: [151.544, 151.544, 375.0, 238.3, -0.015, 0.002, -0.0006, 5.0e-05]
  max_ray_angle_deg: 95.0
  cam_from_rig:
    rotation_wxyz: [0.45438794872532956, 0.5410890197379468, 0.5431685636638101, -0.45356606599216487]
    translation: [0.00012707332979391514, -0.08088391340408237, -0.1160076566645916]
  pixel_sigma: 0.5
  sigma:
    params: [0.0227316, 0.0227316, 0.02, 0.02, null, null, null, null]
    cam_from_rig:
      rotation: [6.981317007977319e-05, 6.981317007977319e-05, 6.981317007977319e-05]
      translation: [0.00025, 0.00025, 0.00025]
stereo_pairs:
- [cam0, cam1]
- [cam2, cam3]
