"""SIFT keypoints and RootSIFT descriptors of one decoded image, in COLMAP's conventions.

    kp, desc, colors = extract(pixels, detection_options(opts.detect))

SIFT is OpenCV's (``cv2.SIFT_create``), on the gray image resized with INTER_AREA so that its
larger side is at most ``max_image_size`` (OpenCV doubles it internally for the first octave,
as COLMAP does; ``enable_precise_upscale`` is on, otherwise OpenCV's doubling shifts every
keypoint of that octave by a quarter pixel). Thresholds, mapped from COLMAP's (VLFeat's)
definitions:

- COLMAP's ``peak_threshold`` is the minimum |DoG| of an extremum of an image in [0, 1].
  OpenCV rejects an extremum when ``|DoG| * nOctaveLayers < contrastThreshold`` (also in [0, 1]
  units), so ``contrastThreshold = peak_threshold * nOctaveLayers`` (3 layers, as COLMAP's
  octave_resolution). OpenCV's own default of 0.04 finds far fewer keypoints than COLMAP's.
- ``edge_threshold`` is the same ratio r of principal curvatures in both (default 10).

``max_num_features`` keeps the keypoints of the largest scales, as COLMAP does (descriptors are
computed for those only). OpenCV's own ``nfeatures`` keeps the strongest responses instead,
which in a busy image (foliage, gravel) are its finest grain: on sceaux-castle's 100_7110,
88013 keypoints of which the 8192 strongest matched 100_7109 with 31 inliers of E, the 8192
largest with 1008 (pycolmap: 1300). Where the octaves at and above the image's resolution hold
``max_num_features`` keypoints, none of the doubled first octave's (the smallest scales) is
kept: those octaves are detected on the image halved, a quarter of the pixels.

An image of weak texture (a dark, smooth object) yields few keypoints at the peak threshold:
as OpenSfM does (``feature_min_frames``), an image with fewer than ``min_num_features`` is
detected again with the threshold lowered, down to ``MIN_PEAK_THRESHOLD_FACTOR`` of it, and
keeps the ``min_num_features`` strongest. OpenCV's keypoints at a threshold are those of a
lower threshold with a larger response, so one second pass stands for lowering it step by
step until the count is reached.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from ..options import DetectOptions

N_OCTAVE_LAYERS = 3
# The weakest peak threshold a weakly textured image is detected again with, as a fraction of
# peak_threshold: a tenth still finds extrema well above the noise of 8-bit images after the
# first octave's blur, where lower ones start to pick grain.
MIN_PEAK_THRESHOLD_FACTOR = 0.1
DETECTOR = f"opencv-sift {cv2.__version__} precise-upscale largest-scales coarse-from-half"
# Up to this many pixels per wanted feature, an image is detected and described in one pass
# (see _detect_and_compute): 640 x 480 images of 1,500 keypoints 0.18 -> 0.14 s. Above, it
# would describe every keypoint of a busy image for the cap's few (sceaux-castle's 2832 x
# 2128: 49,186 keypoints, two passes 2.4 s, one 3.7 s).
ONE_PASS_MAX_PIXELS_PER_FEATURE = 256


def detection_options(opts: DetectOptions) -> dict[str, Any]:
    """The options the keypoints depend on (stored in features.h5; ``jobs`` is not one)."""
    return {"max_image_size": int(opts.max_image_size),
            "max_num_features": int(opts.max_num_features),
            "min_num_features": int(opts.min_num_features),
            "peak_threshold": float(opts.peak_threshold),
            "edge_threshold": float(opts.edge_threshold),
            "detector": DETECTOR}


def detector_summary(params: dict[str, Any]) -> dict[str, Any]:
    """The OpenCV SIFT settings that ``params`` (see :func:`detection_options`) map to."""
    return {"name": DETECTOR, "n_octave_layers": N_OCTAVE_LAYERS,
            "contrast_threshold": params["peak_threshold"] * N_OCTAVE_LAYERS,
            "edge_threshold": params["edge_threshold"]}


def root_sift(desc: np.ndarray) -> np.ndarray:
    """SIFT (N, 128) float -> RootSIFT uint8 as COLMAP stores it (L1, sqrt, *512, clip 255)."""
    d = np.asarray(desc, dtype=np.float32).reshape(-1, 128)
    d = np.maximum(d, 0)
    d = d / np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
    return np.clip(np.rint(np.sqrt(d) * 512.0), 0, 255).astype(np.uint8)


def detection_image(gray: np.ndarray, full_size: tuple[int, int], max_size: int) -> np.ndarray:
    """``gray`` resized so that the larger side of the full-resolution image is ``max_size``.

    The detection size depends on the full size only, so an image decoded reduced (see
    :class:`sfm_cli.io.images.DecodedImage`) is detected at the same size as a full decode.
    """
    w, h = full_size
    if max(w, h) <= max_size:
        return gray
    scale = max_size / max(w, h)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    if size == (gray.shape[1], gray.shape[0]):
        return gray
    return cv2.resize(gray, size, interpolation=cv2.INTER_AREA)


def opencv_sift(gray: np.ndarray, params: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV SIFT of ``gray``: rows (x, y, size, angle, response) float64 in OpenCV's pixels,
    strongest first, and their SIFT descriptors (N, 128) float32."""
    n_max = int(params["max_num_features"])
    n_min = min(int(params["min_num_features"]), n_max)
    peak = float(params["peak_threshold"])
    edge = float(params["edge_threshold"])
    kps, desc = _detect_and_compute(gray, n_max, peak, edge, largest=True)
    if len(kps) < n_min:
        # Fewer than the floor: all of the first pass are among the strongest n_min here.
        kps, desc = _detect_and_compute(gray, n_min, peak * MIN_PEAK_THRESHOLD_FACTOR, edge,
                                        largest=False)
    if not kps or desc is None:
        return np.zeros((0, 5)), np.zeros((0, 128), np.float32)
    raw = np.array([(k.pt[0], k.pt[1], k.size, k.angle, k.response) for k in kps],
                   dtype=np.float64)
    # strongest first, ties broken by position so that the order never depends on threads
    order = np.lexsort((raw[:, 3], raw[:, 2], raw[:, 1], raw[:, 0], -raw[:, 4]))[:n_max]
    return raw[order], desc[order]


