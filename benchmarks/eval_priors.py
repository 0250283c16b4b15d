"""Prior vs random initialisation on shapes the prior never saw (issues 5 and 36).

Two modes, each reconstructing every test task twice with the same
architecture, views, ground-truth object state and ray draws: from the prior
(its parameters and its density grid as the sampling grid) and from a random
initialisation (uniform sampling, as the mapper treats an object without a
prior; ``--random-sampling cdf``: a sampling grid computed from the random
field, an ablation).

- ``--mode lofo`` (the default), leave one family out: for each category,
  meta-learn a prior here on all its procedural families but one
  (``data.tasks.leave_one_family_out``; ``--held-out all``: every family in
  turn) and test it on the held-out family: shapes of another structure than
  any it was trained on. Beside it, the same prior on new instances of the
  families it saw ("seen", ``--seen-tasks``), so the gap shows. With
  ``--shapes DIR`` the test tasks are DIR's meshes (``data.shapes.MeshFolderShapes``:
  ``DIR/<category>/`` or ShapeNet's synset folders) and the prior learns on
  all the families.
- ``--mode shipped``: the priors found on disk (``--priors``), on the test
  instances of the shape source they were trained on (new seeds of the same
  generators: fit to the generators, not generalisation), or on ``--shapes DIR``.

At each budget (default 100, 250 and 500 iterations) the field is meshed by
marching cubes and compared with the ground-truth mesh: Chamfer distance (mm)
and completion ratio (< 0.4 cm, the paper's CR; < 1 cm as well). A run with
no surface at a budget has no score: it is counted (``failed_prior``,
``failed_random``) and its task is left out of both sides' means at that
budget (the means are over the tasks where both runs have a surface).

Checks: the mean CD reduction over categories against the 20% claim (issue
5), and issue 36's targets per held-out category: >= 30% at 100 and 250
iterations, >= 15% at 500, never worse than -5%.

    python benchmarks/eval_priors.py --device cuda                          # LOFO, paper size, 5 test tasks
    python benchmarks/eval_priors.py --quick --categories mug display        # LOFO at a small CPU size
    python benchmarks/eval_priors.py --mode shipped --device cuda            # the shipped priors
    python benchmarks/eval_priors.py --shapes DIR --categories mug           # a user mesh folder

Writes <out>/eval_priors.json, <out>/eval_priors.md and <out>/contact_sheet.png
(LOFO: also the priors it meta-learned, <out>/priors/<category>-without-<family>.safetensors).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("WARP_CACHE_PATH", str(pathlib.Path(__file__).resolve().parents[1] / "build" / "warp-cache"))
from _timing import environment, timed_s, write_json  # noqa: E402

from prenom_warp.base.errors import InputValueError  # noqa: E402
from prenom_warp.core.field import ObjectField  # noqa: E402
from prenom_warp.core.mesh import extract_mesh, observed_space  # noqa: E402
from prenom_warp.priors.meta_learning import NeRFTaskTrainer, Reptile, TaskPool  # noqa: E402
from prenom_warp.core.metrics import reconstruction_metrics  # noqa: E402
from prenom_warp.priors import build_prior, contact_sheet, find_prior, load_prior, save_prior  # noqa: E402
from prenom_warp.priors.training import PriorRunConfig, device_description, git_commit, make_source, run_config_for  # noqa: E402
from prenom_warp.data.shapes import CATEGORY_NAMES, FAMILIES, MeshFolderShapes  # noqa: E402
from prenom_warp.data.tasks import FamilyShapes, family_folds, leave_one_family_out  # noqa: E402
from prenom_warp.core.trainer import ObjectTrainer, TrainerConfig  # noqa: E402

CLAIM = 0.20  # mean relative CD reduction the prior must reach (issue 5)
# Issue 36's targets for every held-out category: reduction at least this at each budget, never below FLOOR.
TARGETS = {100: 0.30, 250: 0.30, 500: 0.15}
FLOOR = -0.05
HELD_OUT_SPLITS = ("held_out", "folder", "test")  # the splits the claim and the targets are scored on
# The mapper's visibility settings for the hidden-space fill (MapperConfig's defaults).
FILL_MARGIN_M, FILL_VIEWS = 0.004, 16


def _run_config(prior, category: str, preset: str) -> PriorRunConfig:
    """The preset's tasks and trainer, with the shape source (instances, split) the prior was trained on."""
    config = run_config_for(category, preset)
    run = prior.training.get("run")
    if run:
        trained = PriorRunConfig.from_dict(run)
        config = dataclasses.replace(config, n_instances=trained.n_instances, shapes=trained.shapes, split_seed=trained.split_seed)
    return config


def _merged_note(args) -> str:
    """For a --merge table: which runs it joins (their own commits are in each run's JSON)."""
    merged = getattr(args, "merged_from", None)
    return f" (the first of the merged runs {', '.join(f'`{m}`' for m in merged)})" if merged else ""


