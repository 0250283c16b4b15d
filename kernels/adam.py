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


# Four entries a thread, through 16-byte loads and stores on CUDA (ld/st.v4):
# the scalar kernel's 7 accesses of 4 bytes per entry ran at about 2 TB/s on
# an H200 (28 us a step for the default field's 1.9 M parameters). The
# arithmetic per entry is the scalar kernel's, in the same order and, with
# this module's fuse_fp=False, without contraction, so both kernels give the
# same bits. Every pointer must be 16-byte aligned (checked by the caller).
@wp.func_native("""
    float* p = &wp::index(param, 4 * q);
    const float* gp = &wp::index(grad, 4 * q);
    float* mp = &wp::index(exp_avg, 4 * q);
    float* vp = &wp::index(exp_avg_sq, 4 * q);
    float x[4], g[4], m[4], v[4];
#if defined(__CUDA_ARCH__)
    *reinterpret_cast<float4*>(x) = *reinterpret_cast<const float4*>(p);
    *reinterpret_cast<float4*>(g) = *reinterpret_cast<const float4*>(gp);
    *reinterpret_cast<float4*>(m) = *reinterpret_cast<const float4*>(mp);
    *reinterpret_cast<float4*>(v) = *reinterpret_cast<const float4*>(vp);
#else
    for (int c = 0; c < 4; ++c) { x[c] = p[c]; g[c] = gp[c]; m[c] = mp[c]; v[c] = vp[c]; }
#endif
    for (int c = 0; c < 4; ++c) {
        m[c] = beta1 * m[c] + (1.0f - beta1) * g[c];
        v[c] = beta2 * v[c] + (1.0f - beta2) * (g[c] * g[c]);
        const float denom = sqrtf(v[c]) / bias_correction2_sqrt + eps;
        x[c] = x[c] - step_size * m[c] / denom;
    }
#if defined(__CUDA_ARCH__)
    *reinterpret_cast<float4*>(mp) = *reinterpret_cast<const float4*>(m);
    *reinterpret_cast<float4*>(vp) = *reinterpret_cast<const float4*>(v);
    *reinterpret_cast<float4*>(p) = *reinterpret_cast<const float4*>(x);
#else
    for (int c = 0; c < 4; ++c) { mp[c] = m[c]; vp[c] = v[c]; p[c] = x[c]; }
#endif
""")
def adam_update_quad(
    param: wp.array(dtype=wp.float32),
    grad: wp.array(dtype=wp.float32),
    exp_avg: wp.array(dtype=wp.float32),
    exp_avg_sq: wp.array(dtype=wp.float32),
    q: int,
    step_size: wp.float32,
    bias_correction2_sqrt: wp.float32,
    beta1: wp.float32,
    beta2: wp.float32,
    eps: wp.float32,
):
    """Entries 4q .. 4q + 3 of adam_update_kernel's update, in place."""
    ...


@wp.kernel
def adam_update_kernel_quad(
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
    """adam_update_kernel for entries 4q .. 4q + 3 (q = thread id) of a flattened
    parameter tensor whose size is a multiple of 4, every array 16-byte aligned."""
    q = wp.tid()
    t = step[0]
    step_size = lr / (1.0 - wp.pow(beta1, t))
    bias_correction2_sqrt = wp.sqrt(1.0 - wp.pow(beta2, t))
    adam_update_quad(param, grad, exp_avg, exp_avg_sq, q, step_size, bias_correction2_sqrt, beta1, beta2, eps)
