# Frames of a video: match each frame with the next ones only, and share one camera.
camera:
  single_camera: true
match:
  pairs: sequential
  overlap: 10
mapper:
  init_min_tri_angle: 3.0
