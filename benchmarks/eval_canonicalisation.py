"""Canonical-yaw accuracy of the prior sweep (+ ICP) on held-out shapes.

For every non-symmetric category with a prior: the category's *test*
instances (never seen by meta-learning), each placed at a random yaw and
observed by a ring of RGB-D views over an arc of azimuths (the full 360
degrees, or a partial arc as an object just seen by a mapper). The views'
depth is fused into the object's world cloud, a box is fit to it at yaw 0,
and ``mapping.canonicalise`` (the mapper's canonicalisation) is run with
each sweep score ("clipped": density clipped at the prior mesh's iso level,
the default; "raw": the paper's plain density sum) and number of yaw
hypotheses (1: the sweep's maximum, the paper; 4, the default: the best
four maxima, each ICP-refined, the one closest to the prior mesh kept;
``--box-hypotheses on`` adds the coarse box's yaw and its quarter turns,
``--long-side-ratios`` the long-side check, both the mapper's defaults;
``--coarse estimate`` (the default) fits the coarse box at the mapper's yaw
from the cloud, ``zero`` at yaw 0, an ablation; ``--free-space on`` gives
canonicalise the views, so that each hypothesis is also charged for how far
the views saw past the prior mesh placed at it, as the mapper does; the
views' pixels that miss the shape are taken as seeing far: a scene would
show the room behind); ``--placements`` scores each hypothesis's prior mesh
where its ICP aligned it ("aligned", the default) or at its refit box
("box"); ``--ambiguity-margins`` sets when a close call falls back to the
coarse state (0: never); ``--free-space-weight`` and ``--flip-hypothesis``
the other settings of the choice. The error is the
difference between the estimated and the true yaw, in (-180, 180], with no
symmetry (a half turn is wrong); a result counts as wrong when it is more
than 30 degrees off (beyond what the ICP step may correct), and the summary
counts results within 10 and 20 degrees, half turns (more than 150 off),
quarter turns and fall-backs per category.

Shapes: ``--split test`` (the default) takes the prior's held-out test
shapes, ``train`` its training shapes, ``fresh`` shapes of its generator
that its training never drew (to choose settings on without touching the
test shapes); ``--first`` and ``--instances`` slice them, ``--seeds`` draws
the yaws and views again.

    python benchmarks/eval_canonicalisation.py                                  # shipped priors, 12 shapes
    python benchmarks/eval_canonicalisation.py --categories mug --arcs 360 --instances 4
    python benchmarks/eval_canonicalisation.py --split fresh --instances 8 --arcs 360 90 --scores clipped --hypotheses 4

Writes <out>/eval_canonicalisation.json and .md. The renders run on the CPU
by default (``--device cuda`` for the GPU); the sweep runs on the same device.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time

import types

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("WARP_CACHE_PATH", str(pathlib.Path(__file__).resolve().parents[1] / "build" / "warp-cache"))
from _timing import environment, write_json  # noqa: E402
from eval_priors import _run_config  # noqa: E402

from prenom_warp.data.datasets.fusion import backproject  # noqa: E402
from prenom_warp.mapping.canonicalisation import SCORE_PLACEMENTS, SWEEP_SCORES, CanonicalisationConfig, canonicalise  # noqa: E402
from prenom_warp.mapping.object_state import StateConfig, box_from_points, estimate_yaw, yaw_rotation  # noqa: E402
from prenom_warp.priors import find_prior  # noqa: E402
from prenom_warp.priors.training import make_source  # noqa: E402
from prenom_warp.data.render import RaycastRenderer, RenderObject, intrinsics_from_fov, look_at  # noqa: E402
from prenom_warp.data.shapes import CATEGORY_NAMES, ProceduralShapes  # noqa: E402

WRONG_DEG = 30.0  # beyond the ICP step's acceptance range (CanonicalisationConfig.max_yaw_deg)
WITHIN_DEG = (10.0, 20.0)  # the fractions of results this close to the true yaw
FLIP_DEG = 150.0  # a half turn: more than this off (front for back)
QUARTER_DEG = (60.0, 120.0)  # a quarter turn: between these
# Depth (metres) given to the views' pixels that miss the shape: free space up to the room behind,
# beyond any shape here (CanonicalisationConfig.free_space_cap clips what it can add).
FAR_DEPTH_M = 10.0


def _wrap_deg(angle: float) -> float:
    return float((angle + 180.0) % 360.0 - 180.0)


def observe(mesh, yaw: float, arc_deg: float, rng: np.random.Generator, n_views: int, width: int, height: int, device: str):
    """``mesh`` at ``yaw`` (radians) seen by ``n_views`` cameras over ``arc_deg`` of azimuth.

    Returns the (n_points, 3) world cloud and the views (``depth``, ``intrinsics``,
    ``T_world_camera``; pixels that miss the shape at ``FAR_DEPTH_M``).
    """
    T = np.eye(4)
    T[:3, :3] = yaw_rotation(yaw)
    T[:3, 3] = (0.0, 0.0, float(mesh.extents[2]) / 2.0)  # standing on the ground plane z = 0
    largest = float(mesh.extents.max())
    start = rng.uniform(0.0, 2.0 * np.pi)
    azimuths = start + np.radians(arc_deg) * (np.arange(n_views) / max(n_views - 1, 1) if arc_deg < 360.0 else np.arange(n_views) / n_views)
    elevations = np.radians(rng.uniform(20.0, 45.0, n_views))
    radii = rng.uniform(1.5, 2.2, n_views) * largest
    centre = T[:3, 3]
    poses = np.stack([
        look_at(centre + r * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)]), centre)
        for a, e, r in zip(azimuths, elevations, radii)
    ])
    intrinsics = intrinsics_from_fov(width, height, 50.0)
    renderer = RaycastRenderer([RenderObject(mesh, T, 1, "object")], device=device)
    result = renderer.render(intrinsics, poses, face_index=False)
    clouds = [backproject(result.depth[i], intrinsics, poses[i], result.instance_mask[i] == 1) for i in range(n_views)]
    views = [types.SimpleNamespace(depth=np.where(result.instance_mask[i] == 1, result.depth[i], FAR_DEPTH_M).astype(np.float32),
                                   intrinsics=intrinsics, T_world_camera=poses[i]) for i in range(n_views)]
    return np.concatenate(clouds, axis=0), views


def shapes(category: str, prior, split: str, first: int, n: int):
    """(source, instance ids) of ``split``: "test" or "train" of the split the prior was trained on
    (``first`` onwards), or "fresh": procedural shapes of the prior's generator seed that its
    training never drew (ids from its ``n_instances + first`` on)."""
    config = _run_config(prior, category, "paper")  # the shape source and split the prior was trained on
    if split == "fresh":
        if config.shapes:
            raise SystemExit(f"{category}: --split fresh needs a procedural prior; this one was trained on {config.shapes}")
        start = config.n_instances + first
        source = ProceduralShapes(category, n_instances=start + n, seed=config.split_seed)
        return source, source.instance_ids[start:start + n]
    source = make_source(config)
    return source, source.split(split, seed=config.split_seed)[first:first + n]


def evaluate_category(category: str, prior, args) -> dict:
    source, instances = shapes(category, prior, args.split, args.first, args.instances)
    rows = []
    for k, instance in enumerate(instances, start=args.first):
        mesh = source.mesh(instance)
        mesh.apply_scale(source.spec.mean_diagonal / float(np.linalg.norm(mesh.extents)))
        for seed, arc in ((seed, arc) for seed in args.seeds for arc in args.arcs):
            # k: the instance's place in the split (not in this run's slice), so --first gives the same draws
            rng = np.random.default_rng([seed, k, int(arc)])
            yaw = rng.uniform(-np.pi, np.pi)
            points, views = observe(mesh, yaw, arc, rng, args.views, args.width, args.height, args.device)
            if len(points) > args.max_points:  # the mapper's clouds are voxel-thinned; a random subset keeps the density
                points = points[rng.choice(len(points), args.max_points, replace=False)]
            coarse_yaw = estimate_yaw(points, [], StateConfig())[0] if args.coarse == "estimate" else 0.0
            coarse = box_from_points(points, coarse_yaw, StateConfig())
            for method in _methods(args):
                score, n_hypotheses, box, ratio, free, placement, margin = method
                cfg = CanonicalisationConfig(sweep_score=score, n_hypotheses=n_hypotheses, icp=not args.no_icp,
                                             icp_backend=args.icp_backend, box_hypotheses=box, long_side_ratio=ratio,
                                             score_placement=placement, ambiguity_margin=margin,
                                             free_space_weight=args.free_space_weight,
                                             flip_hypothesis=args.flip_hypothesis == "on")
                t0 = time.perf_counter()
                result = canonicalise(points, coarse, prior, cfg, device=args.sweep_device, views=views if free else None)
                rows.append({
                    "instance": instance, "seed": int(seed), "arc_deg": float(arc), "method": _label(*method), "score": score,
                    "n_hypotheses": n_hypotheses, "box_hypotheses": box, "long_side_ratio": ratio, "free_space": free,
                    "score_placement": placement, "ambiguity_margin": margin,
                    "seconds": time.perf_counter() - t0, "n_points": int(len(points)),
                    "coarse_yaw_deg": float(np.degrees(coarse_yaw)),
                    "true_yaw_deg": float(np.degrees(yaw)),
                    "sweep_error_deg": _wrap_deg(result.sweep_yaw_deg - np.degrees(yaw)),
                    "error_deg": _wrap_deg(result.yaw_deg - np.degrees(yaw)),
                    "icp": result.icp, "fallback": result.fallback, "margin": result.margin,
                    "runner_up_error_deg": None if result.runner_up_yaw_deg is None else _wrap_deg(result.runner_up_yaw_deg - np.degrees(yaw)),
                    "hypotheses": [dict(source=h["source"], error_deg=_wrap_deg(h["yaw_deg"] - np.degrees(yaw)), score_m=h["score_m"],
                                        mesh_distance_m=h["mesh_distance_m"], free_space_m=h["free_space_m"])
                                   for h in result.hypotheses],
                })
        print(f"  {category} {instance}: " + ", ".join(
            f"{r['method']}@{r['arc_deg']:.0f}/{r['seed']} {r['error_deg']:+.0f}{' (coarse)' if r['fallback'] else ''}"
            for r in rows if r["instance"] == instance), flush=True)
    table = []
    for arc in args.arcs:
        for method in map(lambda m: _label(*m), _methods(args)):
            picked = [r for r in rows if r["arc_deg"] == float(arc) and r["method"] == method]
            table.append({"category": category, "arc_deg": float(arc), "method": method, **summary(picked)})
    return {"category": category, "table": table, "rows": rows, "prior_provenance": prior.provenance}


def summary(rows: list) -> dict:
    """Counts over ``rows`` (errors with no symmetry: a half turn is wrong); a fallback counts by the coarse yaw's error."""
    errors = np.abs([r["error_deg"] for r in rows])
    committed = np.array([not r.get("fallback") for r in rows], dtype=bool)
    return {
        "n": int(len(errors)), "median_error_deg": float(np.median(errors)), "wrong": int((errors > WRONG_DEG).sum()),
        **{f"within_{d:.0f}": int((errors <= d).sum()) for d in WITHIN_DEG},
        "flips": int(((errors > FLIP_DEG) & committed).sum()),
        "quarter_turns": int(((errors > QUARTER_DEG[0]) & (errors < QUARTER_DEG[1]) & committed).sum()),
        "fallbacks": int((~committed).sum()),
        "median_seconds": float(np.median([r["seconds"] for r in rows])),
    }


