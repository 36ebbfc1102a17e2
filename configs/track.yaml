# mvba track: defaults of every setting (mvba.tracking.config.TrackConfig); docs/tracking.md
# explains the method. Copy, edit and pass with --config; unknown keys are an error.
detect:  # detection and bucketing
  grid: [12, 8]  # buckets across x down (cells span the whole image)
  max_per_cell: 3  # feature cap per bucket (spreads features over the circle)
  quality_level: 0.002  # goodFeaturesToTrack quality, relative to the image's best corner
  min_distance_px: 8.0  # minimum distance between features (new and existing)
  block_size: 5  # Shi-Tomasi structure-tensor window (px)
  mask_erosion_px: 8  # features stay this far inside the valid-FOV mask
  redetect_every: 4  # detect in empty buckets at least every N frames
  redetect_below: 0.85  # ... or when the feature count fell below this fraction of the last count after detection
klt:  # frame-to-frame tracking
  window_px: 15  # LK window side (odd, px)
  levels: 3  # pyramid levels above the base image
  max_iterations: 20  # LK iterations per level
  epsilon: 0.02  # LK stop when the update is below this (px)
  min_eigenvalue: 0.0001  # LK drops points whose gradient matrix is weaker (cv2 minEigThreshold)
  fb_threshold_px: 0.5  # forward-backward error above which a track ends (px)
  template_px: 11  # affine refinement against the feature's first patch: template side (odd px; 0 = off)
  template_iterations: 4  # inverse-compositional Gauss-Newton iterations per frame
  template_sigma_px: 0.0  # Gaussian weighting of the template around the feature (px; 0 = uniform)
  template_min_ncc: 0.8  # a track whose patch no longer matches its template (NCC) ends
  template_max_shift_px: 1.5  # ... or whose refinement moves it further from the KLT result
  reanchor_scale: 1.6  # the template is re-taken when its affine scale leaves [1/s, s]
  split_threshold_px: 0.3  # a track ends when a template quadrant alone would move this far (patch across an occluding edge; 0 = off)
  max_gap_frames: 2  # missing/dark frames a camera may skip and keep its tracks
outliers:  # ray-based MSAC rejection
  enabled: true  # run the check (off: keep every KLT track)
  frame_gap: 4  # short check: reference frame t - frame_gap, every frame
  long_gap: 16  # long check (catches slowly sliding tracks, e.g. on occlusion edges): reference t - long_gap
  long_every: 2  # ... run every N frames; observations are final only after long_gap frames
  three_view: true  # long check also with frame t - long_gap/2: one static point must explain all three rays
  three_view_threshold_px: 2.0  # largest residual of the three-ray triangulation (px units)
  threshold_px: 1.5  # MSAC inlier threshold (Sampson angle on the sphere, in pixel units of the ray sigma)
  rotation_threshold_px: 4.0  # threshold when the baseline is too small for E (rotation-only model)
  min_parallax_px: 1.5  # below this 80th-percentile parallax the motion counts as pure rotation
  min_tracks: 12  # fewer common tracks: skip the check this frame
  min_inlier_ratio: 0.5  # a best model explaining fewer tracks is not trusted (no rejection)
  max_hypotheses: 256  # MSAC hypothesis budget (drawn in vectorised batches)
  batch: 32  # hypotheses scored per batch (early stop by the RANSAC bound)
  confidence: 0.999  # RANSAC termination confidence
association:  # stereo association
  enabled: true  # associate features between the rig's stereo pairs
  min_depth_m: 0.5  # nearest point searched (the curve runs from here to infinity)
  sample_step_px: 0.7  # spacing of NCC samples along the curve (px, partner image)
  max_samples: 640  # cap on samples per curve
  patch_px: 9  # NCC patch side (odd, px), warped by the local ray-to-ray map
  refine_px: 11  # template side of the affine sub-pixel refinement (odd, px)
  ncc_threshold: 0.85  # minimum normalised cross-correlation of the best sample
  uniqueness: 0.6  # (1 - best) <= uniqueness * (1 - second best away from the peak)
  peak_exclusion_px: 3.0  # samples this close to the best are not 'second best'
  lr_threshold_px: 1.5  # left-right check: the back-search must land this close to the start
  merge_radius_px: 2.0  # a match this close to a partner feature joins that feature
  min_texture: 4.0  # patch standard deviation (grey levels) below which no search is made
  epipolar_threshold_px: 2.0  # associated pairs drifting off the calibrated epipolar curve are split
  retry_every: 10  # unassociated older features are searched again every N frames
  max_per_pair: 150  # search budget per pair and direction per frame
dark_mean: 10.0  # an image whose valid area has a lower mean grey level is 'dark'
dark_std: 3.0  # ... or a lower standard deviation ('textureless'); its tracks pause
frame_rate: 20.0  # Hz for timestamps when the sequence has no timestamps.txt (videos use their own rate)
allow_missing_frames: false  # cameras with different frame names: error (False) or gaps in frame_status (True)
checkpoint_every: 200  # frame sets between checkpoints of the resumable partial output
preview_every: 10  # with --preview: one picture every N frame sets
threads: 2  # worker threads for per-camera work (OpenCV releases the GIL)
seed: 0  # seed of every random choice (MSAC samples)
