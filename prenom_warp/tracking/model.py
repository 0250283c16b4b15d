"""The fused model the keyframes are aligned to: a voxel-averaged point cloud with normals, and frame-to-model ICP.

:class:`PointModel` fuses each keyframe's back-projected depth (every
``pixel_stride``-th pixel, normals from the depth map's neighbour
differences) into a world point cloud, one point per ``voxel`` cube (the
mean of the points and normals that fell into it). Aligning a new keyframe
to it, rather than only to the previous keyframe, bounds the drift that
chained frame-to-keyframe odometry accumulates (KinectFusion's
frame-to-model tracking, Newcombe et al. 2011).

Two ICPs, the same point-to-plane objective ``sum (n_m . (T v - m))^2``:

- :func:`align_to_model` (torch, any device): projective association as in
  KinectFusion, reversed: each model point ``m`` is projected into the frame
  at the current pose; the frame's vertex ``v`` at that pixel is its match
  if ``|T v - m| < max_distance``; Gauss-Newton for a left increment of
  ``T_world_camera`` with the Jacobian ``[n_m, (T v) x n_m]``.
- :func:`align_to_model_open3d`: open3d's ``registration_icp`` with
  ``TransformationEstimationPointToPlane``, the frame's points (voxel
  downsampled) against the model cloud (nearest neighbours in 3D).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from prenom_warp.base.errors import InputValueError
from prenom_warp.base.frames import CameraIntrinsics
from .dense import se3_exp, solve_step

__all__ = ["PointModel", "ModelAlignment", "frame_points", "align_to_model", "align_to_model_open3d"]


@dataclass
class ModelAlignment:
    """A keyframe aligned to the model: ``T_world_camera`` (4, 4) float64, ``fitness``
    (the fraction of matched points that are inliers: of the model points in
    view for the torch ICP, of the frame's points for open3d's), ``rmse_m``
    (RMS residual of the inliers), ``n_inliers``."""

    T_world_camera: np.ndarray
    fitness: float
    rmse_m: float
    n_inliers: int


def _normals(points: torch.Tensor) -> torch.Tensor:
    """(H, W, 3) unit normals of an (H, W, 3) camera-space vertex map, facing the camera; 0 where undefined."""
    du = torch.zeros_like(points)
    dv = torch.zeros_like(points)
    du[:, 1:-1] = points[:, 2:] - points[:, :-2]
    dv[1:-1] = points[2:] - points[:-2]
    n = torch.cross(du, dv, dim=-1)
    n = n / n.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    flip = (n * points).sum(-1, keepdim=True) > 0
    return torch.where(flip, -n, n)


def frame_points(depth: torch.Tensor, intrinsics: CameraIntrinsics, depth_max: float, edge_jump: float = 0.05):
    """Camera-space points, normals and their pixels of a depth map.

    Returns (n, 3) points, (n, 3) normals, (n,) rows, (n,) columns; pixels
    whose 4-neighbours are holes or lie more than ``edge_jump`` metres away
    in depth (an occlusion edge) give no point.
    """
    k = intrinsics
    h, w = depth.shape
    v, u = torch.meshgrid(torch.arange(h, device=depth.device), torch.arange(w, device=depth.device), indexing="ij")
    z = torch.where((depth > 0) & (depth < depth_max), depth, torch.zeros_like(depth))
    vertex = torch.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], dim=-1)
    normal = _normals(vertex)
    ok = z > 0
    for shift in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        other = torch.roll(z, shifts=shift, dims=(0, 1))
        ok &= (other > 0) & ((other - z).abs() < edge_jump)
    ok[[0, -1], :] = False
    ok[:, [0, -1]] = False
    ok &= normal.norm(dim=-1) > 0.5
    rows, cols = torch.nonzero(ok, as_tuple=True)
    return vertex[rows, cols], normal[rows, cols], rows, cols


# Voxel coordinates packed into one int64 (21 bits each, offset to be non-negative): a 1-D unique
# is a sort, several times faster than torch.unique over rows. 2^20 voxels of 1 cm: +-10 km.
_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)


def _voxel_keys(ijk: torch.Tensor) -> torch.Tensor:
    """(n,) int64 keys of (n, 3) integer voxel coordinates."""
    if len(ijk) and (ijk.abs().max() >= _KEY_OFFSET):
        raise InputValueError("PointModel: a point lies beyond 2^20 voxels of the origin (wrong depth scale?)")
    shifted = ijk + _KEY_OFFSET
    return (shifted[:, 0] << (2 * _KEY_BITS)) | (shifted[:, 1] << _KEY_BITS) | shifted[:, 2]


# A match's model and frame normals must be within 30 degrees.
_NORMAL_COSINE = 0.866


class PointModel:
    """The fused world point cloud (module docstring).

    Args:
        voxel: metres; one model point per voxel cube.
        pixel_stride: fuse every n-th pixel of a keyframe in each direction.
        depth_max: metres; farther depth is not fused (noisier, coarser).
        device: torch device.
    """

    def __init__(self, voxel: float = 0.01, pixel_stride: int = 2, depth_max: float = 4.0, device="cpu"):
        if not voxel > 0 or pixel_stride < 1:
            raise InputValueError(f"PointModel: expected voxel > 0 and pixel_stride >= 1, got {voxel}, {pixel_stride}")
        self.voxel, self.pixel_stride, self.depth_max = float(voxel), int(pixel_stride), float(depth_max)
        self.device = torch.device(device)
        self._sum = torch.zeros(0, 6, dtype=torch.float64, device=self.device)  # point and normal sums per voxel
        self._count = torch.zeros(0, dtype=torch.float64, device=self.device)
        self._keys = torch.zeros(0, dtype=torch.int64, device=self.device)

    def __len__(self) -> int:
        return len(self._keys)

    @property
    def points(self) -> torch.Tensor:
        """(m, 3) float32 world points."""
        return (self._sum[:, :3] / self._count[:, None]).to(torch.float32)

    @property
    def normals(self) -> torch.Tensor:
        """(m, 3) float32 unit world normals."""
        n = self._sum[:, 3:]
        return (n / n.norm(dim=1, keepdim=True).clamp(min=1e-12)).to(torch.float32)

    def fuse(self, depth, intrinsics: CameraIntrinsics, T_world_camera: np.ndarray) -> None:
        """Add one keyframe's depth ((H, W) metres, numpy or torch) seen from ``T_world_camera``."""
        depth = torch.as_tensor(depth, dtype=torch.float32, device=self.device)
        stride = self.pixel_stride
        # Every stride-th pixel, normals from the strided image's neighbours: the same points, a stride^2 of the work.
        k = intrinsics
        strided = CameraIntrinsics(k.fx / stride, k.fy / stride, k.cx / stride, k.cy / stride,
                                   (k.width + stride - 1) // stride, (k.height + stride - 1) // stride)
        points, normals, _, _ = frame_points(depth[::stride, ::stride], strided, self.depth_max)
        T = torch.as_tensor(T_world_camera, dtype=torch.float64, device=self.device)
        world = points.to(torch.float64) @ T[:3, :3].T + T[:3, 3]
        world_n = normals.to(torch.float64) @ T[:3, :3].T
        keys = _voxel_keys(torch.floor(world / self.voxel).to(torch.int64))
        all_keys = torch.cat([self._keys, keys])
        all_sum = torch.cat([self._sum, torch.cat([world, world_n], dim=1)])
        all_count = torch.cat([self._count, torch.ones(len(keys), dtype=torch.float64, device=self.device)])
        self._keys, inverse = torch.unique(all_keys, return_inverse=True)
        self._sum = torch.zeros(len(self._keys), 6, dtype=torch.float64, device=self.device).index_add_(0, inverse, all_sum)
        self._count = torch.zeros(len(self._keys), dtype=torch.float64, device=self.device).index_add_(0, inverse, all_count)


def align_to_model(
    model: PointModel,
    depth,
    intrinsics: CameraIntrinsics,
    init: np.ndarray,
    max_distance: float = 0.03,
    iterations: int = 10,
    depth_max: float = 4.0,
) -> Optional[ModelAlignment]:
    """Point-to-plane ICP of a frame's depth against ``model`` from ``init`` (T_world_camera), torch.

    Returns None when the model has no point in view.
    """
    k = intrinsics
    depth = torch.as_tensor(depth, dtype=torch.float32, device=model.device)
    h, w = depth.shape
    vertex = torch.zeros(h, w, 3, dtype=torch.float32, device=model.device)
    normal_map = torch.zeros(h, w, 3, dtype=torch.float32, device=model.device)
    points, normals, rows, cols = frame_points(depth, k, depth_max)
    vertex[rows, cols] = points
    normal_map[rows, cols] = normals
    m, n_m = model.points, model.normals
    if len(m) == 0:
        return None
    T = np.array(init, dtype=np.float64)
    for it in range(iterations + 1):
        Tf = torch.as_tensor(T, dtype=torch.float32, device=model.device)
        cam = (m - Tf[:3, 3]) @ Tf[:3, :3]  # R^T (m - t)
        z = cam[:, 2].clamp(min=1e-6)
        u = torch.round(k.fx * cam[:, 0] / z + k.cx).long()
        v = torch.round(k.fy * cam[:, 1] / z + k.cy).long()
        in_view = (cam[:, 2] > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        # Masks over all model points rather than an index of those in view: no device sync.
        u, v = u.clamp(0, w - 1), v.clamp(0, h - 1)
        vc = vertex[v, u]
        world = vc @ Tf[:3, :3].T + Tf[:3, 3]
        diff = world - m
        r = (diff * n_m).sum(1)
        # A model point on a surface the frame does not see (the back of a thin book, the table's
        # underside) projects onto the visible surface a few centimetres off: the normals must agree.
        frame_normal = normal_map[v, u] @ Tf[:3, :3].T
        agree = (frame_normal * n_m).sum(1) > _NORMAL_COSINE
        inlier = in_view & (vc[:, 2] > 0) & (diff.norm(dim=1) < max_distance) & agree
        weight = inlier.to(torch.float32)
        rows = torch.cat([n_m, torch.cross(world, n_m, dim=1), r[:, None]], dim=1) * weight[:, None]
        system = torch.cat([(rows.T @ rows).flatten(), weight.sum()[None], in_view.sum()[None].to(torch.float32)])
        system = system.double().cpu().numpy()
        n_inliers, n_view = int(system[49]), int(system[50])
        if n_view == 0:
            return None
        if it == iterations or n_inliers < 6:
            break
        T = se3_exp(solve_step(system[:49].reshape(7, 7))) @ T
    rmse = float(np.sqrt(max(system[48], 0.0) / max(n_inliers, 1)))  # r^T r of the inliers
    return ModelAlignment(T, n_inliers / n_view, rmse, n_inliers)


def align_to_model_open3d(
    model: PointModel,
    depth,
    intrinsics: CameraIntrinsics,
    init: np.ndarray,
    max_distance: float = 0.03,
    iterations: int = 10,
    depth_max: float = 4.0,
) -> Optional[ModelAlignment]:
    """The same alignment with open3d's point-to-plane ``registration_icp`` (CPU); None for an empty model."""
    import open3d as o3d

    if len(model) == 0:
        return None
    reg = o3d.pipelines.registration
    points, _, _, _ = frame_points(torch.as_tensor(depth, dtype=torch.float32), intrinsics, depth_max)
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.numpy().astype(np.float64)))
    source = source.voxel_down_sample(model.voxel)
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model.points.cpu().numpy().astype(np.float64)))
    target.normals = o3d.utility.Vector3dVector(model.normals.cpu().numpy().astype(np.float64))
    result = reg.registration_icp(
        source, target, max_distance, np.asarray(init, dtype=np.float64),
        reg.TransformationEstimationPointToPlane(), reg.ICPConvergenceCriteria(max_iteration=iterations),
    )  # fmt: skip
    n = int(len(result.correspondence_set))
    return ModelAlignment(np.asarray(result.transformation).copy(), float(result.fitness), float(result.inlier_rmse), n)