def _detect_and_compute(gray: np.ndarray, n_max: int, peak_threshold: float,
                        edge_threshold: float, largest: bool) -> tuple[Any, Any]:
    """OpenCV's keypoints (a tuple) and descriptors (None without keypoints): at most
    ``n_max``, those of the largest scales (``largest``) or of the strongest responses."""
    detector = cv2.SIFT_create(
        nfeatures=0 if largest else n_max, nOctaveLayers=N_OCTAVE_LAYERS,
        contrastThreshold=peak_threshold * N_OCTAVE_LAYERS,
        edgeThreshold=edge_threshold, sigma=1.6, enable_precise_upscale=True)
    if not largest:
        kps, desc = detector.detectAndCompute(gray, None)
        return kps or (), desc
    # Described in the pass that detects them where the image is likely to give at most n_max
    # keypoints: a separate pass would build the Gaussian pyramid again. A larger image is
    # described after the choice, only its kept keypoints. The descriptors are the same.
    if gray.size <= n_max * ONE_PASS_MAX_PIXELS_PER_FEATURE:
        kps, desc = detector.detectAndCompute(gray, None)
    else:
        kps, desc = _coarse_keypoints(detector, gray, n_max), None
        if kps is None:
            kps = detector.detect(gray, None)
    if len(kps) > n_max:
        keep = _largest_scales(kps, n_max)
        kps = [kps[i] for i in keep]
        desc = None if desc is None else desc[keep]
    if not kps:
        return (), None
    if desc is None:
        kps, desc = detector.compute(gray, kps)
    return kps or (), desc


def _largest_scales(kps, count: int) -> np.ndarray:
    """Indices of the ``count`` keypoints of largest size, ties broken by response and
    position so that the choice never depends on threads."""
    rows = np.array([(k.size, k.response, k.pt[0], k.pt[1]) for k in kps])
    return np.lexsort((rows[:, 3], rows[:, 2], -rows[:, 1], -rows[:, 0]))[:count]


