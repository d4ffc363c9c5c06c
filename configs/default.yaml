# Every option of sfm-cli with its default. Pass a file like this one with
# --config FILE (any subset of it); command-line flags override the file.

pipeline:
  tracker: sift  # what `sfm run` makes features.h5 and matches.h5 with: sift (detect + match) or klt (track: corners tracked frame to frame)

camera:
  camera_model: SIMPLE_RADIAL  # COLMAP camera model of the cameras
  camera_params: ''  # known intrinsics, comma-separated in COLMAP's order
  intrinsics: ''  # file with a 3x3 K (rows on lines) or a COLMAP cameras.txt
  single_camera: null  # share one camera between all images (default: when sizes and EXIF agree)
  camera_per_folder: false  # one camera per sub-folder of the images (COLMAP's single_camera_per_folder)
  default_focal_factor: 1.2  # focal prior as a factor of the larger image side

detect:
  max_image_size: 3200  # images are resized so their larger side is at most this
  max_num_features: 8192  # keep at most this many keypoints per image (the largest)
  min_num_features: 1024  # images with fewer keypoints are detected again with a lower peak threshold
  peak_threshold: 0.0066  # SIFT contrast threshold (COLMAP's peak threshold)
  edge_threshold: 10.0  # SIFT edge threshold
  jobs: 0  # parallel workers for detection (0: the number of cores)
  mask_path: ''  # folder of masks, COLMAP's convention: <image name>.png of the image's size, black (0) = no keypoints there; an image without one is not masked

match:
  pairs: auto  # auto (exhaustive up to exhaustive_max_images, retrieval above), exhaustive, sequential, retrieval, spatial (nearest by EXIF GPS), or a file of 'name0 name1' lines
  overlap: 10  # sequential pairs: match each image with the next N
  quadratic_overlap: false  # sequential pairs: also match each image with the images 2^k after it (k < overlap), as COLMAP's sequential matcher
  loop_closure: false  # sequential pairs: also match every loop_closure_period-th image with its num_neighbors most similar images more than overlap frames away (retrieval); --tracker klt: the same over the keyframes (see track.loop_closure)
  loop_closure_period: 10  # sequential pairs with loop_closure: query every N-th image
  num_neighbors: 10  # retrieval pairs: match each image with its N most similar images; spatial pairs: with its N nearest by GPS
  transitive_rounds: 2  # retrieval pairs: then this many rounds of transitive pairs (images that share a verified partner), each matched before the next is chosen
  transitive_per_image: 5  # transitive pairs: at most this many new partners per image and round, those with the most verified partners in common first
  exhaustive_max_images: 100  # auto pairs: exhaustive up to this many images, retrieval above
  ratio: 0.8  # Lowe's ratio test threshold
  mutual: true  # keep only mutual nearest neighbours
  max_error: 4.0  # RANSAC inlier threshold in pixels
  confidence: 0.9999  # RANSAC confidence
  min_inliers: 15  # pairs with fewer verified inliers are dropped
  preemptive_features: 1200  # exhaustive pairs: match a pair fully only when the N largest-scale features of each image give at least preemptive_matches putative matches (VisualSFM's preemptive matching); a pair whose images have at most N features, or under 2 N in geometric mean (the test would cost over a quarter of the full matching), and other pair modes, are matched fully; 0: every pair fully
  preemptive_matches: 8  # preemptive matching: the putative matches a pair needs
  jobs: 0  # worker threads for matching and verification (0: the number of cores)

frames:
  fps: 0.0  # video input: take this many frames per second of video (0: see num_frames)
  num_frames: 0  # video input: take this many frames, evenly spaced (0 with fps 0: every frame)
  max_blur: 0.5  # video input: drop a frame whose sharpness (variance of the Laplacian) is more than this fraction below the median of its 2 neighbours on each side (1: keep all)

