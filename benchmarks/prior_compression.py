"""What storing a prior's hash tables in uint8 costs: first-iteration renders and Chamfer after training.

A compressed prior collection (``prenom prior-compress``) against the one it was made from, on the
held-out test tasks of ``benchmarks/eval_priors.py`` (its task pool, views, object states, ray
draws, training and scoring; only the prior's side, since the random start does not depend on how
the prior is stored):

1. rendering at iteration 0: the rays of the first training iteration (drawn once, from the
   reference prior's grid) rendered through both fields; mean absolute difference of colour
   (0-255), expected depth (mm) and opacity over the rays that hit the box;
2. Chamfer after training from each prior (its parameters and its grid as the sampling grid) at
   each budget: mean CD of each and the relative change (compressed - reference) / reference.

    python benchmarks/prior_compression.py --reference REF_DIR --compressed build/priors8 --out build/evq

Writes <out>/prior_compression.json and <out>/prior_compression.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("WARP_CACHE_PATH", str(pathlib.Path(__file__).resolve().parents[1] / "build" / "warp-cache"))
from _timing import environment, write_json  # noqa: E402
from eval_priors import _reconstruct, _run_config  # noqa: E402

from prenom_warp.core.trainer import ObjectTrainer, TrainerConfig  # noqa: E402
from prenom_warp.data.shapes import CATEGORY_NAMES  # noqa: E402
from prenom_warp.priors import load_prior  # noqa: E402
from prenom_warp.priors.meta_learning import TaskPool  # noqa: E402
from prenom_warp.priors.training import make_source  # noqa: E402
from prenom_warp.reference.volume_rendering import render_rays  # noqa: E402


@torch.no_grad()
def first_iteration_difference(reference, compressed, n_tasks: int, seed: int, n_rays) -> dict:
    """Mean |colour (0-255)|, |depth (mm)| and |opacity| differences of the two fields' first-iteration renders."""
    config = _run_config(reference, reference.category, "cpu")
    trainer_config = config.trainer if n_rays is None else dataclasses.replace(config.trainer, n_rays=n_rays)
    pool = TaskPool(make_source(config), n_tasks, split="test", split_seed=config.split_seed, seed=seed,
                    config=config.tasks, device="cpu")
    diffs = []
    for k in range(len(pool)):
        prepared = pool[k]
        field = reference.make_field()
        cfg = dataclasses.replace(trainer_config, seed=seed * 1000 + k)
        trainer = ObjectTrainer(field, prepared.views, prepared.state, cfg, density_grid=reference.density_grid_tensor())
        rays = trainer.sample_rays()
        n, s = cfg.n_rays, cfg.n_samples
        renders = []
        for prior in (reference, compressed):
            rgb, sigma = prior.make_field()(rays.points.view(-1, 3))
            renders.append(render_rays(rays.t, rays.delta, sigma.view(n, s), rgb.view(n, s, 3), rays.background))
        hit = rays.hit
        (c0, d0, o0, _), (c1, d1, o1, _) = renders
        diffs.append({
            "task": k, "instance": prepared.task.instance_id, "n_hit": int(hit.sum()),
            "colour_255": float(255 * (c1 - c0)[hit].abs().mean()),
            "depth_mm": float(1000 * (d1 - d0)[hit].abs().mean()),
            "opacity": float((o1 - o0)[hit].abs().mean()),
            "colour_255_reference_to_target": float(255 * (c0 - rays.rgb)[hit].abs().mean()),
        })
    mean = {key: float(np.mean([d[key] for d in diffs])) for key in ("colour_255", "depth_mm", "opacity", "colour_255_reference_to_target")}
    return {"tasks": diffs, "mean": mean}


def chamfer_after_training(reference, compressed, args) -> list:
    """Per task and budget: CD (mm) of eval_priors' prior run from each prior."""
    config = _run_config(reference, reference.category, "cpu")
    trainer_config = config.trainer if args.n_rays is None else dataclasses.replace(config.trainer, n_rays=args.n_rays)
    pool = TaskPool(make_source(config), args.n_test_tasks, split="test", split_seed=config.split_seed, seed=args.seed,
                    config=config.tasks, device="cpu")
    runs = []
    for k in range(len(pool)):
        prepared = pool[k]
        cfg = dataclasses.replace(trainer_config, seed=args.seed * 1000 + k)  # eval_priors' rays for task k
        for name, prior in (("reference", reference), ("compressed", compressed)):
            for row in _reconstruct(prior, prepared, "prior", cfg, torch.device("cpu"), args):
                runs.append({"task": k, "instance": prepared.task.instance_id, "prior": name, **row})
        print(f"  {reference.category} task {k}: " + ", ".join(
            f"{r['prior']}@{r['iterations']} {r['cd_mm']:.3f} mm" for r in runs if r["task"] == k), flush=True)
    return runs


