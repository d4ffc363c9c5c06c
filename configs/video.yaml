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
