"""The fused training ops (prenom_warp.ops.training_batch) against their twins."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from prenom_warp.base.errors import InputTypeError, InputValueError
from prenom_warp.ops import training_batch as op
from prenom_warp.reference import training_batch as twin
from prenom_warp.data.render import look_at

# Ray directions come from a mat33 product in both, in the same order, but
# torch's CPU and CUDA kernels may still differ from Warp's by an ulp or two;
# samples and points inherit that through the slab test. Relative 1e-5 is a
# few ulps of float32 at these magnitudes (t up to ~4 in the normalised frame).
SAMPLE_TOL = dict(rtol=1e-5, atol=1e-6)
# Loss values: the same per-ray terms, summed by torch in both, but each term's
# compositing associates differently (loop or tiled kernels vs the twin's cumsum).
LOSS_TOL = dict(rtol=1e-5, atol=1e-7)
# Gradients: the same analytic backward in a different association order.
GRAD_TOL = dict(rtol=1e-4, atol=1e-6)


def make_pool(device, n_views=3, width=24, height=20, seed=0):
    """A random pixel pool of views looking at the unit cube from ~2 units away."""
    rng = np.random.default_rng(seed)
    K = np.array([[30.0, 0.0, width / 2], [0.0, 30.0, height / 2], [0.0, 0.0, 1.0]])
    linears, origins, counts = [], [], []
    for v in range(n_views):
        angle = 2 * np.pi * v / n_views
        centre = np.array([0.5 + 2.0 * np.cos(angle), 0.5 + 2.0 * np.sin(angle), 1.2])
        linears.append(look_at(centre, (0.5, 0.5, 0.5))[:3, :3] @ np.linalg.inv(K))
        origins.append(centre)
        counts.append(int(rng.integers(20, width * height)))
    n_pixels = sum(counts)
    uv = np.stack([rng.integers(0, width, n_pixels), rng.integers(0, height, n_pixels)], axis=1)
    f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32, device=device).contiguous()  # noqa: E731
    i64 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.int64, device=device).contiguous()  # noqa: E731
    depth = rng.uniform(0.5, 3.0, n_pixels) * (rng.uniform(size=n_pixels) > 0.2)  # some invalid (0) depths
    return dict(
        pool_uv=f32(uv),
        pool_rgb=f32(rng.uniform(size=(n_pixels, 3))),
        pool_depth=f32(depth),
        pool_is_object=f32(rng.uniform(size=n_pixels) > 0.5),
        view_offsets=i64(np.concatenate([[0], np.cumsum(counts)[:-1]])),
        view_counts=i64(counts),
        ray_linear=f32(np.stack(linears)),
        ray_origin=f32(np.stack(origins)),
    )


def blob_grid(device, resolution=16):
    """A positive density blob in the cube's centre (a prior-like grid)."""
    x = torch.linspace(0, 1, resolution, device=device)
    gx, gy, gz = torch.meshgrid(x, x, x, indexing="ij")
    r2 = (gx - 0.5) ** 2 + (gy - 0.5) ** 2 + (gz - 0.45) ** 2
    return (40.0 * torch.exp(-r2 / 0.02)).contiguous()


def _sample(module, pool, grid, step_value, device, n_rays=300, n_samples=12, n_coarse=10, uniform_mix=0.0,
            kernels=None):  # fmt: skip
    """The op on the kernel family ``kernels`` (None: the device's), or the twin."""
    step = torch.tensor([step_value], dtype=torch.int64, device=device)
    kw = dict(**pool, density_grid=grid, step=step, n_rays=n_rays, n_samples=n_samples, n_coarse=n_coarse,
              seed=1234, uniform_mix=uniform_mix)  # fmt: skip
    if module is op:
        return op.sample_training_rays_using(kernels, **kw)
    return module.sample_training_rays(**kw)


def test_sample_training_rays_with_a_uniform_mix_matches_twin(device, render_kernels):
    """The fused ray kernel's CDF with uniform_mix (0.5) agrees with the twin
    as the plain CDF does, and differs from the plain CDF."""
    pool = make_pool(device)
    grid = (torch.rand(12, 12, 12, generator=torch.Generator().manual_seed(2)) * 4 - 0.5).to(device)
    got = _sample(op, pool, grid, 7, device, uniform_mix=0.5, kernels=render_kernels)
    want = _sample(twin, pool, grid, 7, device, uniform_mix=0.5)
    for name in ("t", "delta", "points"):
        torch.testing.assert_close(getattr(got, name), getattr(want, name), rtol=0, atol=2e-5, msg=name)
    assert not torch.equal(got.t, _sample(op, pool, grid, 7, device, kernels=render_kernels).t)


