"""Fused kernels of one training iteration: the ray batch and the rendered loss.

As torch ops a training step is some forty small launches (torch draws and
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
from .sampling import RaySampler, box_interval, sample_ray, zero_ray
from .volume_rendering import (
    Composite,
    RenderGrads,
    RenderSamples,
    sample_cotangent,
    sample_weight,
    write_composite,
)

wp.set_module_options({"fuse_fp": False, "enable_backward": False})

# Draws per ray from draw_seed: view, pixel, background r, g, b.
DRAWS_PER_RAY = wp.constant(5)

# A distance beyond every ray's samples (metres): the cutoff of a background
# ray, and the margin that gives object rays no free-space samples.
FAR_AWAY = wp.constant(1.0e30)


# Argument bundles, shared with the tiled twins (kernels/tiled_training_rays.py,
# kernels/tiled_rendering.py); ops/training_batch.py documents each array.


@wp.struct
class PixelPool:
    """The training views' pixels: per pixel its (column, row) uv, colour,
    depth and object mask; per view its range in the pool and its ray map
    (direction ``ray_linear [u, v, 1]``, origin ``ray_origin``)."""

    uv: wp.array(dtype=wp.vec2)
    rgb: wp.array(dtype=wp.vec3)
    depth: wp.array(dtype=float)
    is_object: wp.array(dtype=float)
    view_offsets: wp.array(dtype=wp.int64)
    view_counts: wp.array(dtype=wp.int64)
    ray_linear: wp.array(dtype=wp.mat33)
    ray_origin: wp.array(dtype=wp.vec3)


@wp.struct
class TrainingRays:
    """One iteration's ray batch as the training ray kernels write it
    (ops.training_batch.TrainingRays, field for field, less n_hit)."""

    points: wp.array2d(dtype=wp.vec3)
    t: wp.array2d(dtype=float)
    delta: wp.array2d(dtype=float)
    hit: wp.array(dtype=wp.bool)
    rgb: wp.array(dtype=wp.vec3)
    depth: wp.array(dtype=float)
    is_object: wp.array(dtype=float)
    background: wp.array(dtype=wp.vec3)
    pixel: wp.array(dtype=wp.int64)


@wp.struct
class Loss:
    """The training loss of a ray batch: each ray's targets (colour, depth,
    object mask) and whether it is in the loss (``hit``), the in-box count
    ``n_hit`` (1,), the terms' weights, the forward's per-ray terms
    ``ray_losses`` (4, n_rays) = [total, colour, depth, density] and the
    backward's cotangent ``grad_losses`` (4,) of their sums (each a
    placeholder in the other pass). ``free_space_margin`` (metres) and
    ``free_space_margin_per_m2`` (metres per square metre of depth) set which
    samples of an object ray the density term sees (free_space_cutoff); a
    margin of FAR_AWAY turns the line-of-sight part off. A new loss term adds its
    target and weight here and a row to the two term arrays."""

    target_rgb: wp.array(dtype=wp.vec3)
    target_depth: wp.array(dtype=float)
    is_object: wp.array(dtype=float)
    hit: wp.array(dtype=wp.bool)
    n_hit: wp.array(dtype=float)
    lambda_depth: float
    lambda_density: float
    free_space_margin: float
    free_space_margin_per_m2: float
    ray_losses: wp.array2d(dtype=float)
    grad_losses: wp.array(dtype=float)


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
def draw_training_ray(r: int, draw_seed: wp.uint32, pool: PixelPool):
    """Ray r's view and pixel draws (module docstring) and its ray in the
    normalised frame: (first draw index, pixel, o, d). Shared by the loop and
    the tiled kernel (kernels/tiled_training_rays.py), which must agree bit for bit."""
    base = wp.uint32(r) * wp.uint32(DRAWS_PER_RAY)
    view = wp.int32(draw_index(uniform01(draw_seed, base), wp.int64(pool.view_counts.shape[0])))
    pixel = pool.view_offsets[view] + draw_index(uniform01(draw_seed, base + wp.uint32(1)), pool.view_counts[view])
    uv = pool.uv[pixel]
    o = pool.ray_origin[view]
    d = pool.ray_linear[view] * wp.vec3(uv[0], uv[1], 1.0)
    return base, pixel, o, d


@wp.func
def write_ray_draws(r: int, draw_seed: wp.uint32, base: wp.uint32, pixel: wp.int64, crosses: bool, pool: PixelPool,
                    rays: TrainingRays):  # fmt: skip
    """Ray r's per-ray outputs: its background draws, pixel, targets and box hit."""
    rays.background[r] = wp.vec3(
        uniform01(draw_seed, base + wp.uint32(2)),
        uniform01(draw_seed, base + wp.uint32(3)),
        uniform01(draw_seed, base + wp.uint32(4)),
    )
    rays.pixel[r] = pixel
    rays.rgb[r] = pool.rgb[pixel]
    rays.depth[r] = pool.depth[pixel]
    rays.is_object[r] = pool.is_object[pixel]
    rays.hit[r] = crosses