def chamfer_table(category: str, runs: list, budgets: list) -> list:
    rows = []
    for budget in budgets:
        pick = lambda name, key: [r[key] for r in runs if r["iterations"] == budget and r["prior"] == name]  # noqa: E731
        a, b = float(np.mean(pick("reference", "cd_mm"))), float(np.mean(pick("compressed", "cd_mm")))
        rows.append({"category": category, "iterations": budget, "n_tasks": len(pick("reference", "cd_mm")),
                     "cd_reference_mm": a, "cd_compressed_mm": b, "cd_change": (b - a) / a,
                     "failed": [int(sum(pick("reference", "failed"))), int(sum(pick("compressed", "failed")))]})
    return rows


def _markdown(renders: dict, rows: list, sizes: dict, env: dict, args) -> str:
    lines = [
        "# Prior compression: uint8 hash tables against the reference collection",
        "",
        f"Device: {env['device_name']}; commit {env['commit']}; reference `{args.reference}`, compressed `{args.compressed}`.",
        "",
        "| category | size (MB) reference -> compressed | iteration-0 render: colour (0-255) | depth (mm) | opacity |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for category, r in renders.items():
        m = r["mean"]
        lines.append(f"| {category} | {sizes[category][0] / 1e6:.2f} -> {sizes[category][1] / 1e6:.2f} |"
                     f" {m['colour_255']:.3f} | {m['depth_mm']:.3f} | {m['opacity']:.5f} |")
    if rows:
        lines += ["", "| category | iterations | CD reference (mm) | CD compressed (mm) | change | no surface (ref / compr.) |",
                  "| --- | ---: | ---: | ---: | ---: | ---: |"]
        lines += [f"| {r['category']} | {r['iterations']} | {r['cd_reference_mm']:.3f} | {r['cd_compressed_mm']:.3f} |"
                  f" {100 * r['cd_change']:+.2f}% | {r['failed'][0]} / {r['failed'][1]} |" for r in rows]
        lines.append("")
        for budget in sorted({r["iterations"] for r in rows}):
            pick = [r["cd_change"] for r in rows if r["iterations"] == budget]
            lines.append(f"Mean CD change at {budget} iterations: {100 * np.mean(pick):+.2f}%"
                         f" (mean |change| {100 * np.mean(np.abs(pick)):.2f}%).")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", type=pathlib.Path, required=True, help="folder of the reference priors")
    parser.add_argument("--compressed", type=pathlib.Path, required=True, help="folder of the compressed priors")
    parser.add_argument("--categories", nargs="+", default=list(CATEGORY_NAMES))
    parser.add_argument("--n-test-tasks", type=int, default=2)
    parser.add_argument("--n-rays", type=int, default=None, help="rays of the first iteration (default: the cpu preset's)")
    parser.add_argument("--seed", type=int, default=0, help="eval_priors.py's --seed (the same tasks and rays)")
    parser.add_argument("--budgets", type=int, nargs="+", default=[100, 500], help="training iterations scored")
    parser.add_argument("--mesh-resolution", type=int, default=64, help="marching cubes of the trained field")
    parser.add_argument("--n-samples", type=int, default=20_000, help="surface samples of the Chamfer distance")
    parser.add_argument("--renders-only", action="store_true", help="only the first-iteration renders (no training)")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("build/prior_compression"))
    args = parser.parse_args(argv)
    # eval_priors' settings of the prior's side: CDF sampling mixed by the trainer's default, open meshes.
    args.prior_sampling, args.cdf_uniform_mix, args.close_box_faces = "cdf", TrainerConfig().cdf_uniform_mix, False
    args.budgets = sorted(set(args.budgets))
    renders, sizes, rows, runs = {}, {}, [], {}
    for category in args.categories:
        paths = [d / f"{category}.safetensors" for d in (args.reference, args.compressed)]
        if not all(p.is_file() for p in paths):
            print(f"{category}: not in both folders, skipped")
            continue
        reference, compressed = (load_prior(p) for p in paths)
        sizes[category] = [p.stat().st_size for p in paths]
        renders[category] = first_iteration_difference(reference, compressed, args.n_test_tasks, args.seed, args.n_rays)
        print(f"{category}: {renders[category]['mean']}", flush=True)
        if not args.renders_only:
            runs[category] = chamfer_after_training(reference, compressed, args)
            rows += chamfer_table(category, runs[category], args.budgets)
        _write(renders, rows, runs, sizes, args)  # after every category: a long CPU run keeps what it measured
    print(_write(renders, rows, runs, sizes, args))
    return 0


def _write(renders: dict, rows: list, runs: dict, sizes: dict, args) -> str:
    env = environment(torch.device("cpu"))
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(str(args.out / "prior_compression.json"),
               {"environment": env, "arguments": {k: str(v) for k, v in vars(args).items()}, "sizes": sizes,
                "first_iteration": renders, "chamfer": rows, "runs": runs})
    text = _markdown(renders, rows, sizes, env, args)
    (args.out / "prior_compression.md").write_text(text)
    return text


if __name__ == "__main__":
    raise SystemExit(main())