@pytest.mark.parametrize("use_grid", [False, True], ids=["stratified", "cdf"])
def test_sample_training_rays_matches_twin(device, use_grid, render_kernels):
    pool = make_pool(device)
    # Moderate densities as in test_sampling.test_cdf_matches_twin: there the
    # only difference (an ulp of exp) moves t by < 2e-5. Steep grids amplify
    # it in nearly empty bins (target shift / bin weight), so none here.
    grid = None
    if use_grid:
        grid = (torch.rand(12, 12, 12, generator=torch.Generator().manual_seed(2)) * 4 - 0.5).to(device)
    got = _sample(op, pool, grid, 7, device, kernels=render_kernels)
    want = _sample(twin, pool, grid, 7, device)
    # The draws are bit-exact, so the picked pixels and backgrounds are equal.
    for name in ("hit", "pixel", "rgb", "depth", "is_object", "background", "n_hit"):
        torch.testing.assert_close(getattr(got, name), getattr(want, name), rtol=0, atol=0, msg=name)
    tol = dict(rtol=0, atol=2e-5) if use_grid else SAMPLE_TOL
    for name in ("t", "delta", "points"):
        torch.testing.assert_close(getattr(got, name), getattr(want, name), **tol, msg=name)
    assert 0 < float(got.n_hit) <= 300  # cameras look at the cube: most rays hit it
    assert float(got.n_hit) > 100
    assert bool((got.points >= 0).all() and (got.points <= 1).all())
    assert bool((got.delta >= 0).all())


def test_step_counter_changes_the_draws(device):
    pool = make_pool(device)
    a, b, again = (_sample(op, pool, None, s, device) for s in (3, 4, 3))
    assert not torch.equal(a.background, b.background)
    assert not torch.equal(a.t, b.t)
    torch.testing.assert_close(a.t, again.t, rtol=0, atol=0)
    torch.testing.assert_close(a.background, again.background, rtol=0, atol=0)


def test_cdf_samples_concentrate_on_the_prior(device, render_kernels):
    """Rays through a blob prior put their CDF samples near it, where the
    stratified samples of the same rays (same draws: same pixels) spread over
    the whole box interval; a broken CDF would not move them."""
    pool = make_pool(device)
    grid = blob_grid(device)
    cdf = _sample(op, pool, grid, 0, device, n_rays=400, n_coarse=32, kernels=render_kernels)
    uniform = _sample(op, pool, None, 0, device, n_rays=400, kernels=render_kernels)
    centre = torch.tensor([0.5, 0.5, 0.45], device=device)
    near_uniform = (uniform.points - centre).norm(dim=-1)
    near_cdf = (cdf.points - centre).norm(dim=-1)
    closest = near_uniform.min(dim=1).values  # ~ each ray's closest approach (dense uniform samples)
    through_blob = uniform.hit & (closest < 0.2)
    assert int(through_blob.sum()) >= 15
    # How far past its closest approach a ray's samples lie, on average.
    excess_cdf = (near_cdf - closest[:, None])[through_blob].mean()
    excess_uniform = (near_uniform - closest[:, None])[through_blob].mean()
    assert float(excess_cdf) < 0.4 * float(excess_uniform)


def sparse_grid(device, resolution=12, seed=3):
    """Steep, mostly empty density: many bins of exactly zero weight (negative
    values clamp to sigma = 0), some rays that escape (no weight at all)."""
    u = torch.rand(resolution, resolution, resolution, generator=torch.Generator().manual_seed(seed))
    return torch.where(u > 0.8, u * 60.0, -torch.ones_like(u)).contiguous().to(device)


def _grid(name, device):
    if name == "stratified":
        return None
    if name == "random":
        return (torch.rand(12, 12, 12, generator=torch.Generator().manual_seed(2)) * 4 - 0.5).to(device)
    if name == "blob":
        return blob_grid(device)
    return sparse_grid(device)


def _assert_bit_identical(a, b):
    for name in a._fields:
        assert torch.equal(getattr(a, name), getattr(b, name)), name


