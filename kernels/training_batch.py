"""Fused kernels of one training iteration: the ray batch and the rendered loss.

The trainer's step used to be some forty small launches (torch draws and
gathers, ray/box, sampling, rendering, a dozen loss ops) plus two host syncs
for input checks. These kernels fold them into three launches that read their
per-iteration randomness from a device counter, so a step has no host sync and
no per-step kernel parameter: it can be captured in a CUDA graph and replayed.

``training_rays_kernel`` (one thread per ray): draws a view and a pixel of its
pool, builds the ray in the normalised object frame (``d = M_v [u, v, 1]``,
``o = o_v``), intersects the unit cube, places stratified or prior-CDF samples
(the same @wp.func as kernels/sampling.py) and writes the clamped sample
points, the pixel's targets and a random background colour.

Random streams of iteration ``step`` (uint32 arithmetic, kernels/random.py):
``draw_seed = pcg_hash(seed + pcg_hash(step))`` gives ray r's view, pixel and
background draws ``uniform01(draw_seed, 5 r + k)``, k = 0..4;
``sample_seed = pcg_hash(draw_seed)`` is the ``seed`` of the samplers. The
torch twin (prenom_warp/reference/training_batch.py) draws the same numbers.

Its twin with one block of lanes per ray, the same outputs bit for bit, is
kernels/tiled_training_rays.py (used where the compositing kernels are tiled).

``render_loss_forward`` / ``render_loss_backward`` (one thread per ray): volume
rendering (kernels/volume_rendering.py's arithmetic) fused with the trainer's
loss, L = L_colour + lambda_d L_depth + lambda_sigma L_density, each term a sum
over in-box rays divided by their count n_hit (trainer.py documents the terms).
The forward writes each ray's four loss terms (the op sums them over the rays
in one reduction); the backward takes the four cotangents from device memory
and writes d/dsigma and d/drgb.
"""

from __future__ import annotations

import warp as wp

from .random import pcg_hash, uniform01
from .sampling import box_interval, cdf_ray, ray_norm, stratified_ray, zero_ray
from .volume_rendering import sample_cotangent, sample_weight

wp.set_module_options({"fuse_fp": False, "enable_backward": False})

# Draws per ray from draw_seed: view, pixel, background r, g, b.
DRAWS_PER_RAY = wp.constant(5)


@wp.func
def iteration_seeds(seed: wp.uint32, step: wp.int64):
    """(draw_seed, sample_seed) of one iteration (module docstring)."""
    step_word = wp.uint32(step & wp.int64(0xFFFFFFFF))
    draw_seed = pcg_hash(seed + pcg_hash(step_word))
    return draw_seed, pcg_hash(draw_seed)


@wp.func
def draw_index(u: float, count: wp.int64) -> wp.int64:
    """floor(u * count) for u in [0, 1), capped at count - 1 (u * count can round up to count)."""
    return wp.min(wp.int64(u * wp.float32(count)), count - wp.int64(1))


@wp.func
def draw_training_ray(
    r: int,
    draw_seed: wp.uint32,
    pool_uv: wp.array(dtype=wp.vec2),
    view_offsets: wp.array(dtype=wp.int64),
    view_counts: wp.array(dtype=wp.int64),
    ray_linear: wp.array(dtype=wp.mat33),
    ray_origin: wp.array(dtype=wp.vec3),
):
    """Ray r's view and pixel draws (module docstring) and its ray in the
    normalised frame: (first draw index, pixel, o, d). Shared by the loop and
    the tiled kernel (kernels/tiled_training_rays.py), which must agree bit for bit."""
    base = wp.uint32(r) * wp.uint32(DRAWS_PER_RAY)
    view = wp.int32(draw_index(uniform01(draw_seed, base), wp.int64(view_counts.shape[0])))
    pixel = view_offsets[view] + draw_index(uniform01(draw_seed, base + wp.uint32(1)), view_counts[view])
    uv = pool_uv[pixel]
    o = ray_origin[view]
    d = ray_linear[view] * wp.vec3(uv[0], uv[1], 1.0)
    return base, pixel, o, d


