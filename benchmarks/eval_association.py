"""Association and box fitting of the online mapper on small noisy synthetic scenes.

Each seed's scene (``--objects`` objects on a table, ``--frames`` frames of an
orbit at ``--width`` x ``--height``, the ``--sensor`` / ``--masks`` /
``--poses`` presets of :mod:`prenom_warp.data.sensors`) is written in the Cube
Diorama format (cached in ``--scenes``), mapped by the online mapper as
``prenom map`` runs it by default (association without the dataset's ids,
``--iterations`` per object: training does not move the boxes, only costs
time) and scored per object against the scene's ground-truth boxes:

- each mapped object belongs to the ground-truth object holding most of its
  fused cloud (inside the true box grown by ``MARGIN_M``), or to none when
  that is less than half of its cloud (a track of the table, the room, or
  of several objects);
- a ground-truth object is *found once* with exactly one mapped object of
  its category, *split* with more (the extras are duplicates), *missed*
  with none; a mapped object of another category than the object it
  belongs to (a wrong label that spawned a track) or belonging to none is
  *spurious*;
- a box *merged with the table* is one whose horizontal extent exceeds the
  truth's by more than ``TABLE_RATIO`` (the table points it swallowed);
- extent error: per axis ``|mapped - true| / true`` with the two horizontal
  extents compared sorted (a yaw error of a quarter turn swaps them), of
  objects found once.

    python benchmarks/eval_association.py --seeds 11 12 13 14 --sensor structured_light --masks segmenter
    python benchmarks/eval_association.py --seeds --scene-dir ../shared/datasets/cube_diorama/room --stride 4

Writes ``<out>/eval_association.json`` (per scene, per object, and the totals).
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

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("WARP_CACHE_PATH", str(pathlib.Path(__file__).resolve().parents[1] / "build" / "warp-cache"))
from _timing import git_commit, write_json  # noqa: E402

MARGIN_M = 0.01  # metres around a true box that still count as the object (sensor noise, mask bleeding)
TABLE_RATIO = 1.3  # a horizontal extent this many times the truth's: table points in the box


def scene_folder(root: pathlib.Path, seed: int, args) -> pathlib.Path:
    """The scene of ``seed`` with the presets of ``args``, generated once and cached under ``root``."""
    from prenom_warp.data.scenes import SceneConfig, generate_scene, noise_models, write_cube_diorama

    name = f"n{args.objects}_f{args.frames}_{args.width}x{args.height}_{args.sensor}_{args.masks}_{args.poses}_s{seed}"
    folder = root / name
    if (folder / "transforms.json").exists():
        return folder
    scale = args.width / 640.0
    config = SceneConfig(
        n_objects=(args.objects, args.objects), n_frames=args.frames, width=args.width, height=args.height,
        focal=SceneConfig.focal * scale, cx=(args.width - 1) / 2.0, cy=(args.height - 1) / 2.0,
        **noise_models(args.sensor, args.masks, args.poses),
    )
    write_cube_diorama(generate_scene(seed, config), folder)
    return folder


def ground_truth(folder: pathlib.Path) -> list[dict]:
    """The scene's ground-truth boxes, as its reader gives them (the real room's come from its fused depth)."""
    from prenom_warp.data.datasets import open_sequence

    return [dict(name=a.name, category=a.category, T=np.asarray(a.T_world_object), size=np.asarray(a.size))
            for a in open_sequence(folder).annotations]


def inside_fraction(points: np.ndarray, T: np.ndarray, size: np.ndarray, margin: float) -> float:
    """Fraction of ``points`` inside the box (T, size) grown by ``margin`` metres per side."""
    local = (points - T[:3, 3]) @ T[:3, :3]
    return float(np.mean(np.all(np.abs(local) <= size / 2.0 + margin, axis=1))) if len(points) else 0.0


def extent_errors(mapped_size: np.ndarray, true_size: np.ndarray) -> np.ndarray:
    """(3,) relative extent errors, horizontal extents compared sorted."""
    m = np.concatenate([np.sort(mapped_size[:2]), mapped_size[2:]])
    t = np.concatenate([np.sort(true_size[:2]), true_size[2:]])
    return np.abs(m - t) / t


def score_scene(objects, truths: list[dict]) -> dict:
    """Per ground-truth object and per mapped object (module docstring)."""
    mapped = []
    for obj in objects:
        points = obj.track.points()
        fractions = [inside_fraction(points, t["T"], t["size"], MARGIN_M) for t in truths]
        best = int(np.argmax(fractions)) if fractions else -1
        owner = best if best >= 0 and fractions[best] >= 0.5 else None
        size = np.asarray(obj.state.size)
        row = dict(id=obj.id, category=obj.category, n_observations=obj.n_observations, size=size.tolist(),
                   owner=None if owner is None else truths[owner]["name"], inside_fraction=fractions[best] if fractions else 0.0)
        if owner is not None:
            true_size = truths[owner]["size"]
            horizontal = np.sort(size[:2]) / np.sort(true_size[:2])
            row.update(right_category=obj.category == truths[owner]["category"],
                       merged_with_table=bool(horizontal.max() > TABLE_RATIO),
                       extent_error=extent_errors(size, true_size).tolist())
        mapped.append(row)
    per_truth = []
    for t in truths:
        mine = [m for m in mapped if m["owner"] == t["name"] and m["right_category"]]
        status = "found once" if len(mine) == 1 else ("missed" if not mine else "split")
        row = dict(name=t["name"], category=t["category"], size=t["size"].tolist(), status=status, tracks=[m["id"] for m in mine])
        if len(mine) == 1:
            row.update(extent_error=mine[0]["extent_error"], merged_with_table=mine[0]["merged_with_table"],
                       mapped_size=mine[0]["size"])
        per_truth.append(row)
    return dict(truths=per_truth, mapped=mapped, summary=summarise(per_truth, mapped))


def summarise(per_truth: list[dict], mapped: list[dict]) -> dict:
    once = [t for t in per_truth if t["status"] == "found once"]
    errors = np.array([t["extent_error"] for t in once]) if once else np.zeros((0, 3))
    return dict(
        objects=len(per_truth),
        found_once=len(once),
        found_once_clean=sum(not t["merged_with_table"] for t in once),
        split=sum(t["status"] == "split" for t in per_truth),
        duplicates=sum(max(0, len(t["tracks"]) - 1) for t in per_truth),
        missed=sum(t["status"] == "missed" for t in per_truth),
        spurious=sum(m["owner"] is None or not m["right_category"] for m in mapped),
        merged_with_table=sum(bool(m.get("merged_with_table")) for m in mapped),
        extent_error_mean=float(errors.mean()) if len(errors) else None,
        extent_error_max=float(errors.max()) if len(errors) else None,
    )


def map_scene(folder: pathlib.Path, args):
    from prenom_warp.data.datasets import open_sequence
    from prenom_warp.mapping import Mapper, MapperConfig

    # prenom map's defaults but the training budget (it does not move the boxes) and the mesh resolution.
    config = MapperConfig(iterations=args.iterations, frame_iterations=args.frame_iterations, mesh_resolution=args.mesh_resolution,
                          trainer=dataclasses.replace(MapperConfig().trainer, n_rays=args.rays), device=args.device)
    mapper = Mapper(config)
    sequence = open_sequence(folder, stride=args.stride)
    for frame in sequence:
        mapper.process_frame(frame)
    return mapper.finish(), mapper


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="*", default=[11, 12, 13, 14])
    parser.add_argument("--objects", type=int, default=5)
    parser.add_argument("--frames", type=int, default=36)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--sensor", default="structured_light")
    parser.add_argument("--masks", default="segmenter")
    parser.add_argument("--poses", default="exact")
    parser.add_argument("--iterations", type=int, default=30, help="training iterations per object")
    parser.add_argument("--frame-iterations", type=int, default=5, help="online training steps per frame")
    parser.add_argument("--rays", type=int, default=1024)
    parser.add_argument("--mesh-resolution", type=int, default=32)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--stride", type=int, default=1, help="use every n-th frame")
    parser.add_argument("--scenes", type=pathlib.Path, default=pathlib.Path("build/eval_association/scenes"))
    parser.add_argument("--scene-dir", type=pathlib.Path, nargs="*", default=[], help="also score these Cube Diorama folders")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("build/eval_association"))
    args = parser.parse_args(argv)

    folders = [scene_folder(args.scenes, seed, args) for seed in args.seeds] + list(args.scene_dir)
    scenes = []
    for folder in folders:
        start = time.perf_counter()
        objects, mapper = map_scene(folder, args)
        truths = ground_truth(folder)
        result = score_scene(objects, truths)
        result.update(scene=str(folder), seconds=time.perf_counter() - start, timings=mapper.timings)
        scenes.append(result)
        s = result["summary"]
        print(f"{folder.name}: {s['found_once']}/{s['objects']} found once ({s['found_once_clean']} without table), "
              f"{s['duplicates']} duplicates, {s['missed']} missed, {s['spurious']} spurious, "
              f"extent error {s['extent_error_mean'] if s['extent_error_mean'] is None else round(s['extent_error_mean'], 3)}")
        for t in result["truths"]:
            size = " x ".join(f"{100 * v:.1f}" for v in t["size"])
            got = " x ".join(f"{100 * v:.1f}" for v in t.get("mapped_size", [])) or "-"
            print(f"   {t['category']:<8} {t['status']:<10} true {size:<20} mapped {got}")
    totals = {key: sum(s["summary"][key] for s in scenes) for key in
              ("objects", "found_once", "found_once_clean", "split", "duplicates", "missed", "spurious", "merged_with_table")}
    errors = [e for s in scenes for t in s["truths"] if t["status"] == "found once" for e in t["extent_error"]]
    totals["extent_error_mean"] = float(np.mean(errors)) if errors else None
    payload = dict(name="eval_association", commit=git_commit(), argv=sys.argv[1:] if argv is None else list(argv),
                   settings={k: (str(v) if isinstance(v, pathlib.Path) else v) for k, v in vars(args).items() if k != "scene_dir"},
                   totals=totals, scenes=scenes)
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(str(args.out / "eval_association.json"), payload)
    print("totals:", json.dumps(totals))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
