"""Pure-torch twin of :mod:`prenom_warp.ops.adam`: same name and signature.

The arithmetic of ``kernels/adam.py`` (torch's fused CUDA Adam), op by op in
float32, the bias corrections computed from the step tensor on its device.
"""

from __future__ import annotations

import torch

__all__ = ["adam_update"]


@torch.no_grad()
def adam_update(
    param: torch.Tensor,
    grad: torch.Tensor,
    exp_avg: torch.Tensor,
    exp_avg_sq: torch.Tensor,
    step: torch.Tensor,
    lr: float,
    beta1: float,
    beta2: float,
    eps: float,
) -> None:
    """One Adam update of ``param``, ``exp_avg``, ``exp_avg_sq`` in place; ``step`` is
    this update's count t (>= 1), a one-element float32 tensor. No validation."""
    exp_avg.mul_(beta1).add_(grad, alpha=1.0 - beta1)
    exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1.0 - beta2)
    t = step.reshape(())
    step_size = lr / (1.0 - torch.pow(torch.tensor(beta1, dtype=torch.float32, device=t.device), t))
    bias_correction2_sqrt = torch.sqrt(1.0 - torch.pow(torch.tensor(beta2, dtype=torch.float32, device=t.device), t))
    denom = exp_avg_sq.sqrt() / bias_correction2_sqrt + eps
    param.sub_(step_size * exp_avg / denom)