@wp.kernel
def training_rays_kernel(
    pool_uv: wp.array(dtype=wp.vec2),
    pool_rgb: wp.array(dtype=wp.vec3),
    pool_depth: wp.array(dtype=float),
    pool_is_object: wp.array(dtype=float),
    view_offsets: wp.array(dtype=wp.int64),
    view_counts: wp.array(dtype=wp.int64),
    ray_linear: wp.array(dtype=wp.mat33),
    ray_origin: wp.array(dtype=wp.vec3),
    grid: wp.array3d(dtype=float),
    use_grid: int,
    n_coarse: int,
    inv_n_coarse: float,
    inv_n: float,
    seed: wp.uint32,
    step: wp.array(dtype=wp.int64),
    eps: float,
    mix: float,
    keep: float,
    t: wp.array2d(dtype=float),
    delta: wp.array2d(dtype=float),
    points: wp.array2d(dtype=wp.vec3),
    hit: wp.array(dtype=wp.bool),
    target_rgb: wp.array(dtype=wp.vec3),
    target_depth: wp.array(dtype=float),
    is_object: wp.array(dtype=float),
    background: wp.array(dtype=wp.vec3),
    pixel_index: wp.array(dtype=wp.int64),
):
    """One training ray per thread (module docstring); the caller counts the
    in-box rays from ``hit``. ``use_grid`` 0: stratified samples (``grid`` is
    then a placeholder, never read), 1: prior-CDF samples.
    """
    r = wp.tid()
    draw_seed, sample_seed = iteration_seeds(seed, step[0])
    base, pixel, o, d = draw_training_ray(r, draw_seed, pool_uv, view_offsets, view_counts, ray_linear, ray_origin)
    background[r] = wp.vec3(
        uniform01(draw_seed, base + wp.uint32(2)),
        uniform01(draw_seed, base + wp.uint32(3)),
        uniform01(draw_seed, base + wp.uint32(4)),
    )
    pixel_index[r] = pixel
    target_rgb[r] = pool_rgb[pixel]
    target_depth[r] = pool_depth[pixel]
    is_object[r] = pool_is_object[pixel]

    tn, tf, crosses = box_interval(o, d, 0.0)
    hit[r] = crosses
    if not crosses:
        zero_ray(r, t, delta)
    elif use_grid != 0:
        cdf_ray(r, o, d, tn, tf, grid, n_coarse, inv_n_coarse, inv_n, sample_seed, eps, mix, keep, t, delta)
    else:
        stratified_ray(r, tn, tf, ray_norm(d), inv_n, sample_seed, t, delta)
    # Samples on the box faces may round a hair outside [0, 1]^3; misses
    # (t = 0) evaluate the field at the clamped origin, harmlessly.
    unit = wp.vec3(1.0)
    for j in range(t.shape[1]):
        points[r, j] = wp.min(wp.max(o + t[r, j] * d, wp.vec3(0.0)), unit)


@wp.func
def loss_scale(inside: bool, n_hit: float) -> float:
    """1 / n_hit for an in-box ray (n_hit floored at 1), 0 otherwise."""
    if not inside:
        return 0.0
    return 1.0 / wp.max(n_hit, 1.0)


@wp.func
def colour_target(is_object: float, target_rgb: wp.vec3, background: wp.vec3) -> wp.vec3:
    """Object rays fit the image, background rays the random background colour."""
    if is_object > 0.0:
        return target_rgb
    return background