@pytest.mark.parametrize("mix", [0.0, 0.5], ids=["mix0", "mix0.5"])
@pytest.mark.parametrize("grid_name", ["stratified", "random", "blob", "sparse"])
@pytest.mark.parametrize(
    "n_samples, n_coarse", [(32, 32), (12, 10), (16, 48), (48, 16), (1, 1)], ids=lambda v: str(v)
)
def test_tiled_ray_batch_is_bit_identical_to_the_loop_kernel(device, grid_name, mix, n_samples, n_coarse):
    """The tiled ray kernel (kernels/tiled_training_rays.py) writes exactly the
    loop kernel's outputs: stratified and prior-CDF samples, rays that miss
    the box, escaped prior rays, zero-weight bins, the uniform mix (which the
    stratified sampler ignores), and sample / bin counts below, at and above
    the 32 lanes. On the CPU the block is one lane, so every bin is a chunk."""
    pool = make_pool(device)
    grid = _grid(grid_name, device)
    kw = dict(n_rays=300, n_samples=n_samples, n_coarse=n_coarse, uniform_mix=mix)
    loop = _sample(op, pool, grid, 7, device, **kw, kernels="loop")
    tiled = _sample(op, pool, grid, 7, device, **kw, kernels="tiled")
    _assert_bit_identical(loop, tiled)
    assert bool((~loop.hit).any()) and bool(loop.hit.any())  # misses and hits both covered
    if grid_name in ("blob", "sparse") and mix == 0.0 and n_coarse > 1:
        # Escaped prior rays take the stratified samples (same sample seed):
        # both kinds of in-box ray occur.
        stratified = _sample(op, pool, None, 7, device, **kw, kernels="loop")
        same = (loop.t == stratified.t).all(dim=1) & loop.hit
        assert 0 < int(same.sum()) < int(loop.hit.sum())


def test_tiled_ray_batch_follows_the_step_counter(device):
    """Both families draw the same batch of each step, and a new one per step."""
    pool = make_pool(device)
    grid = sparse_grid(device)
    for step in (0, 1, 123456789):
        loop = _sample(op, pool, grid, step, device, kernels="loop")
        tiled = _sample(op, pool, grid, step, device, kernels="tiled")
        _assert_bit_identical(loop, tiled)


# Warp >= 1.20 runs CPU blocks of several threads as cooperative fibers
# (wp.config.enable_cpu_blocks): the tiled kernel then runs with lanes > 1 as
# on CUDA (shared tiles, per-lane walks, chunks of lanes bins). A subprocess,
# so that the setting and its builds stay out of the other tests (its own
# kernel cache folder).
_LANES_SCRIPT = textwrap.dedent(
    """
    import json, os, sys
    os.environ["WARP_CACHE_PATH"] = sys.argv[2]
    import torch
    import warp as wp
    wp.config.quiet = True
    wp.config.enable_backward = False
    wp.config.enable_cpu_blocks = True
    wp.init()
    sys.path.insert(0, sys.argv[3])
    from test_training_batch import _grid, _sample, make_pool
    from prenom_warp.ops import training_batch as op
    from prenom_warp.kernels.tiled_training_rays import training_rays_kernel_tiled

    state = {"lanes": 1, "tiled_launches": 0}

    def launch(kernel, dim, inputs, device, *, per_ray=False, tiled_rays=False, tile_threads=None):
        if tiled_rays:
            assert kernel is training_rays_kernel_tiled
            state["tiled_launches"] += 1
            lanes = state["lanes"]
            wp.launch(kernel, dim=(dim, lanes), inputs=inputs, device="cpu", block_dim=lanes)
        else:
            wp.launch(kernel, dim=dim, inputs=inputs, device="cpu", block_dim=1)

    op.launch = launch
    device = torch.device("cpu")
    pool = make_pool(device)
    mismatches = []
    for lanes in json.loads(sys.argv[1]):
        state["lanes"] = lanes
        for grid_name in ("stratified", "random", "blob", "sparse"):
            grid = _grid(grid_name, device)
            for n_samples, n_coarse in ((32, 32), (12, 10), (16, 48), (48, 16), (33, 70)):
                for mix in (0.0, 0.5):
                    kw = dict(n_rays=200, n_samples=n_samples, n_coarse=n_coarse, uniform_mix=mix)
                    out = {}
                    for name in ("loop", "tiled"):
                        out[name] = _sample(op, pool, grid, 7, device, **kw, kernels=name)
                    for field in out["loop"]._fields:
                        if not torch.equal(getattr(out["loop"], field), getattr(out["tiled"], field)):
                            mismatches.append([lanes, grid_name, n_samples, n_coarse, mix, field])
    print("RESULTS " + json.dumps({"mismatches": mismatches, "tiled_launches": state["tiled_launches"]}))
    """
)