@wp.kernel
def training_rays_kernel(pool: PixelPool, sampler: RaySampler, step: wp.array(dtype=wp.int64), rays: TrainingRays):
    """One training ray per thread (module docstring); the caller counts the
    in-box rays from ``rays.hit``. ``sampler.seed`` is the run's seed, from
    which each iteration's seeds are drawn (``step[0]``).
    """
    r = wp.tid()
    draw_seed, sample_seed = iteration_seeds(sampler.seed, step[0])
    base, pixel, o, d = draw_training_ray(r, draw_seed, pool)
    tn, tf, crosses = box_interval(o, d, 0.0)
    write_ray_draws(r, draw_seed, base, pixel, crosses, pool, rays)
    t = rays.t
    if not crosses:
        zero_ray(r, t, rays.delta)
    else:
        sample_ray(r, o, d, tn, tf, sampler, sample_seed, t, rays.delta)
    # Samples on the box faces may round a hair outside [0, 1]^3; misses
    # (t = 0) evaluate the field at the clamped origin, harmlessly.
    unit = wp.vec3(1.0)
    for j in range(t.shape[1]):
        rays.points[r, j] = wp.min(wp.max(o + t[r, j] * d, wp.vec3(0.0)), unit)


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
def free_space_cutoff(r: int, loss: Loss) -> float:
    """The samples of ray r at t < cutoff are in the density term (L1 of their
    sigma): every sample of a background ray (the paper's L_sigma); on an
    object ray with a measured depth D, those in front of D - margin(D),
    margin(D) = free_space_margin + free_space_margin_per_m2 D^2 (depth
    noise grows with D^2), where the camera saw through empty space (a line-of-sight term: without it,
    density in a cavity seen by few rays, such as a mug's inside, is only
    weakly pulled down by the colour and depth of those rays); none on an
    object ray without depth."""
    if loss.is_object[r] <= 0.0:
        return FAR_AWAY
    depth = loss.target_depth[r]
    if depth <= 0.0:
        return -FAR_AWAY
    return depth - (loss.free_space_margin + loss.free_space_margin_per_m2 * depth * depth)


@wp.func
def in_front(t: float, cutoff: float) -> float:
    """1 for a sample in the density term (t < cutoff), else 0."""
    if t < cutoff:
        return 1.0
    return 0.0


@wp.func
def write_ray_losses(r: int, c: wp.vec3, ray_depth: float, sigma_sum: float, background: wp.vec3, loss: Loss):
    """loss.ray_losses[:, r] = [total, colour, depth, density] of ray r with
    colour c, depth ray_depth, sigma_sum the sum of |sigma_i| over the samples
    in front of free_space_cutoff, and background colour ``background``,
    each divided by n_hit (term-major, (4, n_rays): each
    term's sum over rays is a contiguous row's)."""
    scale = loss_scale(loss.hit[r], loss.n_hit[0])
    colour_term = float(0.0)
    depth_term = float(0.0)
    density_term = float(0.0)
    is_object = loss.is_object[r]
    if scale != 0.0:
        err = c - colour_target(is_object, loss.target_rgb[r], background)
        colour_term = wp.dot(err, err) / 3.0 * scale
        if is_object > 0.0 and loss.target_depth[r] > 0.0:
            depth_term = wp.abs(ray_depth - loss.target_depth[r]) * scale
        density_term = sigma_sum * scale
    loss.ray_losses[0, r] = colour_term + loss.lambda_depth * depth_term + loss.lambda_density * density_term
    loss.ray_losses[1, r] = colour_term
    loss.ray_losses[2, r] = depth_term
    loss.ray_losses[3, r] = density_term


