# scene description for mvba.synthetic.load_world (seed + boxes + spec); boards are posed per frame by board_poses.txt
seed: 1
spec:
  ground_texel: 0.03
  ground_size: 2048
  n_buildings: 14
  building_area: 45.0
  building_size: [4.0, 12.0]
  building_height: [5.0, 20.0]
  n_objects: 6
  object_size: [0.8, 3.5]
  object_height: [0.8, 2.8]
  clearance: 10.0
  object_clearance: 4.0
  facade_texel: 0.0125
  facade_size: 512
  mountain_radius: 4000.0
  mountain_height: [250.0, 900.0]
  mountain_texture_width: 4096
  sky_size: 2048
  cloud_cover: 0.35
  sun_azimuth_deg: 35.0
  sun_elevation_deg: 50.0
  ambient: 0.55
boxes:
- center: [20.43530112091332, 13.510765796658442]
  half_size: [4.644939713570632, 2.8239609475901686]
  yaw_deg: 91.59223306581102
  height: 19.81880740745357
  kind: building
  texture: 3
  u_offset: 3.3267410976172407
- center: [-18.2806208299316, 0.7551088493712422]
  half_size: [4.079808126293594, 2.4685274333827225]
  yaw_deg: 4.089409227257036
  height: 9.045137336761698
  kind: building
  texture: 3
  u_offset: 9.87412057970006
- center: [-2.6873029461820415, -21.768794282887693]
  half_size: [2.895709328116686, 2.139067400757969]
  yaw_deg: 95.42738177866956
  height: 17.516163149733288
  kind: building
  texture: 0
  u_offset: 1.5941968629433967
- center: [-11.326400291836645, -12.574004898649807]
  half_size: [3.722195629754029, 2.3180266610865687]
  yaw_deg: -10.6864054917232
  height: 8.333187986351433
  kind: building
  texture: 1
  u_offset: 7.455539060950846
- center: [-3.6667548773818655, 18.30152709057096]
  half_size: [5.825260631161804, 5.669531468373427]
  yaw_deg: 21.896800014299654
  height: 17.97429512493536
  kind: building
  texture: 2
  u_offset: 4.857545128998155
- center: [16.59157710174144, -19.346386176866915]
  half_size: [5.468607430178036, 4.632164002393779]
  yaw_deg: 3.211623872834142
  height: 19.768483622400787
  kind: building
  texture: 0
  u_offset: 4.5650219827831275
- center: [17.501486800220118, -4.397995760449182]
  half_size: [2.5440713750407293, 2.441038243388357]
  yaw_deg: 9.136389890108452
  height: 19.574774736393636
  kind: building
  texture: 0
  u_offset: 0.6424625220390123
- center: [10.169333990432003, 24.08561055630855]
  half_size: [3.520285325357034, 3.955937655876553]
  yaw_deg: -17.86374148754252
  height: 5.872298273193254
  kind: building
  texture: 2
  u_offset: 6.978785743324104
- center: [4.717604454554478, -26.77805653439297]
  half_size: [2.7216535801307686, 3.306762265765799]
  yaw_deg: -17.756668644110537
  height: 11.463932184115981
  kind: building
  texture: 2
  u_offset: 1.9573390913470856
- center: [27.403924270149393, 2.7860451937514186]
  half_size: [4.718352035168646, 3.122619338119886]
  yaw_deg: 6.26439644608017
  height: 10.767759351726784
  kind: building
  texture: 3
  u_offset: 8.00361847408916
- center: [-22.72537625336213, 13.482774756646517]
  half_size: [4.395295489772614, 2.777541132052892]
  yaw_deg: 83.30781174398665
  height: 10.93681846552272
  kind: building
  texture: 3
  u_offset: 3.287243943152516
- center: [-13.688305955873563, -24.04366249458475]
  half_size: [2.1777970504299526, 5.9129067255895755]
  yaw_deg: -4.5529663983224555
  height: 9.002163758180338
  kind: building
  texture: 1
  u_offset: 7.812043701091561
- center: [-23.074182862824134, -13.908652454906205]
  half_size: [3.1385152666036134, 3.2995779457748573]
  yaw_deg: 78.07118177553104
  height: 12.22736328127353
  kind: building
  texture: 1
  u_offset: 0.7456158724014172
- center: [25.08667810746848, -8.697438720922106]
  half_size: [2.4874931173684223, 2.9210649590464106]
  yaw_deg: 28.358262135224926
  height: 6.2372541792143865
  kind: building
  texture: 0
  u_offset: 1.7732645056581842
- center: [-9.620903936440616, -0.9485126944661486]
  half_size: [0.9643636379680142, 1.0852079745352612]
  yaw_deg: 5.639721688754421
  height: 1.427927263102767
  kind: object
  texture: 2
  u_offset: 3.7588690230167865
- center: [9.456563956570259, -3.2802934944033253]
  half_size: [0.4570770405007391, 0.4131347978515394]
  yaw_deg: -4.550919125969703
  height: 1.2776890445883922
  kind: object
  texture: 2
  u_offset: 7.645564250699017
- center: [6.198629144472395, -5.892880078002516]
  half_size: [0.6829121373178055, 1.6681065184123365]
  yaw_deg: -6.329678884093762
  height: 2.5665696113919774
  kind: object
  texture: 3
  u_offset: 8.236603570269555
- center: [-7.902111561507949, 3.5542889725712308]
  half_size: [1.6196037365826368, 0.9977121890806392]
  yaw_deg: 16.92721670404558
  height: 0.912332149594576
  kind: object
  texture: 0
  u_offset: 9.715157064869674
- center: [-4.947979587708696, 7.4954976386708765]
  half_size: [0.6435934537212596, 1.4523620607103669]
  yaw_deg: 68.16025709950165
  height: 1.8519305983285674
  kind: object
  texture: 3
  u_offset: 5.334363144077061
- center: [6.826135671290411, 2.7391248885366837]
  half_size: [1.4484139010431583, 1.655563392492716]
  yaw_deg: 4.5578820393496375
  height: 2.2498186269053306
  kind: object
  texture: 3
  u_offset: 3.8530572893901804
boards:
- type: charuco
  squares: [10, 7]
  square_size: 0.08
  marker_size: 0.06
  dictionary: DICT_4X4_250
  first_marker: 0
  margin: 1
  px_per_square: 128
- type: charuco
  squares: [10, 7]
  square_size: 0.08
  marker_size: 0.06
  dictionary: DICT_4X4_250
  first_marker: 35
  margin: 1
  px_per_square: 128
- type: charuco
  squares: [10, 7]
  square_size: 0.08
  marker_size: 0.06
  dictionary: DICT_4X4_250
  first_marker: 70
  margin: 1
  px_per_square: 128
- type: charuco
  squares: [10, 7]
  square_size: 0.08
  marker_size: 0.06
  dictionary: DICT_4X4_250
  first_marker: 105
  margin: 1
  px_per_square: 128