@wp.func
def write_ray_losses(
    r: int,
    c: wp.vec3,
    ray_depth: float,
    sigma_sum: float,
    hit: wp.array(dtype=wp.bool),
    n_hit: wp.array(dtype=float),
    is_object: wp.array(dtype=float),
    target_rgb: wp.array(dtype=wp.vec3),
    target_depth: wp.array(dtype=float),
    background: wp.array(dtype=wp.vec3),
    lambda_depth: float,
    lambda_density: float,
    ray_losses: wp.array2d(dtype=float),
):
    """ray_losses[:, r] = [total, colour, depth, density] of ray r with colour c,
    depth ray_depth and sum_i |sigma_i| sigma_sum, each divided by n_hit
    (term-major, (4, n_rays): each term's sum over rays is a contiguous row's)."""
    scale = loss_scale(hit[r], n_hit[0])
    colour_term = float(0.0)
    depth_term = float(0.0)
    density_term = float(0.0)
    if scale != 0.0:
        err = c - colour_target(is_object[r], target_rgb[r], background[r])
        colour_term = wp.dot(err, err) / 3.0 * scale
        if is_object[r] > 0.0 and target_depth[r] > 0.0:
            depth_term = wp.abs(ray_depth - target_depth[r]) * scale
        density_term = (1.0 - is_object[r]) * sigma_sum * scale
    ray_losses[0, r] = colour_term + lambda_depth * depth_term + lambda_density * density_term
    ray_losses[1, r] = colour_term
    ray_losses[2, r] = depth_term
    ray_losses[3, r] = density_term


@wp.kernel
def render_loss_forward(
    t: wp.array2d(dtype=float),
    delta: wp.array2d(dtype=float),
    sigma: wp.array2d(dtype=float),
    rgb: wp.array2d(dtype=wp.vec3),
    background: wp.array(dtype=wp.vec3),
    target_rgb: wp.array(dtype=wp.vec3),
    target_depth: wp.array(dtype=float),
    is_object: wp.array(dtype=float),
    hit: wp.array(dtype=wp.bool),
    n_hit: wp.array(dtype=float),
    lambda_depth: float,
    lambda_density: float,
    colour: wp.array(dtype=wp.vec3),
    depth: wp.array(dtype=float),
    opacity: wp.array(dtype=float),
    weights: wp.array2d(dtype=float),
    transmittance_after: wp.array2d(dtype=float),
    ray_losses: wp.array2d(dtype=float),
):
    """Composite ray r (as render_rays_forward) and write its loss terms
    ``ray_losses[:, r] = [total, colour, depth, density]`` (zeros for a ray
    outside the loss). The caller sums them over the rays: per-ray terms and
    one reduction instead of four atomics per ray on the same four addresses,
    which also makes the sum's order, and so the loss, reproducible."""
    r = wp.tid()
    optical_depth = float(0.0)
    transmittance = float(1.0)
    acc_colour = wp.vec3(0.0)
    acc_depth = float(0.0)
    acc_opacity = float(0.0)
    sigma_sum = float(0.0)
    for i in range(sigma.shape[1]):
        s = sigma[r, i]
        thickness = s * delta[r, i]
        w = sample_weight(transmittance, thickness)
        weights[r, i] = w
        acc_colour += w * rgb[r, i]
        acc_depth += w * t[r, i]
        acc_opacity += w
        sigma_sum += wp.abs(s)
        optical_depth += thickness
        transmittance = wp.exp(-optical_depth)
        transmittance_after[r, i] = transmittance
    c = acc_colour + (1.0 - acc_opacity) * background[r]
    colour[r] = c
    depth[r] = acc_depth
    opacity[r] = acc_opacity

    write_ray_losses(r, c, acc_depth, sigma_sum, hit, n_hit, is_object, target_rgb, target_depth, background,
                     lambda_depth, lambda_density, ray_losses)  # fmt: skip


@wp.func
def signum(x: float) -> float:
    """d|x|/dx as torch takes it: -1, 0 at 0, +1."""
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


