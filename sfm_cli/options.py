"""Options of every stage: one dataclass per stage, one field per knob with its default.

Each field's ``help`` metadata is its one-line documentation, used by the CLI's ``--help``
and by ``configs/default.yaml``. ``check()`` rejects nonsense before any work starts.

    opts = load_config(Path("configs/calibrated.yaml"))   # Options: .detect, .match, ...
    opts.match.ratio = 0.75                              # flags override the file
    save_config(opts, ws.config_path)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .errors import SfmError
from .io.files import atomic_path


def opt(default: Any, help: str) -> Any:
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata={"help": help})
    return field(default=default, metadata={"help": help})


@dataclass
class CameraOptions:
    camera_model: str = opt("SIMPLE_RADIAL", "COLMAP camera model of the cameras")
    camera_params: str = opt("", "known intrinsics, comma-separated in COLMAP's order")
    intrinsics: str = opt("", "file with a 3x3 K (rows on lines) or a COLMAP cameras.txt")
    single_camera: bool | None = opt(
        None, "share one camera between all images (default: when sizes and EXIF agree)")
    camera_per_folder: bool = opt(
        False, "one camera per sub-folder of the images (COLMAP's single_camera_per_folder)")
    default_focal_factor: float = opt(1.2, "focal prior as a factor of the larger image side")

    def check(self) -> None:
        # Imported here, not at the top: the table's module loads numpy, and the CLI imports
        # this module before it parses anything (`sfm --help` stays free of numpy).
        from .geometry import camera_models

        if self.camera_model not in camera_models.PROJECTED_MODELS:
            raise SfmError(f"unknown camera model {self.camera_model!r}; "
                           f"known: {', '.join(camera_models.PROJECTED_MODELS)}")
        if self.camera_params:
            values = parse_camera_params(self.camera_params)
            expected = camera_models.param_names(self.camera_model)
            if len(values) != len(expected):
                raise SfmError(
                    f"--camera-params has {len(values)} values but {self.camera_model} takes "
                    f"{len(expected)}: {', '.join(expected)}")
            if camera_models.has_nonpositive_focal(self.camera_model, values):
                raise SfmError(f"--camera-params: the focal length must be positive, "
                               f"got {self.camera_params}")
        if self.intrinsics and not Path(self.intrinsics).is_file():
            raise SfmError(f"--intrinsics {self.intrinsics}: no such file")
        if self.default_focal_factor <= 0:
            raise SfmError("default_focal_factor must be positive")
        if self.camera_per_folder and self.single_camera is not None:
            raise SfmError("--camera-per-folder and --single-camera/--no-single-camera exclude "
                           "each other: give one")


def parse_camera_params(text: str) -> list[float]:
    try:
        return [float(v) for v in text.replace(";", ",").split(",") if v.strip()]
    except ValueError as err:
        raise SfmError(f"--camera-params {text!r} is not a comma-separated list of numbers") \
            from err


@dataclass
class DetectOptions:
    max_image_size: int = opt(3200, "images are resized so their larger side is at most this")
    max_num_features: int = opt(8192, "keep at most this many keypoints per image (the largest)")
    min_num_features: int = opt(
        1024, "images with fewer keypoints are detected again with a lower peak threshold")
    peak_threshold: float = opt(0.0066, "SIFT contrast threshold (COLMAP's peak threshold)")
    edge_threshold: float = opt(10.0, "SIFT edge threshold")
    jobs: int = opt(0, "parallel workers for detection (0: the number of cores)")
    mask_path: str = opt(
        "", "folder of masks, COLMAP's convention: <image name>.png of the image's size, "
        "black (0) = no keypoints there; an image without one is not masked")

    def check(self) -> None:
        if self.mask_path and not Path(self.mask_path).is_dir():
            raise SfmError(f"--mask-path {self.mask_path}: no such folder")
        if self.max_image_size < 16:
            raise SfmError("max_image_size must be at least 16")
        if self.max_num_features < 8:
            raise SfmError("max_num_features must be at least 8")
        if self.jobs < 0:
            raise SfmError("jobs must be >= 0")


# The pair modes of MatchOptions.pairs besides a pairs file (features/pairs.py).
PAIR_MODES = ("auto", "exhaustive", "sequential", "retrieval", "spatial")


@dataclass
class MatchOptions:
    pairs: str = opt("auto", "auto (exhaustive up to exhaustive_max_images, retrieval above), "
                     "exhaustive, sequential, retrieval, spatial (nearest by EXIF GPS), or a "
                     "file of 'name0 name1' lines")
    overlap: int = opt(10, "sequential pairs: match each image with the next N")
    quadratic_overlap: bool = opt(
        False, "sequential pairs: also match each image with the images 2^k after it "
        "(k < overlap), as COLMAP's sequential matcher")
    loop_closure: bool = opt(
        False, "sequential pairs: also match every loop_closure_period-th image with its "
        "num_neighbors most similar images more than overlap frames away (retrieval); "
        "--tracker klt: the same over the keyframes (see track.loop_closure)")
    loop_closure_period: int = opt(10, "sequential pairs with loop_closure: query every N-th image")
    num_neighbors: int = opt(
        10, "retrieval pairs: match each image with its N most similar images; spatial "
        "pairs: with its N nearest by GPS")
    transitive_rounds: int = opt(
        2, "retrieval pairs: then this many rounds of transitive pairs (images that share a "
        "verified partner), each matched before the next is chosen")
    transitive_per_image: int = opt(
        5, "transitive pairs: at most this many new partners per image and round, those "
        "with the most verified partners in common first")
    exhaustive_max_images: int = opt(
        100, "auto pairs: exhaustive up to this many images, retrieval above")
    ratio: float = opt(0.8, "Lowe's ratio test threshold")
    mutual: bool = opt(True, "keep only mutual nearest neighbours")
    max_error: float = opt(4.0, "RANSAC inlier threshold in pixels")
    confidence: float = opt(0.9999, "RANSAC confidence")
    min_inliers: int = opt(15, "pairs with fewer verified inliers are dropped")
    preemptive_features: int = opt(
        1200, "exhaustive pairs: match a pair fully only when the N largest-scale features "
        "of each image give at least preemptive_matches putative matches (VisualSFM's "
        "preemptive matching); a pair whose images have at most N features, or under 2 N "
        "in geometric mean (the test would cost over a quarter of the full matching), and "
        "other pair modes, are matched fully; 0: every pair fully")
    preemptive_matches: int = opt(8, "preemptive matching: the putative matches a pair needs")
    jobs: int = opt(0, "worker threads for matching and verification (0: the number of cores)")

    def check(self) -> None:
        if not 0 < self.ratio <= 1:
            raise SfmError("ratio must be in (0, 1]")
        if self.pairs not in PAIR_MODES and not Path(self.pairs).is_file():
            raise SfmError(f"--pairs {self.pairs}: neither {', '.join(PAIR_MODES)} nor a file")
        if self.overlap < 1 or self.max_error <= 0 or self.min_inliers < 5:
            raise SfmError("overlap >= 1, max_error > 0 and min_inliers >= 5 are required")
        if self.preemptive_features < 0 or self.preemptive_matches < 1:
            raise SfmError("preemptive_features >= 0 and preemptive_matches >= 1 are required")
        if self.num_neighbors < 1 or self.loop_closure_period < 1 \
                or self.exhaustive_max_images < 2 or self.transitive_rounds < 0 \
                or self.transitive_per_image < 1:
            raise SfmError("num_neighbors >= 1, loop_closure_period >= 1, "
                           "exhaustive_max_images >= 2, transitive_rounds >= 0 and "
                           "transitive_per_image >= 1 are required")


@dataclass
class FramesOptions:
    fps: float = opt(0.0, "video input: take this many frames per second of video (0: see "
                     "num_frames)")
    num_frames: int = opt(0, "video input: take this many frames, evenly spaced (0 with fps 0: "
                          "every frame)")
    max_blur: float = opt(
        0.5, "video input: drop a frame whose sharpness (variance of the Laplacian) is more "
        "than this fraction below the median of its 2 neighbours on each side (1: keep all)")

    def check(self) -> None:
        if self.fps < 0 or self.num_frames < 0:
            raise SfmError("fps and num_frames must be >= 0")
        if self.fps > 0 and self.num_frames > 0:
            raise SfmError("give --fps or --num-frames, not both")
        if not 0 <= self.max_blur <= 1:
            raise SfmError("max_blur must be in [0, 1]")


TRACKERS = ("sift", "klt")


@dataclass
class PipelineOptions:
    tracker: str = opt("sift", "what `sfm run` makes features.h5 and matches.h5 with: sift "
                       "(detect + match) or klt (track: corners tracked frame to frame)")

    def check(self) -> None:
        if self.tracker not in TRACKERS:
            raise SfmError(f"unknown tracker {self.tracker!r}; known: {', '.join(TRACKERS)}")


@dataclass
class TrackOptions:
    max_corners: int = opt(2000, "klt: corners tracked at most per frame")
    grid_cells: int = opt(8, "klt: new corners are spread over a grid of N x N cells")
    corner_quality: float = opt(0.01, "klt: Shi-Tomasi quality level (of the best corner)")
    corner_distance: float = opt(10.0, "klt: minimum distance between corners (px)")
    flow_window: int = opt(15, "klt: Lucas-Kanade window side (px)")
    flow_levels: int = opt(3, "klt: pyramid levels above the image")
    max_fb_error: float = opt(3.0, "klt: forward-backward check, largest distance (px)")
    max_track_error: float = opt(1.5, "klt: RANSAC threshold of each frame pair (px)")
    anchor_max_shift: float = opt(
        3.0, "klt: at each keyframe a track is aligned (affine) to its patch in the keyframe "
        "it was anchored in; it ends if that moves it more than this from where the frame-to-"
        "frame tracking put it (px; 0: no alignment)")
    anchor_min_zncc: float = opt(
        0.8, "klt: below this correlation with its anchor patch a track is anchored anew")
    keyframe_parallax: float = opt(
        20.0, "klt: a new keyframe once the median displacement since the last one reaches "
        "this (px)")
    keyframe_tracked: float = opt(
        0.7, "klt: or once fewer than this fraction of the last keyframe's tracks survive")
    keyframe_window: int = opt(5, "klt: verify each keyframe with the next N keyframes")
    descriptor_size: float = opt(12.0, "klt: keypoint size of the RootSIFT descriptors (px)")
    # The names of match's retrieval options: one flag sets both (sfm run --loop-closure).
    loop_closure: bool = opt(
        False, "klt: also match every loop_closure_period-th keyframe with its num_neighbors "
        "most similar keyframes (retrieval on the RootSIFT descriptors) that no track links "
        "to it, where the camera comes back")
    loop_closure_period: int = opt(10, "klt with loop_closure: query every N-th keyframe")
    num_neighbors: int = opt(10, "klt with loop_closure: the keyframes matched per query")

    def check(self) -> None:
        if self.max_corners < 8 or self.grid_cells < 1 or self.flow_window < 5 \
                or self.flow_levels < 0:
            raise SfmError("max_corners >= 8, grid_cells >= 1, flow_window >= 5 and "
                           "flow_levels >= 0 are required")
        if not 0 < self.corner_quality < 1 or self.corner_distance <= 0:
            raise SfmError("corner_quality in (0, 1) and corner_distance > 0 are required")
        if not -1 <= self.anchor_min_zncc <= 1 or self.anchor_max_shift < 0:
            raise SfmError("anchor_min_zncc in [-1, 1] and anchor_max_shift >= 0 are required")
        if min(self.max_fb_error, self.max_track_error, self.descriptor_size) <= 0 \
                or self.keyframe_parallax < 0 or not 0 <= self.keyframe_tracked <= 1 \
                or self.keyframe_window < 1:
            raise SfmError("max_fb_error, max_track_error, descriptor_size > 0, "
                           "keyframe_parallax >= 0, keyframe_tracked in [0, 1] and "
                           "keyframe_window >= 1 are required")
        if self.loop_closure_period < 1 or self.num_neighbors < 1:
            raise SfmError("loop_closure_period >= 1 and num_neighbors >= 1 are required")


@dataclass
class MapperOptions:
    seed: int = opt(0, "random seed of every RANSAC, so that a run is reproducible")
    max_rotation_error: float = opt(
        5.0, "drop pairs whose rotation disagrees with the view graph's loops by more (deg)")
    init_min_inliers: int = opt(100, "initial pair: at least this many E inliers")
    init_min_tri_angle: float = opt(4.0, "initial pair: median triangulation angle (deg)")
    init_max_h_ratio: float = opt(0.8, "initial pair: at most this fraction of H inliers")
    min_tri_angle: float = opt(1.5, "points need at least this triangulation angle (deg)")
    max_reproj_error: float = opt(4.0, "observations with a larger error (px) are rejected")
    abs_pose_max_error: float = opt(8.0, "PnP RANSAC inlier threshold (px)")
    abs_pose_min_inliers: int = opt(30, "an image needs this many PnP inliers to register")
    abs_pose_min_inlier_ratio: float = opt(0.25, "and this fraction of its 2D-3D matches")
    abs_pose_min_inliers_confirmed: int = opt(
        12, "or this many, when the pose agrees with a verified pair with a registered "
        "image: its two-view pose (rotation within 2 deg, baseline direction within 10 deg) "
        "or 80 % of its inliers within 4 px of the epipolar geometry of the two poses")
    local_ba_images: int = opt(6, "local bundle adjustment: the new image and N-1 neighbours")
    global_ba_growth: float = opt(0.1, "global bundle adjustment when the model grew by this")
    global_ba_function_tolerance: float = opt(
        1e-5, "global bundle adjustments while registering stop when an iteration lowers the "
        "cost by less than this fraction, those refining a prior's intrinsics once these "
        "move no projection by 1e-4 px (else at 1e-6, as the final adjustment)")
    registration_principal_points: bool = opt(
        True, "choose the prior cameras whose principal point is refined at each global "
        "adjustment while registering, by the final adjustment's test "
        "(bundle_adjust.principal_point_max_std), not only at the end")
    min_model_size: int = opt(3, "keep further models with at least this many images")
    max_models: int = opt(10, "stop seeding new models after this many")

    def check(self) -> None:
        if self.min_tri_angle < 0 or self.max_reproj_error <= 0 or self.abs_pose_max_error <= 0:
            raise SfmError("angles must be >= 0 and errors > 0")
        if min(self.abs_pose_min_inliers, self.abs_pose_min_inliers_confirmed) < 4 \
                or self.local_ba_images < 2 or not 0 <= self.global_ba_function_tolerance < 1:
            raise SfmError("abs_pose_min_inliers >= 4, local_ba_images >= 2 and "
                           "0 <= global_ba_function_tolerance < 1 are required")


@dataclass
class BundleAdjustOptions:
    loss: str = opt("cauchy", "robust loss: trivial, huber, soft_l1 or cauchy")
    loss_scale: float = opt(1.0, "scale of the robust loss in pixels")
    max_iterations: int = opt(100, "Levenberg-Marquardt iterations at most")
    filter_max_reproj_error: float = opt(
        2.0, "final filtering: drop observations with a larger error (px) and adjust again")
    filter_min_tri_angle: float = opt(1.5, "final filtering: drop points below this angle (deg)")
    refine_focal: bool = opt(True, "refine focal lengths (for cameras whose K is a prior)")
    refine_principal_point: bool = opt(False, "refine principal points in every adjustment")
    principal_point_max_std: float = opt(
        1.0, "final adjustment: refine a prior's principal point where the data determine it "
        "to this standard deviation (px); 0: never")
    refine_distortion: bool = opt(True, "refine distortion parameters")
    refine_intrinsics: bool = opt(False, "refine known intrinsics too")

    def check(self) -> None:
        if self.loss not in ("trivial", "huber", "soft_l1", "cauchy"):
            raise SfmError(f"unknown loss {self.loss!r}")
        if self.loss_scale <= 0 or self.max_iterations < 1 or self.principal_point_max_std < 0:
            raise SfmError("loss_scale > 0, max_iterations >= 1 and principal_point_max_std >= 0 "
                           "are required")


@dataclass
class Options:
    """Every stage's options, one section per stage (the sections of the YAML files)."""

    pipeline: PipelineOptions = field(default_factory=PipelineOptions)
    camera: CameraOptions = field(default_factory=CameraOptions)
    detect: DetectOptions = field(default_factory=DetectOptions)
    match: MatchOptions = field(default_factory=MatchOptions)
    frames: FramesOptions = field(default_factory=FramesOptions)
    track: TrackOptions = field(default_factory=TrackOptions)
    mapper: MapperOptions = field(default_factory=MapperOptions)
    bundle_adjust: BundleAdjustOptions = field(default_factory=BundleAdjustOptions)

    def section(self, name: str) -> Any:
        return getattr(self, name)

    def as_dict(self, sections: Iterable[str] | None = None) -> dict[str, dict[str, Any]]:
        """The options as plain data (of ``sections`` only, if given), as reports record them."""
        names = SECTIONS if sections is None else sections
        return {name: dataclasses.asdict(self.section(name)) for name in names}

    def check(self) -> None:
        for name in SECTIONS:
            self.section(name).check()


