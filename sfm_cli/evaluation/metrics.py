"""Accuracy of camera poses against ground truth: similarity alignment, errors, pose AUC.

    est = {img.name: (img.R, img.t) for img in rec.images.values()}
    res = evaluate_poses(est, read_gt(path))      # gt values (K, R, t) or (R, t)
    res["num_registered"], res["rotation_error_deg"]["median"], res["auc"][3]

Poses are world-to-camera (``x_cam = R @ X + t``), as everywhere in the package.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..geometry.rotation import rotation_angle_deg
from ..geometry.similarity import robust_align

Pose = tuple[np.ndarray, np.ndarray]  # (R 3x3 world-to-camera, t 3)

AUC_THRESHOLDS = (1, 3, 5, 10)


def vector_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle between two vectors, in degrees (0 if either is zero)."""
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        return 0.0
    return float(np.degrees(np.arccos(np.clip(a @ b / (na * nb), -1.0, 1.0))))


def pose_auc(errors: Sequence[float], thresholds: Sequence[float] = AUC_THRESHOLDS
             ) -> dict[float, float]:
    """Area under the recall-vs-error curve up to each threshold, in percent (0..100).

    The curve is the piecewise-linear one of SuperGlue / the Image Matching Challenge
    (recall i/n at the i-th smallest error); infinite errors are failures.
    """
    e = np.sort(np.asarray(errors, np.float64))
    if len(e) == 0:
        return {t: 0.0 for t in thresholds}
    recall = np.arange(1, len(e) + 1) / len(e)
    e, recall = np.r_[0.0, e], np.r_[0.0, recall]
    out = {}
    for t in thresholds:
        k = int(np.searchsorted(e, t))
        x, y = np.r_[e[:k], t], np.r_[recall[:k], recall[k - 1]]
        out[t] = float(100 * np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2) / t)
    return out


def error_statistics(v: np.ndarray) -> dict[str, float]:
    """Median, mean and max of errors; NaN for none (no errors is not a zero or an infinite
    error; strict JSON writes it as null)."""
    if len(v) == 0:
        return {"median": math.nan, "mean": math.nan, "max": math.nan}
    return {"median": float(np.median(v)), "mean": float(np.mean(v)), "max": float(np.max(v))}


def _pose(v: Sequence[np.ndarray]) -> Pose:
    """(R, t) of an ``(R, t)`` or a ``(K, R, t)`` tuple."""
    return np.asarray(v[-2], np.float64), np.asarray(v[-1], np.float64)


def relative_pose_errors(est: Mapping[str, Pose], gt: Mapping[str, Pose]) -> list[float]:
    """Per pair of gt images (in the order of itertools.combinations over the sorted names):
    max(relative rotation error, relative translation angle), in degrees; inf where an image
    of the pair is not in ``est``. Vectorised a row of pairs at a time: 1,600 images are
    1.3 M pairs, and the memory stays that of one row."""
    names = sorted(gt)
    found = np.array([name in est for name in names], bool)
    R, t = _stack([_pose(est[n]) if n in est else (np.eye(3), np.zeros(3)) for n in names])
    G, g = _stack([_pose(gt[n]) for n in names])
    rows = []
    for a in range(len(names) - 1):
        b = np.arange(a + 1, len(names))
        R_rel, G_rel = R[b] @ R[a].T, G[b] @ G[a].T
        t_rel, g_rel = t[b] - R_rel @ t[a], g[b] - G_rel @ g[a]
        # rotation_angle_deg(A, B) is the angle of A @ B.T: here of R_rel.T @ G_rel.
        rotation = rotation_angle_deg(np.swapaxes(R_rel, 1, 2), np.swapaxes(G_rel, 1, 2))
        error = np.maximum(rotation, _vector_angles_deg(t_rel, g_rel))
        error[~(found[a] & found[b])] = np.inf
        rows.append(error)
    return np.concatenate(rows).tolist() if rows else []