def _mix_note(args) -> str:
    mix = getattr(args, "cdf_uniform_mix", 0.0)
    return f" (uniform mix {mix:g})" if getattr(args, "prior_sampling", "cdf") == "cdf" and mix else ""


def _score(field, prepared, args, fill=None) -> dict:
    """CD (mm) and completion ratios of the field's mesh against the task's ground truth.

    ``fill``: {"prior_grid", "hidden"} for extract_mesh (the mapper's hidden-space fill), or None.
    """
    task = prepared.task
    gt = task.mesh.copy().apply_transform(task.T_world_object)
    try:
        mesh = extract_mesh(field, resolution=args.mesh_resolution, state=prepared.state, world=True,
                            close_box_faces=getattr(args, "close_box_faces", False), **(fill or {}))
        scores = reconstruction_metrics(mesh, gt, n_samples=args.n_samples, seed=0, thresholds_cm=(0.4, 1.0), n_emd=None)
    except InputValueError:  # no surface crosses the threshold yet: no score (counted, left out of the means)
        return {"cd_mm": None, "cr_04": None, "cr_1": None, "failed": True}
    return {"cd_mm": 10.0 * scores["chamfer_cm"], "cr_04": scores["completion_ratio_0.4cm"],
            "cr_1": scores["completion_ratio_1cm"], "failed": False}


def _reconstruct(prior, prepared, init: str, trainer_config, device, args) -> list:
    """Train from ``init`` ("prior" or "random") and score at every budget."""
    if init == "prior":
        field, grid = prior.make_field(device), prior.density_grid_tensor(device)
        if args.prior_sampling == "uniform":  # the meta-learned initialisation alone (paper Table IV, ML without PS)
            trainer_config, grid = dataclasses.replace(trainer_config, sampling="uniform"), None
        else:  # the prior's CDF, mixed with uniform sampling by --cdf-uniform-mix (0: the paper's)
            trainer_config = dataclasses.replace(trainer_config, cdf_uniform_mix=getattr(args, "cdf_uniform_mix", 0.0))
    else:
        field, grid = ObjectField(prior.architecture, device=device, seed=trainer_config.seed), None
        if args.random_sampling == "uniform":  # as the mapper treats an object without a prior
            trainer_config = dataclasses.replace(trainer_config, sampling="uniform")
    trainer = ObjectTrainer(field, prepared.views, prepared.state, trainer_config, density_grid=grid)
    fill = None
    if init == "prior" and getattr(args, "mesh_prior_fill", False):
        # As the mapper meshes an object with a prior: the prior's density where the views saw only
        # surfaces in front. The views and the box do not change while training: computed once.
        _, hidden = observed_space(prepared.views, prepared.state, args.mesh_resolution, FILL_MARGIN_M,
                                   device=field.device, max_views=FILL_VIEWS)
        fill = {"prior_grid": prior.density_grid, "hidden": hidden, "fill_inset": args.fill_inset}
    rows, done, seconds = [], 0, 0.0
    for budget in args.budgets:
        seconds += timed_s(lambda: trainer.train(iterations=budget - done), device)
        done = budget
        rows.append({"init": init, "iterations": budget, "train_seconds": seconds, **_score(field, prepared, args)})
        if fill is not None:  # the same field meshed with the fill: its own rows, init "prior+fill"
            rows.append({"init": "prior+fill", "iterations": budget, "train_seconds": seconds,
                         "hidden_fraction": float(fill["hidden"].mean()), **_score(field, prepared, args, fill)})
    return rows


# What the random start's runs depend on: with these equal, an earlier run's random rows are this run's.
_RANDOM_RUN_KEYS = ("preset", "budgets", "n_test_tasks", "n_rays", "mesh_resolution", "n_samples", "seed", "random_sampling",
                    "close_box_faces", "device")


def _reused_random_rows(args, category: str) -> dict:
    """{task: rows} of the random start from ``--reuse-random``'s run (empty without it).

    The random start does not depend on the prior's parameters, grid or the
    fill, only on the architecture, the task and the settings in
    ``_RANDOM_RUN_KEYS`` (the CPU runs are deterministic: a run repeated
    gives the same rows to the digit), so a run that changes only the
    prior's side need not train it again.
    """
    if not getattr(args, "reuse_random", None):
        return {}
    earlier = json.loads((pathlib.Path(args.reuse_random) / "eval_priors.json").read_text())
    for key in _RANDOM_RUN_KEYS:
        a, b = earlier["arguments"].get(key), getattr(args, key)
        if a != b:
            raise SystemExit(f"--reuse-random: the earlier run differs in {key}: {a!r} vs {b!r}")
    (result,) = [r for r in earlier["results"] if r["category"] == category] or [None]
    if result is None:
        return {}
    rows = {}
    for r in result["runs"]:
        if r["init"] == "random":
            rows.setdefault(r["task"], []).append(r)
    return {"architecture": result["architecture"], "rows": rows}


def _mean(values):
    return float(np.mean(values)) if values else None


