"""Dense RGB-D odometry in torch: photometric + geometric alignment, coarse to fine (Gauss-Newton on SE(3)).

The torch twin of open3d's ``compute_rgbd_odometry`` with
``RGBDOdometryJacobianFromHybridTerm`` (Steinbruecker et al. 2011 for the
photometric term, Park et al. ICCV 2017 for the hybrid weighting): every
source pixel with valid depth is back-projected, moved by the current
estimate ``T_target_source``, projected into the target image, and gives two
residuals,

    r_I = I_target(u', v') - I_source(u, v)          (intensity in [0, 1])
    r_D = D_target(u', v') - z'                       (metres)

weighted ``lambda_intensity = 0.032`` and ``lambda_depth = 0.968`` (open3d's
hybrid weights). Correspondences whose depth residual exceeds
``depth_diff_max`` are dropped (open3d's outlier rule). Each Gauss-Newton
step solves the 6x6 normal equations for a left increment
``T <- exp(xi) T`` (xi = (translation, rotation)); the Jacobian of a
residual with image gradient ``g`` (3x3 Sobel of the target) at the
projected point ``p' = (x, y, z)`` is ``[a, p' x a]`` with
``a = g^T d(pi)/d(p')`` (minus ``e_z`` for the depth term). Differences from
open3d: the target is sampled bilinearly at the projected point (open3d
rounds to the nearest pixel) and the source intensity is not rescaled to the
target's mean. Images form a pyramid (3x3 Gaussian, then 2x2 means; depth as
the mean of valid pixels, invalid where a 2x2 block spans a depth edge);
``iterations`` lists the steps per level, coarsest first (open3d's order
and defaults). Everything runs on the device of the tensors (CPU or CUDA).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F

from prenom_warp.base.errors import InputValueError
from prenom_warp.base.frames import CameraIntrinsics

__all__ = ["OdometryConfig", "OdometryResult", "RGBDPyramid", "dense_odometry", "intensity", "se3_exp", "solve_step"]

# ITU-R BT.601 luma, open3d's RGB-to-intensity conversion.
_LUMA = (0.299, 0.587, 0.114)
# A 2x2 block whose depths differ by more than this fraction of their mean spans an occlusion edge.
_EDGE_JUMP = 0.1
# Below this many inlier correspondences a level's step is not taken (a 6-DoF system needs many more than 6).
_MIN_INLIERS = 30
# The largest Gauss-Newton step (metres, radians): a step beyond it is shortened (a trust region
# against a near-singular system; frame-to-frame motion is centimetres).
_MAX_STEP = 0.1
_DAMPING = 1e-6
# A level stops once a step moves less than this (metres, radians): the next would not change the result.
_CONVERGED = 1e-6


@dataclass(frozen=True)
class OdometryConfig:
    """Settings of one frame-to-frame alignment (both backends).

    Attributes:
        iterations: Gauss-Newton steps per pyramid level, coarsest first
            (open3d's default (20, 10, 5); the number of entries is the
            number of levels).
        depth_diff_max: metres; a correspondence whose depths differ more is
            an outlier (open3d's default 0.03).
        depth_min, depth_max: metres; depth outside is ignored (open3d: 0, 4).
        lambda_depth: weight of the geometric term; the photometric term has
            ``1 - lambda_depth`` (open3d's hybrid term: 0.968).
        max_source_points: cap on source points per level (evenly strided),
            None for all; bounds the cost of the finest level on a CPU.
    """

    iterations: tuple[int, ...] = (20, 10, 5)
    depth_diff_max: float = 0.03
    depth_min: float = 0.0
    depth_max: float = 4.0
    lambda_depth: float = 0.968
    max_source_points: Optional[int] = None

    def __post_init__(self):
        if not self.iterations or any(int(n) != n or n < 0 for n in self.iterations):
            raise InputValueError(f"OdometryConfig.iterations: expected non-negative integers per level, got {self.iterations}")
        if not self.depth_diff_max > 0 or not 0 <= self.depth_min < self.depth_max:
            raise InputValueError("OdometryConfig: expected depth_diff_max > 0 and 0 <= depth_min < depth_max")
        if not 0.0 <= self.lambda_depth <= 1.0:
            raise InputValueError(f"OdometryConfig.lambda_depth: expected a weight in [0, 1], got {self.lambda_depth}")


@dataclass
class OdometryResult:
    """One alignment: ``T_target_source`` (4, 4) float64 and how well it fits.

    ``fitness``: the fraction of the source's valid pixels with an inlier
    correspondence at the end; ``rmse_depth_m``: RMS depth residual of the
    inliers; ``n_source``: the source's valid pixels (finest level);
    ``converged``: the last step was small and everything finite.
    """

    T_target_source: np.ndarray
    fitness: float
    rmse_depth_m: float
    n_source: int
    converged: bool


def intensity(rgb: torch.Tensor) -> torch.Tensor:
    """(H, W) intensity of (H, W, 3) RGB in [0, 1] (BT.601 luma, as open3d)."""
    weights = torch.tensor(_LUMA, dtype=rgb.dtype, device=rgb.device)
    return rgb @ weights


def se3_exp(xi) -> np.ndarray:
    """(4, 4) float64 exp of the twist xi = (translation, rotation) (6,) (scipy's matrix exponential)."""
    from scipy.linalg import expm

    v, w = np.asarray(xi, dtype=np.float64)[:3], np.asarray(xi, dtype=np.float64)[3:]
    twist = np.zeros((4, 4))
    twist[:3, :3] = [[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]]
    twist[:3, 3] = v
    return expm(twist)


def solve_step(system: np.ndarray) -> np.ndarray:
    """The Gauss-Newton step (6,) of an augmented system ``[[H, b], [b^T, r^T r]]`` (7, 7), float64;
    a step beyond the trust region (``_MAX_STEP``) is shortened."""
    H, b = system[:6, :6], system[:6, 6]
    # The damping keeps a degenerate level (no texture, one plane) solvable.
    step = -np.linalg.solve(H + _DAMPING * (1.0 + np.trace(H) / 6) * np.eye(6), b)
    largest = np.abs(step).max()
    return step * (_MAX_STEP / largest) if largest > _MAX_STEP else step


def _level_intrinsics(k: CameraIntrinsics, level: int) -> tuple[float, float, float, float]:
    s = 0.5**level
    return k.fx * s, k.fy * s, (k.cx + 0.5) * s - 0.5, (k.cy + 0.5) * s - 0.5


def _gaussian3(image: torch.Tensor) -> torch.Tensor:
    kernel = torch.tensor([1.0, 2.0, 1.0], dtype=image.dtype, device=image.device) / 4.0
    kernel = (kernel[:, None] * kernel[None, :])[None, None]
    return F.conv2d(F.pad(image[None, None], (1, 1, 1, 1), mode="replicate"), kernel)[0, 0]


def _sobel(image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """d/du, d/dv per pixel (Sobel / 8: units per pixel)."""
    kx = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]], dtype=image.dtype, device=image.device) / 8.0
    padded = F.pad(image[None, None], (1, 1, 1, 1), mode="replicate")
    return F.conv2d(padded, kx[None, None])[0, 0], F.conv2d(padded, kx.T[None, None])[0, 0]


def _minmod_gradient(depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """d/du, d/dv of depth per pixel: of the two one-sided differences, the smaller (0 where their signs differ).

    At an occlusion edge one side is the flat surface, so the gradient stays
    that of the surface; a central difference (or Sobel) would be the depth
    jump over two pixels, whose huge Jacobian lets the few points landing on
    the edge dominate the normal equations and bias the estimate.
    """

    def minmod(a, b):
        return torch.where(a * b > 0, torch.where(a.abs() < b.abs(), a, b), torch.zeros_like(a))

    padded = F.pad(depth[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    centre = padded[1:-1, 1:-1]
    gu = minmod(padded[1:-1, 2:] - centre, centre - padded[1:-1, :-2])
    gv = minmod(padded[2:, 1:-1] - centre, centre - padded[:-2, 1:-1])
    return gu, gv


def _down(gray: torch.Tensor, depth: torch.Tensor, depth_diff_max: float):
    """Half-size intensity (blur + 2x2 mean) and depth (mean of valid, invalid across a depth edge)."""
    h, w = (gray.shape[0] // 2) * 2, (gray.shape[1] // 2) * 2
    gray = F.avg_pool2d(_gaussian3(gray)[None, None, :h, :w], 2)[0, 0]
    d = depth[None, None, :h, :w]
    valid = (d > 0).to(d.dtype)
    count = F.avg_pool2d(valid, 2) * 4
    mean = F.avg_pool2d(d, 2) * 4 / count.clamp(min=1)
    spread = F.max_pool2d(d, 2) + F.max_pool2d(torch.where(d > 0, -d, torch.full_like(d, -1e9)), 2)
    # A block across an occlusion edge would be a surface that is not there; a slanted surface spans
    # a few centimetres per coarse pixel, so the edge test is relative to the depth.
    keep = (count > 0) & (spread < torch.clamp(_EDGE_JUMP * mean, min=depth_diff_max))
    return gray, torch.where(keep, mean, torch.zeros_like(mean))[0, 0]


class RGBDPyramid:
    """One RGB-D image as the alignment uses it: per level intensity, depth, gradients, valid mask.

    Args:
        rgb: (H, W, 3) float in [0, 1] (numpy or torch).
        depth: (H, W) float metres, 0 = invalid.
        intrinsics: the camera of the full-size images.
        config: the levels and depth range (OdometryConfig).
        device: torch device of the tensors.
    """

    def __init__(self, rgb, depth, intrinsics: CameraIntrinsics, config: OdometryConfig = OdometryConfig(), device="cpu"):
        rgb = torch.as_tensor(np.asarray(rgb) if not torch.is_tensor(rgb) else rgb, dtype=torch.float32, device=device)
        depth = torch.as_tensor(np.asarray(depth) if not torch.is_tensor(depth) else depth, dtype=torch.float32, device=device)
        h, w = intrinsics.height, intrinsics.width
        if rgb.shape != (h, w, 3) or depth.shape != (h, w):
            raise InputValueError(f"RGBDPyramid: expected rgb ({h}, {w}, 3) and depth ({h}, {w}), got {tuple(rgb.shape)} and {tuple(depth.shape)}")
        self.intrinsics = intrinsics
        self.config = config
        depth = torch.where((depth > config.depth_min) & (depth < config.depth_max), depth, torch.zeros_like(depth))
        gray = intensity(rgb)
        self.levels = []  # finest first: (gray, depth)
        for level in range(len(config.iterations)):
            if level:
                gray, depth = _down(gray, depth, config.depth_diff_max)
            self.levels.append((gray, depth))
        self._targets: dict[int, torch.Tensor] = {}
        self._sources: dict[int, tuple] = {}
        self.n_valid = int((self.levels[0][1] > 0).sum())

    def target(self, level: int) -> torch.Tensor:
        """(1, 6, h, w): intensity, depth, their u and v gradients; sampled as one image (cached)."""
        if level not in self._targets:
            gray, depth = self.levels[level]
            valid = (depth > 0).to(depth.dtype)
            # A depth gradient next to a hole is meaningless: invalid where any 3x3 neighbour is.
            solid = -F.max_pool2d(-valid[None, None], 3, stride=1, padding=1)[0, 0]
            gx_i, gy_i = _sobel(_gaussian3(gray))
            gx_d, gy_d = _minmod_gradient(depth)
            depth = torch.where(solid > 0, depth, torch.zeros_like(depth))
            self._targets[level] = torch.stack([gray, depth, gx_i, gy_i, gx_d, gy_d])[None]
        return self._targets[level]

    def source(self, level: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(n, 3) camera points and (n,) intensities of the valid pixels of a level (cached)."""
        if level not in self._sources:
            gray, depth = self.levels[level]
            fx, fy, cx, cy = _level_intrinsics(self.intrinsics, level)
            v, u = torch.nonzero(depth > 0, as_tuple=True)
            cap = self.config.max_source_points
            if cap is not None and len(u) > cap:
                pick = torch.linspace(0, len(u) - 1, cap, device=u.device).long()
                v, u = v[pick], u[pick]
            z = depth[v, u]
            points = torch.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], dim=1)
            self._sources[level] = (points, gray[v, u])
        return self._sources[level]


def _normal_equations(pyramid_target: torch.Tensor, points, gray_src, T, k, config: OdometryConfig) -> torch.Tensor:
    """The normal equations at the estimate ``T`` (float32 4x4): see the return statement."""
    fx, fy, cx, cy = k
    h, w = pyramid_target.shape[-2:]
    p = points @ T[:3, :3].T + T[:3, 3]
    x, y, z = p.unbind(1)
    z_safe = z.clamp(min=1e-6)
    u, v = fx * x / z_safe + cx, fy * y / z_safe + cy
    grid = torch.stack([u / (w - 1) * 2 - 1, v / (h - 1) * 2 - 1], dim=1)[None, None]
    sampled = F.grid_sample(pyramid_target, grid, mode="bilinear", padding_mode="zeros", align_corners=True)[0, :, 0]
    gray_t, depth_t, gx_i, gy_i, gx_d, gy_d = sampled
    # Bilinear depth is trusted only where no corner is a hole: a hole pulls the sample towards 0.
    corner_ok = F.grid_sample((pyramid_target[:, 1:2] > 0).to(points.dtype), grid, mode="bilinear", align_corners=True)[0, 0, 0]
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1) & (z > 1e-6)
    r_d = depth_t - z
    inlier = inside & (corner_ok > 0.999) & (r_d.abs() < config.depth_diff_max)
    r_i = gray_t - gray_src
    weight = inlier.to(points.dtype)

    def jacobian(gu, gv, depth_term: bool):
        a = torch.stack([gu * fx / z_safe, gv * fy / z_safe, -(gu * fx * x + gv * fy * y) / (z_safe * z_safe)], dim=1)
        if depth_term:
            a = a - torch.tensor([0.0, 0.0, 1.0], dtype=a.dtype, device=a.device)
        return torch.cat([a, torch.cross(p, a, dim=1)], dim=1)

    si, sd = (1.0 - config.lambda_depth) ** 0.5, config.lambda_depth**0.5
    rows_i = torch.cat([jacobian(gx_i, gy_i, False), r_i[:, None]], dim=1) * (si * weight)[:, None]
    rows_d = torch.cat([jacobian(gx_d, gy_d, True), r_d[:, None]], dim=1) * (sd * weight)[:, None]
    rows = torch.cat([rows_i, rows_d])
    # One (51,) tensor: the augmented system [[H, b], [b^T, r^T r]] (7, 7), the inlier count and the
    # inliers' squared depth residuals; a single device-to-host copy per step.
    return torch.cat([(rows.T @ rows).flatten(), weight.sum()[None], (r_d * r_d * weight).sum()[None]])


def dense_odometry(
    source: RGBDPyramid,
    target: RGBDPyramid,
    init: Optional[np.ndarray] = None,
    config: Optional[OdometryConfig] = None,
) -> OdometryResult:
    """Align ``source`` to ``target``: the (4, 4) ``T_target_source`` moving source-camera points into the target camera.

    Args:
        source, target: RGBDPyramid of the same camera and levels, on one device.
        init: (4, 4) initial ``T_target_source`` (default identity).
        config: default the source pyramid's.
    """
    config = config or source.config
    if len(source.levels) != len(config.iterations) or len(target.levels) != len(config.iterations):
        raise InputValueError("dense_odometry: the pyramids must have one level per entry of config.iterations")
    device = source.levels[0][0].device
    T = np.eye(4) if init is None else np.array(init, dtype=np.float64)
    step_norm = 0.0
    # The 6x6 solve and the exponential run on the host in float64: one small copy per step, and
    # no chain of tiny kernels (a GPU's matrix_exp and solve cost more than the residuals).
    for level in reversed(range(len(config.iterations))):
        k = _level_intrinsics(source.intrinsics, level)
        points, gray = source.source(level)
        tgt = target.target(level)
        for _ in range(config.iterations[len(config.iterations) - 1 - level]):
            system = _normal_equations(tgt, points, gray, torch.as_tensor(T, dtype=torch.float32, device=device), k, config)
            system = system.double().cpu().numpy()
            if system[49] < _MIN_INLIERS or not np.all(np.isfinite(system)):
                break
            step = solve_step(system[:49].reshape(7, 7))
            T = se3_exp(step) @ T
            step_norm = float(np.abs(step).max())
            if step_norm < _CONVERGED:
                break
    points, gray = source.source(0)
    final = _normal_equations(target.target(0), points, gray, torch.as_tensor(T, dtype=torch.float32, device=device),
                              _level_intrinsics(source.intrinsics, 0), config).double().cpu().numpy()
    n_inliers, sq = float(final[49]), float(final[50])
    T_np = T
    n_points = max(len(points), 1)
    finite = bool(np.all(np.isfinite(T_np)))
    return OdometryResult(
        T_target_source=T_np,
        fitness=n_inliers / n_points if finite else 0.0,
        rmse_depth_m=float(np.sqrt(sq / max(n_inliers, 1.0))),
        n_source=source.n_valid,
        converged=finite and step_norm < 1e-3,
    )
