"""Pure-torch twins of :mod:`prenom_warp.ops.sampling`.

Same names and signatures as the ops, no input validation (the ops validate).
The arithmetic mirrors ``kernels/sampling.py`` operation by operation (float32,
same order, divisions by a sample count as multiplications by ``1.0 / n``), so
ray_box_intersect and stratified_samples match the kernels bit for bit;
cdf_samples differs only where ``exp`` differs by an ulp between libraries.
Conventions: docs/design.md, "Depth, rays and samples".
"""

from __future__ import annotations

import numpy as np
import torch

from ._random import uniform01
from .density_grid import query_density_grid

__all__ = ["ray_box_intersect", "stratified_samples", "cdf_samples"]


def ray_box_intersect(
    rays_o: torch.Tensor, rays_d: torch.Tensor, t_min: float = 0.0, *, check_values: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Slab test of rays against the unit cube [0, 1]^3 (normalised object frame).

    Args:
        rays_o, rays_d: (n_rays, 3) float32; rays_d non-zero (not necessarily unit).
        t_min: lower bound of t (e.g. 0: nothing behind the camera).
        check_values: accepted and ignored (twins do not validate).

    Returns:
        t_near, t_far: (n_rays,) float32 with t_near = max(entry, t_min);
        hit: (n_rays,) bool, t_far > t_near. Misses have t_near = t_far = 0.
    """
    parallel = rays_d == 0
    inside_slab = (rays_o >= 0) & (rays_o <= 1)
    # A zero component never divides: parallel axes are unbounded inside the slab.
    safe_d = torch.where(parallel, torch.ones_like(rays_d), rays_d)
    t0 = (0.0 - rays_o) / safe_d
    t1 = (1.0 - rays_o) / safe_d
    inf = torch.full_like(t0, float("inf"))
    lo = torch.where(parallel, -inf, torch.minimum(t0, t1))
    hi = torch.where(parallel, inf, torch.maximum(t0, t1))
    entry = torch.clamp(lo.amax(dim=1), min=t_min)
    t_exit = hi.amin(dim=1)
    hit = (inside_slab | ~parallel).all(dim=1) & (t_exit > entry)
    zero = torch.zeros_like(entry)
    return torch.where(hit, entry, zero), torch.where(hit, t_exit, zero), hit


def _ray_norm(rays_d: torch.Tensor) -> torch.Tensor:
    """(n_rays,) |d|, summed x, y, z in the kernel's order.

    The square root is taken in float64 and rounded once to float32, which is
    the correctly rounded float32 sqrt (53 >= 2 * 24 + 2 bits) like the
    kernels' sqrtf; torch's vectorised float32 sqrt on the CPU is sometimes an
    ulp off (e.g. sqrt(4418.041) for rays_d = (38.3747, 38.3747, 38.3747)).
    """
    d = rays_d
    squared = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
    return torch.sqrt(squared.double()).to(torch.float32)


def _draws(seed: int, n_rays: int, n_samples: int, device) -> torch.Tensor:
    """(n_rays, n_samples) uniform01(seed, r * n_samples + j)."""
    r = torch.arange(n_rays, dtype=torch.int64, device=device)[:, None]
    j = torch.arange(n_samples, dtype=torch.int64, device=device)[None, :]
    return uniform01(seed, r * n_samples + j)


def _deltas(t: torch.Tensor, t_far: torch.Tensor, d_norm: torch.Tensor) -> torch.Tensor:
    """delta_j = (t_{j+1} - t_j) |d|, the last (t_far - t_last) |d| (design note)."""
    following = torch.cat([t[:, 1:], t_far[:, None]], dim=1)
    return (following - t) * d_norm[:, None]


def _mask_misses(hit: torch.Tensor, t: torch.Tensor, delta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    zero = torch.zeros_like(t)
    return torch.where(hit[:, None], t, zero), torch.where(hit[:, None], delta, zero)


def stratified_samples(
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    t_near: torch.Tensor,
    t_far: torch.Tensor,
    hit: torch.Tensor,
    n_samples: int,
    seed: int,
    *,
    check_values: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One jittered sample in each of n_samples equal bins of [t_near, t_far]
    (``check_values`` is accepted and ignored: twins do not validate).

    Returns:
        t, delta: (n_rays, n_samples) float32; t sorted, delta by the design
        note's rule (normalised-frame lengths); zeros for misses.
    """
    n_rays = rays_d.shape[0]
    step = (t_far - t_near) * (1.0 / n_samples)
    j = torch.arange(n_samples, dtype=torch.float32, device=rays_d.device)
    t = t_near[:, None] + (j + _draws(seed, n_rays, n_samples, rays_d.device)) * step[:, None]
    # Capped at t_far like the kernel: j + u can round up to n and land past t_far.
    t = torch.minimum(t, t_far[:, None])
    return _mask_misses(hit, t, _deltas(t, t_far, _ray_norm(rays_d)))


def _coarse_weights(rays_o, rays_d, t_near, bin_t, density_grid, n_coarse):
    """(n_rays, n_coarse) termination weights rho_term and their running sums, in bin order."""
    n_rays = rays_o.shape[0]
    i = torch.arange(n_coarse, dtype=torch.float32, device=rays_o.device)
    t_centre = t_near[:, None] + (i + 0.5) * bin_t[:, None]
    x = rays_o[:, None, :] + t_centre[..., None] * rays_d[:, None, :]
    sigma = query_density_grid(x.reshape(-1, 3), density_grid).reshape(n_rays, n_coarse).clamp(min=0.0)
    bin_len = bin_t * _ray_norm(rays_d)
    occ = 1.0 - torch.exp(-(sigma * bin_len[:, None]))
    # Sequential product and sum, in the kernel's order (no scan reassociation).
    weights = torch.empty_like(occ)
    trans = torch.ones_like(t_near)
    for b in range(n_coarse):
        weights[:, b] = occ[:, b] * trans
        trans = trans * (1.0 - occ[:, b])
    return weights, _running_sum(weights)


def _uniform_mix_pair(uniform_mix: float) -> tuple[float, float]:
    # The ops' float32 rounding of (mix, 1 - mix), without their validation.
    mix32 = np.float32(uniform_mix)
    return float(mix32), float(np.float32(1.0) - mix32)


def _running_sum(weights: torch.Tensor) -> torch.Tensor:
    """(n_rays, n_bins) sums over bins 0..b, added in bin order (the kernel's, no scan)."""
    cumulative = torch.empty_like(weights)
    total = torch.zeros_like(weights[:, 0])
    for b in range(weights.shape[1]):
        total = total + weights[:, b]
        cumulative[:, b] = total
    return cumulative


def _invert_cdf(target: torch.Tensor, weights: torch.Tensor, cumulative: torch.Tensor) -> torch.Tensor:
    """(n_rays, n_samples) continuous bin coordinate (bin index + fraction) of each target.

    The bin is the first one with a positive weight whose running sum reaches
    the target (the kernel's walk): for target > 0 that is the first bin with
    cumulative >= target; for target = 0 the first with cumulative > 0.
    """
    left = torch.searchsorted(cumulative, target, side="left")
    right = torch.searchsorted(cumulative, target, side="right")
    b = torch.where(target > 0, left, right).clamp(max=weights.shape[1] - 1)
    w = torch.gather(weights, 1, b)
    below = torch.cat([torch.zeros_like(cumulative[:, :1]), cumulative[:, :-1]], dim=1)
    cum_lo = torch.gather(below, 1, b)
    positive = w > 0
    frac = torch.clamp((target - cum_lo) / torch.where(positive, w, torch.ones_like(w)), 0.0, 1.0)
    return b.to(torch.float32) + torch.where(positive, frac, torch.zeros_like(frac))


def cdf_samples(
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    t_near: torch.Tensor,
    t_far: torch.Tensor,
    hit: torch.Tensor,
    density_grid: torch.Tensor,
    n_coarse: int,
    n_samples: int,
    seed: int,
    eps: float = 1e-4,
    *,
    uniform_mix: float = 0.0,
    check_values: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The paper's probabilistic ray sampling from a prior density grid
    (``check_values`` is accepted and ignored: twins do not validate).

    n_coarse equal bins of [t_near, t_far]; sigma_i = max(grid(x_i), 0) at the
    bin centres, rho_occ_i = 1 - exp(-sigma_i h) (h: bin length in the
    normalised frame), rho_term_i = rho_occ_i prod_{j<i} (1 - rho_occ_j), and
    n_samples sorted samples by inverse transform of the discrete CDF with
    stratified u_k = (k + uniform01(seed, r n_samples + k)) / n_samples,
    uniform inside the chosen bin. Escaped rays (sum rho_term < eps, or = 0)
    get stratified_samples' exact result. ``uniform_mix`` > 0: bin i weighs
    ``(1 - mix) rho_term_i + (mix sum) / n_coarse`` (in float32, summed in
    bin order like the kernel's walk).

    Returns:
        t, delta: (n_rays, n_samples) float32, as stratified_samples.
    """
    n_rays = rays_o.shape[0]
    device = rays_o.device
    bin_t = (t_far - t_near) * (1.0 / n_coarse)
    weights, cumulative = _coarse_weights(rays_o, rays_d, t_near, bin_t, density_grid, n_coarse)
    total = cumulative[:, -1]
    mix, keep = _uniform_mix_pair(uniform_mix)
    if mix > 0.0:
        floor = (total * mix) * (1.0 / n_coarse)
        weights = keep * weights + floor[:, None]
        cumulative = _running_sum(weights)
    k = torch.arange(n_samples, dtype=torch.float32, device=device)
    u = (k + _draws(seed, n_rays, n_samples, device)) * (1.0 / n_samples)
    target = u * total[:, None]
    t_cdf = t_near[:, None] + _invert_cdf(target.contiguous(), weights, cumulative) * bin_t[:, None]
    t_cdf = torch.minimum(t_cdf, t_far[:, None])  # capped like the kernel (see stratified_samples)
    t_strat, _ = stratified_samples(rays_o, rays_d, t_near, t_far, hit, n_samples, seed)
    escaped = (total < eps) | (total <= 0)  # no prior weight: no CDF to invert (the kernel's rule)
    t = torch.where(escaped[:, None], t_strat, t_cdf)
    return _mask_misses(hit, t, _deltas(t, t_far, _ray_norm(rays_d)))