track:
  max_corners: 2000  # klt: corners tracked at most per frame
  grid_cells: 8  # klt: new corners are spread over a grid of N x N cells
  corner_quality: 0.01  # klt: Shi-Tomasi quality level (of the best corner)
  corner_distance: 10.0  # klt: minimum distance between corners (px)
  flow_window: 15  # klt: Lucas-Kanade window side (px)
  flow_levels: 3  # klt: pyramid levels above the image
  max_fb_error: 3.0  # klt: forward-backward check, largest distance (px)
  max_track_error: 1.5  # klt: RANSAC threshold of each frame pair (px)
  anchor_max_shift: 3.0  # klt: at each keyframe a track is aligned (affine) to its patch in the keyframe it was anchored in; it ends if that moves it more than this from where the frame-to-frame tracking put it (px; 0: no alignment)
  anchor_min_zncc: 0.8  # klt: below this correlation with its anchor patch a track is anchored anew
  keyframe_parallax: 20.0  # klt: a new keyframe once the median displacement since the last one reaches this (px)
  keyframe_tracked: 0.7  # klt: or once fewer than this fraction of the last keyframe's tracks survive
  keyframe_window: 5  # klt: verify each keyframe with the next N keyframes
  descriptor_size: 12.0  # klt: keypoint size of the RootSIFT descriptors (px)
  loop_closure: false  # klt: also match every loop_closure_period-th keyframe with its num_neighbors most similar keyframes (retrieval on the RootSIFT descriptors) that no track links to it, where the camera comes back
  loop_closure_period: 10  # klt with loop_closure: query every N-th keyframe
  num_neighbors: 10  # klt with loop_closure: the keyframes matched per query

mapper:
  seed: 0  # random seed of every RANSAC, so that a run is reproducible
  max_rotation_error: 5.0  # drop pairs whose rotation disagrees with the view graph's loops by more (deg)
  init_min_inliers: 100  # initial pair: at least this many E inliers
  init_min_tri_angle: 4.0  # initial pair: median triangulation angle (deg)
  init_max_h_ratio: 0.8  # initial pair: at most this fraction of H inliers
  min_tri_angle: 1.5  # points need at least this triangulation angle (deg)
  max_reproj_error: 4.0  # observations with a larger error (px) are rejected
  abs_pose_max_error: 8.0  # PnP RANSAC inlier threshold (px)
  abs_pose_min_inliers: 30  # an image needs this many PnP inliers to register
  abs_pose_min_inlier_ratio: 0.25  # and this fraction of its 2D-3D matches
  abs_pose_min_inliers_confirmed: 12  # or this many, when the pose agrees with a verified pair with a registered image: its two-view pose (rotation within 2 deg, baseline direction within 10 deg) or 80 % of its inliers within 4 px of the epipolar geometry of the two poses
  local_ba_images: 6  # local bundle adjustment: the new image and N-1 neighbours
  global_ba_growth: 0.1  # global bundle adjustment when the model grew by this
  global_ba_function_tolerance: 1.0e-05  # global bundle adjustments while registering stop when an iteration lowers the cost by less than this fraction, those refining a prior's intrinsics once these move no projection by 1e-4 px (else at 1e-6, as the final adjustment)
  registration_principal_points: true  # choose the prior cameras whose principal point is refined at each global adjustment while registering, by the final adjustment's test (bundle_adjust.principal_point_max_std), not only at the end
  min_model_size: 3  # keep further models with at least this many images
  max_models: 10  # stop seeding new models after this many

bundle_adjust:
  loss: cauchy  # robust loss: trivial, huber, soft_l1 or cauchy
  loss_scale: 1.0  # scale of the robust loss in pixels
  max_iterations: 100  # Levenberg-Marquardt iterations at most
  filter_max_reproj_error: 2.0  # final filtering: drop observations with a larger error (px) and adjust again
  filter_min_tri_angle: 1.5  # final filtering: drop points below this angle (deg)
  refine_focal: true  # refine focal lengths (for cameras whose K is a prior)
  refine_principal_point: false  # refine principal points in every adjustment
  principal_point_max_std: 1.0  # final adjustment: refine a prior's principal point where the data determine it to this standard deviation (px); 0: never
  refine_distortion: true  # refine distortion parameters
  refine_intrinsics: false  # refine known intrinsics too
