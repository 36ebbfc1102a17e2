# Defaults of `mvba calibrate` (mvba.calibration.config.CalibrationConfig; a test keeps the two
# equal). Copy, edit and pass with --config; command-line options (--model) win over the file.
model: OPENCV_FISHEYE          # camera model of every camera: OPENCV_FISHEYE, EUCM, PINHOLE, OPENCV
camera_models: {}              # per-camera overrides, e.g. {cam2: EUCM} (same as --model cam2=EUCM)
cameras: []                    # camera folders of IMAGES_DIR in rig order ([]: every sub-folder with images; same as --cameras)
reference_camera: null         # camera whose frame is the rig frame (null: the first folder)
fix_params: []                 # parameters held constant: "k4" (every camera) or "cam1.k4"
pixel_sigma: 0.3               # prior std of a detected corner (px); weights the ray residuals
rig_pixel_sigma: 0.5           # pixel_sigma written to rig.yaml (noise of tracked points)
min_corners: 8                 # views with fewer detected corners are not used
subpix_half_window: 5          # cornerSubPix half window (px); shrunk where corners are dense
chessboard_fallback: sb        # when findChessboardCorners fails: sb, sb_exhaustive or none
workers: 0                     # detection threads (0: one per core)
weighting: covariance          # ray residual whitening: covariance (2x2) or isotropic (scalar)
loss: huber                    # robust kernel: huber, cauchy or none
loss_scale: 3.0                # kernel width in robust std of the whitened residuals
covariance: sandwich           # sigma of the result: sandwich (from the residuals, per corner) or white
outlier_view_factor: 4.0       # views with RMS > factor x median RMS ...
outlier_view_min_px: 1.0       # ... and above this many pixels are rejected
outlier_corner_factor: 5.0     # corners with error > factor x robust std ...
outlier_corner_min_px: 0.3     # ... and above this many pixels are removed
max_rejection_rounds: 3        # adjust / reject rounds
max_iterations: 100            # Levenberg-Marquardt iterations per adjustment
tolerance: 1.0e-10             # relative cost decrease that ends an adjustment
correlation_warning: 0.95      # warn for parameter pairs with |rho| above this
max_ray_angle_deg: null        # FOV written to rig.yaml (null: image border, <= widest corner + 5 deg)
plots: true                    # write calibration_*.png next to rig.yaml
extra_targets: []              # calibration room: target files of the boards besides --target
#                                (distinct chessboards, told apart by corner counts, or ChArUco
#                                boards with disjoint marker ids), docs/calibration.md
