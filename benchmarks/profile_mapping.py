"""Where mapping's non-training time goes: the room's frames through the mapper, without training.

Runs ``Mapper.process_frame`` over a sequence with ``frame_iterations=0``
(association, keyframes and object initialisation only, no checkpoints),
``--repeats`` times, each in a fresh process (the one-time costs a warm-up
is about are paid once per process), alternating the background warm-up on
and off when ``--warm-up both``, and writes the per-stage timings (medians
and every run) to JSON. ``--cprofile N`` also prints the N most expensive
functions of one extra run (after the last timed one, in its process).

    python benchmarks/profile_mapping.py --device cpu --warm-up both --repeats 2 --out results/cpu/profile_mapping.json
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import json
import os
import pstats
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import environment, write_json  # noqa: E402

from prenom_warp.datasets import open_sequence  # noqa: E402
from prenom_warp.mapping import Mapper, MapperConfig  # noqa: E402

ROOM = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "datasets", "cube_diorama", "room")


def run_once(frames, config: MapperConfig, warm_up: bool) -> dict:
    """Seconds per mapper stage (and in all) for one pass over ``frames``."""
    start = time.perf_counter()
    mapper = Mapper(config, warm_up=warm_up)
    for frame in frames:
        mapper.process_frame(frame)
    if mapper._warmup is not None:
        mapper._warmup.wait()  # a warm-up still running counts (nothing initialised: it was never waited for)
    return dict(mapper.timings, total=time.perf_counter() - start, warm_up=warm_up)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default=ROOM, help="Cube Diorama sequence folder (default: ../shared's room)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--priors", default=None, help="prior folder (default: the shipped priors)")
    parser.add_argument("--warm-up", choices=("on", "off", "both"), default="off")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--cprofile", type=int, default=0, metavar="N", help="print the N top functions of one more run")
    parser.add_argument("--out", default=None, help="JSON file to write")
    parser.add_argument("--one", choices=("on", "off"), default=None, help=argparse.SUPPRESS)  # a child run
    args = parser.parse_args(argv)
    if args.one is None:
        return _parent(args)

    sequence = open_sequence(args.scene, format="cube_diorama")
    frames = [sequence[i] for i in range(len(sequence))]  # read once: disk time is not the mapper's
    config = dataclasses.replace(
        MapperConfig(device=args.device), frame_iterations=0, checkpoint_every=0,
        prior_paths=[args.priors] if args.priors else [],
    )  # fmt: skip
    print(json.dumps(run_once(frames, config, args.one == "on")))
    if args.cprofile:
        profile = cProfile.Profile()
        profile.runcall(run_once, frames, config, args.one == "on")
        pstats.Stats(profile, stream=sys.stderr).sort_stats("tottime").print_stats(args.cprofile)
    return 0


def _parent(args) -> int:
    import subprocess

    child = [sys.executable, __file__, "--scene", args.scene, "--device", args.device]
    child += ["--priors", args.priors] if args.priors else []
    settings = {"on": [True], "off": [False], "both": [True, False]}[args.warm_up]
    runs = []
    for repeat in range(args.repeats):
        for warm in settings:
            extra = ["--cprofile", str(args.cprofile)] if args.cprofile and repeat == args.repeats - 1 else []
            out = subprocess.run([*child, *extra, "--one", "on" if warm else "off"],
                                 check=True, stdout=subprocess.PIPE, text=True).stdout  # fmt: skip
            runs.append(json.loads(out.strip().splitlines()[-1]))
    medians = {}
    for warm in settings:
        mine = [r for r in runs if r["warm_up"] == warm]
        medians["on" if warm else "off"] = {k: statistics.median(r[k] for r in mine) for k in mine[0] if k != "warm_up"}
    for name, stages in medians.items():
        print(f"warm-up {name}: " + ", ".join(f"{k} {v:.2f} s" for k, v in stages.items()))
    if args.out:
        document = dict(benchmark="profile_mapping", environment=environment(torch.device(args.device)),
                        scene=args.scene, repeats=args.repeats, medians=medians, runs=runs)  # fmt: skip
        write_json(args.out, document)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
