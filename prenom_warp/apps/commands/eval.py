"""``prenom eval``: compare a mapper output folder with a scene's ground truth (prenom_warp.evaluation.evaluate).

The config is :class:`prenom_warp.evaluation.evaluate.EvalConfig`; the flags below
override ``--config``. The evaluation runs on the CPU (NumPy, SciPy):
``--device`` is accepted for consistency and only logged.

``--peer tsdf`` also fuses the scene's frames per object with TSDF fusion
(:mod:`prenom_warp.evaluation.tsdf_peer`, open3d; the dataset's instance ids
trusted) and evaluates those meshes with the same config into ``OUT/tsdf/``
(``eval.json``, ``eval.md``, ``meshes/``), then prints both scene means.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from ._common import add_shared_arguments, build_config

NAME = "eval"
HELP = "evaluate a mapper output folder against a scene's ground truth; writes eval.json and eval.md"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from prenom_warp.evaluation.evaluate import EvalConfig

    d = EvalConfig()
    parser.add_argument("run_dir", type=pathlib.Path, help="a mapper output folder (objects.json, meshes/)")
    parser.add_argument("--gt", type=pathlib.Path, required=True, help="the scene with ground truth (a Cube Diorama folder)")
    parser.add_argument("--samples", type=int, default=d.n_samples, help="surface samples per mesh")
    parser.add_argument("--emd-points", type=int, default=d.n_emd, help="EMD subsample size (0: skip the EMD)")
    parser.add_argument("--gt-stride", type=int, default=d.gt_stride, help="fuse every n-th frame for ground truth without meshes")
    parser.add_argument("--peer", choices=("tsdf",), default=None,
                        help="also evaluate a classical peer made from the --gt scene's own frames (all of them): tsdf, "
                             "per-object TSDF fusion (open3d, 3 mm voxels, the dataset's instance ids trusted), into OUT/tsdf/")
    add_shared_arguments(parser, out_help="where eval.json, eval.md and prenom.log go (default: RUN_DIR)",
                         seed_default=d.seed, seed_help="seed of the surface samples",
                         device_help="unused: the evaluation runs on the CPU (accepted for consistency)",
                         config_help="JSON/YAML of EvalConfig keys (n_samples, n_emd, thresholds_cm, margin_frac, "
                                     "max_match_m, gt_voxel, gt_stride, seed)")


def _emd(data: dict, value) -> None:
    data["n_emd"] = value or None  # 0 skips the EMD


_FLAGS = {"samples": "n_samples", "emd_points": _emd, "gt_stride": "gt_stride", "seed": "seed"}


def out_dir(args: argparse.Namespace):
    """--out, else RUN_DIR when it exists (a missing RUN_DIR is an error to report, not a folder to create)."""
    return args.out or (args.run_dir if args.run_dir.is_dir() else None)


def make_config(args: argparse.Namespace):
    from prenom_warp.base.errors import InputValueError
    from prenom_warp.evaluation.evaluate import EvalConfig

    if args.samples < 1 or args.emd_points is not None and args.emd_points < 0 or args.gt_stride < 1:
        raise InputValueError("--samples and --gt-stride must be >= 1, --emd-points >= 0")
    return build_config(EvalConfig, args, _FLAGS)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from prenom_warp.evaluation.evaluate import evaluate_run, write_eval

    config = make_config(args)
    bars = []  # opened at the first object, so that a refused input prints its one error line only

    def progress(row) -> None:
        if not bars:
            bars.append(tqdm(desc="evaluate", unit="object", file=sys.stderr))
        bars[0].update(1)

    try:
        result = evaluate_run(args.run_dir, args.gt, config, progress=progress)
    finally:
        for bar in bars:
            bar.close()
    json_path, md_path = write_eval(args.out or args.run_dir, result)
    print(md_path.read_text())
    print(f"wrote {json_path} and {md_path}")
    if args.peer == "tsdf":
        _tsdf_peer(args, config, result, pathlib.Path(args.out or args.run_dir) / "tsdf")
    return 0


def _tsdf_peer(args: argparse.Namespace, config, result: dict, peer_dir: pathlib.Path) -> None:
    """Fuse, mesh and evaluate the TSDF peer of the --gt scene into ``peer_dir``; print both scene means."""
    from prenom_warp.evaluation.evaluate import evaluate_objects, load_ground_truth, write_eval
    from prenom_warp.evaluation.tsdf_peer import TSDFConfig, open3d_available, run_tsdf_peer
    from prenom_warp.base.errors import PrenomError

    if not open3d_available():
        raise PrenomError("--peer tsdf needs open3d, which cannot be imported here (pip install open3d)")
    peer = run_tsdf_peer(args.gt, TSDFConfig())
    (peer_dir / "meshes").mkdir(parents=True, exist_ok=True)
    for record, mesh in zip(peer["records"], peer["meshes"]):
        record["mesh"] = f"meshes/tsdf_{record['id']}.ply"
        mesh.export(peer_dir / record["mesh"])
    peer_result = evaluate_objects(peer["records"], peer["meshes"], load_ground_truth(args.gt, config), config)
    peer_result.update(run_dir=str(peer_dir), scene_dir=str(args.gt), peer="tsdf", tsdf_config=TSDFConfig().to_dict(),
                       fusion_seconds=peer["seconds"], n_frames=peer["n_frames"])
    json_path, md_path = write_eval(peer_dir, peer_result)
    print(f"\nTSDF peer ({peer['n_frames']} frames fused in {peer['seconds']:.1f} s): wrote {json_path} and {md_path}")
    print(f"{'scene mean':<12} {'objects':>7} {'missed':>6} {'acc. (cm)':>9} {'comp. (cm)':>10} {'Chamfer (cm)':>12} {'CR < 0.4 cm':>11}")
    for name, scene in (("run", result["scene"]), ("tsdf", peer_result["scene"])):
        cells = [f"{scene[k]:.3f}" if scene.get(k) is not None else "-" for k in
                 ("accuracy_cm", "completion_cm", "chamfer_cm", "completion_ratio_0.4cm")]
        print(f"{name:<12} {scene['n_objects']:>7} {scene['n_missed']:>6} {cells[0]:>9} {cells[1]:>10} {cells[2]:>12} {cells[3]:>11}")


__all__ = ["NAME", "HELP", "add_arguments", "make_config", "out_dir", "run"]