@pytest.mark.skipif(not hasattr(__import__("warp").config, "enable_cpu_blocks"), reason="needs Warp's CPU blocks")
def test_tiled_ray_batch_with_several_lanes_is_bit_identical():
    """The CUDA configuration (32 lanes a ray) and odd lane counts (7: chunk
    boundaries inside the bins and the samples), run on the CPU's fibers."""
    import pathlib

    tests = pathlib.Path(__file__).resolve().parent
    cache = tests.parent / "build" / "warp-cache-cpu-blocks"
    lanes = [32, 7]
    run = subprocess.run(
        [sys.executable, "-c", _LANES_SCRIPT, json.dumps(lanes), str(cache), str(tests)],
        capture_output=True, text=True, timeout=600, cwd=str(tests.parent),
    )  # fmt: skip
    lines = [line for line in run.stdout.splitlines() if line.startswith("RESULTS ")]
    assert run.returncode == 0 and lines, run.stderr[-3000:]
    results = json.loads(lines[-1][len("RESULTS ") :])
    assert results["tiled_launches"] == len(lanes) * 4 * 5 * 2
    assert results["mismatches"] == []


def _loss_inputs(device, n_rays=64, n_samples=10, seed=0):
    pool = make_pool(device)
    rays = _sample(op, pool, None, seed, device, n_rays=n_rays, n_samples=n_samples)
    g = torch.Generator(device="cpu").manual_seed(seed)
    sigma = (torch.rand(n_rays, n_samples, generator=g) * 8.0).to(device)
    sigma[0, :3] = 0.0  # exact zeros: |sigma| has gradient 0 there in both
    rgb = torch.rand(n_rays, n_samples, 3, generator=g).to(device)
    return rays, sigma.requires_grad_(), rgb.requires_grad_()


def _losses(module, rays, sigma, rgb, lambdas=(0.7, 0.05), kernels=None, margin=None):
    """``margin``: None, a free_space_margin, or (free_space_margin, free_space_margin_per_m2)."""
    margin = margin if isinstance(margin, tuple) else (margin, 0.0)
    """The op on the kernel family ``kernels`` (None: the device's), or the twin."""
    args = (rays.t, rays.delta, sigma, rgb, rays.background, rays.rgb, rays.depth, rays.is_object, rays.hit,
            rays.n_hit, *lambdas, *margin)  # fmt: skip
    if module is op:
        return op.render_loss_using(kernels, *args)
    return module.render_loss(*args)


# Free-space margins (metres): None is the paper's loss; the pool's depths lie
# inside the unit box's rays, so 0.02 leaves samples in front of them.
MARGINS = [None, 0.02, (0.01, 0.05)]


@pytest.mark.parametrize("margin", MARGINS)
def test_render_loss_matches_twin(device, render_kernels, margin):
    rays, sigma, rgb = _loss_inputs(device)
    got = _losses(op, rays, sigma, rgb, kernels=render_kernels, margin=margin)
    want = _losses(twin, rays, sigma, rgb, margin=margin)
    torch.testing.assert_close(got, want, **LOSS_TOL)
    assert float(got[1]) > 0 and float(got[3]) > 0
    torch.testing.assert_close(got[0], got[1] + 0.7 * got[2] + 0.05 * got[3], **LOSS_TOL)


def test_free_space_margin_adds_the_object_rays_samples_in_front_of_their_depth(device, render_kernels):
    rays, sigma, rgb = _loss_inputs(device)
    paper = _losses(op, rays, sigma, rgb, kernels=render_kernels)
    with_margin = _losses(op, rays, sigma, rgb, kernels=render_kernels, margin=0.02)
    # The added density: |sigma| of object-ray samples at t < depth - 0.02, over n_hit.
    front = (rays.is_object[:, None] > 0) & (rays.depth[:, None] > 0) & (rays.t < rays.depth[:, None] - 0.02)
    front &= rays.hit[:, None]
    assert bool(front.any()), "the test rays need samples in front of their depth"
    added = float((sigma.detach().abs() * front).sum() / rays.n_hit.clamp_min(1.0))
    assert float(with_margin[3] - paper[3]) == pytest.approx(added, rel=1e-4)
    torch.testing.assert_close(with_margin[1:3], paper[1:3], **LOSS_TOL)  # colour and depth unchanged
    # The quadratic part: D - (0.01 + 0.05 D^2).
    quadratic = _losses(op, rays, sigma, rgb, kernels=render_kernels, margin=(0.01, 0.05))
    front = (rays.is_object[:, None] > 0) & (rays.depth[:, None] > 0) & rays.hit[:, None]
    front = front & (rays.t < (rays.depth - 0.01 - 0.05 * rays.depth**2)[:, None])
    added = float((sigma.detach().abs() * front).sum() / rays.n_hit.clamp_min(1.0))
    assert float(quadratic[3] - paper[3]) == pytest.approx(added, rel=1e-4)
    # A margin beyond every depth puts no object-ray sample in the term.
    torch.testing.assert_close(_losses(op, rays, sigma, rgb, kernels=render_kernels, margin=1e6), paper, **LOSS_TOL)


