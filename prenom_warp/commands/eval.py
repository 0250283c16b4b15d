"""``prenom eval``: compare a mapper output folder with a scene's ground truth (prenom_warp.evaluation)."""

from __future__ import annotations

import argparse
import pathlib
import sys

NAME = "eval"
HELP = "evaluate a mapper output folder against a scene's ground truth; writes eval.json and eval.md"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..evaluation import EvalConfig

    d = EvalConfig()
    parser.add_argument("run_dir", type=pathlib.Path, help="a mapper output folder (objects.json, meshes/)")
    parser.add_argument("--gt", type=pathlib.Path, required=True, help="the scene with ground truth (a Cube Diorama folder)")
    parser.add_argument("--out", type=pathlib.Path, default=None, help="where eval.json and eval.md go (default: RUN_DIR)")
    parser.add_argument("--seed", type=int, default=d.seed, help="seed of the surface samples")
    parser.add_argument("--samples", type=int, default=d.n_samples, help="surface samples per mesh")
    parser.add_argument("--emd-points", type=int, default=d.n_emd, help="EMD subsample size (0: skip the EMD)")
    parser.add_argument("--gt-stride", type=int, default=d.gt_stride, help="fuse every n-th frame for ground truth without meshes")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from ..errors import InputValueError
    from ..evaluation import EvalConfig, evaluate_run, write_eval

    if args.seed < 0 or args.samples < 1 or args.emd_points < 0:
        raise InputValueError("--seed and --emd-points must be >= 0, --samples >= 1")
    config = EvalConfig(n_samples=args.samples, n_emd=args.emd_points or None, gt_stride=args.gt_stride, seed=args.seed)
    with tqdm(desc="evaluate", unit="object", file=sys.stderr) as bar:
        result = evaluate_run(args.run_dir, args.gt, config, progress=lambda row: bar.update(1))
    json_path, md_path = write_eval(args.out or args.run_dir, result)
    print(md_path.read_text())
    print(f"wrote {json_path} and {md_path}")
    return 0


__all__ = ["NAME", "HELP", "add_arguments", "run"]
