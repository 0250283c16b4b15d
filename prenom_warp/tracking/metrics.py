"""Trajectory errors: absolute trajectory error (ATE) after a rigid alignment, relative pose error (RPE).

The definitions of Sturm et al. (IROS 2012, the TUM RGB-D benchmark): the
ATE aligns the estimated camera positions to the ground truth's with the
rigid transform that minimises their squared distances (Horn / Kabsch; here
scipy's ``Rotation.align_vectors`` on the centred positions) and reports the
root mean square of the remaining position errors; the RPE compares each
frame-to-frame motion ``inv(T_i) T_{i+delta}`` of the estimate with the
ground truth's, a rotation angle in degrees and a translation in metres per
frame pair. Poses are camera-to-world (4, 4), metres (docs/design.md).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from prenom_warp.base.errors import InputValueError

__all__ = ["rigid_alignment", "absolute_trajectory_error", "relative_pose_errors", "trajectory_errors"]


def _poses(poses, name: str) -> np.ndarray:
    array = np.asarray(poses, dtype=np.float64)
    if array.ndim != 3 or array.shape[1:] != (4, 4):
        raise InputValueError(f"{name}: expected (n, 4, 4) camera-to-world poses, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise InputValueError(f"{name}: contains NaN or inf")
    return array


def _pair(estimate, truth) -> tuple[np.ndarray, np.ndarray]:
    estimate, truth = _poses(estimate, "estimate"), _poses(truth, "truth")
    if len(estimate) != len(truth):
        raise InputValueError(f"estimate and truth: expected as many poses, got {len(estimate)} and {len(truth)}")
    if len(estimate) == 0:
        raise InputValueError("estimate and truth: no poses")
    return estimate, truth


def rigid_alignment(points, target) -> np.ndarray:
    """(4, 4) rigid transform ``T`` minimising ``sum |T points_i - target_i|^2`` (no scale).

    Args:
        points, target: (n, 3) positions, paired by row. With fewer than three
            points (or collinear ones) the rotation is not unique; scipy
            returns one of the minimisers.
    """
    points, target = np.asarray(points, dtype=np.float64), np.asarray(target, dtype=np.float64)
    if points.shape != target.shape or points.ndim != 2 or points.shape[1] != 3:
        raise InputValueError(f"rigid_alignment: expected two (n, 3) arrays, got {points.shape} and {target.shape}")
    mu_p, mu_t = points.mean(axis=0), target.mean(axis=0)
    T = np.eye(4)
    if len(points) > 1 and np.ptp(points, axis=0).max() > 0:
        # align_vectors(a, b) rotates b onto a: the Kabsch solution on centred clouds.
        rotation, _ = Rotation.align_vectors(target - mu_t, points - mu_p)
        T[:3, :3] = rotation.as_matrix()
    T[:3, 3] = mu_t - T[:3, :3] @ mu_p
    return T


def absolute_trajectory_error(estimate, truth, align: bool = True) -> dict:
    """ATE of camera positions: RMSE, mean, median, max (metres) after the rigid alignment.

    Args:
        estimate, truth: (n, 4, 4) camera-to-world poses of the same frames.
        align: align the estimate rigidly first (False: compare as they are,
            for trajectories that share their world frame by construction).

    Returns:
        ``rmse_m``, ``mean_m``, ``median_m``, ``max_m``, ``n_frames`` and
        ``alignment`` (the (4, 4) transform applied to the estimate, as a list).
    """
    estimate, truth = _pair(estimate, truth)
    T = rigid_alignment(estimate[:, :3, 3], truth[:, :3, 3]) if align else np.eye(4)
    aligned = estimate[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
    errors = np.linalg.norm(aligned - truth[:, :3, 3], axis=1)
    return dict(
        rmse_m=float(np.sqrt(np.mean(errors**2))),
        mean_m=float(errors.mean()),
        median_m=float(np.median(errors)),
        max_m=float(errors.max()),
        n_frames=int(len(errors)),
        alignment=T.tolist(),
    )


def relative_pose_errors(estimate, truth, delta: int = 1) -> dict:
    """Per-pair RPE of the motions over ``delta`` frames: rotation (degrees) and translation (metres).

    Returns:
        ``rotation_deg`` and ``translation_m`` ((n - delta,) lists), their
        ``*_rmse``, ``*_mean`` and ``*_max``, and ``delta``. Empty lists (and
        None statistics) for fewer than ``delta + 1`` frames.
    """
    estimate, truth = _pair(estimate, truth)
    if isinstance(delta, bool) or not isinstance(delta, (int, np.integer)) or delta < 1:
        raise InputValueError(f"delta: expected a positive integer, got {delta!r}")
    motion_est = np.linalg.inv(estimate[:-delta]) @ estimate[delta:]
    motion_true = np.linalg.inv(truth[:-delta]) @ truth[delta:]
    error = np.linalg.inv(motion_true) @ motion_est
    rotation = np.degrees(Rotation.from_matrix(error[:, :3, :3]).magnitude()) if len(error) else np.zeros(0)
    translation = np.linalg.norm(error[:, :3, 3], axis=1)
    result = dict(delta=int(delta), rotation_deg=rotation.tolist(), translation_m=translation.tolist())
    for name, values in (("rotation_deg", rotation), ("translation_m", translation)):
        result[f"{name}_rmse"] = float(np.sqrt(np.mean(values**2))) if len(values) else None
        result[f"{name}_mean"] = float(values.mean()) if len(values) else None
        result[f"{name}_max"] = float(values.max()) if len(values) else None
    return result


def trajectory_errors(estimate, truth, delta: int = 1, per_frame: bool = False, align: bool = True) -> dict:
    """ATE and RPE in one JSON-safe dict (``ate`` and ``rpe``); per-pair lists only with ``per_frame``."""
    rpe = relative_pose_errors(estimate, truth, delta)
    if not per_frame:
        rpe = {k: v for k, v in rpe.items() if not isinstance(v, list)}
    ate = absolute_trajectory_error(estimate, truth, align)
    return dict(ate=ate, rpe=rpe)