def _coarse_keypoints(detector: Any, gray: np.ndarray, n_max: int) -> list | None:
    """The keypoints of the octaves at and above the image's own resolution, detected on the
    image halved (whose doubled first octave is that resolution): OpenCV always doubles the
    image first, and that octave holds three quarters of the pyramid's pixels but only the
    smallest scales, which the largest-scale choice drops whenever the coarser octaves hold
    ``n_max`` keypoints. Then the ``n_max`` largest in the image's pixels, their octave one
    up, to be described on the image itself; None when the halved image has fewer."""
    h, w = gray.shape[:2]
    half = cv2.resize(gray, ((w + 1) // 2, (h + 1) // 2), interpolation=cv2.INTER_AREA)
    coarse = detector.detect(half, None)
    if len(coarse) < n_max:
        return None
    sx, sy = w / half.shape[1], h / half.shape[0]
    kps = []
    for i in _largest_scales(coarse, n_max):
        k = coarse[i]
        # OpenCV packs the octave (a signed byte), layer and sub-layer offset into one int and
        # shifts the octave the same way for its doubled image
        packed = (k.octave & ~255) | ((k.octave + 1) & 255)
        kps.append(cv2.KeyPoint((k.pt[0] + 0.5) * sx - 0.5, (k.pt[1] + 0.5) * sy - 0.5,
                                k.size * (sx + sy) / 2, k.angle, k.response, packed))
    return kps


def colmap_keypoints(raw: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """OpenCV keypoint rows of :func:`opencv_sift` -> (N, 4) float32 (x, y, scale, orientation) in
    COLMAP's full-resolution pixels, the detection image being ``sx``, ``sy`` times smaller."""
    kp = np.empty((len(raw), 4), np.float32)
    kp[:, 0] = (raw[:, 0] + 0.5) * sx
    kp[:, 1] = (raw[:, 1] + 0.5) * sy
    kp[:, 2] = raw[:, 2] / 2.0 * (sx + sy) / 2.0  # OpenCV's size is the diameter 2 sigma
    kp[:, 3] = np.deg2rad(raw[:, 3])
    return kp


def keypoint_colors(img: np.ndarray, kp: np.ndarray, reduction: int) -> np.ndarray:
    """(N, 3) uint8 colours of ``img`` (decoded at 1/``reduction``) under full-resolution
    keypoints ``kp``: the pixel of ``x_full / r`` in img's COLMAP coordinates."""
    h_img, w_img = img.shape[:2]
    ix = np.clip(np.floor(kp[:, 0] / reduction).astype(np.int64), 0, w_img - 1)
    iy = np.clip(np.floor(kp[:, 1] / reduction).astype(np.int64), 0, h_img - 1)
    colors = img[iy, ix]
    if colors.ndim == 1:
        colors = np.repeat(colors[:, None], 3, axis=1)
    return np.ascontiguousarray(colors, dtype=np.uint8)


def in_mask(keypoints: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """(N,) bool: which keypoints (COLMAP pixels, full resolution) fall on a pixel of the
    mask ``keep`` (H, W) bool that is True. As COLMAP's MaskKeypoints: the pixel is the
    keypoint's coordinates truncated; one outside the mask is dropped."""
    ix = np.floor(keypoints[:, 0]).astype(np.int64)
    iy = np.floor(keypoints[:, 1]).astype(np.int64)
    h, w = keep.shape
    inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    out = np.zeros(len(keypoints), bool)
    out[inside] = keep[iy[inside], ix[inside]]
    return out


def extract(img: np.ndarray, params: dict[str, Any], full_size: tuple[int, int] | None = None,
            reduction: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SIFT of a decoded image: keypoints (N,4) float32, descriptors (N,128) uint8, colors.

    ``img`` may be the file decoded at 1/``reduction`` of its ``full_size`` (w, h) (see
    :class:`sfm_cli.io.images.DecodedImage`); keypoints are in full-resolution pixels anyway
    and colors are sampled from ``img``.
    """
    h_img, w_img = img.shape[:2]
    gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    gray = detection_image(gray, full_size or (w_img, h_img), int(params["max_image_size"]))
    raw, desc = opencv_sift(gray, params)
    if not len(raw):
        return (np.zeros((0, 4), np.float32), np.zeros((0, 128), np.uint8),
                np.zeros((0, 3), np.uint8))
    # COLMAP coordinates scale exactly by src/dst for cv2.resize and by r for libjpeg's
    # reduction (ceil(w / r) pixels: w / w_img would be off when r does not divide w)
    kp = colmap_keypoints(raw, reduction * w_img / gray.shape[1], reduction * h_img / gray.shape[0])
    return kp, root_sift(desc), keypoint_colors(img, kp, reduction)