def _table(category: str, runs: list, budgets, n_tasks: int) -> list:
    """Per budget: the two starts' means over the tasks where both have a surface, and the failures."""
    table = []
    for budget in budgets:
        at = [r for r in runs if r["iterations"] == budget]
        scored = lambda init: {r["task"]: r for r in at if r["init"] == init and not r["failed"]}  # noqa: E731
        prior, random = scored("prior"), scored("random")
        both = sorted(set(prior) & set(random))
        pick = lambda rows, key: [rows[k][key] for k in both]  # noqa: E731
        cd_p, cd_r = _mean(pick(prior, "cd_mm")), _mean(pick(random, "cd_mm"))
        row = {
            "category": category, "iterations": budget, "n_tasks": n_tasks, "n_scored": len(both),
            "cd_prior_mm": cd_p, "cd_random_mm": cd_r,
            "cd_reduction": (cd_r - cd_p) / cd_r if both and cd_r > 0 else None,
            "cr04_prior": _mean(pick(prior, "cr_04")), "cr04_random": _mean(pick(random, "cr_04")),
            "cr1_prior": _mean(pick(prior, "cr_1")), "cr1_random": _mean(pick(random, "cr_1")),
            "failed_prior": sum(r["failed"] for r in at if r["init"] == "prior"),
            "failed_random": sum(r["failed"] for r in at if r["init"] == "random"),
        }
        fill = scored("prior+fill")
        if any(r["init"] == "prior+fill" for r in at):
            both_fill = sorted(set(fill) & set(random))
            cd_f = _mean([fill[k]["cd_mm"] for k in both_fill])
            cd_rf = _mean([random[k]["cd_mm"] for k in both_fill])
            row.update({"cd_prior_fill_mm": cd_f,
                        "cd_reduction_fill": (cd_rf - cd_f) / cd_rf if both_fill and cd_rf > 0 else None,
                        "cr04_prior_fill": _mean([fill[k]["cr_04"] for k in both_fill]),
                        "failed_prior_fill": sum(r["failed"] for r in at if r["init"] == "prior+fill")})
        table.append(row)
    return table


def evaluate_pool(category: str, prior, pool, trainer_config, device, args, reused=None) -> dict:
    """Both starts on every task of ``pool``: {"category", "table", "runs", ...}."""
    runs = []
    reused = reused or {}
    for k in range(len(pool)):
        prepared = pool[k]
        cfg = dataclasses.replace(trainer_config, seed=args.seed * 1000 + k)  # the same rays for both inits
        for init in ("prior", "random"):
            earlier = reused.get("rows", {}).get(k) if init == "random" else None
            if earlier is not None:
                if earlier[0]["instance"] != prepared.task.instance_id:
                    raise SystemExit(f"--reuse-random: {category} task {k} was {earlier[0]['instance']}, now {prepared.task.instance_id}")
                runs.extend(dict(r, reused=True) for r in earlier)
                continue
            for row in _reconstruct(prior, prepared, init, cfg, device, args):
                runs.append({"task": k, "instance": prepared.task.instance_id, **row})
        print(f"  {category} task {k} ({prepared.task.instance_id}): " + ", ".join(
            f"{r['init']}@{r['iterations']} " + ("no surface" if r["failed"] else f"{r['cd_mm']:.2f} mm")
            for r in runs if r["task"] == k), flush=True)
    return {"category": category, "table": _table(category, runs, args.budgets, len(pool)), "runs": runs,
            "prior_provenance": prior.provenance, "architecture": prior.architecture.to_dict(),
            "trainer": trainer_config.to_dict(), "task_pool": pool.describe()}


def _trainer_config(config: PriorRunConfig, args) -> TrainerConfig:
    return config.trainer if args.n_rays is None else dataclasses.replace(config.trainer, n_rays=args.n_rays)


def _warp_device(device) -> str:
    return "cpu" if device.type == "cpu" else "cuda"


def evaluate_category(category: str, prior, device, args) -> dict:
    """The prior against the random start on the test split of the source it was trained on (or ``args.shapes``)."""
    config = _run_config(prior, category, args.preset)
    source, split, label = make_source(config), "test", "test instances of the training source"
    if getattr(args, "shapes", None):
        source, split, label = MeshFolderShapes(args.shapes, category), "all", f"meshes of {args.shapes}"
    pool = TaskPool(source, args.n_test_tasks, split=split, split_seed=config.split_seed,
                    seed=args.seed, config=config.tasks, device=_warp_device(device))
    reused = _reused_random_rows(args, category)
    if reused and reused["architecture"] != prior.architecture.to_dict():
        raise SystemExit(f"--reuse-random: {category}'s earlier run had another architecture")
    result = evaluate_pool(category, prior, pool, _trainer_config(config, args), device, args, reused)
    return {**result, "split": "folder" if getattr(args, "shapes", None) else "test", "label": label}


# ---- leave one family out ----------------------------------------------------------------------


