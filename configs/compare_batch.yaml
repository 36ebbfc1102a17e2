# mvba compare-batch: calibrating Ceres batch BA (pycolmap) and the comparisons.
# Every key is optional (these are the defaults); unknown keys are an error.
ceres:
  refine_focal_length: true       # refine fx, fy
  refine_principal_point: true    # refine cx, cy
  refine_extra_params: true       # refine distortion / EUCM alpha, beta
  refine_cam_from_rig: true       # refine cam_from_rig (camera 0 and the scale camera are held)
  loss: cauchy                    # trivial | huber | cauchy | soft_l1
  loss_scale_px: 1.5              # pixels where the robust loss starts to bend
  max_iterations: 100             # Ceres iterations per solve
  gradient_tolerance: 1.0e-10     # Ceres gradient tolerance
  function_tolerance: 1.0e-09     # Ceres relative cost decrease tolerance
  dense_schur_max_frames: 300     # DENSE_SCHUR up to this many frames (rig poses)
  num_threads: -1                 # -1: all cores
  datum_frame: -1                 # frame set held constant; -1: the first keyframe
  scale_camera: ''                # camera whose cam_from_rig carries the scale; '': farthest from cam0
  covariance: true                # covariances of poses, intrinsics, cam_from_rig
  variance_factor: a_priori       # a_priori (rig pixel_sigma) | a_posteriori (sigma0 of the fit)
  covariance_backend: numpy       # numpy (mvba, default) | pycolmap (estimate_ba_covariance)
  covariance_damping: 1.0e-08     # damping of the point blocks in the Schur complement
  frames: keyframes               # keyframes | registered (frame sets handed to COLMAP)
  max_ray_angle_deg: 88.0         # rays farther off the axis: mvba's camera model in Ceres (past 90 deg)
  far_point_distance: 1000.0      # m: finite points beyond are optimised as directions (on their sphere)
  far_point_radius: 1000000000000.0  # m: points at infinity lie on this sphere (directions)
  triangulate_at_infinity: true   # points at infinity whose rays meet: free finite points
  reject_sigma: 0.0               # > 0: observations this many robust sigmas off are rejected (counted), Ceres re-solves
  reject_floor: 0.2               # ... never below this fraction of the a-priori pixel sigma
  min_track_length: 2             # points with fewer usable observations are left out
  rig_prior: rig_yaml             # rig_yaml (rig.yaml's sigma blocks as residual blocks in Ceres; a rig.yaml without any: precision unknown, calibration held) | none (no prior: free self-calibration from the data alone)
  prior_pixel_sigma: a_priori     # pixel sigma weighing prior vs reprojections: a_priori (rig.yaml) | a_posteriori (robust sigma of the residuals)
  determined_ratio: 0.7071        # determined: a-posteriori sigma <= this x the prior's sigma
  hold_undetermined: true         # parameters with a prior the data do not determine are held (else: estimated with the prior)
  rig_prior_flag: 4.0             # a prior group (a camera's intrinsics / cam_from_rig) with max |w| above is flagged
  rig_prior_drop_flagged: true    # flagged groups lose their prior (largest |w| first) and Ceres re-solves
  gnss_priors: true               # a workspace reconstructed with gnss: priors: the same priors, no frame set held
  points_at_infinity: directions   # far points in Ceres: directions (on their sphere) | homogeneous (mvba's (x, w) on S^3, negative parallax representable)
mvba_batch: true                  # batch mode of mvba's ray solver (rig fixed)
mvba_batch_gnss_priors: true      # a workspace reconstructed with gnss: priors: the same priors in mvba's batch, no keyframe fixed
reference: true                   # pycolmap's own SIFT + matching + mapping on the images
reference_pipeline:
  matcher: sequential             # sequential | exhaustive
  overlap: 5                      # sequential: neighbouring images matched (per camera)
  max_num_features: 2048          # SIFT features per image
  use_rig: true                   # apply mvba's calibrated rig (apply_rig_config)
  refine_rig: false               # let COLMAP refine sensor_from_rig (its scale then drifts)
  refine_intrinsics: true         # let COLMAP refine focal length + extra parameters
  max_extra_param: 0.0            # COLMAP's "bogus camera" bound; 0: automatic (EUCM beta > 1)
  min_num_matches: 15             # minimum matches of an image pair
  init_min_tri_angle_deg: 4.0     # initial pair triangulation angle (COLMAP's default: 16)
  init_num_trials: 30             # initial pairs tried before giving up (COLMAP's default: 200)
  max_runtime_s: 900              # s: mapping is stopped after this (-1: no limit)
  ba_global_max_iterations: 25    # Ceres iterations per global BA (COLMAP's default: -1 = 100)
  ba_global_max_refinements: 2    # global BA refinement rounds (COLMAP's default: 5)
  num_threads: -1                 # -1: all cores
  seed: 0                         # COLMAP's PRNG seed
  frames: keyframes               # keyframes | all: frame sets whose images are used
groundtruth_max_dt: 0.02          # s: timestamps matched to groundtruth.txt within this
rpe_delta: 1                      # RPE over keyframe pairs this far apart
write_models: true                # write batch_ceres/ (model.npz, rig.yaml, colmap/, ceres.log)
plots: true                       # write compare_*.png