@pytest.mark.parametrize("margin", MARGINS)
def test_render_loss_gradients_match_twin_with_random_cotangents(device, render_kernels, margin):
    rays, sigma, rgb = _loss_inputs(device, seed=1)
    cotangent = torch.randn(4, generator=torch.Generator().manual_seed(5)).to(device)
    got = torch.autograd.grad(_losses(op, rays, sigma, rgb, kernels=render_kernels, margin=margin), (sigma, rgb),
                              cotangent)  # fmt: skip
    want = torch.autograd.grad(_losses(twin, rays, sigma, rgb, margin=margin), (sigma, rgb), cotangent)
    for a, b, name in zip(got, want, ("sigma", "rgb")):
        torch.testing.assert_close(a, b, **GRAD_TOL, msg=name)
    # Missed rays get exactly no gradient.
    missed = ~rays.hit
    if bool(missed.any()):
        assert float(got[0][missed].abs().max()) == 0.0


@pytest.mark.parametrize("margin", MARGINS)
def test_render_loss_gradient_of_total_matches_finite_differences(device, render_kernels, margin):
    """Central differences of the twin in float64 against the kernel's analytic gradient."""
    rays, sigma, rgb = _loss_inputs(device, n_rays=6, n_samples=5, seed=2)
    analytic = torch.autograd.grad(_losses(op, rays, sigma, rgb, kernels=render_kernels, margin=margin)[0], sigma)[0]
    rays64 = rays._replace(**{k: getattr(rays, k).double() for k in ("t", "delta", "rgb", "depth", "is_object",
                                                                       "background", "n_hit")})  # fmt: skip
    s64 = sigma.detach().double()
    h = 1e-6
    numeric = torch.zeros_like(s64)
    for idx in np.ndindex(*s64.shape):
        if float(s64[idx]) < 2 * h:
            continue  # |sigma| is not differentiable at 0
        plus, minus = s64.clone(), s64.clone()
        plus[idx] += h
        minus[idx] -= h
        f = lambda s: float(_losses(twin, rays64, s, rgb.detach().double(), margin=margin)[0])  # noqa: E731
        numeric[idx] = (f(plus) - f(minus)) / (2 * h)
    keep = s64 >= 2 * h
    # float32 analytic vs float64 numeric: relative 1e-3 covers float32 rounding of the suffix sums.
    torch.testing.assert_close(analytic.double()[keep], numeric[keep], rtol=1e-3, atol=1e-5)


def test_bad_inputs_are_refused(device):
    pool = make_pool(device)
    step = torch.zeros(1, dtype=torch.int64, device=device)
    kw = dict(density_grid=None, step=step, n_rays=8, n_samples=4, n_coarse=4, seed=0)
    with pytest.raises(InputTypeError, match="pool_uv"):
        op.sample_training_rays(**{**pool, "pool_uv": pool["pool_uv"].double()}, **kw)
    with pytest.raises(InputValueError, match="inside the pool"):
        op.sample_training_rays(**{**pool, "view_offsets": pool["view_offsets"] + 10_000}, **kw)
    with pytest.raises(InputValueError, match="singular"):
        op.sample_training_rays(**{**pool, "ray_linear": torch.zeros_like(pool["ray_linear"])}, **kw)
    with pytest.raises(InputTypeError, match="step"):
        op.sample_training_rays(**pool, **{**kw, "step": step.int()})
    with pytest.raises(InputValueError, match="n_rays"):
        op.sample_training_rays(**pool, **{**kw, "n_rays": 0})
    rays, sigma, rgb = _loss_inputs(device)
    with pytest.raises(InputValueError, match="rgb"):
        op.render_loss(rays.t, rays.delta, sigma, rgb[:, :-1], rays.background, rays.rgb, rays.depth,
                       rays.is_object, rays.hit, rays.n_hit, 1.0, 0.1)  # fmt: skip
    with pytest.raises(InputValueError, match="lambda_depth"):
        _losses(op, rays, sigma, rgb, lambdas=(-1.0, 0.0))
    with pytest.raises(InputValueError, match="free_space_margin"):
        _losses(op, rays, sigma, rgb, margin=-0.01)
