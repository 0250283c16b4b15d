"""The line-of-sight term against the paper's loss, one object at a time.

Per category and sensor preset: one procedural test instance rendered from
30 views (160x120 by default), trained from a random start with the default
architecture and ground-truth object state, once with the paper's loss
(``free_space_margin=None``) and once per margin setting, meshed (64^3) and
scored against the true mesh (Chamfer, accuracy, completion in mm).
docs/design.md, "The training loss and the line-of-sight term", records a
run and says which categories the default was chosen on.

    python benchmarks/line_of_sight.py --categories mug,laptop --sensors ideal,structured_light \\
        --margins paper,0.003,0.01 --out build/bench/line_of_sight.json
    python benchmarks/line_of_sight.py --categories book,display,chair --margins paper,default
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import environment, write_json  # noqa: E402

from prenom_warp.base.errors import InputValueError  # noqa: E402
from prenom_warp.core.field import NeRFArchitecture, ObjectField  # noqa: E402
from prenom_warp.core.mesh import extract_mesh  # noqa: E402
from prenom_warp.core.metrics import reconstruction_metrics  # noqa: E402
from prenom_warp.core.rays import ObjectState  # noqa: E402
from prenom_warp.core.trainer import ObjectTrainer, TrainerConfig, TrainingView  # noqa: E402
from prenom_warp.data.sensors import SensorNoise  # noqa: E402
from prenom_warp.data.shapes import ProceduralShapes  # noqa: E402
from prenom_warp.data.tasks import TaskConfig, make_task  # noqa: E402


def margin_settings(names: str) -> dict:
    """``paper`` -> the paper's loss, ``default`` -> TrainerConfig's defaults,
    a number -> that free_space_margin (metres) with no depth-squared part."""
    out = {}
    for name in names.split(","):
        if name == "paper":
            out[name] = dict(free_space_margin=None)
        elif name == "default":
            out[name] = {}
        else:
            out[name] = dict(free_space_margin=float(name), free_space_margin_per_m2=0.0)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--categories", default="mug,laptop")
    parser.add_argument("--sensors", default="ideal,structured_light", help="comma-separated SensorNoise presets")
    parser.add_argument("--margins", default="paper,default", help="comma-separated: paper, default, or metres")
    parser.add_argument("--instances", default="0", help="comma-separated indices into each category's test split")
    parser.add_argument("--iterations", type=int, default=300)
    parser.add_argument("--rays", type=int, default=1024)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=120)
    parser.add_argument("--out", default="build/bench/line_of_sight.json")
    args = parser.parse_args(argv)

    device = torch.device(args.device)
    settings = margin_settings(args.margins)
    rows = []
    for category in args.categories.split(","):
        source = ProceduralShapes(category, n_instances=20, seed=0)
        for index in (int(i) for i in args.instances.split(",")):
            instance = source.split("test", seed=0)[index]
            for sensor in args.sensors.split(","):
                noise = None if sensor == "ideal" else SensorNoise.preset(sensor)
                config = TaskConfig(width=args.width, height=args.height, n_train_views=(30, 30), n_test_views=(1, 1),
                                    noise=noise)  # fmt: skip
                task = make_task(source, instance, seed=0, config=config, device="cuda" if device.type == "cuda" else "cpu")
                views = [TrainingView.from_frame(f, f.detections[0]) for f in task.train_views if f.detections]
                state = ObjectState(task.T_world_object, task.size)
                truth = task.mesh.copy().apply_transform(task.T_world_object)
                for name, overrides in settings.items():
                    field = ObjectField(NeRFArchitecture(), device=device, seed=0)
                    trainer = ObjectTrainer(field, views, state, TrainerConfig(n_rays=args.rays, seed=0, **overrides))
                    t0 = time.perf_counter()
                    trainer.train(iterations=args.iterations)
                    row = dict(category=category, instance=instance, sensor=sensor, loss=name,
                               iterations=args.iterations, train_seconds=time.perf_counter() - t0)  # fmt: skip
                    try:
                        mesh = extract_mesh(field, resolution=64, state=state, world=True)
                        scores = reconstruction_metrics(mesh, truth, n_samples=50_000, seed=0, n_emd=None)
                        row.update(chamfer_mm=10 * scores["chamfer_cm"], accuracy_mm=10 * scores["accuracy_cm"],
                                   completion_mm=10 * scores["completion_cm"])  # fmt: skip
                    except InputValueError as error:  # no surface on the grid: a result, not a crash
                        row.update(no_surface=str(error)[:200])
                    rows.append(row)
                    print(row, flush=True)
    write_json(args.out, {"environment": environment(device), "settings": {k: v for k, v in settings.items()},
                          "image": [args.width, args.height], "rays": args.rays, "rows": rows})  # fmt: skip
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