@wp.func
def loss_cotangents(
    r: int,
    scale: float,
    grad_losses: wp.array(dtype=float),
    lambda_depth: float,
    lambda_density: float,
    is_object: wp.array(dtype=float),
    colour: wp.array(dtype=wp.vec3),
    depth: wp.array(dtype=float),
    target_rgb: wp.array(dtype=wp.vec3),
    target_depth: wp.array(dtype=float),
    background: wp.array(dtype=wp.vec3),
):
    """(dL/dC, dL/dD, g_s) of ray r, whose loss terms are divided by ``scale``'s
    inverse (see render_loss_backward): g_s weighs the density term's
    sign(sigma_i)."""
    g_c = (grad_losses[0] + grad_losses[1]) * scale
    g_d = (grad_losses[0] * lambda_depth + grad_losses[2]) * scale
    g_s = (grad_losses[0] * lambda_density + grad_losses[3]) * scale * (1.0 - is_object[r])
    g_colour = (2.0 / 3.0) * g_c * (colour[r] - colour_target(is_object[r], target_rgb[r], background[r]))
    g_depth = float(0.0)
    if is_object[r] > 0.0 and target_depth[r] > 0.0:
        g_depth = g_d * signum(depth[r] - target_depth[r])
    return g_colour, g_depth, g_s


@wp.kernel
def render_loss_backward(
    t: wp.array2d(dtype=float),
    delta: wp.array2d(dtype=float),
    sigma: wp.array2d(dtype=float),
    rgb: wp.array2d(dtype=wp.vec3),
    background: wp.array(dtype=wp.vec3),
    target_rgb: wp.array(dtype=wp.vec3),
    target_depth: wp.array(dtype=float),
    is_object: wp.array(dtype=float),
    hit: wp.array(dtype=wp.bool),
    n_hit: wp.array(dtype=float),
    lambda_depth: float,
    lambda_density: float,
    colour: wp.array(dtype=wp.vec3),
    depth: wp.array(dtype=float),
    opacity: wp.array(dtype=float),
    weights: wp.array2d(dtype=float),
    transmittance_after: wp.array2d(dtype=float),
    grad_losses: wp.array(dtype=float),
    grad_sigma: wp.array2d(dtype=float),
    grad_rgb: wp.array2d(dtype=wp.vec3),
):
    """d/dsigma and d/drgb of g . [total, colour, depth, density] for ray r.

    With total = colour + lambda_d depth + lambda_sigma density, the three
    terms' weights are g_c = g0 + g1, g_d = g0 lambda_d + g2,
    g_s = g0 lambda_sigma + g3. The colour and depth terms reach sigma and rgb
    through the rendering backward (kernels/volume_rendering.py) with
    dL/dC = g_c 2 (C - target) / 3 and dL/dD = g_d sign(D - D*); the density
    term adds g_s sign(sigma_i) directly. The background gets no gradient (it
    is a random draw, not a parameter).
    """
    r = wp.tid()
    n = sigma.shape[1]
    scale = loss_scale(hit[r], n_hit[0])
    if scale == 0.0:
        for i in range(n):
            grad_sigma[r, i] = 0.0
            grad_rgb[r, i] = wp.vec3(0.0)
        return
    g_colour, g_depth, g_s = loss_cotangents(
        r, scale, grad_losses, lambda_depth, lambda_density, is_object, colour, depth, target_rgb, target_depth,
        background,
    )  # fmt: skip
    g_colour_dot_background = wp.dot(g_colour, background[r])
    suffix = float(0.0)  # sum_{k>i} w_k v_k
    for i in range(n - 1, -1, -1):
        v = sample_cotangent(g_colour, g_depth, 0.0, 0.0, g_colour_dot_background, rgb[r, i], t[r, i])
        w = weights[r, i]
        grad_sigma[r, i] = delta[r, i] * (transmittance_after[r, i] * v - suffix) + g_s * signum(sigma[r, i])
        grad_rgb[r, i] = w * g_colour
        suffix += w * v
