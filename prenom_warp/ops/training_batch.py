"""The fused ops of one training iteration: the ray batch and the rendered loss.

:func:`sample_training_rays` replaces the trainer's draws, gathers, ray/box
test and sampling (kernels/training_batch.py, one launch); :func:`render_loss`
replaces volume rendering and the loss arithmetic (one launch forward, one
backward). Neither syncs with the host unless asked to check values, and
their randomness comes from a device step counter, so a training step built
from them can be captured in a CUDA graph. Twins with the same signatures:
:mod:`prenom_warp.reference.training_batch`.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import torch

from prenom_warp.base.errors import InputValueError
from .common import bundle, check_tensor, launch, launch_compositing, use_tiled, warp, warp_ctype
from .density_grid import check_grid
from .sampling import check_count, check_float, check_seed, check_uniform_mix, ray_sampler
from .volume_rendering import composite, render_samples

__all__ = [
    "TrainingRays",
    "sample_training_rays",
    "sample_training_rays_using",
    "render_loss",
    "render_loss_using",
    "LOSS_NAMES",
]

# The order of render_loss's output vector.
LOSS_NAMES = ("loss", "colour", "depth", "density")


class TrainingRays(NamedTuple):
    """One iteration's ray batch (normalised object frame; docs/design.md).

    Attributes:
        points: (n_rays, n_samples, 3) float32 sample points clamped to [0, 1]^3.
        t, delta: (n_rays, n_samples) float32 samples (camera-z depth) and
            intervals; zeros for rays that miss the box.
        hit: (n_rays,) bool, the ray crosses the object's box.
        rgb: (n_rays, 3) float32 pixel colour; depth: (n_rays,) float32
            camera-z depth in metres (0 = invalid); is_object: (n_rays,)
            float32 1 on the object's mask, 0 on background pixels.
        background: (n_rays, 3) float32 random background colour in [0, 1).
        pixel: (n_rays,) int64 the drawn pixel's index in the pool.
        n_hit: (1,) float32 number of rays that hit the box.
    """

    points: torch.Tensor
    t: torch.Tensor
    delta: torch.Tensor
    hit: torch.Tensor
    rgb: torch.Tensor
    depth: torch.Tensor
    is_object: torch.Tensor
    background: torch.Tensor
    pixel: torch.Tensor
    n_hit: torch.Tensor


def _kernels():
    warp().init()
    from prenom_warp.kernels import training_batch

    return training_batch


def _check_pool(pool_uv, pool_rgb, pool_depth, pool_is_object, view_offsets, view_counts, ray_linear, ray_origin):
    sizes: dict = {}
    f32 = torch.float32
    check_tensor("pool_uv", pool_uv, dtype=f32, shape=("n_pixels", 2), sizes=sizes)
    device = pool_uv.device
    check_tensor("pool_rgb", pool_rgb, dtype=f32, shape=("n_pixels", 3), sizes=sizes, device=device)
    check_tensor("pool_depth", pool_depth, dtype=f32, shape=("n_pixels",), sizes=sizes, device=device)
    check_tensor("pool_is_object", pool_is_object, dtype=f32, shape=("n_pixels",), sizes=sizes, device=device)
    check_tensor("view_offsets", view_offsets, dtype=torch.int64, shape=("n_views",), sizes=sizes, device=device)
    check_tensor("view_counts", view_counts, dtype=torch.int64, shape=("n_views",), sizes=sizes, device=device)
    check_tensor("ray_linear", ray_linear, dtype=f32, shape=("n_views", 3, 3), sizes=sizes, device=device)
    check_tensor("ray_origin", ray_origin, dtype=f32, shape=("n_views", 3), sizes=sizes, device=device)
    if sizes["n_pixels"] == 0 or sizes["n_views"] == 0:
        raise InputValueError("pool: expected at least one view with at least one pixel")
    return device, sizes["n_pixels"]


def check_pool_values(pool_uv, view_offsets, view_counts, ray_linear, ray_origin, density_grid, n_pixels) -> None:
    """Pools that index inside themselves, finite pixels and ray maps, and
    invertible maps (a singular one gives zero-length directions). One host sync."""
    with torch.no_grad():
        ends = view_offsets + view_counts
        flags = [
            (view_counts >= 1).all(),
            ((view_offsets >= 0) & (ends <= n_pixels)).all(),
            torch.isfinite(pool_uv).all(),
            (torch.isfinite(ray_linear).all() & torch.isfinite(ray_origin).all()),
            (torch.linalg.det(ray_linear.double()).abs() > 0).all(),
        ]
        if density_grid is not None:
            flags.append(torch.isfinite(density_grid).all())
        ok = torch.stack(flags).cpu()
    messages = (
        "view_counts: every view needs at least one pixel",
        f"view_offsets, view_counts: each view's range must lie inside the pool of {n_pixels} pixels",
        "pool_uv: contains NaN or infinite pixel coordinates",
        "ray_linear, ray_origin: contain NaN or infinite values",
        "ray_linear: a view's pixel-to-ray map is singular (it would give zero-length directions)",
        "density_grid: contains NaN or infinite values",
    )
    for good, message in zip(ok.tolist(), messages):
        if not good:
            raise InputValueError(message)


def sample_training_rays(
    pool_uv: torch.Tensor,
    pool_rgb: torch.Tensor,
    pool_depth: torch.Tensor,
    pool_is_object: torch.Tensor,
    view_offsets: torch.Tensor,
    view_counts: torch.Tensor,
    ray_linear: torch.Tensor,
    ray_origin: torch.Tensor,
    density_grid: Optional[torch.Tensor],
    step: torch.Tensor,
    n_rays: int,
    n_samples: int,
    n_coarse: int,
    seed: int,
    eps: float = 1e-4,
    check_values: bool = True,
    uniform_mix: float = 0.0,
) -> TrainingRays:
    """Draw one iteration's training rays and their samples.

    Ray r picks view ``v = floor(u0 V)`` and pixel ``offsets[v] + floor(u1
    counts[v])`` of its pool, with background ``(u2, u3, u4)``, where
    ``u_k = uniform01(draw_seed, 5 r + k)``; its ray is ``o = ray_origin[v]``,
    ``d = ray_linear[v] [u, v, 1]``; its samples are
    :func:`~prenom_warp.ops.sampling.stratified_samples` (``density_grid``
    None) or :func:`~prenom_warp.ops.sampling.cdf_samples` with seed
    ``sample_seed`` (seeds of ``step``: kernels/training_batch.py).

    Kernels: one block of lanes per ray on CUDA
    (kernels/tiled_training_rays.py), one thread per ray elsewhere
    (kernels/training_batch.py); both give the same outputs bit for bit, and
    :func:`sample_training_rays_using` names the family.

    Args:
        pool_uv: (n_pixels, 2) float32 pixel coordinates (column, row).
        pool_rgb: (n_pixels, 3) float32; pool_depth: (n_pixels,) float32
            metres; pool_is_object: (n_pixels,) float32 0/1.
        view_offsets, view_counts: (n_views,) int64 each view's range in the pool.
        ray_linear: (n_views, 3, 3) float32 pixel-to-direction maps into the
            normalised object frame; ray_origin: (n_views, 3) float32 camera
            centres in that frame.
        density_grid: (R, R, R) float32 prior grid for CDF sampling, or None
            for stratified samples.
        step: (1,) int64 iteration counter on the same device (read, not
            changed: the caller advances it, on the device if it likes).
        n_rays, n_samples, n_coarse: batch size, samples per ray (N_r) and
            coarse bins (N_c), each >= 1.
        seed: any int (mod 2^32). eps: CDF escape threshold (paper: 1e-4).
        check_values: check the pool's ranges and finiteness (one host sync);
            a trainer that built the pool itself passes False.
        uniform_mix: CDF sampling's uniform share, as
            :func:`~prenom_warp.ops.sampling.cdf_samples`' (0: the paper's).

    Returns:
        TrainingRays.
    """
    return sample_training_rays_using(
        None, pool_uv, pool_rgb, pool_depth, pool_is_object, view_offsets, view_counts, ray_linear, ray_origin,
        density_grid, step, n_rays, n_samples, n_coarse, seed, eps, check_values, uniform_mix,
    )  # fmt: skip


def sample_training_rays_using(
    kernels: Optional[str],
    pool_uv: torch.Tensor,
    pool_rgb: torch.Tensor,
    pool_depth: torch.Tensor,
    pool_is_object: torch.Tensor,
    view_offsets: torch.Tensor,
    view_counts: torch.Tensor,
    ray_linear: torch.Tensor,
    ray_origin: torch.Tensor,
    density_grid: Optional[torch.Tensor],
    step: torch.Tensor,
    n_rays: int,
    n_samples: int,
    n_coarse: int,
    seed: int,
    eps: float = 1e-4,
    check_values: bool = True,
    uniform_mix: float = 0.0,
) -> TrainingRays:
    """:func:`sample_training_rays` on the kernel family ``kernels``: "loop",
    "tiled", or None for the device's default. For comparing the families
    (tests, benchmarks: the same bits either way); a user calls
    :func:`sample_training_rays`."""
    device, n_pixels = _check_pool(
        pool_uv, pool_rgb, pool_depth, pool_is_object, view_offsets, view_counts, ray_linear, ray_origin
    )
    if density_grid is not None:
        check_grid("density_grid", density_grid, device=device)
    check_tensor("step", step, dtype=torch.int64, shape=(1,), device=device)
    n_rays = check_count("n_rays", n_rays)
    n_samples = check_count("n_samples", n_samples)
    n_coarse = check_count("n_coarse", n_coarse)
    seed = check_seed(seed)
    eps = check_float("eps", eps, minimum=0.0)
    mix, keep = check_uniform_mix(uniform_mix)
    if check_values:
        check_pool_values(pool_uv, view_offsets, view_counts, ray_linear, ray_origin, density_grid, n_pixels)
    wp = warp()
    k = _kernels()
    f32 = torch.float32
    out = TrainingRays(
        points=torch.empty((n_rays, n_samples, 3), dtype=f32, device=device),
        t=torch.empty((n_rays, n_samples), dtype=f32, device=device),
        delta=torch.empty((n_rays, n_samples), dtype=f32, device=device),
        hit=torch.empty((n_rays,), dtype=torch.bool, device=device),
        rgb=torch.empty((n_rays, 3), dtype=f32, device=device),
        depth=torch.empty((n_rays,), dtype=f32, device=device),
        is_object=torch.empty((n_rays,), dtype=f32, device=device),
        background=torch.empty((n_rays, 3), dtype=f32, device=device),
        pixel=torch.empty((n_rays,), dtype=torch.int64, device=device),
        n_hit=torch.empty((0,), dtype=f32, device=device),  # counted after the launch
    )
    c = warp_ctype
    pool = bundle(k.PixelPool, uv=c(pool_uv, wp.vec2), rgb=c(pool_rgb, wp.vec3), depth=c(pool_depth),
                  is_object=c(pool_is_object), view_offsets=c(view_offsets), view_counts=c(view_counts),
                  ray_linear=c(ray_linear, wp.mat33), ray_origin=c(ray_origin, wp.vec3))  # fmt: skip
    sampler = ray_sampler(density_grid, n_coarse, n_samples, seed, eps, mix, keep)
    rays = bundle(k.TrainingRays, points=c(out.points, wp.vec3), t=c(out.t), delta=c(out.delta), hit=c(out.hit),
                  rgb=c(out.rgb, wp.vec3), depth=c(out.depth), is_object=c(out.is_object),
                  background=c(out.background, wp.vec3), pixel=c(out.pixel))  # fmt: skip
    inputs = [pool, sampler, c(step), rays]
    if use_tiled(kernels, device):
        # One block of lanes per ray, the same outputs bit for bit
        # (kernels/tiled_training_rays.py).
        from prenom_warp.kernels import tiled_training_rays

        launch(tiled_training_rays.training_rays_kernel_tiled, n_rays, inputs, device, tiled_rays=True)
    else:
        launch(k.training_rays_kernel, n_rays, inputs, device, per_ray=True)
    # The in-box count by one reduction, not one same-address atomic per ray
    # in the kernel; exact in float32 up to 2^24 rays.
    return out._replace(n_hit=out.hit.sum(dtype=f32).reshape(1))


def _check_loss_inputs(t, delta, sigma, rgb, background, target_rgb, target_depth, is_object, hit, n_hit):
    sizes: dict = {}
    f32 = torch.float32
    check_tensor("t", t, dtype=f32, shape=("n_rays", "n_samples"), sizes=sizes)
    device = t.device
    for name, value, shape in (
        ("delta", delta, ("n_rays", "n_samples")),
        ("sigma", sigma, ("n_rays", "n_samples")),
        ("rgb", rgb, ("n_rays", "n_samples", 3)),
        ("background", background, ("n_rays", 3)),
        ("target_rgb", target_rgb, ("n_rays", 3)),
        ("target_depth", target_depth, ("n_rays",)),
        ("is_object", is_object, ("n_rays",)),
        ("n_hit", n_hit, (1,)),
    ):
        check_tensor(name, value, dtype=f32, shape=shape, sizes=sizes, device=device)
    check_tensor("hit", hit, dtype=torch.bool, shape=("n_rays",), sizes=sizes, device=device)


def render_loss(
    t: torch.Tensor,
    delta: torch.Tensor,
    sigma: torch.Tensor,
    rgb: torch.Tensor,
    background: torch.Tensor,
    target_rgb: torch.Tensor,
    target_depth: torch.Tensor,
    is_object: torch.Tensor,
    hit: torch.Tensor,
    n_hit: torch.Tensor,
    lambda_depth: float,
    lambda_density: float,
    free_space_margin: Optional[float] = None,
    free_space_margin_per_m2: float = 0.0,
) -> torch.Tensor:
    """Render the rays and return the training loss and its terms.

    Per in-box ray (``hit``), with C, D the rendered colour and depth
    (:func:`~prenom_warp.ops.volume_rendering.render_rays`) and n = max(n_hit, 1):
    colour = mean_rgb (C - target)^2 / n, target the pixel's colour on object
    rays and ``background`` on background rays; depth = |D - target_depth| / n
    on object rays with target_depth > 0; density = sum_i |sigma_i| / n over
    every sample of a background ray and, with a ``free_space_margin`` m0,
    over the samples of an object ray with target_depth D > 0 at
    t < D - (m0 + m2 D^2), m2 = ``free_space_margin_per_m2`` (a line-of-sight
    term: the camera saw through them). loss = colour +
    lambda_depth depth + lambda_density density, each summed over rays.

    Args:
        t, delta, sigma: (n_rays, n_samples) float32; rgb: (n_rays, n_samples, 3)
            float32; background, target_rgb: (n_rays, 3) float32;
            target_depth, is_object: (n_rays,) float32; hit: (n_rays,) bool;
            n_hit: (1,) float32 (TrainingRays' fields).
        lambda_depth, lambda_density: finite weights >= 0.
        free_space_margin: metres >= 0 (t and target_depth are camera-z
            metres), or None: object rays add nothing to the density term
            (the paper's loss).
        free_space_margin_per_m2: m2 >= 0, metres per square metre.

    Returns:
        (4,) float32 [loss, colour, depth, density] (LOSS_NAMES),
        differentiable with respect to sigma and rgb.
    """
    return render_loss_using(None, t, delta, sigma, rgb, background, target_rgb, target_depth, is_object, hit, n_hit,
                             lambda_depth, lambda_density, free_space_margin, free_space_margin_per_m2)  # fmt: skip


def render_loss_using(
    kernels: Optional[str],
    t: torch.Tensor,
    delta: torch.Tensor,
    sigma: torch.Tensor,
    rgb: torch.Tensor,
    background: torch.Tensor,
    target_rgb: torch.Tensor,
    target_depth: torch.Tensor,
    is_object: torch.Tensor,
    hit: torch.Tensor,
    n_hit: torch.Tensor,
    lambda_depth: float,
    lambda_density: float,
    free_space_margin: Optional[float] = None,
    free_space_margin_per_m2: float = 0.0,
) -> torch.Tensor:
    """:func:`render_loss` on the kernel family ``kernels``: "loop", "tiled",
    or None for the device's default. For comparing the families (tests,
    benchmarks: the same values to float32 rounding); a user calls
    :func:`render_loss`."""
    _check_loss_inputs(t, delta, sigma, rgb, background, target_rgb, target_depth, is_object, hit, n_hit)
    lambda_depth = check_float("lambda_depth", lambda_depth, minimum=0.0)
    lambda_density = check_float("lambda_density", lambda_density, minimum=0.0)
    margin = free_space_margin_value(free_space_margin)
    per_m2 = check_float("free_space_margin_per_m2", free_space_margin_per_m2, minimum=0.0)
    tiled = use_tiled(kernels, t.device)
    return _RenderLoss.apply(
        t, delta, sigma, rgb, background, target_rgb, target_depth, is_object, hit, n_hit,
        (lambda_depth, lambda_density, margin, per_m2), tiled,
    )  # fmt: skip


def free_space_margin_value(free_space_margin: Optional[float]) -> float:
    """The kernels' margin: ``free_space_margin`` checked (metres >= 0), or
    FAR_AWAY for None (no object-ray sample is in front of D - FAR_AWAY)."""
    if free_space_margin is None:
        return float(_kernels().FAR_AWAY)
    return check_float("free_space_margin", free_space_margin, minimum=0.0)


def _loss(target_rgb, target_depth, is_object, hit, n_hit, lambdas, ray_losses, grad_losses):
    """The Loss bundle (kernels/training_batch.py) of the tensors (None: the
    other pass's term array, a placeholder)."""
    wp = warp()
    c = warp_ctype
    return bundle(_kernels().Loss, target_rgb=c(target_rgb, wp.vec3), target_depth=c(target_depth),
                  is_object=c(is_object), hit=c(hit), n_hit=c(n_hit), lambda_depth=lambdas[0],
                  lambda_density=lambdas[1], free_space_margin=lambdas[2], free_space_margin_per_m2=lambdas[3], ray_losses=None if ray_losses is None else c(ray_losses),
                  grad_losses=None if grad_losses is None else c(grad_losses))  # fmt: skip


class _RenderLoss(torch.autograd.Function):
    """Forward: composite, per-ray loss terms, their sum; backward: one reverse
    pass per ray from the saved weights and T_{i+1} (as render_rays)."""

    @staticmethod
    def forward(ctx, t, delta, sigma, rgb, background, target_rgb, target_depth, is_object, hit, n_hit, weights_margin,
                tiled):  # fmt: skip
        k = _kernels()
        n_rays, n_samples = sigma.shape
        f32, device = torch.float32, sigma.device
        colour = torch.empty((n_rays, 3), dtype=f32, device=device)
        depth = torch.empty((n_rays,), dtype=f32, device=device)
        opacity = torch.empty((n_rays,), dtype=f32, device=device)
        weights = torch.empty((n_rays, n_samples), dtype=f32, device=device)
        transmittance_after = torch.empty((n_rays, n_samples), dtype=f32, device=device)
        ray_losses = torch.empty((4, n_rays), dtype=f32, device=device)  # term-major
        targets = (target_rgb, target_depth, is_object, hit, n_hit)
        outputs = (colour, depth, opacity, weights, transmittance_after)
        args = [
            render_samples(t, delta, sigma, rgb, background),
            _loss(*targets, weights_margin, ray_losses, None),  # grad_losses: the backward's
            composite(*outputs),
        ]
        ctx.tiled = tiled
        launch_compositing(k.render_loss_forward, n_rays, args, device, tiled=tiled)
        ctx.save_for_backward(t, delta, sigma, rgb, background, *targets, *outputs)
        ctx.lambdas = weights_margin  # (lambda_depth, lambda_density, free_space_margin, its per-m^2 part)
        # One reduction of the per-ray terms (a fixed order: reproducible), over
        # contiguous rows, which torch sums faster than the columns of an
        # (n_rays, 4) tensor (benchmarks/profile_train_step.py).
        return ray_losses.sum(dim=1)

    @staticmethod
    def backward(ctx, grad_losses):
        k = _kernels()
        saved = ctx.saved_tensors
        samples, targets, outputs = saved[:5], saved[5:10], saved[10:]
        sigma, rgb, background = samples[2], samples[3], samples[4]
        grad_sigma = torch.empty_like(sigma)
        grad_rgb = torch.empty_like(rgb)
        if grad_losses is None:
            grad_losses = torch.zeros((4,), dtype=torch.float32, device=sigma.device)
        wp = warp()
        args = [
            render_samples(*samples),
            _loss(*targets, ctx.lambdas, None, grad_losses.contiguous()),  # ray_losses: the forward's
            composite(*outputs),
            bundle(k.RenderGrads, sigma=warp_ctype(grad_sigma), rgb=warp_ctype(grad_rgb, wp.vec3),
                   background=None),  # the background is no parameter
        ]  # fmt: skip
        launch_compositing(k.render_loss_backward, sigma.shape[0], args, sigma.device, tiled=ctx.tiled)
        return None, None, grad_sigma, grad_rgb, None, None, None, None, None, None, None, None
