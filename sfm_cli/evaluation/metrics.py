"""Accuracy of camera poses against ground truth: similarity alignment, errors, pose AUC.

    est = {img.name: (img.R, img.t) for img in rec.images.values()}
    res = evaluate_poses(est, read_gt(path))      # gt values (K, R, t) or (R, t)
    res["num_registered"], res["rotation_error_deg"]["median"], res["auc"][3]

Poses are world-to-camera (``x_cam = R @ X + t``), as everywhere in the package.
"""

from __future__ import annotations

import itertools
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
    """Per pair of gt images: max(relative rotation error, relative translation angle), in
    degrees; inf where an image of the pair is not in ``est``."""
    names = sorted(gt)
    errors = []
    for a, b in itertools.combinations(names, 2):
        if a not in est or b not in est:
            errors.append(float("inf"))
            continue
        (Ra, ta), (Rb, tb) = _pose(est[a]), _pose(est[b])
        (Ga, ga), (Gb, gb) = _pose(gt[a]), _pose(gt[b])
        R_rel, G_rel = Rb @ Ra.T, Gb @ Ga.T
        t_rel, g_rel = tb - R_rel @ ta, gb - G_rel @ ga
        # rotation_angle_deg(A, B) is the angle of A @ B.T: here of R_rel.T @ G_rel.
        errors.append(max(float(rotation_angle_deg(R_rel.T, G_rel.T)),
                          vector_angle_deg(t_rel, g_rel)))
    return errors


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
