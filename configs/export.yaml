# mvba export: how a workspace's model is written (`mvba export WS --format F --out P -c this`).
# Every key is optional (these are the defaults); unknown keys are an error.
frames: registered          # COLMAP: registered (every frame set with a pose) | keyframes
far_points: leave_out       # COLMAP: leave_out (far points and points at infinity not in the model, listed in far_points.json) | sphere (on far_point_radius, ids in far_points.json)
far_point_radius: 100000.0  # m: COLMAP "sphere": far points placed on this sphere around the rig centre
far_point_distance: 1000.0  # m: COLMAP: finite points farther than this from the rig centre are far points
max_ray_angle_deg: 88.0     # COLMAP: observations farther off the optical axis are left out (COLMAP projects through x/z)
ply_far_radius: 0.0         # PLY: sphere of far points (m); 0: automatic
ply_binary: true            # PLY: binary (else ASCII)
images: null                # COLMAP and PLY: the sequence (folder, video, ROS bag) whose images colour the points (median over each point's keyframe observations); null: grey by height
bag_topics: null            # with a ROS bag as images: {cam0: /cam0/image_raw, ...} (as track's bag_topics)