def lofo_run_config(category: str, args) -> PriorRunConfig:
    """The preset's run for ``category``, with the meta-learning sizes of ``args`` (None: the preset's)."""
    config = run_config_for(category, args.preset)
    reptile = {k: v for k, v in (("meta_steps", args.meta_steps), ("inner_steps", args.inner_steps)) if v is not None}
    if reptile:
        config = dataclasses.replace(config, reptile=dataclasses.replace(config.reptile, **reptile))
    if args.n_train_tasks is not None:
        config = dataclasses.replace(config, n_tasks=args.n_train_tasks)
    return config


class NoPriorMesh(RuntimeError):
    """Meta-learning ended with a density that never crosses the mesh threshold (too few steps)."""


def meta_learn(config: PriorRunConfig, source, device, families: dict, log=print):
    """A prior meta-learned (Reptile, as ``train_prior``) on the training split of ``source``."""
    start = time.perf_counter()
    pool = TaskPool(source, config.n_tasks, split="train", split_seed=config.split_seed, seed=config.reptile.seed,
                    config=config.tasks, device=_warp_device(device))
    trainer = NeRFTaskTrainer(config.architecture, pool, config.reptile.inner_steps, config.trainer, device=device)
    theta0 = ObjectField(config.architecture, seed=config.reptile.seed).flat_parameters().to(device)
    reptile = Reptile(theta0, trainer, config.reptile)
    reptile.run()
    field = ObjectField(config.architecture, device=device)
    field.load_flat_parameters(reptile.theta)
    seconds = time.perf_counter() - start
    losses = [r["loss_end"] for r in reptile.history if r.get("loss_end") is not None]
    training = {"method": "reptile", "run": config.to_dict(), "families": families, "task_pool": pool.describe(),
                "history": reptile.history, "final_task_loss": losses[-1] if losses else None}
    provenance = {"command": "benchmarks/eval_priors.py --mode lofo", "git_commit": git_commit(),
                  "seed": config.reptile.seed, "task_count": len(pool), "meta_steps": reptile.step,
                  "duration_s": seconds, "device": device_description(device)}
    log(f"  {config.category}: meta-learned on {', '.join(families['train_families'])} ({len(pool)} tasks,"
        f" {reptile.step} meta steps of {config.reptile.inner_steps}, {seconds:.0f} s)")
    try:
        return build_prior(field, config.category, training=training, provenance=provenance,
                           grid_resolution=config.grid_resolution, threshold=config.mesh_threshold,
                           table_dtype=config.table_dtype)
    except InputValueError as exc:
        raise NoPriorMesh(f"{config.category}: the meta-learned prior has no usable mesh ({exc});"
                          " meta-learn longer (--meta-steps, --inner-steps)") from exc


def _lofo_prior(config: PriorRunConfig, source, families: dict, path: pathlib.Path, device, args):
    """The fold's prior: read back from ``path`` with --reuse-priors when it was learned with the same settings."""
    if args.reuse_priors and path.is_file():
        prior = load_prior(path)
        if prior.training.get("run") == config.to_dict() and prior.training.get("families") == families:
            print(f"  {config.category}: the prior of {path} (same run and families)")
            return prior
    prior = meta_learn(config, source, device, families)
    save_prior(prior, path)
    return prior


def lofo_splits(category: str, held_out: str) -> list:
    """The folds of ``category``: one with ``held_out`` out (None: the default family), or every family ("all")."""
    return family_folds(category) if held_out == "all" else [leave_one_family_out(category, held_out)]


def evaluate_lofo(category: str, device, args) -> tuple:
    """Leave-one-family-out results of ``category``: per fold, the held-out (or folder) rows and the seen rows."""
    config = lofo_run_config(category, args)
    trainer_config = _trainer_config(config, args)
    # With --shapes the user's meshes are the held-out set: one prior learns on every family (fold None).
    folds = [None] if args.shapes else lofo_splits(category, args.held_out)
    results, priors = [], []
    for split in folds:
        train_families = FAMILIES[category] if split is None else split.train_families
        train = FamilyShapes(category, train_families, args.n_per_family, seed=config.split_seed)
        families = {"category": category, "train_families": list(train_families),
                    "test_families": [] if split is None else list(split.test_families)}
        name = f"{category}-all-families" if split is None else split.name
        prior = _lofo_prior(config, train, families, pathlib.Path(args.out) / "priors" / f"{name}.safetensors", device, args)
        priors.append(prior)
        if split is None:
            test, test_split, kind = MeshFolderShapes(args.shapes, category), "all", "folder"
            label = f"meshes of {args.shapes}"
        else:
            test = FamilyShapes(category, split.test_families, args.n_per_family, seed=config.split_seed)
            test_split, kind, label = "all", "held_out", f"held out: {'+'.join(split.test_families)}"
        pool = TaskPool(test, args.n_test_tasks, split=test_split, seed=args.seed, config=config.tasks,
                        device=_warp_device(device))
        print(f"  {category}: {label}", flush=True)
        results.append({**evaluate_pool(category, prior, pool, trainer_config, device, args),
                        "split": kind, "label": label, "families": families})
        if args.seen_tasks:
            seen = TaskPool(train, args.seen_tasks, split="test", split_seed=config.split_seed, seed=args.seed,
                            config=config.tasks, device=_warp_device(device))
            label = f"seen: new instances of {'+'.join(train_families)}"
            print(f"  {category}: {label}", flush=True)
            results.append({**evaluate_pool(category, prior, seen, trainer_config, device, args),
                            "split": "seen", "label": label, "families": families})
    return results, priors


