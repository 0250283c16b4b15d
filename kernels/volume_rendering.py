"""Volume rendering along rays: forward compositing and its analytic backward.

Equations and units: docs/design.md, "Depth, rays and samples". One thread per
ray, a loop over its samples; no early termination, so the kernels follow the
torch twin (prenom_warp/reference/volume_rendering.py) sample for sample.

Notation (per ray): s_i = sigma_i delta_i, S_i = sum_{j<i} s_j,
T_i = exp(-S_i), alpha_i = 1 - exp(-s_i), w_i = T_i alpha_i.

Backward. The loss seen by the op is
L = g_C . C + g_D D + g_A A + sum_i g_W_i w_i, and since
C = sum_i w_i c_i + (1 - sum_i w_i) bg, L = g_C . bg + sum_i w_i v_i with
v_i = g_C . c_i + g_D t_i + g_A + g_W_i - g_C . bg. With w_k = T_k - T_{k+1}:
dw_i/ds_i = T_{i+1}, dw_k/ds_i = -w_k for k > i, 0 for k < i, hence
dL/dsigma_i = delta_i (T_{i+1} v_i - sum_{k>i} w_k v_k),
dL/dc_i = w_i g_C, dL/dbg = (1 - A) g_C.
The suffix sum is accumulated in a reverse loop (small terms first, and no
``total - prefix`` cancellation).
"""

from __future__ import annotations

import warp as wp

__all__ = ["render_rays_forward", "render_rays_backward"]


@wp.func
def sample_weight(transmittance: float, thickness: float) -> float:
    """w_i = T_i alpha_i with alpha_i = 1 - exp(-sigma_i delta_i)."""
    return transmittance * (1.0 - wp.exp(-thickness))


@wp.func
def sample_cotangent(
    g_colour: wp.vec3,
    g_depth: float,
    g_opacity: float,
    g_weight: float,
    g_colour_dot_background: float,
    colour: wp.vec3,
    t: float,
) -> float:
    """v_i = dL/dw_i, the background's share folded in (see module docstring)."""
    return wp.dot(g_colour, colour) + g_depth * t + g_opacity + g_weight - g_colour_dot_background


@wp.func
def ray_cotangents(
    ray: int,
    grad_colour: wp.array(dtype=wp.vec3),
    grad_depth: wp.array(dtype=wp.float32),
    grad_opacity: wp.array(dtype=wp.float32),
    has_grad_colour: wp.int32,
    has_grad_depth: wp.int32,
    has_grad_opacity: wp.int32,
):
    """(g_C, g_D, g_A) of one ray; an output whose flag is 0 has a zero
    cotangent and its array (a placeholder) is never read."""
    g_colour = wp.vec3(0.0)
    if has_grad_colour != 0:
        g_colour = grad_colour[ray]
    g_depth = float(0.0)
    if has_grad_depth != 0:
        g_depth = grad_depth[ray]
    g_opacity = float(0.0)
    if has_grad_opacity != 0:
        g_opacity = grad_opacity[ray]
    return g_colour, g_depth, g_opacity


@wp.kernel
def render_rays_forward(
    t: wp.array2d(dtype=wp.float32),
    delta: wp.array2d(dtype=wp.float32),
    sigma: wp.array2d(dtype=wp.float32),
    rgb: wp.array2d(dtype=wp.vec3),
    background: wp.array(dtype=wp.vec3),
    store_transmittance: wp.int32,
    colour: wp.array(dtype=wp.vec3),
    depth: wp.array(dtype=wp.float32),
    opacity: wp.array(dtype=wp.float32),
    weights: wp.array2d(dtype=wp.float32),
    transmittance_after: wp.array2d(dtype=wp.float32),
):
    """Composite one ray. ``transmittance_after[ray, i] = T_{i+1}`` is written
    only when ``store_transmittance`` is nonzero (the backward needs it)."""
    ray = wp.tid()
    # T from exp of the running optical depth, not a running product of
    # (1 - alpha): the product drifts and underflows through denormals.
    optical_depth = float(0.0)
    transmittance = float(1.0)
    acc_colour = wp.vec3(0.0)
    acc_depth = float(0.0)
    acc_opacity = float(0.0)
    for i in range(sigma.shape[1]):
        thickness = sigma[ray, i] * delta[ray, i]
        w = sample_weight(transmittance, thickness)
        weights[ray, i] = w
        acc_colour += w * rgb[ray, i]
        acc_depth += w * t[ray, i]
        acc_opacity += w
        optical_depth += thickness
        transmittance = wp.exp(-optical_depth)
        if store_transmittance != 0:
            transmittance_after[ray, i] = transmittance
    colour[ray] = acc_colour + (1.0 - acc_opacity) * background[ray]
    depth[ray] = acc_depth
    opacity[ray] = acc_opacity


@wp.kernel
def render_rays_backward(
    t: wp.array2d(dtype=wp.float32),
    delta: wp.array2d(dtype=wp.float32),
    rgb: wp.array2d(dtype=wp.vec3),
    background: wp.array(dtype=wp.vec3),
    weights: wp.array2d(dtype=wp.float32),
    transmittance_after: wp.array2d(dtype=wp.float32),
    opacity: wp.array(dtype=wp.float32),
    grad_colour: wp.array(dtype=wp.vec3),
    grad_depth: wp.array(dtype=wp.float32),
    grad_opacity: wp.array(dtype=wp.float32),
    grad_weights: wp.array2d(dtype=wp.float32),
    has_grad_colour: wp.int32,
    has_grad_depth: wp.int32,
    has_grad_opacity: wp.int32,
    has_grad_weights: wp.int32,
    grad_sigma: wp.array2d(dtype=wp.float32),
    grad_rgb: wp.array2d(dtype=wp.vec3),
    grad_background: wp.array(dtype=wp.vec3),
):
    """Gradients of one ray from the forward's weights and T_{i+1}.

    A ``has_grad_*`` flag of 0 means that output's cotangent is zero (autograd
    passed None); its array is then a placeholder and never read.
    """
    ray = wp.tid()
    g_colour, g_depth, g_opacity = ray_cotangents(
        ray, grad_colour, grad_depth, grad_opacity, has_grad_colour, has_grad_depth, has_grad_opacity
    )
    g_colour_dot_background = wp.dot(g_colour, background[ray])

    suffix = float(0.0)  # sum_{k>i} w_k v_k
    for i in range(weights.shape[1] - 1, -1, -1):
        g_weight = float(0.0)
        if has_grad_weights != 0:
            g_weight = grad_weights[ray, i]
        v = sample_cotangent(g_colour, g_depth, g_opacity, g_weight, g_colour_dot_background, rgb[ray, i], t[ray, i])
        w = weights[ray, i]
        grad_sigma[ray, i] = delta[ray, i] * (transmittance_after[ray, i] * v - suffix)
        grad_rgb[ray, i] = w * g_colour
        suffix += w * v
    grad_background[ray] = (1.0 - opacity[ray]) * g_colour
