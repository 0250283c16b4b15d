"""Training one object's NeRF from RGB-D views (paper, "Object-level NeRFs",
"Probabilistic Ray Sampling", "Volume Rendering").

A step: draw rays in the object's 2D boxes, move them to the normalised
object frame, intersect them with the unit box, sample (uniform or CDF from
the density grid), encode and evaluate the field, volume-render over a random
background colour per ray, compute the losses, backward, Adam. The ray batch
is one fused launch and rendering + loss another (prenom_warp/ops/
training_batch.py); the step runs on the training device with no host
synchronisation (pools and ray maps are built and checked once, randomness
comes from a device iteration counter, the losses come back as 0-d tensors),
so on CUDA it is captured in a CUDA graph and replayed (TrainerConfig.cuda_graph).

Ray set (authors' code, where the paper is silent):
- Pixels are drawn uniformly inside each view's 2D box of the object (views
  uniformly too). Pixels of *another* instance are never drawn (occlusion):
  they are left out of the pools.
- Object rays (mask == the object's id in that view) are supervised with the
  image colour and, where the depth is valid, the depth; background rays
  (mask == 0 in the box) with their random background colour and a density
  L1 on their samples.
- Rays that miss the unit box render the background only (their samples have
  ``delta = 0``) and are dropped from every loss, like the authors' code
  keeps only in-box rays.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from typing import Optional, Sequence

import numpy as np
import torch

from prenom_warp.base.configs import check_known_keys
from prenom_warp.base.errors import InputTypeError, InputValueError
from .field import ObjectField
from prenom_warp.base.frames import CameraIntrinsics, Detection, RGBDFrame, check_rigid_transform
from .optim import Adam
from .rays import ObjectState, camera_to_normalised

__all__ = ["TrainingView", "TrainerConfig", "PixelPool", "build_pixel_pool", "ObjectTrainer"]

_SAMPLINGS = ("uniform", "cdf")


@dataclasses.dataclass
class TrainingView:
    """One RGB-D view of one object.

    Attributes:
        rgb: (H, W, 3) float32 in [0, 1].
        depth: (H, W) float32 camera-z depth in metres, 0 = invalid.
        instance_mask: (H, W) int32 instance ids, 0 = no instance.
        object_id: this object's instance id in *this* view's mask.
        intrinsics: the camera.
        T_world_camera: (4, 4) float64 camera-to-world (OpenCV axes).
        box: (x_min, y_min, x_max, y_max) pixels, max exclusive, the object's
            2D box in this view; None derives the tight box of the object's
            mask pixels. Clipped to the image.
    """

    rgb: np.ndarray
    depth: np.ndarray
    instance_mask: np.ndarray
    object_id: int
    intrinsics: CameraIntrinsics
    T_world_camera: np.ndarray
    box: Optional[tuple[int, int, int, int]] = None

    def __post_init__(self):
        h, w = self.intrinsics.height, self.intrinsics.width
        if not isinstance(self.rgb, np.ndarray) or self.rgb.shape != (h, w, 3) or self.rgb.dtype != np.float32:
            raise InputValueError(f"view.rgb: expected float32 ({h}, {w}, 3), got {_describe(self.rgb)}")
        if not isinstance(self.depth, np.ndarray) or self.depth.shape != (h, w) or self.depth.dtype != np.float32:
            raise InputValueError(f"view.depth: expected float32 ({h}, {w}), got {_describe(self.depth)}")
        if not np.all(np.isfinite(self.depth)) or np.any(self.depth < 0):
            raise InputValueError("view.depth: must be finite and >= 0 metres (0 = invalid)")
        mask = self.instance_mask
        if not isinstance(mask, np.ndarray) or mask.shape != (h, w) or mask.dtype != np.int32:
            raise InputValueError(f"view.instance_mask: expected int32 ({h}, {w}), got {_describe(mask)}")
        if isinstance(self.object_id, bool) or not isinstance(self.object_id, (int, np.integer)) or self.object_id <= 0:
            raise InputValueError(f"view.object_id: expected a positive instance id, got {self.object_id!r}")
        self.object_id = int(self.object_id)
        self.T_world_camera = check_rigid_transform(self.T_world_camera, "view.T_world_camera")
        self.box = self._checked_box() if self.box is not None else self._mask_box()

    def _mask_box(self) -> tuple[int, int, int, int]:
        mask = self.instance_mask == self.object_id
        # The rows and columns holding a pixel of the object: two reductions, where a
        # 2-D np.nonzero builds every pixel's coordinates (host time spent on every view).
        rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
        if rows.size == 0:
            raise InputValueError(
                f"view: object_id {self.object_id} has no pixel in the instance mask and no box was given"
            )
        return int(cols.min()), int(rows.min()), int(cols.max()) + 1, int(rows.max()) + 1

    def _checked_box(self) -> tuple[int, int, int, int]:
        if len(self.box) != 4:
            raise InputValueError(f"view.box: expected (x_min, y_min, x_max, y_max), got {self.box!r}")
        x0, y0, x1, y1 = (int(round(float(c))) for c in self.box)
        w, h = self.intrinsics.width, self.intrinsics.height
        x0, x1 = max(0, x0), min(w, x1)
        y0, y1 = max(0, y0), min(h, y1)
        if x1 <= x0 or y1 <= y0:
            raise InputValueError(f"view.box: {self.box!r} is empty inside the {w}x{h} image")
        return x0, y0, x1, y1

    @classmethod
    def from_frame(cls, frame: RGBDFrame, detection: Detection) -> "TrainingView":
        """The view of ``detection``'s instance in ``frame`` (its box and instance id)."""
        if frame.instance_mask is None:
            raise InputValueError("frame: training needs an instance mask")
        return cls(
            rgb=frame.rgb,
            depth=frame.depth,
            instance_mask=frame.instance_mask,
            object_id=detection.instance_id,
            intrinsics=frame.intrinsics,
            T_world_camera=frame.T_world_camera,
            box=tuple(detection.box),
        )


