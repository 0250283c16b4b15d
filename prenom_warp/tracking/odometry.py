"""The frame-to-keyframe alignment behind one interface, two backends.

- ``open3d``: ``open3d.pipelines.odometry.compute_rgbd_odometry`` with
  ``RGBDOdometryJacobianFromHybridTerm`` (CPU); its fitness is the number
  of correspondences in its information matrix (the translation block of
  ``sum G^T G`` counts one per correspondence) over the source's valid pixels.
- ``torch``: :func:`.dense.dense_odometry`, the same objective on any torch
  device (CUDA machines without open3d).

Both take an ``init`` ``T_keyframe_frame`` and return an :class:`Alignment`
of the frame (source) to the keyframe (target).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from prenom_warp.base.errors import InputValueError
from prenom_warp.base.frames import CameraIntrinsics, RGBDFrame
from .dense import OdometryConfig, RGBDPyramid, dense_odometry

__all__ = ["BACKENDS", "Alignment", "resolve_backend", "make_odometry", "TorchOdometry", "Open3DOdometry"]

BACKENDS = ("auto", "torch", "open3d")


@dataclass
class Alignment:
    """``ok`` (False: ``reason`` says why), ``T_target_source`` (4, 4), ``fitness`` (inlier fraction)."""

    ok: bool
    T_target_source: np.ndarray
    fitness: float
    reason: str = ""


def _open3d_available() -> bool:
    try:
        import open3d  # noqa: F401
    except ImportError:
        return False
    return True


def resolve_backend(backend: str, device="cpu") -> str:
    """The backend "auto" means: torch on every device.

    open3d's odometry is the reference the torch twin is tested against,
    but on the benchmark sequences the twin is the more accurate of the two
    at a similar CPU speed (the Cube Diorama room: ATE 0.03 cm against
    0.33 cm, the largest per-frame rotation error 0.08 degrees against
    1.03; docs/mapping.md, "Camera tracking"), so "auto" does not prefer
    open3d where it is installed.
    """
    if backend not in BACKENDS:
        raise InputValueError(f"tracking backend: expected one of {BACKENDS}, got {backend!r}")
    if backend == "open3d":
        if str(device) != "cpu":
            raise InputValueError(f"tracking backend open3d runs on the CPU only, not on {device!r} (use torch)")
        if not _open3d_available():
            raise InputValueError("tracking backend open3d: open3d is not installed (pip install open3d, or use torch)")
        return "open3d"
    return "torch"


def make_odometry(backend: str, intrinsics: CameraIntrinsics, config: OdometryConfig, device="cpu"):
    """An odometry object with ``prepare(frame)`` and ``align(source, target, init) -> Alignment``."""
    if backend == "open3d":
        return Open3DOdometry(intrinsics, config)
    if backend == "torch":
        return TorchOdometry(intrinsics, config, device)
    raise InputValueError(f"make_odometry: expected 'open3d' or 'torch', got {backend!r}")


def _finite_rigid(T: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(T))) and abs(np.linalg.det(T[:3, :3]) - 1.0) < 1e-3


class TorchOdometry:
    """:func:`.dense.dense_odometry` on ``device``; a frame is prepared as its RGBDPyramid."""

    def __init__(self, intrinsics: CameraIntrinsics, config: OdometryConfig = OdometryConfig(), device="cpu"):
        self.intrinsics, self.config, self.device = intrinsics, config, device

    def prepare(self, frame: RGBDFrame) -> RGBDPyramid:
        return RGBDPyramid(frame.rgb, frame.depth, self.intrinsics, self.config, self.device)

    def align(self, source: RGBDPyramid, target: RGBDPyramid, init: np.ndarray) -> Alignment:
        result = dense_odometry(source, target, init, self.config)
        if not _finite_rigid(result.T_target_source):
            return Alignment(False, result.T_target_source, 0.0, "diverged: the estimate is not a finite rigid transform")
        return Alignment(True, result.T_target_source, result.fitness)


class Open3DOdometry:
    """open3d's hybrid RGB-D odometry (CPU); a frame is prepared as (RGBDImage, valid pixel count)."""

    def __init__(self, intrinsics: CameraIntrinsics, config: OdometryConfig = OdometryConfig()):
        import open3d as o3d

        self._o3d = o3d
        k = intrinsics
        self.intrinsics, self.config = intrinsics, config
        self._camera = o3d.camera.PinholeCameraIntrinsic(k.width, k.height, k.fx, k.fy, k.cx, k.cy)
        self._option = o3d.pipelines.odometry.OdometryOption(
            o3d.utility.IntVector([int(n) for n in config.iterations]), config.depth_diff_max, config.depth_min, config.depth_max
        )
        self._jacobian = o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm()

    def prepare(self, frame: RGBDFrame):
        o3d = self._o3d
        colour = o3d.geometry.Image(np.ascontiguousarray(np.round(frame.rgb * 255.0).astype(np.uint8)))
        depth = o3d.geometry.Image(np.ascontiguousarray(frame.depth, dtype=np.float32))
        image = o3d.geometry.RGBDImage.create_from_color_and_depth(
            colour, depth, depth_scale=1.0, depth_trunc=self.config.depth_max, convert_rgb_to_intensity=True
        )
        n_valid = int(np.count_nonzero((frame.depth > self.config.depth_min) & (frame.depth < self.config.depth_max)))
        return image, n_valid

    def align(self, source, target, init: np.ndarray) -> Alignment:
        (src, n_valid), (tgt, _) = source, target
        success, T, info = self._o3d.pipelines.odometry.compute_rgbd_odometry(
            src, tgt, self._camera, np.asarray(init, dtype=np.float64), self._jacobian, self._option
        )
        T = np.asarray(T).copy()
        if not success:
            return Alignment(False, T, 0.0, "open3d odometry reported no success (too few correspondences or a singular system)")
        if not _finite_rigid(T):
            return Alignment(False, T, 0.0, "diverged: the estimate is not a finite rigid transform")
        return Alignment(True, T, float(np.asarray(info)[5, 5]) / max(n_valid, 1))