def _methods(args) -> list:
    """(sweep_score, n_hypotheses, box_hypotheses, long_side_ratio, free_space, score_placement, ambiguity_margin)
    evaluated; all but the score need n > 1."""
    methods = []
    for n in args.hypotheses:
        for score in args.scores:
            if n == 1:
                methods.append((score, 1, False, 0.0, False, "box", 0.0))
                continue
            for box in args.box_hypotheses:
                for ratio in args.long_side_ratios:
                    for free in args.free_space:
                        for placement in args.placements:
                            for margin in args.ambiguity_margins:
                                methods.append((score, n, box == "on", float(ratio), free == "on", placement, float(margin)))
    return methods


def _label(score: str, n_hypotheses: int, box: bool = False, ratio: float = 0.0, free: bool = False,
           placement: str = "box", margin: float = 0.0) -> str:
    if n_hypotheses == 1:
        return score
    label = f"{score}, {n_hypotheses} hypotheses"
    if box:
        label += " + box turns"
    if ratio:
        label += f", long side {ratio:g}"
    if free:
        label += ", free space"
    if placement != "box":
        label += f", {placement}"
    if margin:
        label += f", margin {margin:g}"
    return label


def _markdown(results: list, env: dict, args) -> str:
    methods = [_label(*m) for m in _methods(args)]
    counts = ", ".join(f"{r['category']} {len({row['instance'] for row in r['rows']})}" for r in results)
    split = {"test": "held-out shapes (the prior's test split)", "train": "the prior's training shapes",
             "fresh": "fresh shapes (its generator's, never drawn for its training)"}[args.split]
    lines = [
        "# Canonical-yaw accuracy of the prior sweep",
        "",
        f"Device: {env['device_name']}; commit {env['commit']}; {split} per category (from {args.first}, up to {args.instances}):"
        f" {counts}; seeds {' '.join(map(str, args.seeds))};"
        f" {args.views} views {args.width}x{args.height} over each arc; ICP {'off' if args.no_icp else 'on (' + args.icp_backend + ')'};"
        f" coarse box yaw {'estimated from the cloud (PCA or footprint)' if args.coarse == 'estimate' else '0'}.",
        f"Error: |estimated - true yaw| after canonicalisation, no symmetry (a half turn is wrong); wrong: more than {WRONG_DEG:.0f}"
        f" degrees off; within 10 / 20: at most 10 / 20 degrees off; flips: more than {FLIP_DEG:.0f} degrees off and"
        f" quarter: {QUARTER_DEG[0]:.0f}-{QUARTER_DEG[1]:.0f} degrees off, both among committed results; coarse: fell back to"
        " the coarse state (ambiguous; counted in the other columns by the coarse yaw's error).",
        "",
        "| category | arc (deg) | " + " | ".join(f"{m}: median error (deg) | {m}: wrong" for m in methods) + " |",
        "| --- | ---: | " + " | ".join("---: | ---:" for _ in methods) + " |",
    ]
    for result in results:
        for arc in args.arcs:
            cells = []
            for method in methods:
                (r,) = [t for t in result["table"] if t["arc_deg"] == float(arc) and t["method"] == method]
                cells.append(f"{r['median_error_deg']:.1f} | {r['wrong']}/{r['n']}")
            lines.append(f"| {result['category']} | {arc:.0f} | " + " | ".join(cells) + " |")
    lines += ["", "| category | method | n | within 10 | within 20 | wrong | flips | quarter | coarse |",
              "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for result in results + [None]:
        for method in methods:
            rows = [row for res in (results if result is None else [result]) for row in res["rows"] if row["method"] == method]
            t = summary(rows)
            lines.append(f"| {'all' if result is None else result['category']} | {method} | {t['n']} | {t['within_10'] / t['n']:.2f}"
                         f" | {t['within_20'] / t['n']:.2f} | {t['wrong']} | {t['flips']} | {t['quarter_turns']} | {t['fallbacks']} |")
    lines += ["", "| arc (deg) | " + " | ".join(f"{m}: wrong (all categories) | {m}: median time (s)" for m in methods) + " |",
              "| ---: | " + " | ".join("---: | ---:" for _ in methods) + " |"]
    for arc in args.arcs:
        cells = []
        for method in methods:
            picked = [t for res in results for t in res["table"] if t["arc_deg"] == float(arc) and t["method"] == method]
            seconds = [row["seconds"] for res in results for row in res["rows"]
                       if row["arc_deg"] == float(arc) and row["method"] == method]
            cells.append(f"{sum(t['wrong'] for t in picked)}/{sum(t['n'] for t in picked)} | {np.median(seconds):.2f}")
        lines.append(f"| {arc:.0f} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--priors", nargs="*", default=None, help="prior folders searched first (then the usual search)")
    parser.add_argument("--categories", nargs="+", default=list(CATEGORY_NAMES))
    parser.add_argument("--instances", type=int, default=12, help="held-out shapes per category")
    parser.add_argument("--arcs", type=float, nargs="+", default=[360.0, 180.0, 90.0], help="azimuth arcs of the views (deg)")
    parser.add_argument("--scores", nargs="+", choices=SWEEP_SCORES, default=list(SWEEP_SCORES))
    parser.add_argument("--hypotheses", type=int, nargs="+", default=[1, 4],
                        help="canonicalisation.n_hypotheses values (1: the sweep's maximum alone)")
    parser.add_argument("--box-hypotheses", nargs="+", choices=("on", "off"), default=["on"],
                        help="add the coarse box's yaw and its quarter turns to the hypotheses (canonicalisation.box_hypotheses)")
    parser.add_argument("--long-side-ratios", type=float, nargs="+", default=[CanonicalisationConfig().long_side_ratio],
                        help="canonicalisation.long_side_ratio values (0: no long-side check)")
    parser.add_argument("--free-space", nargs="+", choices=("on", "off"), default=["on"],
                        help="give canonicalise the views: hypotheses are charged for where the views saw past the prior mesh"
                             " (canonicalisation.free_space_weight; the mapper passes its keyframes)")
    parser.add_argument("--placements", nargs="+", choices=SCORE_PLACEMENTS, default=[CanonicalisationConfig().score_placement],
                        help="canonicalisation.score_placement values: where a hypothesis's prior mesh is scored (aligned:"
                             " at its ICP's yaw and translation; box: at the box refit to the cloud)")
    parser.add_argument("--ambiguity-margins", type=float, nargs="+", default=[CanonicalisationConfig().ambiguity_margin],
                        help="canonicalisation.ambiguity_margin values (0: never fall back to the coarse state)")
    parser.add_argument("--free-space-weight", type=float, default=CanonicalisationConfig().free_space_weight,
                        help="canonicalisation.free_space_weight (with --free-space on)")
    parser.add_argument("--flip-hypothesis", choices=("on", "off"), default="on",
                        help="canonicalisation.flip_hypothesis: the sweep maximum's half turn joins the hypotheses")
    parser.add_argument("--split", choices=("test", "train", "fresh"), default="test",
                        help="shapes: the prior's test split (held out), its training split, or fresh procedural shapes"
                             " its training never drew (to choose settings on, then report on the test split)")
    parser.add_argument("--first", type=int, default=0, help="the first shape of the split taken")
    parser.add_argument("--coarse", choices=("estimate", "zero"), default="estimate",
                        help="coarse box yaw: the mapper's estimate from the cloud (PCA or footprint; no image lines here), "
                             "or 0 (an ablation)")
    parser.add_argument("--views", type=int, default=12)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=120)
    parser.add_argument("--max-points", type=int, default=20000)
    parser.add_argument("--no-icp", action="store_true", help="the sweep alone")
    parser.add_argument("--icp-backend", choices=("auto", "torch", "open3d", "numpy"), default="auto",
                        help="canonicalisation's ICP (auto: torch on a CUDA sweep device, else open3d if importable)")
    parser.add_argument("--device", default="cpu", help="Warp device of the renders (cpu, cuda)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0],
                        help="seeds of the yaws and views (each shape is observed once per seed and arc)")
    parser.add_argument("--out", default="build/eval_canonicalisation")
    args = parser.parse_args(argv)
    args.sweep_device = "cpu" if args.device == "cpu" else "cuda"
    env = environment(__import__("torch").device(args.sweep_device))
    start = time.perf_counter()
    results = []
    for category in args.categories:
        prior = find_prior(category, args.priors)
        if prior is None:
            print(f"{category}: no prior found, skipped")
            continue
        if prior.symmetric:
            print(f"{category}: rotationally symmetric, no yaw to find; skipped")
            continue
        results.append(evaluate_category(category, prior, args))
    if not results:
        print("no prior to evaluate")
        return 1
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seconds = time.perf_counter() - start
    write_json(str(out / "eval_canonicalisation.json"), {"environment": env, "arguments": vars(args), "seconds": seconds, "results": results})
    (out / "eval_canonicalisation.md").write_text(_markdown(results, env, args))
    print((out / "eval_canonicalisation.md").read_text())
    print(f"wrote {out}/eval_canonicalisation.json, eval_canonicalisation.md ({seconds:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