def _fmt(value, spec: str, scale: float = 1.0, suffix: str = "") -> str:
    """A number for the tables, or "-" where no task was scored."""
    return "-" if value is None else f"{scale * value:{spec}}{suffix}"


def _split_of(result: dict) -> str:
    return result.get("split", "test")  # runs written before the splits existed were all on test instances


def _mode_line(args) -> str:
    if getattr(args, "mode", "shipped") == "lofo":
        held = getattr(args, "held_out", None) or "the last family of each category"
        return (f"Leave one family out: each category's prior meta-learned here on all its families but one ({held}),"
                f" {getattr(args, 'n_per_family', '?')} instances per family, {_meta_note(args)};"
                " rows \"held out\" are tasks of the left-out family, rows \"seen\" new instances of the families it"
                " learned on." if not getattr(args, "shapes", None) else
                f"The prior meta-learned here on all the families; the test tasks are the meshes of `{args.shapes}`.")
    return "The priors found on disk, on the test instances of the shape source they were trained on" + (
        f" (here the meshes of `{args.shapes}`)." if getattr(args, "shapes", None) else
        " (new seeds of the same generators: fit to the generators, not generalisation).")


def _meta_note(args) -> str:
    sizes = [f"{v} {k}" for k, v in (("meta steps", getattr(args, "meta_steps", None)),
                                      ("inner steps", getattr(args, "inner_steps", None)),
                                      ("training tasks", getattr(args, "n_train_tasks", None))) if v is not None]
    return f"Reptile at the preset's settings{' but ' + ', '.join(sizes) if sizes else ''}"