# section name -> its dataclass, in the order of configs/default.yaml
SECTIONS: dict[str, type] = {f.name: f.default_factory for f in dataclasses.fields(Options)}


def load_config(path: Path | None) -> Options:
    """Options from a YAML file (sections as in configs/default.yaml), defaults elsewhere."""
    opts = Options()
    if path is None:
        return opts
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as err:
        raise SfmError(f"{path}: cannot read the config: {err}") from err
    if not isinstance(data, dict):
        raise SfmError(f"{path}: a config is a mapping of sections")
    for section, values in data.items():
        if section not in SECTIONS:
            raise SfmError(f"{path}: unknown section {section!r}; known: {', '.join(SECTIONS)}")
        names = {f.name for f in dataclasses.fields(SECTIONS[section])}
        for key, value in (values or {}).items():
            if key not in names:
                raise SfmError(f"{path}: unknown option {section}.{key}")
            setattr(opts.section(section), key, value)
    return opts


def save_config(opts: Options, path: Path) -> None:

    with atomic_path(path) as tmp:
        tmp.write_text(yaml.safe_dump(opts.as_dict(), sort_keys=False))


def default_config_text() -> str:
    """configs/default.yaml: every option with its default and its one-line help."""
    lines = ["# Every option of sfm-cli with its default. Pass a file like this one with",
             "# --config FILE (any subset of it); command-line flags override the file.", ""]
    for section, cls in SECTIONS.items():
        lines.append(f"{section}:")
        for f in dataclasses.fields(cls):
            value = yaml.safe_dump(f.default, default_flow_style=True).strip()
            value = value.removesuffix("\n...").removesuffix(" ...")
            lines.append(f"  {f.name}: {value}  # {f.metadata['help']}")
        lines.append("")
    return "\n".join(lines)
