# Cameras with known intrinsics and negligible distortion (e.g. a calibrated rig):
# give K with --intrinsics K.txt or --camera-params; it is kept fixed in bundle adjustment.
camera:
  camera_model: PINHOLE
bundle_adjust:
  refine_intrinsics: false
