"""``prenom bench-recon``: the paper's Table I (priors vs prior-free) and Table IV (ablation) (prenom_warp.evaluation.bench_recon).

The config is :class:`prenom_warp.evaluation.bench_recon.BenchReconConfig`: the default
(paper size) or, with ``--small``, the SMALL preset (a CPU smoke size), then
``--config FILE`` (JSON/YAML of its keys), then the flags given. A budget
flag replaces the whole budget: ``--seconds 2`` alone means no iteration
limit. ``--device`` and ``--priors`` are flags, not config.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib

from ._common import add_shared_arguments, build_config, given, resolve_device

NAME = "bench-recon"
HELP = ("the paper's Table I (mapper with priors vs prior-free vs TSDF fusion) and Table IV (ablation at ground-truth states) "
        "on the synthetic suite")

_NAMES = lambda text: [name.strip().lower() for name in text.split(",") if name.strip()]  # noqa: E731

# Flag destination -> BenchReconConfig key (the budget flags are handled apart).
_FLAGS = {
    "seed": "seed", "seeds": "n_seeds", "rays": "n_rays", "frames": "n_frames", "width": "width", "height": "height",
    "eval_samples": "eval_samples", "mesh_resolution": "mesh_resolution", "mapper": "mapper", "sensor": "sensor",
    "masks": "masks", "poses": "poses", "tsdf": "tsdf", "tsdf_voxel": "tsdf_voxel_size",
    "scenes": lambda data, text: data.update(scenes=_NAMES(text)),
    "tables": lambda data, text: data.update(tables=_NAMES(text)),
    "suite": lambda data, path: data.update(suite_dir=str(path)),
}


def _presets(name: str) -> str:
    from prenom_warp.data import sensors

    return ", ".join(getattr(sensors, name))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--small", action="store_true", help="tiny CPU size: one scene, small images, a few iterations")
    parser.add_argument("--priors", type=pathlib.Path, default=None, help="folder searched first for category priors")
    parser.add_argument("--seeds", type=int, default=None, help="runs per scene and table (default 3)")
    parser.add_argument("--scenes", default=None, help="comma-separated subset of s0..s5 (default: all six)")
    parser.add_argument("--tables", default=None, help="comma-separated subset of i,iv (default: both)")
    parser.add_argument("--suite", type=pathlib.Path, default=None, help="an existing suite folder (s0 ...) instead of generating one")
    parser.add_argument("--mapper", choices=("online", "offline"), default=None,
                        help="Table I's mapper: online, as `prenom map` runs it by default (default), or offline")
    parser.add_argument("--tsdf", choices=("auto", "on", "off"), default=None,
                        help="Table I's TSDF fusion peer (open3d): auto (when open3d imports; default), on, off")
    parser.add_argument("--tsdf-voxel", type=float, default=None, metavar="METRES", help="the TSDF peer's voxel (default 0.003)")
    noise = parser.add_argument_group("errors of the generated suite (prenom_warp.data.sensors presets; not with --suite)")
    noise.add_argument("--sensor", default=None, help=f"depth sensor preset: {_presets('SENSOR_PRESETS')} (default ideal)")
    noise.add_argument("--masks", default=None, help=f"segmenter error preset: {_presets('MASK_PRESETS')} (default ideal)")
    noise.add_argument("--poses", default=None, help=f"camera pose error preset: {_presets('POSE_PRESETS')} (default exact)")
    budget = parser.add_argument_group("per-object training budget (an object stops at whichever is reached first)")
    budget.add_argument("--iterations", type=int, default=None, help="training iterations per object (default 500)")
    budget.add_argument("--seconds", type=float, default=None, help="training seconds per object (alone: no iteration limit)")
    budget.add_argument("--rays", type=int, default=None, help="rays per training step (default 4096)")
    quality = parser.add_argument_group("meshing, evaluation and the generated suite")
    quality.add_argument("--mesh-resolution", type=int, default=None, help="marching-cubes grid (default 128)")
    quality.add_argument("--eval-samples", type=int, default=None, help="surface samples per mesh in the evaluation (default 200000)")
    quality.add_argument("--frames", type=int, default=None, help="frames per generated scene (default 100)")
    quality.add_argument("--width", type=int, default=None, help="image width (default 640)")
    quality.add_argument("--height", type=int, default=None, help="image height (default 480)")
    add_shared_arguments(parser, out_default=pathlib.Path("bench_recon"), seed_default=None,
                         out_help="folder of the tables (and of the generated suite, OUT/suite)",
                         seed_help="first run seed: runs use seed .. seed + seeds - 1 (default 0)",
                         config_help="JSON/YAML of BenchReconConfig keys (scenes, n_seeds, iterations, seconds, n_rays, "
                                     "n_frames, width, height, max_views, ...) over the preset")


def _was_given(args: argparse.Namespace, dest: str) -> bool:
    seen = given(args)
    return dest in seen if seen is not None else getattr(args, dest, None) is not None


def make_config(args: argparse.Namespace):
    """The effective BenchReconConfig: preset, then --config, then the flags given."""
    from prenom_warp.evaluation.bench_recon import SMALL, BenchReconConfig

    config = build_config(BenchReconConfig, args, _FLAGS, base=SMALL if args.small else BenchReconConfig())
    if _was_given(args, "iterations") or _was_given(args, "seconds"):
        config = dataclasses.replace(config, iterations=args.iterations, seconds=args.seconds)
    return config


def run(args: argparse.Namespace) -> int:
    from prenom_warp.evaluation.bench_recon import run_bench_recon

    run_bench_recon(args.out, make_config(args), device=resolve_device(args.device),
                    prior_paths=(args.priors,) if args.priors else ())
    return 0


__all__ = ["NAME", "HELP", "add_arguments", "make_config", "run"]