@wp.kernel
def render_loss_forward(samples: RenderSamples, loss: Loss, out: Composite):
    """Composite ray r (as render_rays_forward) and write its loss terms
    ``loss.ray_losses[:, r] = [total, colour, depth, density]`` (zeros for a
    ray outside the loss). The caller sums them over the rays: per-ray terms
    and one reduction instead of four atomics per ray on the same four
    addresses, which also makes the sum's order, and so the loss, reproducible."""
    r = wp.tid()
    delta = samples.delta
    sigma = samples.sigma
    optical_depth = float(0.0)
    transmittance = float(1.0)
    acc_colour = wp.vec3(0.0)
    acc_depth = float(0.0)
    acc_opacity = float(0.0)
    sigma_sum = float(0.0)
    cutoff = free_space_cutoff(r, loss)
    for i in range(sigma.shape[1]):
        s = sigma[r, i]
        thickness = s * delta[r, i]
        w = sample_weight(transmittance, thickness)
        out.weights[r, i] = w
        acc_colour += w * samples.rgb[r, i]
        acc_depth += w * samples.t[r, i]
        acc_opacity += w
        sigma_sum += wp.abs(s) * in_front(samples.t[r, i], cutoff)
        optical_depth += thickness
        transmittance = wp.exp(-optical_depth)
        out.transmittance_after[r, i] = transmittance
    background = samples.background[r]
    c = write_composite(r, acc_colour, acc_depth, acc_opacity, background, out)
    write_ray_losses(r, c, acc_depth, sigma_sum, background, loss)


@wp.func
def signum(x: float) -> float:
    """d|x|/dx as torch takes it: -1, 0 at 0, +1."""
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


@wp.func
def loss_cotangents(r: int, scale: float, loss: Loss, colour: wp.vec3, depth: float, background: wp.vec3):
    """(dL/dC, dL/dD, g_s) of ray r with rendered colour and depth, whose loss
    terms are divided by ``scale``'s inverse (see render_loss_backward): g_s
    weighs the density term's sign(sigma_i) on the samples in front of
    free_space_cutoff."""
    g = loss.grad_losses
    is_object = loss.is_object[r]
    g_c = (g[0] + g[1]) * scale
    g_d = (g[0] * loss.lambda_depth + g[2]) * scale
    g_s = (g[0] * loss.lambda_density + g[3]) * scale
    g_colour = (2.0 / 3.0) * g_c * (colour - colour_target(is_object, loss.target_rgb[r], background))
    g_depth = float(0.0)
    if is_object > 0.0 and loss.target_depth[r] > 0.0:
        g_depth = g_d * signum(depth - loss.target_depth[r])
    return g_colour, g_depth, g_s


@wp.kernel
def render_loss_backward(samples: RenderSamples, loss: Loss, saved: Composite, grads: RenderGrads):
    """d/dsigma and d/drgb of g . [total, colour, depth, density] for ray r
    (g = ``loss.grad_losses``; ``saved`` the forward's Composite).

    With total = colour + lambda_d depth + lambda_sigma density, the three
    terms' weights are g_c = g0 + g1, g_d = g0 lambda_d + g2,
    g_s = g0 lambda_sigma + g3. The colour and depth terms reach sigma and rgb
    through the rendering backward (kernels/volume_rendering.py) with
    dL/dC = g_c 2 (C - target) / 3 and dL/dD = g_d sign(D - D*); the density
    term adds g_s sign(sigma_i) directly on the samples in front of
    free_space_cutoff. The background gets no gradient (it
    is a random draw, not a parameter).
    """
    r = wp.tid()
    n = samples.sigma.shape[1]
    scale = loss_scale(loss.hit[r], loss.n_hit[0])
    if scale == 0.0:
        for i in range(n):
            grads.sigma[r, i] = 0.0
            grads.rgb[r, i] = wp.vec3(0.0)
        return
    background = samples.background[r]
    g_colour, g_depth, g_s = loss_cotangents(r, scale, loss, saved.colour[r], saved.depth[r], background)
    g_colour_dot_background = wp.dot(g_colour, background)
    cutoff = free_space_cutoff(r, loss)
    suffix = float(0.0)  # sum_{k>i} w_k v_k
    for i in range(n - 1, -1, -1):
        v = sample_cotangent(g_colour, g_depth, 0.0, 0.0, g_colour_dot_background, samples.rgb[r, i], samples.t[r, i])
        w = saved.weights[r, i]
        density = g_s * signum(samples.sigma[r, i]) * in_front(samples.t[r, i], cutoff)
        grads.sigma[r, i] = samples.delta[r, i] * (saved.transmittance_after[r, i] * v - suffix) + density
        grads.rgb[r, i] = w * g_colour
        suffix += w * v