def _stack(poses: list[Pose]) -> tuple[np.ndarray, np.ndarray]:
    return (np.array([p[0] for p in poses], np.float64).reshape(-1, 3, 3),
            np.array([p[1] for p in poses], np.float64).reshape(-1, 3))


def _vector_angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row by row, vector_angle_deg of (k, 3) arrays (0 where either vector is zero)."""
    norms = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    cos = np.sum(a * b, axis=1) / np.where(norms > 0, norms, 1.0)
    return np.where(norms > 0, np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))), 0.0)


def path_length(gt: Mapping[str, Sequence[np.ndarray]]) -> float:
    """The length of the polyline through the gt camera centres in name order (the order of
    a sequence's frames)."""
    centres = np.array([-_pose(gt[n])[0].T @ _pose(gt[n])[1] for n in sorted(gt)])
    return float(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum()) if len(centres) > 1 \
        else 0.0


def trajectory_error(center_errors: np.ndarray, gt: Mapping[str, Sequence[np.ndarray]]
                     ) -> dict[str, float]:
    """The absolute trajectory error (RMS of the centre errors after the similarity
    alignment, gt units) and that error relative to the gt path length; NaN without errors
    or without a path."""
    length = path_length(gt)
    if len(center_errors) == 0:
        return {"rmse": math.nan, "path_length": length, "relative_to_path_length": math.nan}
    rmse = float(np.sqrt(np.mean(np.square(center_errors))))
    return {"rmse": rmse, "path_length": length,
            "relative_to_path_length": rmse / length if length > 0 else math.nan}


def evaluate_poses(
    est: Mapping[str, Sequence[np.ndarray]],
    gt: Mapping[str, Sequence[np.ndarray]],
    threshold: float | None = None,
) -> dict[str, Any]:
    """Compare estimated poses with ground truth (values ``(R, t)`` or ``(K, R, t)``).

    Estimated camera centres are aligned to the gt centres by ``robust_align`` (gauge:
    similarity); rotation errors are of ``R_est @ R_align.T`` vs ``R_gt``, centre errors are in
    gt units. Returns num_gt, num_registered, num_inliers, scale, per_image
    ``{name: {"rotation_error_deg", "center_error"}}``, rotation_error_deg and center_error
    (median/mean/max; NaN if fewer than 3 images are registered), trajectory_error (RMS of the
    centre errors, absolute and relative to the gt path length: see :func:`trajectory_error`)
    and auc ``{1,3,5,10: %}``.
    """
    common = sorted(set(est) & set(gt))
    res: dict[str, Any] = {"num_gt": len(gt), "num_registered": len(common), "num_inliers": 0,
                           "scale": float("nan"), "per_image": {}}
    rot_err, ctr_err = np.zeros(0), np.zeros(0)
    if len(common) >= 3:
        E = [_pose(est[n]) for n in common]
        G = [_pose(gt[n]) for n in common]
        c_est = np.array([-R.T @ t for R, t in E])
        c_gt = np.array([-R.T @ t for R, t in G])
        s, Ra, ta, inl = robust_align(c_est, c_gt, threshold)
        ctr_err = np.linalg.norm(s * c_est @ Ra.T + ta - c_gt, axis=1)
        rot_err = np.array([rotation_angle_deg(Re @ Ra.T, Rg)
                            for (Re, _), (Rg, _) in zip(E, G, strict=True)])
        res.update(num_inliers=int(inl.sum()), scale=s)
        res["per_image"] = {n: {"rotation_error_deg": float(r), "center_error": float(c)}
                            for n, r, c in zip(common, rot_err, ctr_err, strict=True)}
    res["rotation_error_deg"] = error_statistics(rot_err)
    res["center_error"] = error_statistics(ctr_err)
    res["trajectory_error"] = trajectory_error(ctr_err, gt)
    res["auc"] = pose_auc(relative_pose_errors(est, gt))
    return res
