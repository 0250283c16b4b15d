"""Torch-facing ops backed by Warp kernels (validation, launch, autograd).

Each op has a pure-torch twin of the same name and signature in
:mod:`prenom_warp.reference`. Importing this package compiles no kernel.
"""

from .adam import adam_update
from .field_activation import field_activation
from ._common import RENDER_KERNELS, ray_block_dim, render_kernels, set_ray_block_dim, set_render_kernels
from .density_grid import density_grid_points, query_density_grid, yaw_sweep_scores
from .hash_encoding import (
    BACKWARD_VARIANTS,
    FORWARD_LAYOUTS,
    HashGridConfig,
    HashGridEncoding,
    hash_grid_encode,
    hash_grid_encode_batched,
    init_hash_grid_params,
    set_backward_variant,
    set_forward_layout,
)
from .mlp import mlp_backend, mlp_forward, mlp_forward_batched, mlp_kind, set_mlp_backend
from .sample_mlp import sample_mlp_forward, sample_mlp_forward_batched
from .sampling import cdf_samples, ray_box_intersect, stratified_samples
from .training_batch import TrainingRays, render_loss, sample_training_rays
from .volume_rendering import render_rays

__all__ = [
    "field_activation",
    "adam_update",
    "ray_block_dim",
    "set_ray_block_dim",
    "RENDER_KERNELS",
    "render_kernels",
    "set_render_kernels",
    "HashGridConfig",
    "HashGridEncoding",
    "hash_grid_encode",
    "hash_grid_encode_batched",
    "init_hash_grid_params",
    "set_backward_variant",
    "set_forward_layout",
    "BACKWARD_VARIANTS",
    "FORWARD_LAYOUTS",
    "mlp_forward",
    "mlp_forward_batched",
    "mlp_backend",
    "mlp_kind",
    "sample_mlp_forward",
    "sample_mlp_forward_batched",
    "set_mlp_backend",
    "TrainingRays",
    "sample_training_rays",
    "render_loss",
    "render_rays",
    "ray_box_intersect",
    "stratified_samples",
    "cdf_samples",
    "query_density_grid",
    "yaw_sweep_scores",
    "density_grid_points",
]
