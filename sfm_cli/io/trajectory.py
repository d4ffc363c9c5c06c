"""Camera trajectories in the formats of odometry tools (evo, the TUM and KITTI benchmarks):
writers, the TUM reader, and the time of each frame.

    times, rule = frame_times(names, fps=10.0)     # seconds per image name, and how
    write_tum(path, times, R, t)                   # "timestamp tx ty tz qx qy qz qw" lines
    write_kitti(path, R, t)                        # 12 numbers a line: [R_wc | C], row-major
    times, R, t = read_tum(path)

Both formats hold the camera-to-world pose: the camera centre C = -R^T t and the rotation
R_wc = R^T of our world-to-camera (R, t), in our world frame and units. TUM's quaternion is
Hamilton's, written x y z w (scalar last); KITTI's lines have no time and no name, one a
frame in time order.

The time of a frame (:func:`frame_times`): with a frame rate, the number its name holds (the
frames of a video are named by their index in the stream, ``000042.png``) over the rate;
without one, the number of a name that is one (a TUM RGB-D frame is named by its time,
``1305031102.175304.png``); otherwise the image's rank in name order. The frames of a video
carry their presentation times in ``TIMES_FILE`` beside them, which come first (see
``commands.evaluate.image_times``).
"""

from __future__ import annotations

from pathlib import Path, PurePath

import numpy as np

from ..errors import SfmError
from ..geometry.rotation import quaternion_to_rotmat, rotmat_to_quaternion
from .files import atomic_path

TUM_HEADER = "timestamp tx ty tz qx qy qz qw"
# Beside the frames `sfm frames` writes: {"video", "fps", "times": {frame name: seconds}}.
TIMES_FILE = "frames.json"


def _number(name: str) -> float | None:
    try:
        value = float(PurePath(name).stem)
    except ValueError:
        return None
    return value if np.isfinite(value) else None  # "nan.png" names no time


def frame_times(names: list[str], fps: float | None = None) -> tuple[np.ndarray, str]:
    """Per image name (in the given order), its time in seconds; and which rule gave it:
    ``"index / fps"``, ``"name"`` or ``"rank"`` (see the module's docstring)."""
    numbers = [_number(n) for n in names]
    if fps is not None:
        if fps <= 0:
            raise SfmError(f"the frame rate must be positive, not {fps}")
        bad = [n for n, v in zip(names, numbers) if v is None or v != int(v)]
        if bad:
            raise SfmError(f"with a frame rate, image names must be frame numbers "
                           f"(000042.png): {', '.join(bad[:5])} are not")
        return np.array(numbers, np.float64) / fps, "index / fps"
    if names and all(v is not None for v in numbers):
        return np.array(numbers, np.float64), "name"
    return np.argsort(np.argsort(names, kind="stable")).astype(np.float64), "rank"


def camera_to_world(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R_wc (N, 3, 3), C (N, 3)) of world-to-camera R (N, 3, 3), t (N, 3)."""
    R_wc = np.swapaxes(np.asarray(R, np.float64), 1, 2)
    return R_wc, -np.einsum("nij,nj->ni", R_wc, np.asarray(t, np.float64))


def write_tum(path: Path, times: np.ndarray, R: np.ndarray, t: np.ndarray) -> None:
    """A TUM trajectory file of world-to-camera poses, one line a pose in the given order."""
    R_wc, C = camera_to_world(R, t)
    q = rotmat_to_quaternion(R_wc)  # w x y z
    rows = np.column_stack([times, C, q[:, 1:], q[:, :1]])
    with atomic_path(Path(path)) as tmp:
        np.savetxt(tmp, rows, fmt="%.9f", header=TUM_HEADER, comments="# ")


def write_kitti(path: Path, R: np.ndarray, t: np.ndarray) -> None:
    """A KITTI odometry poses file of world-to-camera poses, one line a pose."""
    R_wc, C = camera_to_world(R, t)
    rows = np.concatenate([R_wc, C[:, :, None]], axis=2).reshape(-1, 12)
    with atomic_path(Path(path)) as tmp:
        np.savetxt(tmp, rows, fmt="%.9e")


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times (N,), R (N, 3, 3), t (N, 3)) world-to-camera of a TUM trajectory file, in file
    order; ``#`` lines are comments. An error names the file and the first bad line."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError as err:
        raise SfmError(f"{path}: not a text file ({err.reason})") from None
    rows = []
    for number, line in enumerate(lines, start=1):
        text = line.split("#")[0].replace(",", " ").split()
        if not text:
            continue
        try:
            values = [float(v) for v in text]
        except ValueError:
            values = []
        if len(values) != 8 or not np.all(np.isfinite(values)):
            raise SfmError(f"{path}, line {number}: expected 8 numbers ({TUM_HEADER}), "
                           f"got {line.strip()!r}")
        rows.append(values)
    if not rows:
        raise SfmError(f"{path}: no poses (lines of {TUM_HEADER})")
    v = np.array(rows)
    R_wc = quaternion_to_rotmat(np.column_stack([v[:, 7], v[:, 4:7]]))
    R = np.swapaxes(R_wc, 1, 2)
    return v[:, 0], R, -np.einsum("nij,nj->ni", R, v[:, 1:4])


def associate(times: np.ndarray, reference: np.ndarray, max_difference: float) -> np.ndarray:
    """Per time, the index of the nearest ``reference`` time within ``max_difference`` s,
    or -1 (as TUM's associate.py, one to one: a reference time serves its nearest time only)."""
    times, reference = np.asarray(times, np.float64), np.asarray(reference, np.float64)
    order = np.argsort(reference, kind="stable")
    ref = reference[order]
    pos = np.clip(np.searchsorted(ref, times), 1, max(len(ref) - 1, 1))
    before, after = ref[pos - 1], ref[np.minimum(pos, len(ref) - 1)]
    pick = np.where(np.abs(times - before) <= np.abs(after - times), pos - 1,
                    np.minimum(pos, len(ref) - 1))
    gap = np.abs(ref[pick] - times)
    match = np.where(gap <= max_difference, order[pick], -1)
    # one to one: where several times take one reference, only the nearest keeps it
    taken = match >= 0
    by_gap = np.lexsort((gap, match))
    first = by_gap[np.r_[True, match[by_gap][1:] != match[by_gap][:-1]]]
    keep = np.zeros(len(times), bool)
    keep[first] = True
    return np.where(taken & keep, match, -1)
