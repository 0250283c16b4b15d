"""Adam's update (Kingma & Ba 2015) as one Warp kernel per parameter tensor.

The arithmetic is that of torch's fused CUDA Adam (``fused_adam_utils.cuh``,
no weight decay, no AMSGrad), so a trainer moved to this kernel follows the
same trajectory to float32 rounding:

    m <- beta1 m + (1 - beta1) g
    v <- beta2 v + (1 - beta2) g^2
    p <- p - (lr / (1 - beta1^t)) m / (sqrt(v) / sqrt(1 - beta2^t) + eps)

The step count ``t`` is read from a one-element device array, already
advanced for this step by the caller, not passed as a launch argument: a
CUDA graph bakes launch arguments in at capture, so a host-side count would
replay the first step's bias corrections forever (why ``warp.optim.Adam``,
which counts on the host, cannot be replayed). Each thread
computes the two bias corrections itself; two ``pow`` per element cost
nothing next to the seven float32 memory accesses of the update.
"""

from __future__ import annotations

import warp as wp

# No fused multiply-add, and (1 - beta2) * (g * g) in that order: the
# kernel then rounds the moments as the twin's torch ops do.
wp.set_module_options({"fuse_fp": False, "enable_backward": False})


@wp.kernel
def adam_update_kernel(
    param: wp.array(dtype=wp.float32),
    grad: wp.array(dtype=wp.float32),
    exp_avg: wp.array(dtype=wp.float32),
    exp_avg_sq: wp.array(dtype=wp.float32),
    step: wp.array(dtype=wp.float32),
    lr: wp.float32,
    beta1: wp.float32,
    beta2: wp.float32,
    eps: wp.float32,
):
    """One Adam update of entry i of a flattened parameter tensor (in place)."""
    i = wp.tid()
    g = grad[i]
    m = beta1 * exp_avg[i] + (1.0 - beta1) * g
    v = beta2 * exp_avg_sq[i] + (1.0 - beta2) * (g * g)
    exp_avg[i] = m
    exp_avg_sq[i] = v
    t = step[0]
    step_size = lr / (1.0 - wp.pow(beta1, t))
    bias_correction2_sqrt = wp.sqrt(1.0 - wp.pow(beta2, t))
    denom = wp.sqrt(v) / bias_correction2_sqrt + eps
    param[i] = param[i] - step_size * m / denom
