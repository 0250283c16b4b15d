"""Pure-torch twin of :mod:`prenom_warp.ops.field_activation`: same name and signature."""

from __future__ import annotations

import torch

__all__ = ["field_activation"]


def field_activation(raw: torch.Tensor, max_log_density: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., 4) raw outputs -> rgb (..., 3) = sigmoid(raw[..., :3]) and
    sigma (...,) = exp(min(raw[..., 3], max_log_density)); autograd by torch."""
    return torch.sigmoid(raw[..., :3]), torch.exp(torch.clamp(raw[..., 3], max=max_log_density))
