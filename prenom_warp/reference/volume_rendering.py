"""Pure-torch twin of :func:`prenom_warp.ops.volume_rendering.render_rays`.

Same name, signature and equations (docs/design.md, "Depth, rays and samples");
autograd by torch. The transmittance comes from an exclusive running sum of
``sigma * delta`` through ``exp``, like the Warp kernel, so both agree in
structure and differ only in float32 rounding order.
"""

from __future__ import annotations

import torch

__all__ = ["render_rays"]


def render_rays(
    t: torch.Tensor,
    delta: torch.Tensor,
    sigma: torch.Tensor,
    rgb: torch.Tensor,
    background: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Volume-render samples along rays (alpha compositing over a background).

    Args:
        t: (n_rays, n_samples) sample positions, camera-z depth in metres.
        delta: (n_rays, n_samples) interval lengths in normalised-frame units.
        sigma: (n_rays, n_samples) densities >= 0 per unit normalised length.
        rgb: (n_rays, n_samples, 3) sample colours.
        background: (n_rays, 3) colour seen through the remaining transmittance.

    Returns:
        colour (n_rays, 3), depth (n_rays,) in metres (unnormalised expected
        depth, no background term), opacity (n_rays,), weights
        (n_rays, n_samples). Gradients flow to sigma, rgb and background only,
        as in the Warp op (t and delta are detached).
    """
    t = t.detach()
    delta = delta.detach()
    thickness = sigma * delta  # optical thickness sigma_i delta_i
    inclusive = torch.cumsum(thickness, dim=-1)
    # Exclusive sum by shifting right, not `inclusive - thickness`, which would
    # cancel catastrophically once the running sum is large.
    exclusive = torch.cat([torch.zeros_like(inclusive[:, :1]), inclusive[:, :-1]], dim=-1)
    transmittance = torch.exp(-exclusive)
    alpha = 1.0 - torch.exp(-thickness)
    weights = transmittance * alpha
    opacity = weights.sum(dim=-1)
    depth = (weights * t).sum(dim=-1)
    colour = (weights[..., None] * rgb).sum(dim=-2) + (1.0 - opacity)[:, None] * background
    return colour, depth, opacity, weights
