"""Volume rendering with one CUDA block per ray: the samples of a ray are a tile.

The same equations as kernels/volume_rendering.py (plain rendering) and
kernels/training_batch.py (rendering fused with the training losses), and the
same arguments, but the loop over a ray's samples becomes tile operations:
the block's threads load ``TILE`` consecutive samples of the ray at once
(coalesced reads of the row-major ``(n_rays, n_samples)`` arrays, where the
one-thread-per-ray kernels have each thread stride through its own row), the
optical depths come from a prefix scan, and the sums from tile reductions.
Rays longer than ``TILE`` samples are walked in chunks of ``TILE``, carrying
the optical depth forwards and the suffix sum of the backward backwards; the
last chunk is padded (loads past the end read 0: zero thickness and weight,
so the padding adds nothing; stores past the end are dropped).

Launch: ``dim=(n_rays, lanes)`` with ``block_dim=lanes`` (``lanes`` = TILE on
CUDA; 1 on the CPU, where Warp runs a block as one thread and the tile
operations as loops); ``r, lane = wp.tid()``, and only lane 0 writes the
per-ray outputs and loss terms.

Numerics against the loop kernels: the prefix sums associate differently, and
the backward's suffix sum is ``chunk total - inclusive prefix`` (plus the later
chunks' total) instead of a reverse running sum, so results agree to float32
rounding, not bit for bit. Notation and the derivation of the backward: the
docstring of kernels/volume_rendering.py.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .training_batch import FAR_AWAY, Loss, free_space_cutoff, in_front, loss_cotangents, loss_scale, signum, write_ray_losses
from .volume_rendering import Composite, Cotangents, RenderGrads, RenderSamples, ray_cotangents, write_composite

__all__ = [
    "TILE",
    "render_rays_forward_tiled",
    "render_rays_backward_tiled",
    "render_loss_forward_tiled",
    "render_loss_backward_tiled",
]

# Samples per tile: one warp of threads, and the paper's N_r = 32 in one chunk.
TILE = wp.constant(32)


@wp.func
def weight_after(before: float, thickness: float) -> float:
    """w_i = exp(-S_i) (1 - exp(-s_i)) from S_i = sum_{j<i} s_j and s_i."""
    return wp.exp(-before) * (1.0 - wp.exp(-thickness))


@wp.func
def transmittance_past(before: float, thickness: float) -> float:
    """T_{i+1} = exp(-(S_i + s_i))."""
    return wp.exp(-(before + thickness))


@wp.func
def scaled_colour(w: float, c: wp.vec3) -> wp.vec3:
    return w * c


@wp.func
def colour_dot(c: wp.vec3, g: wp.vec3) -> float:
    return wp.dot(c, g)


@wp.func
def suffix_from_prefix(inclusive: float, total: float) -> float:
    """sum_{k>i} x_k = total - sum_{k<=i} x_k."""
    return total - inclusive


@wp.func
def abs_in_front(x: float, t: float, cutoff: float) -> float:
    """|sigma| of a sample in the density term (t < cutoff), else 0."""
    return wp.abs(x) * in_front(t, cutoff)


@wp.func
def signum_times_in_front(x: float, t: float, scale: float, cutoff: float) -> float:
    return scale * signum(x) * in_front(t, cutoff)


@wp.func
def composite_chunk(r: int, start: int, optical_depth: float, samples: RenderSamples, store_transmittance: wp.int32,
                    cutoff: float, out: Composite):  # fmt: skip
    """Samples [start, start + TILE) of ray r, entered at optical depth S:
    writes their weights (and T_{i+1} when asked) and returns their sums of
    w c, w t, w, |sigma| over the samples at t < cutoff (the density term's,
    kernels/training_batch.py free_space_cutoff) and sigma delta (what S grows by)."""
    sg = wp.tile_load(samples.sigma, shape=(1, TILE), offset=(r, start))
    thickness = wp.tile_map(wp.mul, sg, wp.tile_load(samples.delta, shape=(1, TILE), offset=(r, start)))
    before = wp.tile_map(wp.add, wp.tile_scan_exclusive(thickness), optical_depth)
    w = wp.tile_map(weight_after, before, thickness)
    # tile_store takes a local array, not a struct member (Warp's codegen).
    weights = out.weights
    wp.tile_store(weights, w, offset=(r, start))
    if store_transmittance != 0:
        transmittance_after = out.transmittance_after
        wp.tile_store(transmittance_after, wp.tile_map(transmittance_past, before, thickness), offset=(r, start))
    ts = wp.tile_load(samples.t, shape=(1, TILE), offset=(r, start))
    cs = wp.tile_load(samples.rgb, shape=(1, TILE), offset=(r, start))
    return (
        wp.tile_extract(wp.tile_sum(wp.tile_map(scaled_colour, w, cs)), 0),
        wp.tile_extract(wp.tile_sum(wp.tile_map(wp.mul, w, ts)), 0),
        wp.tile_extract(wp.tile_sum(w), 0),
        wp.tile_extract(wp.tile_sum(wp.tile_map(abs_in_front, sg, ts, cutoff)), 0),
        wp.tile_extract(wp.tile_sum(thickness), 0),
    )


@wp.func
def gradient_chunk(
    r: int,
    start: int,
    later: float,
    v_extra: Any,
    sigma_extra: Any,
    samples: RenderSamples,
    saved: Composite,
    g_colour: wp.vec3,
    g_depth: float,
    base: float,
    grads: RenderGrads,
):
    """Writes the gradients of samples [start, start + TILE) of ray r and
    returns the chunk's sum of w_k v_k; ``later`` is that sum over the chunks
    after this one. v_i = g_C . c_i + g_D t_i + base + v_extra_i,
    dL/dsigma_i = delta_i (T_{i+1} v_i - sum_{k>i} w_k v_k) + sigma_extra_i,
    dL/dc_i = w_i g_C (v_extra, sigma_extra: (1, TILE) tiles)."""
    cs = wp.tile_load(samples.rgb, shape=(1, TILE), offset=(r, start))
    ts = wp.tile_load(samples.t, shape=(1, TILE), offset=(r, start))
    v = wp.tile_map(wp.add, wp.tile_map(colour_dot, cs, g_colour), wp.tile_map(wp.mul, ts, g_depth))
    v = wp.tile_map(wp.add, wp.tile_map(wp.add, v, base), v_extra)
    w = wp.tile_load(saved.weights, shape=(1, TILE), offset=(r, start))
    inclusive = wp.tile_scan_inclusive(wp.tile_map(wp.mul, w, v))
    chunk_total = wp.tile_extract(inclusive, 0, TILE - 1)
    suffix = wp.tile_map(suffix_from_prefix, inclusive, chunk_total + later)
    after = wp.tile_load(saved.transmittance_after, shape=(1, TILE), offset=(r, start))
    dl = wp.tile_load(samples.delta, shape=(1, TILE), offset=(r, start))
    gs = wp.tile_map(wp.mul, dl, wp.tile_map(wp.sub, wp.tile_map(wp.mul, after, v), suffix))
    grad_sigma = grads.sigma  # a local for tile_store, as in composite_chunk
    grad_rgb = grads.rgb
    wp.tile_store(grad_sigma, wp.tile_map(wp.add, gs, sigma_extra), offset=(r, start))
    wp.tile_store(grad_rgb, wp.tile_map(scaled_colour, w, g_colour), offset=(r, start))
    return chunk_total


@wp.kernel
def render_rays_forward_tiled(samples: RenderSamples, store_transmittance: wp.int32, out: Composite):
    """render_rays_forward (kernels/volume_rendering.py), one block per ray."""
    r, lane = wp.tid()
    optical_depth = float(0.0)  # S at the start of the chunk
    acc_colour = wp.vec3(0.0)
    acc_depth = float(0.0)
    acc_opacity = float(0.0)
    for start in range(0, samples.sigma.shape[1], TILE):
        sum_wc, sum_wt, sum_w, _sum_abs_sigma, sum_thickness = composite_chunk(
            r, start, optical_depth, samples, store_transmittance, FAR_AWAY, out
        )
        acc_colour += sum_wc
        acc_depth += sum_wt
        acc_opacity += sum_w
        optical_depth += sum_thickness
    if lane == 0:
        write_composite(r, acc_colour, acc_depth, acc_opacity, samples.background[r], out)


@wp.kernel
def render_rays_backward_tiled(samples: RenderSamples, saved: Composite, cotangents: Cotangents, grads: RenderGrads):
    """render_rays_backward (kernels/volume_rendering.py), one block per ray.

    An absent weights cotangent (``has_weights`` 0) is a zero-row
    placeholder whose tile loads read 0, its cotangent, so it is added either
    way (a tile reassigned under a branch is avoided).
    """
    r, lane = wp.tid()
    g_colour, g_depth, g_opacity = ray_cotangents(r, cotangents)
    base = g_opacity - wp.dot(g_colour, samples.background[r])
    no_density_term = wp.tile_zeros(shape=(1, TILE), dtype=float)
    later = float(0.0)  # sum of w_k v_k over the chunks after this one
    n = saved.weights.shape[1]
    for chunk in range((n + TILE - 1) // TILE - 1, -1, -1):
        start = chunk * TILE
        g_weights = wp.tile_load(cotangents.weights, shape=(1, TILE), offset=(r, start))
        later += gradient_chunk(r, start, later, g_weights, no_density_term, samples, saved, g_colour, g_depth, base,
                                grads)  # fmt: skip
    if lane == 0:
        grads.background[r] = (1.0 - saved.opacity[r]) * g_colour


@wp.kernel
def render_loss_forward_tiled(samples: RenderSamples, loss: Loss, out: Composite):
    """render_loss_forward (kernels/training_batch.py), one block per ray."""
    r, lane = wp.tid()
    optical_depth = float(0.0)
    acc_colour = wp.vec3(0.0)
    acc_depth = float(0.0)
    acc_opacity = float(0.0)
    sigma_sum = float(0.0)
    cutoff = free_space_cutoff(r, loss)
    for start in range(0, samples.sigma.shape[1], TILE):
        sum_wc, sum_wt, sum_w, sum_abs_sigma, sum_thickness = composite_chunk(r, start, optical_depth, samples, 1,
                                                                              cutoff, out)  # fmt: skip
        acc_colour += sum_wc
        acc_depth += sum_wt
        acc_opacity += sum_w
        sigma_sum += sum_abs_sigma
        optical_depth += sum_thickness
    if lane != 0:
        return
    background = samples.background[r]
    c = write_composite(r, acc_colour, acc_depth, acc_opacity, background, out)
    write_ray_losses(r, c, acc_depth, sigma_sum, background, loss)


@wp.kernel
def render_loss_backward_tiled(samples: RenderSamples, loss: Loss, saved: Composite, grads: RenderGrads):
    """render_loss_backward (kernels/training_batch.py), one block per ray.

    A ray outside the loss (scale 0) runs the same tile code with zero
    cotangents, which writes its zero gradients: every thread of the block
    must reach every tile operation, so no early return before them.
    """
    r, lane = wp.tid()
    scale = loss_scale(loss.hit[r], loss.n_hit[0])
    background = samples.background[r]
    g_colour, g_depth, g_s = loss_cotangents(r, scale, loss, saved.colour[r], saved.depth[r], background)
    cutoff = free_space_cutoff(r, loss)
    base = -wp.dot(g_colour, background)
    no_weight_cotangent = wp.tile_zeros(shape=(1, TILE), dtype=float)
    later = float(0.0)
    n = samples.sigma.shape[1]
    for chunk in range((n + TILE - 1) // TILE - 1, -1, -1):
        start = chunk * TILE
        density = wp.tile_map(signum_times_in_front, wp.tile_load(samples.sigma, shape=(1, TILE), offset=(r, start)),
                              wp.tile_load(samples.t, shape=(1, TILE), offset=(r, start)), g_s, cutoff)  # fmt: skip
        later += gradient_chunk(r, start, later, no_weight_cotangent, density, samples, saved, g_colour, g_depth, base,
                                grads)  # fmt: skip