def _describe(value) -> str:
    if isinstance(value, np.ndarray):
        return f"{value.dtype} {value.shape}"
    return type(value).__name__


# TrainerConfig keys that dicts saved before the key existed (in checkpoints)
# lack, with the value those runs used: a resume compares the saved settings
# with the current ones, and a missing key must read as what the run did.
LEGACY_TRAINER_SETTINGS = {"cdf_uniform_mix": 0.0}  # a run saved before the key sampled the pure prior CDF


def with_legacy_trainer_settings(saved: Optional[dict]) -> Optional[dict]:
    """A saved TrainerConfig dict with the keys it predates filled in as that run had them."""
    if not isinstance(saved, dict):
        return saved
    return {**LEGACY_TRAINER_SETTINGS, **saved}


@dataclasses.dataclass(frozen=True)
class TrainerConfig:
    """Training settings of one object NeRF; defaults are the paper's (IV-A),
    except ``cdf_uniform_mix`` (the paper's pure prior CDF is 0; see there)
    and the line-of-sight term ``free_space_margin`` (the paper has none).

    Attributes:
        n_rays: rays per iteration (paper: 4096).
        n_samples: samples per ray N_r (paper: 32).
        n_coarse: density-grid samples per ray N_c that build the CDF (paper: 32).
        sampling: "cdf" (the paper's probabilistic sampling from the density
            grid) or "uniform" (stratified samples between the box bounds).
        grid_resolution: R of the sampling density grid (paper: 64).
        grid_refresh_every: m, iterations between refreshes of the sampling
            grid from the network's own density (paper: 50); 0 never refreshes.
        cdf_eps: escape threshold epsilon of CDF sampling (paper: 1e-4).
        cdf_uniform_mix: fraction in [0, 1) of each CDF ray's sampling weight
            spread evenly over the ray's box interval (a mixture of the prior
            CDF with uniform sampling, so that some samples still reach where
            the grid says nothing is; ops.cdf_samples' ``uniform_mix``).
            Default 0.5; 0 is the paper's pure prior CDF. On held-out shapes
            of the shipped priors, 0.5 gives a lower Chamfer distance than 0
            in almost every (category, budget) pair of
            benchmarks/eval_priors.py (docs/priors.md, "Sampling from the
            prior").
        seed: seed of ray, background and sample draws.
        adam_betas, adam_eps: Adam's (authors' code: (0.9, 0.99), 1e-15).
        learning_rate, lambda_depth, lambda_density: None takes the value of
            the field's NeRFArchitecture (the searched hyper-parameters).
        free_space_margin, free_space_margin_per_m2: the line-of-sight term:
            on an object ray with a measured depth D (metres), the samples at
            camera depth t < D - (free_space_margin + free_space_margin_per_m2
            D^2) join the density term (L1 of sigma, weight lambda_density) as
            every sample of a background ray does: the camera saw empty space
            there. Without it, density left in a cavity that few rays see (a
            mug's inside) or beside a thin part (a laptop's lid) is only
            weakly pulled down by those rays' colour and depth, and marching
            cubes turns it into surface. The margin grows with D^2 as depth
            noise does. None: the paper's loss (density on background rays
            only). Defaults: 3 mm, chosen on single-object tasks of two
            categories (mug, laptop; docs/design.md, "Line-of-sight term"),
            and twice the z^2 coefficient
            of the Kinect's axial noise (Nguyen et al. 2012: 0.0019 m/m^2),
            so that a surface measured two standard deviations too far is
            not carved at range.
        cuda_graph: on CUDA, capture the step in a CUDA graph after a few
            eager warm-up steps and replay it (removes the launch overhead
            that dominates small batches); False (e.g. to profile the eager
            launches) or the CPU keep every step eager. Results are the same
            either way (same kernels, same order).
    """

    n_rays: int = 4096
    n_samples: int = 32
    n_coarse: int = 32
    sampling: str = "cdf"
    grid_resolution: int = 64
    grid_refresh_every: int = 50
    cdf_eps: float = 1e-4
    cdf_uniform_mix: float = 0.5
    seed: int = 0
    adam_betas: tuple = (0.9, 0.99)
    adam_eps: float = 1e-15
    learning_rate: Optional[float] = None
    lambda_depth: Optional[float] = None
    lambda_density: Optional[float] = None
    free_space_margin: Optional[float] = 0.003
    free_space_margin_per_m2: float = 0.0038
    cuda_graph: bool = True

    def __post_init__(self):
        if not isinstance(self.cuda_graph, bool):
            raise InputValueError(f"cuda_graph: expected true or false, got {self.cuda_graph!r}")
        for name, low in (("n_rays", 1), ("n_samples", 1), ("n_coarse", 1), ("grid_resolution", 2), ("grid_refresh_every", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise InputValueError(f"{name}: expected an integer >= {low}, got {value!r}")
        if self.sampling not in _SAMPLINGS:
            raise InputValueError(f"sampling: expected one of {_SAMPLINGS}, got {self.sampling!r}")
        if not (isinstance(self.seed, int) and not isinstance(self.seed, bool)):
            raise InputValueError(f"seed: expected an integer, got {self.seed!r}")
        betas = tuple(self.adam_betas)
        if len(betas) != 2 or not all(0.0 <= float(b) < 1.0 for b in betas):
            raise InputValueError(f"adam_betas: expected two numbers in [0, 1), got {self.adam_betas!r}")
        object.__setattr__(self, "adam_betas", (float(betas[0]), float(betas[1])))
        if not 0.0 < float(self.adam_eps) < 1.0 or not 0.0 <= float(self.cdf_eps) < 1.0:
            raise InputValueError("adam_eps must be in (0, 1) and cdf_eps in [0, 1)")
        mix = self.cdf_uniform_mix
        if isinstance(mix, bool) or not isinstance(mix, (int, float)) or not 0.0 <= float(mix) < 1.0:
            raise InputValueError(f"cdf_uniform_mix: expected a fraction in [0, 1), got {mix!r}")
        for name in ("learning_rate", "lambda_depth", "lambda_density", "free_space_margin", "free_space_margin_per_m2"):
            value = getattr(self, name)
            if value is not None and (not np.isfinite(value) or value < 0 or (name == "learning_rate" and value == 0)):
                raise InputValueError(f"{name}: expected None or a finite number >= 0 (> 0 for the rate), got {value!r}")

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        data["adam_betas"] = list(self.adam_betas)
        return data

    @classmethod
    def from_dict(cls, data: dict) -> "TrainerConfig":
        check_known_keys("trainer config", data, cls)
        data = dict(data)
        if "adam_betas" in data:
            data["adam_betas"] = tuple(data["adam_betas"])
        return cls(**data)


@dataclasses.dataclass
class PixelPool:
    """The drawable pixels of all views, concatenated view after view, on one device.

    Attributes (n_pixels = sum of the views' pool sizes):
        uv: (n_pixels, 2) float32 pixel coordinates (column, row).
        rgb: (n_pixels, 3) float32 image colour.
        depth: (n_pixels,) float32 camera-z depth, metres (0 = invalid).
        is_object: (n_pixels,) float32, 1 on the object's pixels, 0 on
            background pixels (mask == 0).
        view: (n_pixels,) int64 index of the pixel's view.
        offsets, counts: (n_views,) int64 first pool index and pool size of
            each view.
    """

    uv: torch.Tensor
    rgb: torch.Tensor
    depth: torch.Tensor
    is_object: torch.Tensor
    view: torch.Tensor
    offsets: torch.Tensor
    counts: torch.Tensor


def _view_pixels(view: TrainingView) -> dict:
    """Host arrays of one view's drawable pixels: inside the box, object or no instance."""
    x0, y0, x1, y1 = view.box
    mask = view.instance_mask[y0:y1, x0:x1]
    is_object = mask == view.object_id
    keep = is_object | (mask == 0)  # another instance's pixel: occluded, never drawn
    # np.nonzero's row-major order, from the flat indices (a 2-D np.nonzero is
    # several times slower, and this runs on the host for every view added).
    flat = np.flatnonzero(keep)
    rows, cols = np.divmod(flat, keep.shape[1])
    rows_img, cols_img = rows + y0, cols + x0
    return {
        "uv": np.stack([cols_img, rows_img], axis=1).astype(np.float32),
        "rgb": view.rgb[rows_img, cols_img],
        "depth": view.depth[rows_img, cols_img],
        "is_object": is_object.ravel()[flat].astype(np.float32),
    }


_POOL_KEYS = ("uv", "rgb", "depth", "is_object")


def _device_pixels(view: TrainingView, index: int, device: torch.device) -> dict:
    """One view's drawable pixels as device tensors; raises if it has none."""
    part = _view_pixels(view)
    if part["uv"].shape[0] == 0:
        raise InputValueError(f"views[{index}]: no drawable pixel in the box (all occluded by other instances)")
    return {key: torch.from_numpy(np.ascontiguousarray(part[key])).to(device) for key in _POOL_KEYS}


def _pool_from_parts(parts: Sequence[dict], device: torch.device) -> PixelPool:
    """The PixelPool of per-view device parts (concatenated on the device)."""
    counts = np.array([p["uv"].shape[0] for p in parts], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    cat = {key: torch.cat([p[key] for p in parts]) for key in _POOL_KEYS}
    return PixelPool(
        **cat,
        view=torch.from_numpy(np.repeat(np.arange(len(parts), dtype=np.int64), counts)).to(device),
        offsets=torch.from_numpy(offsets).to(device),
        counts=torch.from_numpy(counts).to(device),
    )


def build_pixel_pool(views: Sequence[TrainingView], device: torch.device) -> PixelPool:
    """The pixel pools of ``views`` on ``device``; raises if a view has no drawable pixel."""
    return _pool_from_parts([_device_pixels(v, i, device) for i, v in enumerate(views)], device)


def training_ops(use_reference: bool):
    """The fused ray-batch and loss ops of a step: Warp's, or their torch twins."""
    if use_reference:
        from prenom_warp.reference import training_batch
    else:
        from prenom_warp.ops import training_batch
    return training_batch


class ObjectTrainer:
    """Trains one ObjectField from its views (paper, "Object-level NeRFs").

    Args:
        field: the network (its device is the training device; its
            ``use_reference`` switch also selects the twin samplers and
            renderer).
        views: the object's TrainingViews.
        state: the object's pose and box size (rays go to its normalised frame).
        config: TrainerConfig.
        density_grid: (R, R, R) float32 sampling grid to start from (e.g. the
            prior's); None computes it from the field when sampling is "cdf".

    Attributes:
        ray_linear: (n_views, 3, 3) float32 on the device, per view the map of
            a pixel [u, v, 1] to its ray direction in the normalised object
            frame (rays_d = ray_linear[v] @ [u, v, 1]).
        ray_origin: (n_views, 3) float32 on the device, per view the camera
            centre in the normalised object frame (rays_o).
            Both are rebuilt (new tensors) by :meth:`add_views` and
            :meth:`set_state`; a captured step reads them by address.
        capture: the :class:`StepCapture` of this trainer's CUDA-graph step.
    """

    def __init__(
        self,
        field: ObjectField,
        views: Sequence[TrainingView],
        state: ObjectState,
        config: TrainerConfig = TrainerConfig(),
        density_grid: Optional[torch.Tensor] = None,
    ):
        if not isinstance(field, ObjectField):
            raise InputTypeError(f"field: expected an ObjectField, got {type(field).__name__}")
        if not isinstance(state, ObjectState):
            raise InputTypeError(f"state: expected an ObjectState, got {type(state).__name__}")
        if not isinstance(config, TrainerConfig):
            raise InputTypeError(f"config: expected a TrainerConfig, got {type(config).__name__}")
        views = list(views)
        if not views or not all(isinstance(v, TrainingView) for v in views):
            raise InputValueError("views: expected a non-empty sequence of TrainingView")
        self.field = field
        self.config = config
        self.device = field.device
        arch = field.architecture
        self.learning_rate = arch.learning_rate if config.learning_rate is None else float(config.learning_rate)
        self.lambda_depth = arch.lambda_depth if config.lambda_depth is None else float(config.lambda_depth)
        self.lambda_density = arch.lambda_density if config.lambda_density is None else float(config.lambda_density)
        # Adam on Warp kernels (its twin for a twin field), step counts on the
        # device so the update can be replayed in a CUDA graph (prenom_warp.core.optim).
        self.optimizer = Adam(
            field.parameters(), lr=self.learning_rate, betas=config.adam_betas, eps=config.adam_eps,
            reference=field.use_reference,
        )
        self.iteration = 0
        # The iteration counter the kernels read their random streams from
        # (a device tensor, so a captured step advances it on the device).
        self.step_counter = torch.zeros(1, dtype=torch.int64, device=self.device)
        self.capture = StepCapture("training step")
        self.views: list[TrainingView] = []
        self._view_parts: list[dict] = []  # per view, its drawable pixels on the device
        self.pool: Optional[PixelPool] = None
        self.state = state
        self.add_views(views)
        self.density_grid = self._initial_grid(density_grid)

    # ---- data -------------------------------------------------------------

    def add_views(self, views: Sequence[TrainingView]) -> None:
        """Add views (e.g. new keyframes) and rebuild the pixel pools.

        Each view's pixels are gathered and copied to the device once; a
        rebuild concatenates the cached parts on the device. It still costs
        a re-capture of the CUDA-graph step, so add views in groups (the
        mapper flushes its keyframes every ``view_flush_every`` steps).
        """
        views = list(views)
        if not all(isinstance(v, TrainingView) for v in views):
            raise InputTypeError("views: expected TrainingView objects")
        first = len(self.views)
        parts = [_device_pixels(v, first + i, self.device) for i, v in enumerate(views)]
        self.views.extend(views)
        self._view_parts.extend(parts)
        self.pool = _pool_from_parts(self._view_parts, self.device)
        self._update_view_maps()

    def set_state(self, state: ObjectState) -> None:
        """Move the object's box (e.g. after canonicalisation); the pools stay valid."""
        if not isinstance(state, ObjectState):
            raise InputTypeError(f"state: expected an ObjectState, got {type(state).__name__}")
        self.state = state
        self._update_view_maps()

    def _update_view_maps(self) -> None:
        """Per view, the pixel-to-ray map in the normalised frame: rays_d = M [u, v, 1], rays_o = o.

        Composed in float64 on the host (metric poses far from the origin keep
        their precision), then stored in float32 on the device. The pools and
        maps are checked here once (one host sync), so the steps need not.
        """
        linears, origins = [], []
        for view in self.views:
            affine = camera_to_normalised(view.T_world_camera, self.state)
            linears.append(affine[:3, :3] @ np.linalg.inv(view.intrinsics.K))
            origins.append(affine[:3, 3])
        self.ray_linear = torch.as_tensor(np.stack(linears), dtype=torch.float32, device=self.device)
        self.ray_origin = torch.as_tensor(np.stack(origins), dtype=torch.float32, device=self.device)
        from prenom_warp.ops.training_batch import check_pool_values

        pool = self.pool
        check_pool_values(pool.uv, pool.offsets, pool.counts, self.ray_linear, self.ray_origin, None, pool.uv.shape[0])
        self.capture.invalidate()  # a captured step holds the old tensors: capture again

    def _initial_grid(self, density_grid: Optional[torch.Tensor]) -> Optional[torch.Tensor]:
        if density_grid is not None:
            if not isinstance(density_grid, torch.Tensor) or density_grid.dtype != torch.float32 or density_grid.ndim != 3:
                raise InputTypeError("density_grid: expected a (R, R, R) float32 tensor")
            if len(set(density_grid.shape)) != 1 or density_grid.shape[0] < 2:
                raise InputValueError(f"density_grid: expected a cubic (R, R, R) grid, got {tuple(density_grid.shape)}")
            if not bool(torch.isfinite(density_grid).all()):
                raise InputValueError("density_grid: contains NaN or infinite values")
            # A copy: refreshes overwrite it in place (a captured step reads it by address).
            return density_grid.detach().to(self.device, copy=True).contiguous()
        if self.config.sampling == "cdf":
            return self._field_grid()
        return None

    # ---- one iteration ------------------------------------------------------

    def sample_rays(self):
        """This iteration's ray batch (a :class:`~prenom_warp.ops.training_batch.TrainingRays`).

        Views are drawn uniformly, then a pixel uniformly in the view's pool;
        the draws, background colours and samples are counter-based random
        streams of (config.seed, iteration), so a run is reproducible and a
        resumed one continues the same streams. Does not advance the iteration.
        """
        return self._sample_rays(training_ops(self.field.use_reference))

    def _sample_rays(self, ops):
        cfg, pool = self.config, self.pool
        return ops.sample_training_rays(
            pool.uv, pool.rgb, pool.depth, pool.is_object, pool.offsets, pool.counts,
            self.ray_linear, self.ray_origin, self.density_grid if cfg.sampling == "cdf" else None,
            self.step_counter, cfg.n_rays, cfg.n_samples, cfg.n_coarse, cfg.seed, cfg.cdf_eps, check_values=False,
            uniform_mix=float(cfg.cdf_uniform_mix),
        )  # fmt: skip

    def eager_step(self) -> torch.Tensor:
        """The device work of one step, run eagerly: sample, encode, render,
        loss, backward, Adam, advance the device step counter; no host sync.

        This is what a CUDA graph captures (:class:`StepCapture`); it leaves
        the host's part of an iteration (``iteration``, the grid refresh) to
        :meth:`step`, which is what training calls.

        Returns (5,) float32 [loss, colour, depth, density, hit_fraction].
        """
        cfg = self.config
        ops = training_ops(self.field.use_reference)
        rays = self._sample_rays(ops)
        rgb, sigma = self.field(rays.points.view(-1, 3))
        n, s = cfg.n_rays, cfg.n_samples
        losses = ops.render_loss(
            rays.t, rays.delta, sigma.view(n, s), rgb.view(n, s, 3), rays.background, rays.rgb, rays.depth,
            rays.is_object, rays.hit, rays.n_hit, self.lambda_depth, self.lambda_density, cfg.free_space_margin,
            cfg.free_space_margin_per_m2,
        )  # fmt: skip
        self.optimizer.zero_grad(set_to_none=True)
        losses[0].backward()
        self.optimizer.step()
        self.step_counter += 1
        return torch.cat([losses.detach(), rays.n_hit / n])

    def restore_iteration(self, iteration: int) -> None:
        """Continue from ``iteration`` (a resumed run): the Python count and the
        device counter the kernels draw their random streams from, which with
        counter-based streams is the whole of the draws' state."""
        if isinstance(iteration, bool) or not isinstance(iteration, int) or iteration < 0:
            raise InputValueError(f"iteration: expected a non-negative int, got {iteration!r}")
        self.iteration = iteration
        self.step_counter.fill_(iteration)

    def step(self) -> dict:
        """One training iteration; returns the losses as detached 0-d device tensors
        (``loss``, ``colour``, ``depth``, ``density``, and ``hit_fraction``).

        The paper's L = L_c + lambda_d L_d + lambda_sigma L_sigma: each term's
        sum over rays is divided by the number of in-box rays (the authors'
        code scales by 1 / n_rays the same way), so the learning rate does not
        depend on the ray count while the terms keep the paper's relative
        weights. Colour: squared error averaged over r, g, b (authors' L2).
        Depth: L1 in metres on object rays with valid depth. Density: L1 of
        every sample's sigma on background rays, summed along the ray as in
        the paper, and with ``free_space_margin`` of the samples in front of
        an object ray's measured depth. Rays that miss the box drop out of
        every term.
        """
        if self.capture.usable(self.device, self.config, self.field.use_reference):
            values = self.capture.step(self)
        else:
            values = self.eager_step()
        self._finish_iteration()
        return dict(zip(("loss", "colour", "depth", "density", "hit_fraction"), values.unbind()))

    def _finish_iteration(self) -> None:
        self.iteration += 1
        cfg = self.config
        if cfg.sampling == "cdf" and cfg.grid_refresh_every and self.iteration % cfg.grid_refresh_every == 0:
            self.refresh_density_grid()

    def _field_grid(self) -> torch.Tensor:
        from .mesh import field_density_grid

        return field_density_grid(self.field, self.config.grid_resolution)

    @torch.no_grad()
    def refresh_density_grid(self) -> torch.Tensor:
        """Recompute the sampling grid from the network's own density (paper: every m iterations).

        Written in place when the resolution is unchanged, so a captured step
        keeps reading the current grid.
        """
        grid = self._field_grid()
        if self.density_grid is not None and self.density_grid.shape == grid.shape:
            self.density_grid.copy_(grid)
        else:
            self.density_grid = grid
            self.capture.invalidate()
        return self.density_grid

    def train(self, iterations: Optional[int] = None, seconds: Optional[float] = None) -> dict:
        """Run steps until ``iterations`` are done or ``seconds`` have passed (whichever first).

        The time budget is checked between steps on the host clock; on CUDA
        the device is synchronised at the end, so the returned ``seconds``
        include the queued work. Returns the last step's losses as floats plus
        ``iterations`` (steps run) and ``seconds``.
        """
        if iterations is None and seconds is None:
            raise InputValueError("train: give iterations, seconds, or both")
        if iterations is not None and (isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0):
            raise InputValueError(f"iterations: expected an integer >= 0, got {iterations!r}")
        if seconds is not None and not seconds >= 0:
            raise InputValueError(f"seconds: expected a number >= 0, got {seconds!r}")
        start = time.perf_counter()
        done, last = 0, {}
        while (iterations is None or done < iterations) and (seconds is None or time.perf_counter() - start < seconds):
            last = self.step()
            done += 1
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        result = {k: float(v) for k, v in last.items()}
        result.update(iterations=done, seconds=time.perf_counter() - start)
        return result


class _TrainingState:
    """A copy of what an eager step changes (parameters, Adam's state, the
    device step counters), to put back in place after warm-up steps.

    ``owner``: an ObjectTrainer (``step_counter``) or a BatchedTrainer
    (``trainers``, each with its counter), with ``optimizer``. Adam state
    that did not exist yet is reset to a fresh state's zeros (moments and
    step count), which is what Adam's first step would have created.
    """

    @torch.no_grad()
    def __init__(self, owner):
        self.optimizer = owner.optimizer
        self.params = [p for group in self.optimizer.param_groups for p in group["params"]]
        self.values = [p.detach().clone() for p in self.params]
        self.adam = {id(p): {k: v.clone() for k, v in self.optimizer.state[p].items() if torch.is_tensor(v)}
                     for p in self.params if p in self.optimizer.state}
        trainers = getattr(owner, "trainers", [owner])
        self.counters = [t.step_counter for t in trainers]
        self.counter_values = [c.clone() for c in self.counters]

    @torch.no_grad()
    def restore(self) -> None:
        for p, value in zip(self.params, self.values):
            p.copy_(value)
        for p in self.params:
            state = self.optimizer.state.get(p, {})
            before = self.adam.get(id(p))
            for key, tensor in state.items():
                if not torch.is_tensor(tensor):
                    continue
                if before is not None and key in before:
                    tensor.copy_(before[key])
                else:
                    tensor.zero_()
        for counter, value in zip(self.counters, self.counter_values):
            counter.copy_(value)


_capture_streams: dict = {}


def _capture(step, device: torch.device):
    """``step()``'s CUDA work captured into a new CUDAGraph (private memory
    pool) on a side stream; returns (graph, step's result).

    What ``torch.cuda.graph`` does, less the device synchronisation and
    ``torch.cuda.empty_cache()`` it runs before every capture: the mapper
    re-captures each time it adds views, and after every ``empty_cache`` the
    allocator asks the driver again for the memory it had cached. The side
    stream waits for the current one, and the current one for the capture,
    as the context manager's streams do.
    """
    device = torch.device(device)
    stream = _capture_streams.get(device)
    if stream is None:
        stream = _capture_streams[device] = torch.cuda.Stream(device)
    current = torch.cuda.current_stream(device)
    stream.wait_stream(current)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.stream(stream):
        graph.capture_begin()
        try:
            result = step()
        except BaseException:
            try:
                graph.capture_end()  # leave capture mode; the capture itself is void
            except Exception:
                pass
            raise
        graph.capture_end()
    current.wait_stream(stream)
    return graph, result


class CapturedStep:
    """A CUDA graph of a trainer's :meth:`~ObjectTrainer.eager_step` and its static outputs.

    PyTorch's recipe for whole-step capture: a few eager warm-up steps on a
    side stream (kernels compiled and loaded, Adam's state allocated, the
    caching allocator settled), then one step captured with the gradients set
    to None so backward allocates them from the graph's private pool. Warp
    kernels join the capture because they launch on torch's current stream.

    The warm-up steps are undone: the parameters, Adam's state and the step
    counters are put back in place (same addresses) before the capture, so a
    step that captures is one iteration like any other, with the random
    streams and the Adam step count of the eager path (without the undo,
    every capture would train three extra iterations). The captured step is
    replayed once at capture: that is this iteration's step.
    ``warm_up=False`` (a re-capture of a trainer captured before) skips them.
    """

    WARMUP_STEPS = 3

    def __init__(self, trainer, warm_up: bool = True):
        device = trainer.device
        if warm_up:
            saved = _TrainingState(trainer)
            side = torch.cuda.Stream(device)
            side.wait_stream(torch.cuda.current_stream(device))
            with torch.cuda.stream(side):
                for _ in range(self.WARMUP_STEPS):
                    trainer.eager_step()
            torch.cuda.current_stream(device).wait_stream(side)
            saved.restore()
        trainer.optimizer.zero_grad(set_to_none=True)  # backward allocates them from the graph's pool
        self.graph, self.values = _capture(trainer.eager_step, device)
        self.graph.replay()  # capture does not run the work: run it once now
        self.last_values = self.values.clone()

    def replay(self) -> torch.Tensor:
        self.graph.replay()
        # A copy: the static buffer is overwritten by the next replay.
        return self.values.clone()


class StepCapture:
    """A trainer's CUDA-graph step: the captured graph and what earlier captures did.

    Owned by an ObjectTrainer or a BatchedTrainer as ``capture``. The owner
    passed to :meth:`step` has ``device``, ``optimizer``, ``eager_step()``
    and either ``step_counter`` (an ObjectTrainer) or ``trainers`` (a batch),
    which is what :class:`CapturedStep` needs. The owner is passed, not kept,
    so a trainer and its graph's memory go as soon as the trainer does.

    Attributes:
        what: the step's name in the warning of a failed capture.
        graph: the current :class:`CapturedStep`, or None (none yet, or
            invalidated: the next :meth:`step` captures).
        captured_before: a capture succeeded once; later re-captures skip
            the warm-up steps.
        failed: a capture failed; the owner runs eagerly from then on.
    """

    def __init__(self, what: str):
        self.what = what
        self.graph: Optional[CapturedStep] = None
        self.captured_before = False
        self.failed = False

    def usable(self, device: torch.device, config: TrainerConfig, use_reference: bool) -> bool:
        """Whether a step on ``device`` runs as a CUDA graph: CUDA,
        config.cuda_graph, no earlier failed capture, Warp ops (not the twins)."""
        return device.type == "cuda" and config.cuda_graph and not self.failed and not use_reference

    def invalidate(self) -> None:
        """Drop the graph (it reads tensors the owner replaced): the next step captures again."""
        self.graph = None

    def step(self, owner) -> torch.Tensor:
        """Replay ``owner``'s captured step, capturing it first (a real step).

        A failed capture is an optimisation lost, not an error: it warns,
        marks this capture failed so it is not tried again, and runs the
        step eagerly.
        """
        if self.graph is None:
            # A re-capture (new views, a new grid) needs no warm-up: the step's
            # tensors have the shapes of the first capture's (n_rays x n_samples,
            # whatever the pool), Adam's state exists and the kernels are loaded.
            # It costs one step's host time instead of four, and the mapper
            # re-captures whenever it adds views. Should it fail all the same,
            # the full recipe is tried before giving up.
            attempts = (False, True) if self.captured_before else (True,)
            for warm_up in attempts:
                try:
                    self.graph = CapturedStep(owner, warm_up=warm_up)
                    self.captured_before = True
                    return self.graph.last_values  # the capture ran this iteration's step
                except Exception as error:  # noqa: BLE001 - any capture failure falls back
                    self.graph, failure = None, error
                    torch.cuda.synchronize(owner.device)
            self.failed = True
            warnings.warn(f"CUDA graph capture of the {self.what} failed ({failure}); running eagerly")
            return owner.eager_step()
        return self.graph.replay()
