"""Camera tracking: frames per second, absolute trajectory error and relative pose error per backend.

Sequences (their own poses are the ground truth; the tracker sees only the
first one, its anchor):

- ``room``: the real Cube Diorama room (``../shared/datasets/cube_diorama/room``,
  100 frames about 6 cm / 4 deg apart), skipped when absent;
- ``suite``: one generated scene like the suite's (``prenom_warp.data.scenes``,
  100-frame orbit, ``--suite-seed``);
- ``orbit``: a dense generated orbit of ``--orbit-frames`` frames (300).

Images are the scenes' full 640x480 unless ``--scale`` shrinks the generated
ones (the room is always full size). Frames are decoded before timing; the
figure is the tracker alone (odometry, keyframes, the model ICP), one frame
after another, each pose back on the host (so CUDA work is synchronised).
A short warm-up run on the first frames comes first (CUDA context, kernels).
Backends: ``open3d`` (CPU, when installed) and ``torch`` (the device given).

    python benchmarks/bench_tracking.py --device cuda --out build/bench/tracking.json
    python benchmarks/bench_tracking.py --device cpu --sequences orbit --scale 0.25 --orbit-frames 300 --threads 1
    python benchmarks/bench_tracking.py --device cpu --sequences suite,orbit --save-frames build/tracking-frames --no-track
    python benchmarks/bench_tracking.py --device cuda --frames build/tracking-frames   # where Warp or trimesh is missing
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import environment, write_json  # noqa: E402

from prenom_warp.base.errors import InputValueError  # noqa: E402
from prenom_warp.tracking import Tracker, TrackingConfig  # noqa: E402
from prenom_warp.tracking.odometry import resolve_backend  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
ROOM = ROOT.parent / "shared" / "datasets" / "cube_diorama" / "room"
SEQUENCES = ("room", "suite", "orbit")


def _scene_config(n_frames: int, scale: float):
    from prenom_warp.data.scenes import SceneConfig

    base = SceneConfig()
    width, height = int(round(base.width * scale)), int(round(base.height * scale))
    return SceneConfig(n_frames=n_frames, width=width, height=height, focal=base.focal * scale,
                       cx=(width - 1) / 2.0, cy=(height - 1) / 2.0)


def save_frames(path: pathlib.Path, frames: list) -> None:
    """Frames as 8-bit colour, depth in 0.1 mm steps and poses in one compressed .npz (numpy only to read back)."""
    k = frames[0].intrinsics
    np.savez_compressed(
        path,
        rgb=np.stack([np.round(f.rgb * 255).astype(np.uint8) for f in frames]),
        depth=np.stack([np.round(f.depth * 1e4).clip(0, 65535).astype(np.uint16) for f in frames]),
        poses=np.stack([f.T_world_camera for f in frames]),
        intrinsics=np.array([k.fx, k.fy, k.cx, k.cy, k.width, k.height], dtype=np.float64),
    )


def read_frames(path: pathlib.Path) -> list:
    """The frames :func:`save_frames` wrote."""
    from prenom_warp.base.frames import CameraIntrinsics, RGBDFrame

    data = np.load(path)
    fx, fy, cx, cy, w, h = data["intrinsics"].tolist()
    k = CameraIntrinsics(fx, fy, cx, cy, int(w), int(h))
    return [RGBDFrame((rgb / 255.0).astype(np.float32), (depth / 1e4).astype(np.float32), pose, k, index=i)
            for i, (rgb, depth, pose) in enumerate(zip(data["rgb"], data["depth"], data["poses"]))]


def load_frames(name: str, args) -> list:
    """The decoded frames of one sequence (their poses the ground truth), or [] when it is absent."""
    if args.frames is not None:
        path = args.frames / f"{name}.npz"
        if not path.exists():
            print(f"{name}: {path} absent, skipped", file=sys.stderr)
            return []
        return read_frames(path)[: args.max_frames or None]
    if name == "room":
        from prenom_warp.data.datasets import open_sequence

        if not (args.room / "transforms.json").exists():
            print(f"room: {args.room} absent, skipped", file=sys.stderr)
            return []
        sequence = open_sequence(args.room, "cube_diorama")
        return [sequence[i] for i in range(min(len(sequence), args.max_frames or len(sequence)))]
    from prenom_warp.data.scenes import generate_scene

    n_frames = 100 if name == "suite" else args.orbit_frames
    seed = args.suite_seed if name == "suite" else args.orbit_seed
    scene = generate_scene(seed, _scene_config(n_frames, args.scale), device=args.render_device)
    return scene.frames[: args.max_frames or None]


def track(frames: list, backend: str, device: str, config: TrackingConfig) -> dict:
    config = dataclasses.replace(config, backend=backend)
    warm = Tracker(frames[0].intrinsics, config, device)
    for frame in frames[: min(4, len(frames))]:  # CUDA context, allocator, first launches
        warm.track(frame)
    tracker = Tracker(frames[0].intrinsics, config, device)
    start = time.perf_counter()
    for frame in frames:
        tracker.track(frame)
    seconds = time.perf_counter() - start
    report = tracker.report()
    errors = report.get("errors", {})
    ate, rpe = errors.get("ate", {}), errors.get("rpe", {})
    return dict(
        backend=tracker.backend,
        device=device,
        frames=len(frames),
        tracked=report["tracked"],
        lost=report["lost"],
        keyframes=len(report["keyframes"]),
        icp_accepted=report["icp_accepted"],
        seconds=seconds,
        frames_per_second=len(frames) / seconds,
        ate_rmse_cm=None if not ate else 100 * ate["rmse_m"],
        ate_max_cm=None if not ate else 100 * ate["max_m"],
        rpe_rotation_deg_rmse=rpe.get("rotation_deg_rmse"),
        rpe_rotation_deg_max=rpe.get("rotation_deg_max"),
        rpe_translation_cm_rmse=None if rpe.get("translation_m_rmse") is None else 100 * rpe["translation_m_rmse"],
        rpe_translation_cm_max=None if rpe.get("translation_m_max") is None else 100 * rpe["translation_m_max"],
    )


def _backends(choice: str, device: str) -> list:
    if choice != "auto":
        return choice.split(",")
    backends = ["torch"]
    if device == "cpu":
        try:
            resolve_backend("open3d", "cpu")  # an error where open3d is not installed
            backends.insert(0, "open3d")
        except InputValueError:
            pass
    return backends


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="torch device of the torch backend")
    parser.add_argument("--backends", default="auto", help="comma-separated open3d,torch (auto: open3d on the CPU if installed, and torch)")
    parser.add_argument("--sequences", default=",".join(SEQUENCES), help=f"comma-separated, of {', '.join(SEQUENCES)}")
    parser.add_argument("--room", type=pathlib.Path, default=ROOM)
    parser.add_argument("--scale", type=float, default=1.0, help="image scale of the generated sequences (1: 640x480)")
    parser.add_argument("--orbit-frames", type=int, default=300)
    parser.add_argument("--orbit-seed", type=int, default=1)
    parser.add_argument("--suite-seed", type=int, default=2)
    parser.add_argument("--max-frames", type=int, default=None, help="track only the first frames of each sequence")
    parser.add_argument("--render-device", default=None, help="Warp device rendering the generated scenes (default: --device)")
    parser.add_argument("--save-frames", type=pathlib.Path, default=None, metavar="DIR",
                        help="also write each sequence's frames to DIR/NAME.npz (8-bit colour, 0.1 mm depth)")
    parser.add_argument("--frames", type=pathlib.Path, default=None, metavar="DIR",
                        help="read the sequences from DIR/NAME.npz (--save-frames) instead of rendering or decoding them: "
                             "for a machine without the renderer's dependencies")
    parser.add_argument("--no-track", dest="track_none", action="store_true", help="only write --save-frames, track nothing")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's own)")
    parser.add_argument("--out", default=str(ROOT / "build" / "bench" / "tracking.json"))
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    args.render_device = args.render_device or args.device
    config = TrackingConfig()
    results = dict(environment=environment(torch.device(args.device)), config=dataclasses.asdict(config),
                   scale=args.scale, torch_threads=torch.get_num_threads(), argv=sys.argv[1:] if argv is None else list(argv),
                   sequences={})
    for name in args.sequences.split(","):
        if name not in SEQUENCES:
            parser.error(f"--sequences: unknown {name!r} (expected {', '.join(SEQUENCES)})")
        frames = load_frames(name, args)
        if not frames:
            continue
        if args.save_frames is not None:
            args.save_frames.mkdir(parents=True, exist_ok=True)
            save_frames(args.save_frames / f"{name}.npz", frames)
            print(f"{name}: wrote {args.save_frames / (name + '.npz')}", flush=True)
        if args.track_none:
            continue
        k = frames[0].intrinsics
        runs = {}
        for backend in _backends(args.backends, args.device):
            device = "cpu" if backend == "open3d" else args.device
            runs[backend] = track(frames, backend, device, config)
            r = runs[backend]
            print(f"{name} {k.width}x{k.height} {len(frames)} frames, {backend} on {device}: {r['frames_per_second']:.1f} fps, "
                  f"ATE {r['ate_rmse_cm']:.2f} cm, RPE {r['rpe_rotation_deg_rmse']:.3f} deg / {r['rpe_translation_cm_rmse']:.2f} cm "
                  f"(max {r['rpe_rotation_deg_max']:.3f} deg), lost {len(r['lost'])}, keyframes {r['keyframes']}", flush=True)
        results["sequences"][name] = dict(width=k.width, height=k.height, frames=len(frames), runs=runs)
    write_json(args.out, results)
    return results


if __name__ == "__main__":
    main()
