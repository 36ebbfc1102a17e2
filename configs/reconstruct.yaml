# mvba reconstruct: defaults of every setting (mvba.reconstruction.ReconstructConfig);
# docs/incremental_ba.md explains the method. Copy, edit and pass with --config; unknown keys
# are an error.
keyframes:  # keyframe selection
  min_distance: 1.0  # rig moved at least this far since the last keyframe (m)
  min_rotation_deg: 15.0  # or turned at least this much (degrees)
  min_mapped_tracks: 40  # or fewer mapped tracks than this are still seen (inliers)
  min_mapped_fraction: 0.3  # or fewer than this fraction of the last keyframe's count
  max_frames: 0  # or this many frame sets passed (0: no limit)
init:  # map initialisation
  search_frames: 30  # look for the first usable frame set among the first N
  min_points: 30  # stereo points (accepted intersections) needed
  min_finite_points: 15  # of which finite (not at infinity)
  relative_pose_min_parallax_deg: 2.0  # rig without stereo pairs: median parallax needed
  relative_pose_min_tracks: 40  # rig without stereo pairs: tracks common to both frames
  max_iterations: 30  # LM iterations that converge the initial map
  new_segments: true  # map lost for good (no mapped track seen again): start a new map (segment) from stereo pairs; the model holds the largest segment, report.json every segment
  segment_min_frames: 5  # a new segment with fewer registered frame sets: dropped
resection:  # per frame set
  kernel: huber  # robust IRLS kernel
  outlier_k: 3.5  # rays off by more than this many sigma are eliminated
  max_iterations: 10  # IRLS iteration limit
  min_inliers: 12  # fewer inlier rays: the frame set is not registered
  min_inlier_ratio: 0.3  # fewer inliers than this fraction of mapped rays: failure
  max_sigma0: 3.0  # a posteriori sigma0 above this: failure (wrong pose)
  ransac_threshold_k: 3.5  # gP3P RANSAC inlier threshold (sigma)
  ransac_max_iterations: 2000  # gP3P RANSAC sample limit
intersection:  # new points
  max_normalized_error: 4.0  # a ray off by more than this many sigma is an outlier
  infinity_k: 3.0  # a point is finite only if Xh > infinity_k * sigma(Xh)
  retries: 1  # re-intersect without the outlier rays this many times
ba:  # incremental/batch BA
  robust_kernel: huber  # IRLS kernel on whitened ray residuals
  robust_k: 4.0  # kernel constant (sigma; inliers (Rayleigh) stay at weight 1)
  reject_sigma: 8.0  # factors with |residual| above this many sigma are switched off
  readmit_sigma: 4.0  # a switched-off factor comes back below this many sigma
  relin_threshold: 0.5  # re-linearise a variable when delta moves its rays by > this (sigma, RMS)
  wildfire_threshold: 0.05  # back-substitute points of poses whose update changed by > this (sigma)
  max_iterations_per_update: 1  # re-linearise + solve rounds per incremental update (iSAM2: 1)
  min_point_conditioning: 1.0e-12  # H_ll eigenvalue ratio below which a point is singular (off)
  batch_max_iterations: 50  # Levenberg-Marquardt iterations of the batch mode
  batch_tolerance: 1.0e-10  # batch stops when the relative cost decrease is below this
  schur_bucket: 8  # points grouped by first/last keyframe // this for the Schur GEMMs
  blas_threads: 1  # BLAS threads for the dense algebra (None: library default)
  schur_merge: 1.5  # Schur buckets summed densely first when their blocks exceed this x their union's (0: never)
  refactor_threads: 1  # BLAS threads for re-factorisations of >= refactor_threads_rows rows (2: idle 2-core machines only)
  refactor_threads_rows: 256
  pose_wildfire_threshold: 0.001  # pose back-substitution stops below this change (sigma)
  profile_chunk: 32  # keyframes per dense chunk of the profile Cholesky
  reduced_system: profile  # profile (block profile, partial re-factorisation) or dense (reference)
  pcg_tolerance: 0.001  # CG with a partly stale factor where cheaper than re-factorising (sigma); 0: off (always re-factorise)
  relin_test: relative  # absolute (iSAM2) or relative: skip re-linearising a common motion of poses and points
  relin_absolute_limit: 4.0  # relative test: re-linearise anyway above this delta (sigma, RMS)
  hold_at_infinity: false  # hold points whose step would take Xh below 0 on the plane at infinity (docs/incremental_ba.md)
  infinity_release_sigma: 0.0  # ... and free them when their data ask for more parallax than this (sigma)
  relin_skip: 10  # iSAM2's relinearizeSkip: the re-linearisation check at every N-th update only
  relin_budget: 0  # at most this many factors re-linearised per check (0: no limit)
  relin_spread: 100000  # a check's re-linearisation spread over the next updates, newest keyframes first, at most this much work each (re-linearised + affected points' factors + 60 per re-factorised row); 0: all at once
  relin_spread_updates: 3  # ... over at most this many following updates (the rest waits for the next check, tested again)
ba_gate_sigma: 12.0  # rays farther from their prediction (Mahalanobis) skip the BA
final_updates: 3  # extra incremental updates (no new factors) at the end
final_relin_threshold: 0.2  # ... with this re-linearisation threshold (sigma)
batch: true  # also run the batch mode of the solver (inc vs batch)
refine_frames: true  # re-resect non-keyframes against the final map
constant_velocity: true  # resection prior: previous pose + last motion
point_uncertainty: true  # resection: ray sigma includes the point's uncertainty
min_registered_fraction: 0.5  # fewer registered frame sets: fail, write nothing
infinity_k: 3.0  # output: point at infinity if |Xh| <= k sigma(Xh)
far_sphere_radius: null  # points.ply: far points on this sphere (m; None: auto)
gnss:  # GNSS position (and INS attitude) priors in the incremental BA (docs/georeferencing.md); path "" = off
  path: ""  # gnss.csv of the flight; the map is then in the local ENU frame of its first fix
  antenna_in_rig: [0.0, 0.0, 0.0]  # antenna in the rig frame (m): the lever arm
  time_offset_s: 0.0  # added to the GNSS clock to reach the sequence's
  max_gap_s: null  # longest fix spacing interpolated (null: 2.5 x the median spacing)
  min_keyframes: 5  # keyframes with a fix before the map is moved into ENU
  min_keyframes_with_attitude: 2  # ... where every fix has an INS attitude
  max_rotation_sigma_deg: 0.5  # ... and the fixes fix its orientation to this
  huber_k: 3.0  # the priors' Huber kernel (sigma)
  reject_k: 5.0  # a fix this far (sigma) from its pose gets no prior
  use_attitude: true  # INS attitude columns of gnss.csv as attitude priors too
  all_fixes: true  # every registered frame set's fix, carried to its keyframe (false: keyframes' own)
images: null  # points.ply coloured from this sequence's images (mvba run sets it)
bag_topics: null  # ... a ROS bag's {camera: topic}
plots: true  # write PNG plots
seed: 0  # seed of every random choice (RANSAC)
ray_weighting: isotropic  # BA ray factors: isotropic (scalar ray_sigma) | exact (the 2x2 square-root information of the pixel noise)
