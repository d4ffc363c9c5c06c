# The benchmark's data sets: `python scripts/bench.py` runs ours and pycolmap on each, in each
# setting, alternating. Paths are relative to the repository. `known_K` gives the camera as
# `intrinsics` (a K.txt) or `camera_params` (PINHOLE, COLMAP order); `no_intrinsics` gives
# nothing (EXIF or the 1.2 x size prior, refined). `gt` may be absent (no accuracy columns).
# `ours` (optional): variants of `sfm run`, label -> extra arguments, each measured as a system.
datasets:
  - name: sample_data
    images: sample_data/images
    gt: sample_data/gt
    intrinsics: sample_data/K.txt
    centre_unit: [m, 1.0]
  - name: middlebury-templeSparseRing
    images: ../shared/datasets/middlebury-templeSparseRing/images
    gt: ../shared/datasets/middlebury-templeSparseRing/templeSR_par.txt
    camera_params: "1520.4,1525.9,302.32,246.87"
    centre_unit: [m, 1.0]
  - name: strecha-fountain-P11
    images: ../shared/datasets/strecha-fountain-P11/images
    gt: ../shared/datasets/strecha-fountain-P11/gt
    intrinsics: ../shared/datasets/strecha-fountain-P11/K.txt
    centre_unit: [mm, 1000.0]
  - name: strecha-Herz-Jesus-P8
    images: ../shared/datasets/strecha-Herz-Jesus-P8/images
    gt: ../shared/datasets/strecha-Herz-Jesus-P8/gt
    intrinsics: ../shared/datasets/strecha-Herz-Jesus-P8/K.txt
    centre_unit: [mm, 1000.0]
  - name: strecha-entry-P10
    images: ../shared/datasets/strecha-entry-P10/images
    gt: ../shared/datasets/strecha-entry-P10/gt
    intrinsics: ../shared/datasets/strecha-entry-P10/K.txt
    centre_unit: [mm, 1000.0]
  - name: bundler-kermit
    images: ../shared/datasets/bundler-kermit/images
    settings: [no_intrinsics]
  - name: sceaux-castle
    images: ../shared/datasets/sceaux-castle/images
    intrinsics: ../shared/datasets/sceaux-castle/K.txt
  - name: strecha-castle-P19
    images: ../shared/datasets/strecha-castle-P19/images
    gt: ../shared/datasets/strecha-castle-P19/gt
    intrinsics: ../shared/datasets/strecha-castle-P19/K.txt
    centre_unit: [mm, 1000.0]
  - name: middlebury-templeRing
    images: ../shared/datasets/middlebury-templeRing/images
    gt: ../shared/datasets/middlebury-templeRing/templeR_par.txt
    camera_params: "1520.4,1525.9,302.32,246.87"
    centre_unit: [m, 1.0]
  - name: middlebury-dinoRing
    images: ../shared/datasets/middlebury-dinoRing/images
    gt: ../shared/datasets/middlebury-dinoRing/dinoR_par.txt
    camera_params: "3310.4,3325.5,316.73,200.55"
    centre_unit: [m, 1.0]
  - name: kitti-vo-seq1
    images: ../shared/datasets/kitti-vo-seq1/images
    gt: ../shared/datasets/kitti-vo-seq1/poses.txt
    camera_params: "707.0912,707.0912,601.8873,183.1104"  # calib.txt's P0
    centre_unit: [m, 1.0]
    settings: [known_K]
    ours:
      klt: [--config, configs/video.yaml]
      sift-sequential: [--config, configs/video.yaml, --tracker, sift]
  - name: kitti-vo-seq2
    images: ../shared/datasets/kitti-vo-seq2/images
    gt: ../shared/datasets/kitti-vo-seq2/poses.txt
    # the datasets README's K: the frames and poses fit it, not the 718.856 of this
    # sequence's calib.txt (docs/DECISIONS.md, "kitti-vo: the K of seq2")
    camera_params: "707.0912,707.0912,601.8873,183.1104"
    centre_unit: [m, 1.0]
    settings: [known_K]
    ours:
      klt: [--config, configs/video.yaml]
      sift-sequential: [--config, configs/video.yaml, --tracker, sift]
settings: [known_K, no_intrinsics]
