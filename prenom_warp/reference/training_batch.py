"""Pure-torch twins of :mod:`prenom_warp.ops.training_batch`, built from the
other twins (sampling, volume rendering) and torch arithmetic.

Same names and signatures as the ops, no input validation. The draws are bit
for bit the kernels' (reference/_random.py); the ray directions and samples
match to float32 rounding (the kernel's mat33 product and the samplers'
arithmetic are mirrored operation by operation).
"""

from __future__ import annotations

from typing import Optional

import torch

from prenom_warp.ops.training_batch import LOSS_NAMES, TrainingRays
from ._random import pcg_hash, uniform01
from .sampling import cdf_samples, ray_box_intersect, stratified_samples
from .volume_rendering import render_rays

__all__ = ["TrainingRays", "sample_training_rays", "render_loss", "LOSS_NAMES"]

_MASK = 0xFFFFFFFF
_DRAWS_PER_RAY = 5


def _hash(word: int) -> int:
    return int(pcg_hash(torch.tensor(word & _MASK, dtype=torch.int64)))


def iteration_seeds(seed: int, step: int) -> tuple[int, int]:
    """(draw_seed, sample_seed) of iteration ``step`` (kernels/training_batch.py)."""
    draw_seed = _hash((seed + _hash(step & _MASK)) & _MASK)
    return draw_seed, _hash(draw_seed)


def _draw_index(u: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """floor(u * count) capped at count - 1, with the kernel's float32 product."""
    return torch.minimum((u * count.to(torch.float32)).long(), count - 1)


def sample_training_rays(
    pool_uv: torch.Tensor,
    pool_rgb: torch.Tensor,
    pool_depth: torch.Tensor,
    pool_is_object: torch.Tensor,
    view_offsets: torch.Tensor,
    view_counts: torch.Tensor,
    ray_linear: torch.Tensor,
    ray_origin: torch.Tensor,
    density_grid: Optional[torch.Tensor],
    step: torch.Tensor,
    n_rays: int,
    n_samples: int,
    n_coarse: int,
    seed: int,
    eps: float = 1e-4,
    check_values: bool = True,
    uniform_mix: float = 0.0,
) -> TrainingRays:
    """Twin of :func:`prenom_warp.ops.training_batch.sample_training_rays`
    (``check_values`` is accepted and ignored: twins do not validate)."""
    device = pool_uv.device
    draw_seed, sample_seed = iteration_seeds(seed & _MASK, int(step[0]))
    index = torch.arange(n_rays, dtype=torch.int64, device=device)[:, None] * _DRAWS_PER_RAY
    u = uniform01(draw_seed, index + torch.arange(_DRAWS_PER_RAY, device=device))
    n_views = torch.tensor(view_counts.shape[0], dtype=torch.int64, device=device)
    view = _draw_index(u[:, 0], n_views)
    pixel = view_offsets[view] + _draw_index(u[:, 1], view_counts[view])
    uv = pool_uv[pixel]
    m = ray_linear[view]
    # Warp's mat33 * vec3: each row summed left to right, no fused multiply-add.
    rays_d = (m[:, :, 0] * uv[:, 0:1] + m[:, :, 1] * uv[:, 1:2]) + m[:, :, 2]
    rays_o = ray_origin[view]
    t_near, t_far, hit = ray_box_intersect(rays_o, rays_d)
    if density_grid is None:
        t, delta = stratified_samples(rays_o, rays_d, t_near, t_far, hit, n_samples, sample_seed)
    else:
        t, delta = cdf_samples(
            rays_o, rays_d, t_near, t_far, hit, density_grid, n_coarse, n_samples, sample_seed, eps, uniform_mix=uniform_mix
        )
    points = (rays_o[:, None, :] + t[..., None] * rays_d[:, None, :]).clamp(0.0, 1.0)
    return TrainingRays(
        points=points,
        t=t,
        delta=delta,
        hit=hit,
        rgb=pool_rgb[pixel],
        depth=pool_depth[pixel],
        is_object=pool_is_object[pixel],
        background=u[:, 2:5].contiguous(),
        pixel=pixel,
        n_hit=hit.sum(dtype=torch.float32).reshape(1),
    )


def render_loss(
    t: torch.Tensor,
    delta: torch.Tensor,
    sigma: torch.Tensor,
    rgb: torch.Tensor,
    background: torch.Tensor,
    target_rgb: torch.Tensor,
    target_depth: torch.Tensor,
    is_object: torch.Tensor,
    hit: torch.Tensor,
    n_hit: torch.Tensor,
    lambda_depth: float,
    lambda_density: float,
    free_space_margin: Optional[float] = None,
    free_space_margin_per_m2: float = 0.0,
) -> torch.Tensor:
    """Twin of :func:`prenom_warp.ops.training_batch.render_loss`: (4,)
    [loss, colour, depth, density], autograd by torch."""
    background = background.detach()
    colour, depth, _, _ = render_rays(t, delta, sigma, rgb, background)
    scale = hit.to(torch.float32) / n_hit.clamp_min(1.0)
    target = torch.where(is_object[:, None] > 0, target_rgb, background)
    colour_loss = (((colour - target) ** 2).sum(dim=1) / 3.0 * scale).sum()
    has_depth = (is_object > 0) & (target_depth > 0)
    depth_loss = torch.where(has_depth, (depth - target_depth).abs() * scale, torch.zeros_like(scale)).sum()
    # The samples in the density term: all of a background ray's; an object
    # ray's in front of its measured depth less the margin (none without one).
    everything = torch.full_like(target_depth, float("inf"))
    nothing = torch.full_like(target_depth, -float("inf"))
    if free_space_margin is None:
        object_cutoff = nothing
    else:
        margin = float(free_space_margin) + float(free_space_margin_per_m2) * target_depth**2
        object_cutoff = torch.where(target_depth > 0, target_depth - margin, nothing)
    cutoff = torch.where(is_object > 0, object_cutoff, everything)
    in_front = (t < cutoff[:, None]).to(sigma.dtype)
    density_loss = ((sigma.abs() * in_front).sum(dim=1) * scale).sum()
    loss = colour_loss + lambda_depth * depth_loss + lambda_density * density_loss
    return torch.stack([loss, colour_loss, depth_loss, density_loss])
