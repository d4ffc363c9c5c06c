"""The commands that are not stages (`sfm info`, `sfm export`, ...), one module each."""

# `sfm export --format`: the formats, named here so that the CLI lists them without loading
# the writers.
EXPORT_FORMATS = ("colmap-text", "colmap-bin", "ply", "nerfstudio", "bundler", "nvm", "colmap-db",
                  "tum", "kitti")
