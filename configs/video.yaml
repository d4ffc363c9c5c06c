# Frames of a video (or a video file): track corners from frame to frame (`sfm track`)
# instead of detecting and matching SIFT, and share one camera.
pipeline:
  tracker: klt
camera:
  single_camera: true
# with --tracker sift: match each frame with the next ones only
match:
  pairs: sequential
  overlap: 10
mapper:
  init_min_tri_angle: 3.0
  # a sequence grows by one image at a time: a global adjustment each time the model doubled
  # (kitti-vo-seq1 and seq2: 8 instead of 17, the same final accuracy)
  global_ba_growth: 1.0