def _markdown(results: list, summary: dict, env: dict, args) -> str:
    lines = [
        "# Prior vs random initialisation on shapes the prior never saw",
        "",
        _mode_line(args),
        "",
        f"Device: {env['device_name']}; commit {env['commit']}"
        f"{_merged_note(args)}; preset `{args.preset}`;"
        f" {args.n_test_tasks or 'all'} test tasks per category; mesh resolution {args.mesh_resolution};"
        f" prior with {getattr(args, 'prior_sampling', 'cdf')} sampling"
        f"{_mix_note(args)}, random initialisation with"
        f" {getattr(args, 'random_sampling', 'cdf')} sampling; meshes"
        f" {'closed' if getattr(args, 'close_box_faces', False) else 'open'} at the box's faces"
        + (f"; the random start's rows from `{args.reuse_random}`." if getattr(args, "reuse_random", None) else "."),
        "CD: Chamfer distance (mm, lower is better); CR: completion ratio < 0.4 cm / < 1 cm (higher is better);"
        " reduction = (CD_random - CD_prior) / CD_random; means over the tasks where both runs have a surface"
        " (scored); runs with no surface are counted in the last column, not scored.",
        "",
        "| category | tasks from | iterations | scored / tasks | CD prior (mm) | CD random (mm) | reduction | CR<0.4cm prior / random | CR<1cm prior / random | no surface (prior / random) |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for result in results:
        for r in result["table"]:
            lines.append(
                f"| {r['category']} | {result.get('label', 'test instances')} | {r['iterations']} | {r.get('n_scored', r['n_tasks'])} / {r['n_tasks']} |"
                f" {_fmt(r['cd_prior_mm'], '.2f')} | {_fmt(r['cd_random_mm'], '.2f')} | {_fmt(r['cd_reduction'], '+.1f', 100, '%')} |"
                f" {_fmt(r['cr04_prior'], '.3f')} / {_fmt(r['cr04_random'], '.3f')} | {_fmt(r['cr1_prior'], '.3f')} / {_fmt(r['cr1_random'], '.3f')} |"
                f" {r['failed_prior']} / {r['failed_random']} |"
            )
    lines += _per_budget_lines(summary["mean_reduction_per_budget"], summary["mean_reduction"], summary["passes"], "",
                               f"; categories: {', '.join(summary['categories'])};"
                               f" missing priors: {', '.join(summary['missing']) or 'none'}")
    if summary.get("seen_mean_reduction_per_budget"):
        lines += ["| iterations | mean CD reduction, seen families (the gap: seen - held out) |", "| ---: | ---: |"]
        for b, v in summary["seen_mean_reduction_per_budget"].items():
            held = summary["mean_reduction_per_budget"].get(b)
            gap = None if v is None or held is None else v - held
            lines.append(f"| {b} | {_fmt(v, '+.1f', 100, '%')} ({_fmt(gap, '+.1f', 100, ' points')}) |")
        lines.append("")
    targets = summary.get("targets")
    if targets:
        lines += [f"Issue 36's targets on every held-out category (>= {', '.join(f'{100 * v:.0f}% at {b}' for b, v in TARGETS.items())},"
                  f" never below {100 * FLOOR:.0f}%): {'met' if targets['met'] else 'not met'}"
                  + (f" (short: {', '.join(targets['short'])})." if targets["short"] else "."), ""]
    if "mean_reduction_fill" in summary:
        lines += [
            "## The prior's runs meshed with the hidden-space fill (`--mesh-prior-fill`)",
            "",
            "The same fields as above, meshed as the mapper meshes an object with a prior: where the training views"
            f" saw only surfaces in front of a grid vertex (at most {FILL_VIEWS} views, margin {1000 * FILL_MARGIN_M:g} mm),"
            " the prior's density when it is the larger (`mesh.observed_space`, `mesh.fill_unobserved_from_prior`,"
            f" {getattr(args, 'fill_inset', 0)} vertices inside the hidden region's border)."
            " The random start has no prior to fill from: its column is the one above.",
            "",
            "| category | tasks from | iterations | CD prior+fill (mm) | CD random (mm) | reduction | CR<0.4cm prior+fill | hidden share of the grid | no surface |",
            "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for result in results:
            hidden = [r["hidden_fraction"] for r in result["runs"] if r["init"] == "prior+fill"]
            for r in result["table"]:
                lines.append(
                    f"| {r['category']} | {result.get('label', 'test instances')} | {r['iterations']} | {_fmt(r['cd_prior_fill_mm'], '.2f')} |"
                    f" {_fmt(r['cd_random_mm'], '.2f')} | {_fmt(r['cd_reduction_fill'], '+.1f', 100, '%')} |"
                    f" {_fmt(r['cr04_prior_fill'], '.3f')} | {np.mean(hidden):.3f} | {r['failed_prior_fill']} |"
                )
        lines += _per_budget_lines(summary["mean_reduction_fill_per_budget"], summary["mean_reduction_fill"],
                                   summary["passes_fill"], ", with the fill", "")
    return "\n".join(lines)


def _per_budget_lines(per_budget: dict, mean, passes: bool, label: str, note: str) -> list:
    """The table of mean reductions per budget and the verdict line."""
    lines = ["", f"| iterations | mean CD reduction over categories{label} |", "| ---: | ---: |"]
    lines += [f"| {b} | {_fmt(v, '+.1f', 100, '%')} |" for b, v in per_budget.items()]
    verdict = "meets" if passes else "does not meet"
    return lines + ["", f"Mean over budgets and categories{label}: {_fmt(mean, '+.1f', 100, '%')} ({verdict} the {100 * CLAIM:.0f}% claim{note}).", ""]


def _per_budget(results: list, budgets, key: str) -> dict:
    """Budget -> mean of ``key`` over the results' rows that have it (None where none has)."""
    out = {}
    for b in budgets:
        values = [r[key] for res in results for r in res["table"] if r["iterations"] == b and r.get(key) is not None]
        out[b] = _mean(values)
    return out


def _targets(results: list) -> dict:
    """Issue 36's per-category check on the held-out rows: reduction >= TARGETS[b] and >= FLOOR at every budget."""
    short = []
    for res in results:
        for r in res["table"]:
            need = TARGETS.get(r["iterations"], FLOOR)
            if r["cd_reduction"] is None or r["cd_reduction"] < max(need, FLOOR):
                short.append(f"{r['category']}@{r['iterations']} {_fmt(r['cd_reduction'], '+.1f', 100, '%')}")
    return {"targets": {str(b): v for b, v in TARGETS.items()}, "floor": FLOOR, "met": not short and bool(results), "short": short}


def _summary(results: list, missing: list, budgets: list, seconds: float) -> dict:
    held = [r for r in results if _split_of(r) in HELD_OUT_SPLITS]
    seen = [r for r in results if _split_of(r) == "seen"]
    per_budget = _per_budget(held, budgets, "cd_reduction")
    scored = [v for v in per_budget.values() if v is not None]
    summary = {
        "categories": list(dict.fromkeys(r["category"] for r in held)),
        "missing": missing,
        "mean_reduction_per_budget": per_budget,
        "mean_reduction": _mean(scored),
        "claim": CLAIM,
        "seconds": seconds,
        "failed_prior": sum(r["failed_prior"] for res in held for r in res["table"]),
        "failed_random": sum(r["failed_random"] for res in held for r in res["table"]),
    }
    summary["passes"] = summary["mean_reduction"] is not None and summary["mean_reduction"] >= CLAIM
    if seen:
        summary["seen_mean_reduction_per_budget"] = _per_budget(seen, budgets, "cd_reduction")
    if any(_split_of(r) in ("held_out", "folder") for r in held):
        summary["targets"] = _targets(held)
    if held and all("cd_reduction_fill" in r for res in held for r in res["table"]):
        fill = _per_budget(held, budgets, "cd_reduction_fill")
        summary["mean_reduction_fill_per_budget"] = fill
        summary["mean_reduction_fill"] = _mean([v for v in fill.values() if v is not None])
        summary["passes_fill"] = summary["mean_reduction_fill"] is not None and summary["mean_reduction_fill"] >= CLAIM
    return summary


def _write(results: list, missing: list, priors: list, env: dict, args, seconds: float) -> None:
    summary = _summary(results, missing, args.budgets, seconds)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(str(out / "eval_priors.json"), {"environment": env, "arguments": vars(args), "summary": summary, "results": results})
    (out / "eval_priors.md").write_text(_markdown(results, summary, env, args))
    if priors:
        contact_sheet(priors, out / "contact_sheet.png", device="cpu" if env.get("device", "cpu") == "cpu" else "cuda",
                      title="prior meshes M_k")
    print((out / "eval_priors.md").read_text())
    print(f"wrote {out}/eval_priors.json, eval_priors.md{', contact_sheet.png' if priors else ''} ({seconds:.0f} s)")


def merge(folders: list, out: str) -> int:
    """One table from runs over disjoint category lists (e.g. run in parallel on one GPU)."""
    runs = [json.loads((pathlib.Path(f) / "eval_priors.json").read_text()) for f in folders]
    first = runs[0]
    args = argparse.Namespace(**first["arguments"])
    args.out, args.merged_from = out, [str(f) for f in folders]
    for other in runs[1:]:
        for key in ("preset", "budgets", "n_test_tasks", "mesh_resolution", "n_samples", "seed", "n_rays", "random_sampling",
                    "prior_sampling", "cdf_uniform_mix", "close_box_faces", "mesh_prior_fill", "fill_inset", "mode",
                    "held_out", "shapes", "n_per_family", "meta_steps", "inner_steps", "n_train_tasks", "seen_tasks"):
            a, b = (run["arguments"].get(key) for run in (first, other))
            if a != b:
                raise SystemExit(f"--merge: the runs differ in {key}: {a!r} vs {b!r}")
    results = [r for run in runs for r in run["results"]]
    # A category one run lacked a prior for is not missing when another run evaluated it.
    evaluated = {r["category"] for r in results}
    missing = sorted({c for run in runs for c in run["summary"]["missing"]} - evaluated)
    seconds = max(run["summary"]["seconds"] for run in runs)  # they ran side by side
    _write(results, missing, [], first["environment"], args, seconds)
    return 0


# --quick: a CPU smoke-size run; meta-learning at the cpu preset's size (10 meta steps of 100 inner steps on 6 tasks).
QUICK = {"preset": "cpu", "n_test_tasks": 2, "seen_tasks": 1, "n_per_family": 6, "mesh_resolution": 48, "n_samples": 10_000}


def _defaults(args) -> None:
    """The preset's (and --quick's) sizes where an option was not given."""
    if args.quick:
        for key, value in QUICK.items():
            if getattr(args, key) is None or key == "preset":
                setattr(args, key, value)
    if args.cdf_uniform_mix is None:  # the trainer's default, recorded as a number
        args.cdf_uniform_mix = TrainerConfig().cdf_uniform_mix
    small = args.preset == "cpu"
    lofo = args.mode == "lofo"
    if args.n_test_tasks is None:  # LOFO: issue 36's >= 5 test tasks; shipped: paper all, cpu 2
        args.n_test_tasks = (2 if small else 5) if lofo else (2 if small else None)
    if args.seen_tasks is None:
        args.seen_tasks = (1 if small else args.n_test_tasks) if lofo and not args.shapes else 0
    args.n_per_family = args.n_per_family or (10 if small else 50)
    args.mesh_resolution = args.mesh_resolution or (64 if small else 128)
    args.n_samples = args.n_samples or (20_000 if small else 100_000)
    args.budgets = sorted(set(args.budgets))
    if lofo and args.reuse_random:
        raise SystemExit("--reuse-random is for --mode shipped (a LOFO run trains its own priors)")
    if args.shapes and not pathlib.Path(args.shapes).is_dir():
        raise SystemExit(f"--shapes: {args.shapes} is not a folder")
    if args.held_out not in (None, "all"):
        for category in args.categories:
            if args.held_out not in FAMILIES[category]:
                raise SystemExit(f"--held-out {args.held_out}: not a family of {category} ({', '.join(FAMILIES[category])});"
                                 " evaluate one category at a time, or pass all")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--mode", choices=["lofo", "shipped"], default="lofo",
                        help="lofo: meta-learn per category without one family, test on it (default); shipped: the"
                             " priors found on disk on their source's test instances")
    parser.add_argument("--priors", nargs="*", default=None, help="--mode shipped: prior folders searched first (then the usual search)")
    parser.add_argument("--categories", nargs="+", default=list(CATEGORY_NAMES))
    parser.add_argument("--preset", choices=["paper", "cpu"], default="paper", help="task and ray sizes (as train-prior)")
    parser.add_argument("--quick", action="store_true",
                        help="a small CPU run: " + ", ".join(f"{k} {v}" for k, v in QUICK.items()) + " (options given win)")
    parser.add_argument("--shapes", metavar="DIR", help="test on the meshes of this folder (DIR/<category>/ or ShapeNet"
                                                        " synset folders, +y up, -z front) instead of procedural shapes")
    parser.add_argument("--held-out", default=None, metavar="FAMILY",
                        help="lofo: the family each category leaves out (default: its last in FAMILIES), or all (one fold each)")
    parser.add_argument("--n-per-family", type=int, default=None, help="lofo: procedural instances per family (paper 50, cpu 10)")
    parser.add_argument("--meta-steps", type=int, default=None, help="lofo: Reptile's N (default: the preset's, per category)")
    parser.add_argument("--inner-steps", type=int, default=None, help="lofo: Reptile's q (default: the preset's)")
    parser.add_argument("--n-train-tasks", type=int, default=None, help="lofo: meta-learning tasks (default: the preset's)")
    parser.add_argument("--seen-tasks", type=int, default=None,
                        help="lofo: also this many tasks on new instances of the families the prior saw (the gap;"
                             " default: paper as many as test tasks, cpu 1; 0: none)")
    parser.add_argument("--reuse-priors", action="store_true",
                        help="lofo: read a fold's prior from <out>/priors/ when it was learned with the same settings")
    parser.add_argument("--n-test-tasks", type=int, default=None,
                        help="test tasks per category (default: lofo paper 5, cpu 2; shipped paper all, cpu 2)")
    parser.add_argument("--budgets", type=int, nargs="+", default=[100, 250, 500], help="iteration counts scored")
    parser.add_argument("--n-rays", type=int, default=None, help="rays per iteration (default: the preset's)")
    parser.add_argument("--mesh-resolution", type=int, default=None, help="marching cubes grid (default: paper 128, cpu 64)")
    parser.add_argument("--n-samples", type=int, default=None, help="surface samples per mesh (default: paper 100k, cpu 20k)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--random-sampling", choices=["uniform", "cdf"], default="uniform",
                        help="ray sampling of the random initialisation: uniform (as the mapper samples an object without"
                             " a prior) or cdf (a grid of the random field's density, refreshed as training goes)")
    parser.add_argument("--prior-sampling", choices=["cdf", "uniform"], default="cdf",
                        help="ray sampling of the prior's run: cdf from the prior's grid (PRENOM) or uniform (its"
                             " initialisation alone)")
    parser.add_argument("--cdf-uniform-mix", type=float, default=None,
                        help="with --prior-sampling cdf: the share of each ray's samples spread uniformly"
                             " (default: TrainerConfig's, 0.5; 0 is the paper's pure prior CDF)")
    parser.add_argument("--open-box-faces", dest="close_box_faces", action="store_false",
                        help="mesh without closing the object at its box's faces (an ablation);"
                             " by default the mesh is closed there: the task's box is tight, so the object touches it"
                             " on all six faces, and the ground-truth mesh is closed")
    parser.add_argument("--mesh-prior-fill", action="store_true",
                        help="also mesh each prior run as the mapper does (MapperConfig.mesh_prior_fill): the prior's"
                             " density where the training views saw only surfaces in front; a second table")
    parser.add_argument("--fill-inset", type=int, default=2,
                        help="with --mesh-prior-fill: extract_mesh's fill_inset (MapperConfig.mesh_fill_inset; 0: the"
                             " fill up to the hidden region's border)")
    parser.add_argument("--reuse-random", metavar="DIR",
                        help="take the random start's rows from this earlier run's eval_priors.json (same settings of"
                             " the random side, checked) instead of training them again")
    parser.add_argument("--out", default="build/eval_priors")
    parser.add_argument("--merge", nargs="+", metavar="DIR", help="only merge the eval_priors.json of these runs into --out")
    args = parser.parse_args(argv)
    if args.merge:
        return merge(args.merge, args.out)
    _defaults(args)
    device = torch.device(args.device)
    env = environment(device)
    start = time.perf_counter()

    results, missing, priors = [], [], []
    for category in args.categories:
        if args.mode == "lofo":
            print(f"{category}: leave one family out ({', '.join(FAMILIES[category])})", flush=True)
            try:
                rows, learned = evaluate_lofo(category, device, args)
            except NoPriorMesh as exc:  # reported with the missing priors; the other categories go on
                print(exc, flush=True)
                missing.append(category)
                continue
            results += rows
            priors += learned
            continue
        prior = find_prior(category, args.priors)
        if prior is None:
            print(f"{category}: no prior found, skipped")
            missing.append(category)
            continue
        print(f"{category}: evaluating the prior from {prior.provenance.get('command', '?')!r}", flush=True)
        priors.append(prior)
        results.append(evaluate_category(category, prior, device, args))
    if not results:
        print("no prior to evaluate")
        return 1
    _write(results, missing, priors, env, args, time.perf_counter() - start)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
