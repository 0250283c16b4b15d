"""``prenom demo``: generate a scene, map it, evaluate it, write a report (prenom_warp.demo)."""

from __future__ import annotations

import argparse
import pathlib

NAME = "demo"
HELP = "map a generated diorama scene end to end and write a report (report.html, report.md) with images and metrics"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="auto: CUDA when torch sees a GPU")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("prenom_demo"), help="the report folder (nothing is written outside it)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the scene, the mapper and the evaluation samples")
    parser.add_argument("--small", action="store_true", help="a tiny scene and budget (well under a minute on a CPU)")


def run(args: argparse.Namespace) -> int:
    from ..demo import DEFAULT, SMALL, run_demo

    run_demo(args.out, device=args.device, seed=args.seed, config=SMALL if args.small else DEFAULT)
    return 0


__all__ = ["NAME", "HELP", "add_arguments", "run"]
